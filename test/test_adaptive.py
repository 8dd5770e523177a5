"""RBF network (eq. 6), Nussbaum gain (eq. 17) and the adaptive laws (eqs. 18-21)."""

import math

import numpy as np
import pytest

from heli_common.errors import ConfigError
from heli_controller.adaptive import AdaptiveNNFTC, ConventionalRBF, adaptive_from_config
from heli_controller.base import RefSample
from heli_controller.nussbaum import nussbaum, nussbaum_derivative
from heli_controller.rbf import RBFNetwork, rbf_input
from heli_sim import dynamics
from heli_sim.params import PAPER


def test_rbf_values_match_eq6():
    net = RBFNetwork.from_layout()
    assert net.n_nodes == 7 and net.n_inputs == 10
    phi = np.linspace(-0.5, 0.5, 10)
    psi = net(phi)
    for i, c in enumerate((-1.2, -0.8, -0.4, 0.0, 0.4, 0.8, 1.2)):
        assert psi[i] == pytest.approx(math.exp(-np.sum((phi - c) ** 2) / 0.25), rel=1e-12)
    assert net(np.full(10, 0.4))[4] == pytest.approx(1.0)  # at a centre
    assert np.allclose(net(np.stack([phi, phi])), np.stack([psi, psi]))


def test_rbf_grid_layout():
    net = RBFNetwork.from_layout(layout="grid", grid_inputs=(0, 1, 2))
    assert net.n_nodes == 343
    assert np.allclose(net.centers[:, 3:], 0.0)
    with pytest.raises(ConfigError, match="rbf_grid_inputs"):
        RBFNetwork.from_layout(layout="grid", grid_inputs=(0, 0))
    with pytest.raises(ConfigError, match="rbf_layout: expected one of diagonal, grid"):
        RBFNetwork.from_layout(layout="hex")


def test_nussbaum_values():
    assert nussbaum(0.0) == 0.0
    assert nussbaum(math.pi) == pytest.approx(-math.pi**2)
    assert nussbaum(2 * math.pi) == pytest.approx(4 * math.pi**2)
    k = np.linspace(-7, 7, 101); e = 1e-6
    assert np.allclose(nussbaum_derivative(k), (nussbaum(k + e) - nussbaum(k - e)) / (2 * e), atol=1e-6)
    # Nussbaum property: the running mean of N swings to both signs with growing magnitude.
    kk = np.linspace(0, 60, 200001)
    avg = np.cumsum(nussbaum(kk)) * (kk[1] - kk[0]) / np.maximum(kk, 1e-9)
    assert avg.max() > 40 and avg.min() < -40  # (1/k) int_0^k N ~ k sin k


def _sample():
    x = np.array([0.05, -0.02, 0.1, 0.3])
    ref = RefSample(np.array([0.04, 0.01]), np.array([0.2, 0.25]), np.array([-0.04, -0.01]))
    c = np.array([2.0, 0.3, -0.1, 2.5])
    return x, ref, c


def test_proposed_law_matches_equations_by_hand():
    ctrl = AdaptiveNNFTC(PAPER)
    x, ref, c = _sample()
    u, cd = ctrl.rhs(0.0, x, ref, c)
    k1, k2, lam, gam, gam1, s, s1 = 25.0, 45.0, 0.01, 2.0, 5.0, 1e-4, 1e-4
    z1 = x[:2] - ref.yd
    z2 = x[2:] - (ref.yd_dot - k1 * z1)
    psi = RBFNetwork.from_layout()(rbf_input(x, ref.yd, ref.yd_dot, ref.yd_ddot))
    S = psi @ psi
    xi = z1 + k2 * z2 + dynamics.F(x, PAPER) + c[0] / (2 * lam**2) * z2 * S + c[1:3]
    u_hand = np.linalg.solve(dynamics.G(x, PAPER), c[3] ** 2 * math.cos(c[3]) * xi)
    assert np.allclose(u, u_hand, rtol=1e-12)
    assert cd[0] == pytest.approx(gam * (z2 @ z2 * S / (2 * lam**2) - s * c[0]), rel=1e-12)
    assert np.allclose(cd[1:3], gam1 * (z2 - s1 * c[1:3]), rtol=1e-12)
    assert cd[3] == pytest.approx(z2 @ xi, rel=1e-12)


def test_printed_signs_flag_flips_only_the_leakage():
    x, ref, c = _sample()
    _, fixed = AdaptiveNNFTC(PAPER).rhs(0.0, x, ref, c)
    _, printed = AdaptiveNNFTC(PAPER, printed_signs=True).rhs(0.0, x, ref, c)
    assert printed[0] - fixed[0] == pytest.approx(2 * 2.0 * 1e-4 * c[0])
    assert np.allclose(printed[1:3] - fixed[1:3], 2 * 5.0 * 1e-4 * c[1:3])
    assert printed[3] == fixed[3]


def test_conventional_law_shapes_and_equation():
    ctrl = ConventionalRBF(PAPER)
    assert ctrl.n_states == 3 + 14
    x, ref, _ = _sample()
    c = ctrl.initial_state()
    c[3:] = np.arange(14) * 0.01
    u, cd = ctrl.rhs(0.0, x, ref, c)
    psi = ctrl.rbf(rbf_input(x, ref.yd, ref.yd_dot, ref.yd_ddot))
    z1 = x[:2] - ref.yd; z2 = x[2:] - (ref.yd_dot - 25 * z1)
    W = c[3:].reshape(7, 2)
    assert np.allclose(cd[3:].reshape(7, 2), 2.0 * (np.outer(psi, z2) - 1e-4 * W))
    xi = z1 + 45 * z2 + dynamics.F(x, PAPER) + W.T @ psi + c[0:2]
    assert cd[2] == pytest.approx(z2 @ xi)
    # batched evaluation equals single
    ub, cdb = ctrl.rhs(0.0, np.stack([x, x]), RefSample(*(np.stack([a, a]) for a in (ref.yd, ref.yd_dot, ref.yd_ddot))), np.stack([c, c]))
    assert np.allclose(ub[1], u) and np.allclose(cdb[0], cd)


def test_config_and_runtime_gains():
    ctrl = adaptive_from_config({"k1": [10, 20], "theta_hat0": 1.5, "kappa0": 2.0}, PAPER)
    assert np.allclose(ctrl.gains.k1, [10, 20]) and np.allclose(ctrl.initial_state(), [1.5, 0, 0, 2.0])
    ctrl.set_gains(k2=[30.0, 30.0], **{"lambda": 0.02})
    assert ctrl.gains.lam == 0.02 and np.allclose(ctrl.gains.k2, 30.0)
    before = ctrl.gains
    with pytest.raises(ConfigError, match=r"adaptive.k1: expected 2 positive finite numbers"):
        ctrl.set_gains(k1=[1.0, -1.0])
    assert ctrl.gains is before


@pytest.mark.parametrize(("cfg", "match"), [
    ({"k1": [25.0]}, r"adaptive_controller.k1: expected 2 positive finite numbers, got 1 value"),
    ({"k2": [45.0, 0.0]}, r"adaptive_controller.k2: expected 2 positive"),
    ({"lambda": -0.01}, r"adaptive_controller.lambda: expected a positive number"),
    ({"gamma": float("inf")}, r"adaptive_controller.gamma: expected a finite number"),
    ({"sigma": -1.0}, r"adaptive_controller.sigma: expected a non-negative number"),
    ({"gama": 2.0}, r"adaptive_controller: unknown key 'gama'; valid keys are: .*gamma"),
    ({"printed_signs": "yes"}, r"adaptive_controller.printed_signs: expected true or false"),
    ({"rbf_width": 0.0}, r"adaptive_controller.rbf_width: expected a positive number"),
])
def test_config_errors(cfg, match):
    with pytest.raises(ConfigError, match=match):
        adaptive_from_config(cfg, PAPER)
