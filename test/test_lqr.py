"""Tests of the LQR baselines (heli_controller/lqr.py)."""

from __future__ import annotations

import numpy as np
import pytest

from heli_common.errors import ConfigError
from heli_controller.base import RefSample
from heli_controller.lqr import (
    PaperLQR,
    QuanserLQRI,
    discretize_zoh,
    dlqr,
    lqr_continuous,
    lqr_discrete,
    lqr_from_config,
    operating_point,
    riccati_residual_continuous,
    riccati_residual_discrete,
)
from heli_sim.dynamics import F, G, derivative, gravity_voltage, matvec
from heli_sim.params import PAPER, QUANSER

PARAM_SETS = [PAPER, QUANSER]
CONTROLLERS = [PaperLQR, QuanserLQRI]
PERIODS = [None, 1e-3, 1e-2]


def _ref(yd, yd_dot=(0.0, 0.0)) -> RefSample:
    yd = np.asarray(yd, dtype=float)
    return RefSample(yd, np.broadcast_to(np.asarray(yd_dot, float), yd.shape), np.zeros_like(yd))


# --------------------------------------------------------------------------------------
# design functions
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("p", PARAM_SETS, ids=lambda p: p.name)
@pytest.mark.parametrize("cls", CONTROLLERS, ids=lambda c: c.name)
@pytest.mark.parametrize("dt", PERIODS)
def test_riccati_residual_and_closed_loop_stability(p, cls, dt):
    ctrl = cls(p, control_period_s=dt)
    d = ctrl.design
    eig = np.linalg.eigvals(d.A - d.B @ d.K)
    if dt is None:
        assert riccati_residual_continuous(d.A, d.B, d.Q, d.R, d.P) <= 1e-9
        assert eig.real.max() < 0.0  # Hurwitz
    else:
        assert riccati_residual_discrete(d.A, d.B, d.Q, d.R, d.P) <= 1e-9
        assert np.abs(eig).max() < 1.0  # Schur
    assert np.allclose(d.P, d.P.T) and np.linalg.eigvalsh(d.P).min() > 0.0


@pytest.mark.parametrize("p", PARAM_SETS, ids=lambda p: p.name)
def test_lqr_functions_match_definitions(p):
    _, _, A, B = operating_point(p)
    Q, R = np.diag([200.0, 200.0, 100.0, 100.0]), np.diag([1.0, 2.0])
    K, P = lqr_continuous(A, B, Q, R)
    assert np.allclose(K, np.linalg.solve(R, B.T @ P))
    assert riccati_residual_continuous(A, B, Q, R, P) <= 1e-9
    dt = 5e-3
    Kd, Pd = lqr_discrete(A, B, Q, R, dt)
    Ad, Bd = discretize_zoh(A, B, dt)
    assert np.allclose(Kd, np.linalg.solve(R + Bd.T @ Pd @ Bd, Bd.T @ Pd @ Ad))
    assert riccati_residual_discrete(Ad, Bd, Q, R, Pd) <= 1e-9
    # the discrete gain tends to the continuous one as dt -> 0
    Kf, _ = lqr_discrete(A, B, Q, R, 1e-5)
    assert np.allclose(Kf, K, rtol=1e-3, atol=1e-3)


def test_residual_detects_a_wrong_solution():
    _, _, A, B = operating_point(QUANSER)
    Q, R = np.diag([200.0, 200.0, 100.0, 100.0]), np.eye(2)
    _, P = lqr_continuous(A, B, Q, R)
    assert riccati_residual_continuous(A, B, Q, R, 1.01 * P) > 1e-4


def test_zoh_matches_closed_form_for_double_integrator():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    Ad, Bd = discretize_zoh(A, B, 0.1)
    assert np.allclose(Ad, [[1.0, 0.1], [0.0, 1.0]])
    assert np.allclose(Bd, [[0.005], [0.1]])


def test_scalar_lqr_hand_derived():
    # x' = a x + b u, J = int q x^2 + r u^2:  p = r (a + sqrt(a^2 + b^2 q / r)) / b^2
    a, b, q, r = 0.5, 2.0, 3.0, 4.0
    K, P = lqr_continuous([[a]], [[b]], [[q]], [[r]])
    p_ref = r * (a + np.sqrt(a * a + b * b * q / r)) / (b * b)
    assert P[0, 0] == pytest.approx(p_ref, rel=1e-12)
    assert K[0, 0] == pytest.approx(b * p_ref / r, rel=1e-12)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (
            (np.zeros((4, 4)), np.zeros((4, 3)), np.eye(4), np.eye(2)),
            r"R matrix; expected \(3, 3\) but found \(2, 2\)",
        ),
        (
            (np.zeros((4, 4)), np.zeros((4, 2)), np.eye(3), np.eye(2)),
            r"Q matrix; expected \(4, 4\) but found \(3, 3\)",
        ),
        (
            (np.zeros((4, 3)), np.zeros((4, 2)), np.eye(4), np.eye(2)),
            r"A matrix; expected \(n, n\) but found \(4, 3\)",
        ),
        (
            (np.zeros((4, 4)), np.zeros((3, 2)), np.eye(4), np.eye(2)),
            r"B matrix; expected \(4, 2\) but found \(3, 2\)",
        ),
        (
            (np.zeros((2, 2)), np.eye(2), [[1.0, 1.0], [0.0, 1.0]], np.eye(2)),
            "Q matrix: expected a symmetric",
        ),
        (
            (np.zeros((2, 2)), np.eye(2), np.diag([1.0, -1.0]), np.eye(2)),
            "Q matrix: expected positive semidefinite",
        ),
        (
            (np.zeros((2, 2)), np.eye(2), np.eye(2), np.diag([1.0, 0.0])),
            "R matrix: expected positive definite",
        ),
        (
            (np.zeros((2, 2)), np.eye(2), np.eye(2), [[1.0, 0.5], [0.0, 1.0]]),
            "R matrix: expected a symmetric",
        ),
        (
            (np.zeros((2, 2)), np.eye(2), np.eye(2), [[1.0, np.nan], [np.nan, 1.0]]),
            "R matrix: expected finite",
        ),
    ],
)
def test_design_validation(args, match):
    with pytest.raises(ConfigError, match=match):
        lqr_continuous(*args)
    A, B, Q, R = args
    # the discrete path: lqr_discrete discretises first, so a non-square A goes to dlqr
    with pytest.raises(ConfigError, match=match):
        dlqr(A, B, Q, R) if np.shape(A)[0] != np.shape(A)[-1] else lqr_discrete(A, B, Q, R, 0.01)


def test_unstabilisable_or_undetectable_is_a_config_error():
    # an integrator the cost does not see has no stabilising ARE solution
    with pytest.raises(ConfigError, match="no stabilising"):
        lqr_continuous([[0.0]], [[1.0]], [[0.0]], [[1.0]])
    with pytest.raises(ConfigError, match="no stabilising"):
        lqr_continuous(np.eye(2), [[1.0], [0.0]], np.eye(2), [[1.0]])
    with pytest.raises(ConfigError, match="control_period_s"):
        lqr_discrete(np.eye(2), np.eye(2), np.eye(2), np.eye(2), 0.0)


# --------------------------------------------------------------------------------------
# PaperLQR
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("p", PARAM_SETS, ids=lambda p: p.name)
def test_operating_point_is_an_equilibrium(p):
    x0, u0, _, _ = operating_point(p)
    assert np.allclose(F(x0, p) + matvec(G(x0, p), u0), 0.0, atol=1e-12)


@pytest.mark.parametrize("p", PARAM_SETS, ids=lambda p: p.name)
@pytest.mark.parametrize("dt", [None, 1e-3])
def test_paper_lqr_holds_equilibrium(p, dt):
    ctrl = PaperLQR(p, control_period_s=dt)
    yd = np.deg2rad([[10.0, 15.0], [-20.0, 0.0], [35.0, -90.0]])  # a batch of references
    xd = np.concatenate([yd, np.zeros_like(yd)], axis=-1)
    u, c_dot = ctrl.rhs(0.0, xd, _ref(yd), ctrl.initial_state((3,)))
    u_ff = np.stack([ctrl.diagnostics(0.0, xd[i], _ref(yd[i]), np.zeros(0)) for i in range(3)])
    u_ff = np.array([[d["u_ff_pitch"], d["u_ff_yaw"]] for d in u_ff])
    assert u.shape == (3, 2) and c_dot.shape == (3, 0)
    assert np.allclose(u, u_ff)
    assert np.allclose(F(xd, p) + matvec(G(xd, p), u), 0.0, atol=1e-12)
    assert np.allclose(derivative(xd, u, p), 0.0, atol=1e-12)


def test_paper_lqr_law_and_names():
    ctrl = PaperLQR(QUANSER)
    assert ctrl.name == "lqr" and ctrl.state_names == () and ctrl.n_states == 0
    assert ctrl.K.shape == (2, 4)
    yd, yd_dot = np.array([0.1, 0.2]), np.array([0.3, -0.1])
    x = np.array([0.15, 0.1, 0.2, 0.05])
    u, _ = ctrl.rhs(0.0, x, _ref(yd, yd_dot), np.zeros(0))
    u_ff, _ = ctrl.rhs(0.0, np.concatenate([yd, yd_dot]), _ref(yd, yd_dot), np.zeros(0))
    assert np.allclose(u, u_ff - ctrl.K @ (x - np.concatenate([yd, yd_dot])))
    d = ctrl.diagnostics(0.0, x, _ref(yd, yd_dot), np.zeros(0))
    assert d["e_theta"] == pytest.approx(0.05) and d["e_psi"] == pytest.approx(-0.1)
    assert {"u_ff_pitch", "u_ff_yaw", "u_pitch", "u_yaw"} <= set(d)
    assert all(isinstance(v, float) for v in d.values())


def test_controllers_use_only_the_nominal_model():
    # the constructors take no uncertainty / omega; the gain is the nominal design
    import inspect

    for cls in CONTROLLERS:
        names = set(inspect.signature(cls).parameters)
        assert not names & {"unc", "uncertainty", "omega", "delta_f", "delta_g"}
    _, _, A, B = operating_point(PAPER)
    K, _ = lqr_continuous(A, B, np.diag([200.0, 200.0, 100.0, 100.0]), np.eye(2))
    assert np.allclose(PaperLQR(PAPER).K, K)


@pytest.mark.parametrize("cls", CONTROLLERS, ids=lambda c: c.name)
def test_rhs_broadcasts_over_batch(cls):
    rng = np.random.default_rng(0)
    ctrl = cls(QUANSER)
    x = rng.normal(scale=0.3, size=(3, 5, 4))
    yd = rng.normal(scale=0.3, size=(3, 5, 2))
    yd_dot = rng.normal(scale=0.3, size=(3, 5, 2))
    c = rng.normal(scale=0.5, size=(3, 5, ctrl.n_states))
    ref = RefSample(yd, yd_dot, np.zeros_like(yd))
    u, c_dot = ctrl.rhs(0.0, x, ref, c)
    assert u.shape == (3, 5, 2) and c_dot.shape == (3, 5, ctrl.n_states)
    for i in range(3):
        for j in range(5):
            r1 = RefSample(yd[i, j], yd_dot[i, j], np.zeros(2))
            u1, c1 = ctrl.rhs(0.0, x[i, j], r1, c[i, j])
            assert np.allclose(u1, u[i, j]) and np.allclose(c1, c_dot[i, j])
    # an unbatched reference broadcasts against a batch of states
    u2, _ = ctrl.rhs(0.0, x, RefSample(yd[0, 0], yd_dot[0, 0], np.zeros(2)), c)
    u3, _ = ctrl.rhs(0.0, x[1, 2], RefSample(yd[0, 0], yd_dot[0, 0], np.zeros(2)), c[1, 2])
    assert np.allclose(u2[1, 2], u3)


# --------------------------------------------------------------------------------------
# QuanserLQRI
# --------------------------------------------------------------------------------------
def test_lqr_i_law_feedforward_and_sign_convention():
    p = QUANSER
    ctrl = QuanserLQRI(p)
    assert ctrl.name == "lqr_i" and ctrl.state_names == ("int_e_theta", "int_e_psi")
    assert ctrl.K.shape == (2, 6)
    yd = np.deg2rad([10.0, 15.0])
    xd = np.concatenate([yd, [0.0, 0.0]])
    u, xi_dot = ctrl.rhs(0.0, xd, _ref(yd), np.zeros(2))
    assert np.allclose(u, [gravity_voltage(yd[0], p), 0.0])
    assert np.allclose(xi_dot, 0.0)
    # e = y - yd: above the reference the integrator state grows, and u decreases
    x = xd + np.array([0.01, -0.02, 0.0, 0.0])
    _, xi_dot = ctrl.rhs(0.0, x, _ref(yd), np.zeros(2))
    assert np.allclose(xi_dot, [0.01, -0.02])
    xi = np.array([0.05, -0.02])
    u_i, _ = ctrl.rhs(0.0, xd, _ref(yd), xi)
    assert np.allclose(u_i, u - ctrl.K_i @ xi)


def test_anti_windup_clamp():
    ctrl = QuanserLQRI(PAPER)  # PAPER needs > 5 V of yaw integral action: it winds up
    lim = ctrl.integrator_limit_v
    yd = np.deg2rad([10.0, 15.0])
    x_far = np.array([-0.5, 1.0, 0.0, 0.0])  # a large constant error
    xd = np.concatenate([yd, [0.0, 0.0]])
    u_xd, _ = ctrl.rhs(0.0, xd, _ref(yd), np.zeros(2))

    # continuous: integrate c' alone (Euler, fine step); K_i xi never leaves the box
    c = np.zeros(2)
    for _ in range(20000):
        _, c_dot = ctrl.rhs(0.0, x_far, _ref(yd), c)
        c = c + 1e-3 * c_dot
        assert np.all(np.abs(ctrl.K_i @ c) <= lim + 1e-2)
    v = ctrl.K_i @ c
    assert np.any(np.isclose(np.abs(v), lim, atol=1e-2))  # it did wind up to the limit
    d = ctrl.diagnostics(0.0, x_far, _ref(yd), c)
    assert max(d["windup_pitch"], d["windup_yaw"]) == 1.0
    # at rest on the reference the integral voltage in u is clamped to +-lim
    u, _ = ctrl.rhs(0.0, xd, _ref(yd), 100.0 * c)
    assert np.all(np.abs(u - u_xd) <= lim + 1e-12)
    # the saturated channel is frozen in voltage space, not pushed further
    _, c_dot = ctrl.rhs(0.0, x_far, _ref(yd), c)
    v_dot = ctrl.K_i @ c_dot
    assert np.all(np.where(np.abs(v) >= lim - 1e-9, v * v_dot <= 1e-12, True))

    # sampled data: step() projects back onto the box, exactly
    c = np.zeros(2)
    for _ in range(2000):
        _, c = ctrl.step(0.0, x_far, _ref(yd), c, 1e-2)
        assert np.all(np.abs(ctrl.K_i @ c) <= lim * (1 + 1e-12))
    # reversing the error unwinds at once (no windup memory beyond the clamp)
    x_back = 2 * xd - x_far
    _, c_next = ctrl.step(0.0, x_back, _ref(yd), c, 1e-2)
    assert np.all(np.abs(ctrl.K_i @ c_next) < lim)


def test_lqr_i_integrator_limit_validated():
    with pytest.raises(ConfigError, match="integrator_limit_v: expected a positive number"):
        QuanserLQRI(QUANSER, integrator_limit_v=0.0)


def test_lqr_i_needs_weighted_integrators():
    with pytest.raises(ConfigError, match="no stabilising"):
        QuanserLQRI(QUANSER, q=[200, 150, 100, 200, 0, 50])


# --------------------------------------------------------------------------------------
# set_gains
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", CONTROLLERS, ids=lambda c: c.name)
def test_set_gains(cls):
    ctrl = cls(QUANSER, control_period_s=1e-3)
    n = cls.n_weights
    K_old = ctrl.K.copy()
    for bad, match in [
        ({"r": [1.0, 0.0]}, r"r: expected 2 positive finite numbers"),
        ({"r": [1.0]}, r"r: expected 2 positive"),
        ({"q": [-1.0] + [1.0] * (n - 1)}, rf"q: expected {n} non-negative"),
        ({"q": [1.0] * (n + 1)}, rf"q: expected {n} non-negative"),
        ({"q": [0.0] * n}, "no stabilising"),
            ({"q": np.diag([1.0] * n) + np.eye(n, k=1)}, "Q matrix: expected a symmetric"),
        ({"gain": 3.0}, "unknown key 'gain'"),
    ]:
        with pytest.raises(ConfigError, match=match):
            ctrl.set_gains(**bad)
        assert np.array_equal(ctrl.K, K_old)
    ctrl.set_gains(q=[10.0] * n)
    K_new = ctrl.K.copy()
    assert not np.allclose(K_new, K_old)
    ctrl.set_gains(r=[1.0, 1.0])  # q kept from the previous call
    assert np.allclose(ctrl.K, K_new)
    d = ctrl.design
    assert riccati_residual_discrete(d.A, d.B, d.Q, d.R, d.P) <= 1e-9


def test_set_gains_integrator_limit():
    ctrl = QuanserLQRI(QUANSER)
    with pytest.raises(ConfigError, match="integrator_limit_v"):
        ctrl.set_gains(q=[1.0] * 6, integrator_limit_v=-1.0)
    assert ctrl.integrator_limit_v == 5.0
    assert np.allclose(ctrl.design.Q, np.diag([200, 150, 100, 200, 50, 50]))
    ctrl.set_gains(integrator_limit_v=2.0)
    assert ctrl.integrator_limit_v == 2.0


# --------------------------------------------------------------------------------------
# closed loop
# --------------------------------------------------------------------------------------
def _simulate(ctrl, p, yd, *, duration_s=5.0, h=1e-3, sampled=False):
    """Tiny local loop: RK4 at h.  Continuous: plant and controller states integrated
    together; sampled: controller step() held over each period (ZOH)."""
    ref = _ref(yd)
    x, c = np.zeros(4), ctrl.initial_state()
    out = []

    def f(x, c):
        u, c_dot = ctrl.rhs(0.0, x, ref, c)
        return derivative(x, u, p), c_dot

    for _ in range(round(duration_s / h)):
        if sampled:
            u, c = ctrl.step(0.0, x, ref, c, h)
            k1 = derivative(x, u, p)
            k2 = derivative(x + h / 2 * k1, u, p)
            k3 = derivative(x + h / 2 * k2, u, p)
            k4 = derivative(x + h * k3, u, p)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        else:
            k1 = f(x, c)
            k2 = f(x + h / 2 * k1[0], c + h / 2 * k1[1])
            k3 = f(x + h / 2 * k2[0], c + h / 2 * k2[1])
            k4 = f(x + h * k3[0], c + h * k3[1])
            x = x + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            c = c + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        out.append(np.concatenate([x, c]))
    return np.array(out)


def test_lqr_i_closed_loop_converges_quanser():
    p = QUANSER
    yd = np.deg2rad([10.0, 15.0])
    ctrl = QuanserLQRI(p)
    traj = _simulate(ctrl, p, yd)
    e = np.rad2deg(traj[:, :2] - yd)
    assert np.all(np.isfinite(traj))
    # the slowest closed-loop pole is about -0.55 1/s (yaw integrator): 5 s is ~3 time
    # constants, so check convergence rather than a settled error
    assert abs(e[-1, 0]) < 0.5 and abs(e[-1, 1]) < 5.0
    assert np.abs(e[4000:]).max(axis=0)[1] < np.abs(e[2000:3000]).max(axis=0)[1]
    assert np.abs(traj[-1, 2:4]).max() < 0.05
    # the integrator supplies the yaw voltage that the pitch-only feedforward lacks
    # to cancel the yaw torque Kyp Vp_ff, inside the +-5 V clamp
    v = ctrl.K_i @ traj[-1, 4:]
    # (u = ... - K_i xi, so the yaw contribution is -v[1] ~ -3 V at 5 s, -3.76 V settled)
    assert 2.5 < v[1] < ctrl.integrator_limit_v


def test_lqr_i_sampled_matches_continuous():
    p = QUANSER
    yd = np.deg2rad([10.0, 15.0])
    cont = _simulate(QuanserLQRI(p), p, yd, duration_s=2.0)
    samp = _simulate(QuanserLQRI(p, control_period_s=1e-3), p, yd, duration_s=2.0, sampled=True)
    assert np.rad2deg(np.abs(cont[:, :2] - samp[:, :2]).max()) < 0.05


def test_paper_lqr_tracks_nominal_setpoint():
    # on the nominal model the equilibrium feedforward makes the setpoint an equilibrium
    p = QUANSER
    yd = np.deg2rad([10.0, 15.0])
    traj = _simulate(PaperLQR(p), p, yd)
    assert np.rad2deg(np.abs(traj[-1, :2] - yd)).max() < 0.1


# --------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------
def test_from_config_variants():
    c = lqr_from_config({}, QUANSER)
    assert isinstance(c, PaperLQR) and c.control_period_s is None
    c = lqr_from_config(
        {
            "variant": "ff_lqr_i",
            "qi": [200, 150, 100, 200, 50, 50],
            "r": [1, 1],
            "integrator_limit_v": 3.0,
        },
        QUANSER,
        control_period_s=1e-3,
    )
    assert isinstance(c, QuanserLQRI) and c.integrator_limit_v == 3.0
    assert np.allclose(c.K, QuanserLQRI(QUANSER, control_period_s=1e-3).K)
    c = lqr_from_config({"variant": "paper", "q": [1, 2, 3, 4], "r": [1, 2]}, PAPER)
    assert np.allclose(c.design.Q, np.diag([1, 2, 3, 4]))
    assert np.allclose(c.design.R, np.diag([1, 2]))


@pytest.mark.parametrize(
    ("cfg", "match"),
    [
        (
            {"varient": "paper"},
            r"lqr_controller: unknown key 'varient'; valid keys are: integrator_limit_v, q, qi, r, variant",
        ),
        ({"variant": "pid"}, r"lqr_controller.variant: expected one of paper, ff_lqr_i, got 'pid'"),
        (
            {"variant": "ff_lqr_i", "qi": [1, 1, 1, 1]},
            r"lqr_controller.qi: expected 6 non-negative finite numbers, got 4",
        ),
        (
            {"variant": "paper", "q": [1, 1, 1, 1, 1, 1]},
            r"lqr_controller.q: expected 4 non-negative finite numbers, got 6",
        ),
        ({"q": [1, -1, 1, 1]}, r"lqr_controller.q: expected 4 non-negative"),
        ({"r": [1, 0]}, r"lqr_controller.r: expected 2 positive finite numbers"),
        ({"r": 1.0}, r"lqr_controller.r: expected 2 positive"),
        ({"r": [1, "a"]}, r"lqr_controller.r: expected 2 positive"),
        (
            {"integrator_limit_v": 0},
            r"lqr_controller.integrator_limit_v: expected a positive number",
        ),
        ({"variant": "ff_lqr_i", "qi": [1, 1, 1, 1, 0, 0]}, r"lqr_controller: .*no stabilising"),
    ],
)
def test_from_config_errors(cfg, match):
    with pytest.raises(ConfigError, match=match):
        lqr_from_config(cfg, QUANSER)


def test_from_config_bad_period_and_section_name():
    with pytest.raises(ConfigError, match=r"lqr_controller.control_period_s: expected a positive"):
        lqr_from_config({}, QUANSER, control_period_s=-1e-3)
    with pytest.raises(ConfigError, match=r"lqr\.q"):
        lqr_from_config({"q": [1]}, QUANSER, section="lqr")
    with pytest.raises(ConfigError, match="expected a mapping"):
        lqr_from_config([1, 2], QUANSER)

