"""Plant model (eqs. 1-4), linearisation and integrators."""

import math

import numpy as np
import pytest

from heli_common.errors import ConfigError
from heli_sim import dynamics
from heli_sim.dynamics import Uncertainty
from heli_sim.integrators import euler_step, get_fixed_step, rk4_step
from heli_sim.params import PAPER, QUANSER, get_param_set
from heli_sim.plant import plant_from_config


def test_F_G_match_hand_computed_values():
    # th = 0.3 rad, thd = 0.5, psd = -0.7; paper Table 2 values, eq. (1)-(2) by hand.
    th, thd, psd = 0.3, 0.5, -0.7
    M, L, g = 1.075, 0.0071, 9.81
    jp = 0.0215 + M * L**2
    jy = 0.0237 + M * L**2 * math.cos(th) ** 2
    fp = (-M * g * L * math.cos(th) - 0.0171 * thd - M * L * psd**2 * math.sin(th) * math.cos(th)) / jp
    fy = (-0.232 * psd + 2 * M * L**2 * psd * thd * math.sin(th) * math.cos(th)) / jy
    x = np.array([th, 0.1, thd, psd])
    assert np.allclose(dynamics.F(x, PAPER), [fp, fy], rtol=1e-13)
    G = dynamics.G(x, PAPER)
    assert np.allclose(G, [[0.0015 / jp, 0.0021 / jp], [-0.0027 / jy, 0.0014 / jy]], rtol=1e-13)
    # Numbers pinned independently of the formulas above.
    assert dynamics.F(np.zeros(4), PAPER)[0] == pytest.approx(-3.4738, abs=1e-4)  # -M g L / (Jp + M L^2)
    assert G[0, 0] == pytest.approx(0.069592, abs=1e-6)


def test_quanser_centripetal_form_uses_ML2():
    x = np.array([0.4, 0.0, 0.0, 2.0])
    f_q = dynamics.F(x, QUANSER)[0]
    jp = QUANSER.Jp + QUANSER.M * QUANSER.L**2
    expect = (-QUANSER.M * QUANSER.g * QUANSER.L * math.cos(0.4)
              - QUANSER.M * QUANSER.L**2 * 4.0 * math.sin(0.4) * math.cos(0.4)) / jp
    assert f_q == pytest.approx(expect, rel=1e-13)
    printed = QUANSER.with_centripetal("printed")
    assert dynamics.F(x, printed)[0] != pytest.approx(f_q)


@pytest.mark.parametrize("p", [PAPER, QUANSER], ids=lambda p: p.name)
def test_G_invertible_over_operating_range(p):
    th = np.linspace(0.0, math.pi / 2 - 1e-3, 200)
    x = np.zeros((200, 4)); x[:, 0] = th
    G = dynamics.G(x, p)
    dets = np.linalg.det(G)
    assert np.all(np.abs(dets) > 1e-4)
    Gi = dynamics.G_inv(x, p)
    assert np.allclose(Gi @ G, np.eye(2), atol=1e-12)
    assert np.all(np.linalg.cond(G) < 1e3)


def test_uncertainty_enters_as_eq4():
    x = np.array([0.2, -0.1, 0.3, 0.4]); u = np.array([3.0, -2.0])
    unc = Uncertainty(np.array([0.1, -0.2]), 0.15, np.array([-1.0, 0.5]))
    xd = dynamics.derivative(x, u, PAPER, unc)
    F, G = dynamics.F(x, PAPER), dynamics.G(x, PAPER)
    expect = F + np.array([0.1, -0.2]) * F + np.diag([-1.0, 0.5]) @ ((G + 0.15 * G) @ u)
    assert np.allclose(xd[:2], x[2:]) and np.allclose(xd[2:], expect, rtol=1e-13)


def test_batch_matches_single():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(5, 4)); U = rng.normal(size=(5, 2))
    batch = dynamics.derivative(X, U, PAPER)
    for k in range(5):
        assert np.allclose(batch[k], dynamics.derivative(X[k], U[k], PAPER), rtol=1e-14)


@pytest.mark.parametrize("p", [PAPER, QUANSER], ids=lambda p: p.name)
def test_linearisation_matches_finite_differences(p):
    unc = Uncertainty(np.array([0.1, -0.2]), 0.15, np.array([-1.0, 1.0]))
    for x in (np.zeros(4), np.array([0.3, 0.2, -0.4, 0.6])):
        u = np.array([1.5, -2.0])
        A, B = dynamics.linearize(x, u, p, unc)
        eps = 1e-6
        An = np.column_stack([(dynamics.derivative(x + eps * e, u, p, unc) - dynamics.derivative(x - eps * e, u, p, unc)) / (2 * eps) for e in np.eye(4)])
        Bn = np.column_stack([(dynamics.derivative(x, u + eps * e, p, unc) - dynamics.derivative(x, u - eps * e, p, unc)) / (2 * eps) for e in np.eye(2)])
        assert np.allclose(A, An, rtol=1e-6, atol=1e-8)
        assert np.allclose(B, Bn, rtol=1e-6, atol=1e-8)


def test_rk4_is_fourth_order_and_euler_first():
    # Closed-loop-free plant with constant input from a non-trivial state, t in [0, 0.5].
    x0 = np.array([0.3, 0.1, 0.5, -0.4]); u = np.array([20.0, 5.0])
    f = lambda t, x: dynamics.derivative(x, u, PAPER)  # noqa: E731

    def solve(step, n):
        x, h = x0.copy(), 0.5 / n
        for i in range(n):
            x = step(f, i * h, x, h)
        return x

    ref = solve(rk4_step, 4096)
    errs = [np.abs(solve(rk4_step, n) - ref).max() for n in (16, 32, 64)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.7) & (orders < 4.3)), orders
    e_errs = [np.abs(solve(euler_step, n) - ref).max() for n in (64, 128)]
    assert 0.8 < math.log2(e_errs[0] / e_errs[1]) < 1.2


def test_unknown_integrator_and_param_set_are_errors():
    with pytest.raises(ConfigError, match=r"plant_sim.integrator: expected one of rk4, euler, got 'rk5'"):
        get_fixed_step("rk5")
    with pytest.raises(ConfigError, match=r"plant_sim.param_set: expected one of paper, quanser"):
        get_param_set("tamiya")
    with pytest.raises(ConfigError, match=r"plant_sim.integrator"):
        plant_from_config({"integrator": "midpoint"})


def test_saturation_quantisation_noise_and_bounds():
    plant = plant_from_config({"param_set": "quanser", "saturation": True, "quantization": True,
                               "noise_std": [0.0, 0.0, 0.01, 0.0], "seed": 3})
    assert np.allclose(plant.applied_voltage(np.array([30.0, -20.0])), [24.0, -15.0])
    y = plant.measure(np.array([0.0123, 0.0456, 0.0, 0.0]))
    q = 2 * math.pi / np.array([4096, 8192])
    assert np.allclose(y[:2] / q, np.round(y[:2] / q))
    assert y[2] != 0.0 and y[3] == 0.0
    again = plant_from_config({"param_set": "quanser", "noise_std": [0.0, 0.0, 0.01, 0.0], "seed": 3})
    assert again.measure(np.zeros(4))[2] == plant_from_config(
        {"param_set": "quanser", "noise_std": [0.0, 0.0, 0.01, 0.0], "seed": 3}).measure(np.zeros(4))[2]
    assert plant.in_bounds(np.zeros(4)) and not plant.in_bounds(np.array([2.0, 0, 0, 0]))
    assert not plant.in_bounds(np.array([np.nan, 0, 0, 0]))


@pytest.mark.parametrize(("cfg", "match"), [
    ({"omega": [1.0, 0.0]}, r"plant_sim.omega: expected 2 nonzero finite numbers"),
    ({"omega": [1.0]}, r"plant_sim.omega: expected 2 nonzero finite numbers, got 1 value"),
    ({"delta_f": [0.1, float("nan")]}, r"plant_sim.delta_f: expected 2 finite numbers"),
    ({"delta_g": "big"}, r"plant_sim.delta_g: expected a number"),
    ({"physics_rate_hz": -5}, r"plant_sim.physics_rate_hz: expected a positive number"),
    ({"omgea": [1, 1]}, r"plant_sim: unknown key 'omgea'; valid keys are: .*omega"),
])
def test_plant_config_errors(cfg, match):
    with pytest.raises(ConfigError, match=match):
        plant_from_config(cfg)
