"""The rig's plant options (encoders with estimated rates, inelastic pitch stops) and the
bounded-input design of config/quanser.yaml (docs/sampled_data.md, "The rig")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from heli_2dof.sim import compiled_loop
from heli_2dof.sim.batch import run_batch
from heli_2dof.sim.config import apply_overrides, load_config
from heli_2dof.sim.loop import run_sampled
from heli_2dof.sim.scenario import build_scenario
from heli_common.errors import ConfigError
from heli_sim.plant import plant_from_config
from test.helpers import ISSUE_REF, ROOT

REALTIME = ROOT / "config" / "realtime.yaml"
QUANSER = ROOT / "config" / "quanser.yaml"
RIG = ["plant_sim.quantization=true", "plant_sim.rate_estimation=second_order", "plant_sim.stops=true",
       "plant_sim.saturation=true", "plant_sim.param_set=quanser", "adaptive_controller.param_set=quanser",
       "lqr_controller.param_set=quanser"]


# ----------------------------------------------------------------------------- stops
def test_lower_stop_holds_the_rig_at_rest_and_is_not_a_bound():
    plant = plant_from_config({"param_set": "quanser", "stops": True, "pitch_stops_deg": [-40.0, 30.0],
                               "initial_state": [math.radians(-40.0), 0.0, 0.0, 0.0]})
    x = plant.x0.copy()
    for k in range(200):  # 0 V: gravity presses the nose onto the lower stop
        x = plant.advance(x, np.zeros(2), k * 1e-3, 1e-3, 1)
    assert x[0] == pytest.approx(math.radians(-40.0), abs=0.0) and x[2] == 0.0
    assert plant.in_bounds(x)
    for k in range(3000):  # full pitch voltage: up to the upper stop, and it stays there
        x = plant.advance(x, np.array([24.0, 0.0]), k * 1e-3, 1e-3, 1)
    assert x[0] == math.radians(30.0) and x[2] == 0.0 and plant.in_bounds(x)


def test_a_falling_rig_stops_inelastically_at_the_lower_stop():
    plant = plant_from_config({"param_set": "quanser", "stops": True})
    x = np.zeros(4)
    for k in range(2000):
        x = plant.advance(x, np.zeros(2), k * 1e-3, 1e-3, 4)
    assert x[0] == math.radians(-40.0) and x[2] == 0.0  # no bounce: at rest on the stop
    free = plant_from_config({"param_set": "quanser"})
    y = np.zeros(4)
    for k in range(2000):
        y = free.advance(y, np.zeros(2), k * 1e-3, 1e-3, 4)
    assert y[0] < math.radians(-40.0)  # without stops it falls further


@pytest.mark.parametrize(("cfg", "match"), [
    ({"stops": True, "pitch_stops_deg": [10.0, -10.0]}, r"plant_sim.pitch_stops_deg: expected \[lower, upper\] "
                                                        r"with lower < upper, got \[10, -10\]"),
    ({"stops": True, "pitch_stops_deg": [-95.0, 10.0]}, r"plant_sim.pitch_stops_deg: expected"),
    ({"stops": True, "initial_state": [-1.0, 0.0, 0.0, 0.0]}, r"plant_sim.initial_state: the initial pitch "
                                                              r"-57.2958 deg is outside the stops \[-40, 40\]"),
    ({"rate_estimation": "kalman"}, r"plant_sim.rate_estimation: expected one of none, first_order, second_order"),
    ({"rate_cutoff_rad_s": 0.0}, r"plant_sim.rate_cutoff_rad_s: expected"),
])
def test_rig_options_are_validated(cfg, match):
    with pytest.raises(ConfigError, match=match):
        plant_from_config(cfg)


def test_continuous_mode_refuses_the_sampled_rig_options():
    cfg = apply_overrides(load_config(REALTIME), ["plant_sim.stops=true"])
    with pytest.raises(ConfigError, match=r"plant_sim.stops: a sampled-data rig option; --mode continuous"):
        build_scenario(cfg, "adaptive", mode="continuous")


# ----------------------------------------------------------------------------- rate estimation
@pytest.mark.parametrize("order", ["first_order", "second_order"])
def test_estimated_rate_of_a_ramp_converges_to_its_slope(order):
    wc = 100.0
    plant = plant_from_config({"rate_estimation": order, "rate_cutoff_rad_s": wc, "control_rate_hz": 1000.0})
    slope = np.array([0.5, -1.25])
    est = []
    for k in range(400):
        t = k * 1e-3
        y = plant.measure(np.array([slope[0] * t, slope[1] * t, 7.0, 7.0]))
        est.append(y[2:])
        assert y[0] == slope[0] * t  # the angles pass through (no quantisation here)
    est = np.array(est)
    assert np.all(est[0] == 0.0)  # a fresh estimator: the rig is taken to be at rest
    assert np.allclose(est[-1], slope, rtol=1e-6)  # the true rates (7) are never seen
    # first order: the matched pole exp(-wc h) of s wc / (s + wc)
    a = math.exp(-wc * 1e-3)
    if order == "first_order":
        assert np.allclose(est[1:6, 0], slope[0] * (1 - a ** np.arange(1, 6)), rtol=1e-12)
    else:  # two stages: slower at first, the same slope in the end
        assert np.all(np.abs(est[1:6, 0]) < np.abs(slope[0] * (1 - a ** np.arange(1, 6))))


def test_estimated_rates_come_from_the_quantised_angles():
    plant = plant_from_config({"quantization": True, "rate_estimation": "first_order", "rate_cutoff_rad_s": 1e5})
    q = 2 * math.pi / 4096
    plant.measure(np.zeros(4))
    y = plant.measure(np.array([0.4 * q, 0.0, 0.0, 0.0]))  # below half a count: nothing moved
    assert y[0] == 0.0 and y[2] == 0.0
    y = plant.measure(np.array([0.6 * q, 0.0, 0.0, 0.0]))  # one count in one period
    assert y[0] == q and y[2] == pytest.approx(q / 1e-3, rel=1e-6)
    plant.reset_measurement()
    assert plant.measure(np.array([0.6 * q, 0.0, 0.0, 0.0]))[2] == 0.0


# ----------------------------------------------------------------------------- one definition, three callers
def _rig_scenario(controller, extra=()):
    cfg = apply_overrides(load_config(REALTIME), ["plant_sim.duration_s=0.8", *RIG, *extra])
    return build_scenario(cfg, controller, mode="sampled")


@pytest.mark.parametrize("controller", ["adaptive", "lqr"])
def test_compiled_loop_equals_python_loop_with_the_rig_options(monkeypatch, controller):
    extra = ["plant_sim.initial_state=[-0.6981317007977318,0.0,0.0,0.0]", "lqr_controller.variant=ff_lqr_i"]
    scn = _rig_scenario(controller, extra)
    assert compiled_loop.supports(scn)
    fast = run_sampled(scn, 1000.0)
    state_fast = scn.plant.meas_state.copy()
    scn = _rig_scenario(controller, extra)
    monkeypatch.setattr(compiled_loop, "supports", lambda s: False)
    slow = run_sampled(scn, 1000.0)
    assert (fast.status, fast.message) == (slow.status, slow.message)
    for f in ("t", "x", "y", "u", "u_f", "c"):
        assert np.array_equal(getattr(fast, f), getattr(slow, f)), f
    assert np.array_equal(state_fast, scn.plant.meas_state)
    assert np.any(fast.y[:, 2:] != fast.x[:, 2:])  # the controller saw the estimate
    assert np.any(fast.x[:, 0] == math.radians(-40.0))  # and the rig sat on its stop


def test_batch_with_the_rig_options_equals_each_run_alone():
    from test.helpers import assert_same_trajectory

    cfgs = [apply_overrides(load_config(REALTIME), ["plant_sim.duration_s=0.6", *RIG, "lqr_controller.variant=ff_lqr_i",
                                                    f"plant_sim.initial_state=[{th},0.0,0.0,0.0]",
                                                    f"plant_sim.omega=[{om},1.0]"])
            for th, om in ((-0.69, 1.0), (-0.2, 0.8), (0.1, 1.3))]
    res = run_batch([build_scenario(c, "lqr", mode="sampled") for c in cfgs], 1000.0, record=True)
    for i, c in enumerate(cfgs):
        assert_same_trajectory(run_sampled(build_scenario(c, "lqr", mode="sampled"), 1000.0), res.trajectory(i))


# ----------------------------------------------------------------------------- bounded-input design
from heli_controller.adaptive import AdaptiveNNFTC, DesignOptions, adaptive_from_config  # noqa: E402
from heli_controller.base import RefSample  # noqa: E402
from heli_sim.params import QUANSER as QP  # noqa: E402

REF0 = RefSample(np.zeros(2), np.zeros(2), np.zeros(2))
BASE = dict(nussbaum_per_axis=True, nussbaum_limit=2.0, nussbaum_scale=10.0)


def test_command_limit_per_motor():
    ctrl = AdaptiveNNFTC(QP, design=DesignOptions(**BASE, command_limit_v=(24.0, 15.0)))
    free = AdaptiveNNFTC(QP, design=DesignOptions(**BASE))
    x, c = np.array([-0.6, 0.3, -2.0, 3.0]), np.array([0.0, 0.0, 0.0, 3.0, 3.0])
    u_free, _ = free.rhs(0.0, x, REF0, c)
    assert abs(u_free[0]) > 24.0 and abs(u_free[1]) > 15.0
    u, _ = ctrl.rhs(0.0, x, REF0, c)
    assert np.array_equal(np.abs(u), [24.0, 15.0]) and np.array_equal(np.sign(u), np.sign(u_free))
    one = adaptive_from_config({"command_limit_v": 10.0}, QP).design.command_limits()
    assert one == (10.0, 10.0)


@pytest.mark.parametrize(("cfg", "match"), [
    ({"command_limit_v": [24.0, -1.0]}, r"adaptive_controller.command_limit_v: expected a number in \[0, 1e\+09\] "
                                        r"or \[pitch, yaw\]"),
    ({"command_limit_v": [24.0, 0.0]}, r"adaptive_controller.command_limit_v: expected"),
    ({"anti_windup_aux": True}, r"adaptive_controller.anti_windup_aux: needs adaptive_controller.command_limit_v > 0"),
    ({"kappa_max": 3.0}, r"adaptive_controller.kappa_max: expected 0 \(unbounded\) or >= 2 pi, got 3"),
    ({"governor_rate_max": [10.0]}, r"adaptive_controller.governor_rate_max: expected"),
    ({"governor_bandwidth": -1.0}, r"adaptive_controller.governor_bandwidth: expected"),
])
def test_bounded_input_options_are_validated(cfg, match):
    with pytest.raises(ConfigError, match=match):
        adaptive_from_config(cfg, QP)


def test_aux_system_integrates_the_unmet_demand_and_the_laws_use_z2_minus_zeta():
    d = DesignOptions(**BASE, command_limit_v=(24.0, 15.0), anti_windup_aux=True)
    ctrl = AdaptiveNNFTC(QP, design=d)
    assert ctrl.state_names[-2:] == ("zeta_pitch", "zeta_yaw")
    x = np.array([-0.6, 0.3, -2.0, 3.0])
    c = np.array([0.0, 0.0, 0.0, 3.0, 3.0, 0.2, -0.1])
    u, cd = ctrl.rhs(0.0, x, REF0, c)
    assert np.array_equal(np.abs(u), [24.0, 15.0])
    plain = AdaptiveNNFTC(QP, design=DesignOptions(**BASE))
    names, t = plain.diagnostics_rows(0.0, x, REF0, c[:5])
    z2 = t[0, [names.index("z2_pitch"), names.index("z2_yaw")]]
    _, cd_plain = plain.rhs(0.0, x, REF0, c[:5])
    xi = cd_plain[3:5] / z2  # kappa_i' = Z2_i Xi_i without the options
    assert np.allclose(cd[3:5], (z2 - c[5:7]) * xi, rtol=1e-12)  # eq. (21) on Z2 - zeta, not frozen
    assert np.array_equal(cd[1:3], [0.0, 0.0]) and cd[0] <= 0.0  # eta_hat, theta_hat: conditional integration
    assert np.all(cd[5:7] != -ctrl.gains.k2 * c[5:7])  # zeta is driven by the clip
    # unclipped: zeta only decays
    small = np.array([0.0, 0.0, 0.0, 0.0])
    c2 = np.array([0.0, 0.0, 0.0, 1.5, 1.5, 0.2, -0.1])  # |N| ~ 1.3: the hover voltage fits
    u2, cd2 = ctrl.rhs(0.0, small, RefSample(np.array([0.001, 0.0]), np.zeros(2), np.zeros(2)), c2)
    assert np.all(np.abs(u2) < [24.0, 15.0])
    assert np.allclose(cd2[5:7], -ctrl.gains.k2 * c2[5:7], rtol=1e-15)
    names2, t2 = plain.diagnostics_rows(0.0, small, RefSample(np.array([0.001, 0.0]), np.zeros(2), np.zeros(2)), c2[:5])
    z2b = t2[0, [names2.index("z2_pitch"), names2.index("z2_yaw")]]
    g1, sig = ctrl.gains.gamma1, ctrl.gains.sigma1
    assert np.allclose(cd2[1:3], g1 * ((z2b - c2[5:7]) - sig * c2[1:3]), rtol=1e-12)  # eq. (20) on Z2 - zeta


def test_governor_starts_at_the_measured_state_and_respects_its_limits():
    d = DesignOptions(**BASE, governor_bandwidth=8.0, governor_rate_max=(60.0, 90.0), governor_accel_max=(600.0, 300.0))
    ctrl = AdaptiveNNFTC(QP, design=d)
    assert ctrl.sampled_only and ctrl.state_names[-5:] == ("r_pitch", "r_yaw", "r_dot_pitch", "r_dot_yaw",
                                                            "governor_started")
    x = np.array([-0.69, 0.1, 0.0, 0.2])
    far = RefSample(np.array([0.35, -1.0]), np.zeros(2), np.zeros(2))  # 60 deg away
    c = ctrl.initial_state()
    h = 1e-3
    _, c1 = ctrl.step(0.0, x, far, c, h)
    assert c1[-1] == 1.0
    assert c1[-5] == x[0] + h * x[2] and c1[-4] == x[1] + h * x[3]  # started at X1, X2
    r_dot = []
    for k in range(3000):
        _, c1 = ctrl.step(k * h, x, far, c1, h)
        r_dot.append(c1[-3:-1].copy())
    r_dot = np.array(r_dot)
    acc = np.diff(r_dot, axis=0) / h
    assert np.all(np.abs(r_dot) <= np.deg2rad([60.0, 90.0]) + 1e-12)
    assert np.all(np.abs(acc) <= np.deg2rad([600.0, 300.0]) * (1 + 1e-9))
    assert np.allclose(c1[-5:-3], far.yd, atol=1e-6)  # arrives


def test_kappa_max_moves_kappa_back_by_two_pi():
    d = DesignOptions(**BASE, kappa_rate_max=0.0, kappa_max=7.0)
    ctrl = AdaptiveNNFTC(QP, design=d)
    free = AdaptiveNNFTC(QP, design=DesignOptions(**BASE))
    x = np.array([0.3, -0.2, 2.0, -2.0])
    c = np.array([0.0, 0.0, 0.0, 6.99, -6.99])
    _, c_free = free.step(0.0, x, REF0, c, 1e-3)
    _, c1 = ctrl.step(0.0, x, REF0, c, 1e-3)
    for i in (3, 4):
        if abs(c_free[i]) > 7.0:
            assert c1[i] == pytest.approx(c_free[i] - math.copysign(2 * math.pi, c_free[i]), abs=1e-12)
        else:
            assert c1[i] == c_free[i]
    assert np.any(np.abs(c_free[3:]) > 7.0)


def test_continuous_mode_refuses_the_governor():
    cfg = apply_overrides(load_config(REALTIME), ["adaptive_controller.governor_bandwidth=5.0"])
    with pytest.raises(ConfigError, match=r"adaptive_controller.governor_bandwidth: the reference governor"):
        build_scenario(cfg, "adaptive", mode="continuous")
    build_scenario(cfg, "adaptive", mode="sampled")


# ----------------------------------------------------------------------------- rig campaigns
from heli_2dof.campaign import rig  # noqa: E402
from heli_2dof.campaign.engine import CampaignSpec, ScenarioDraw, draw_scenario, scenario_config  # noqa: E402
from heli_common.errors import HeliInputError  # noqa: E402


def test_rig_draws_are_seeded_and_inside_the_issue_ranges():
    spec = CampaignSpec(300, 4, 1000.0, 30.0, references=rig.RIG_REFERENCE_KINDS, onset_s=rig.ONSET_S,
                        profile="rig").validated()
    draws = [draw_scenario(spec, i) for i in range(300)]
    assert draws[17] == draw_scenario(spec, 17)
    th = np.rad2deg([d.initial_state[0] for d in draws])
    assert th.min() >= -40.0 and th.max() <= 0.0 and th.min() < -35.0 and th.max() > -5.0
    assert all(abs(np.rad2deg(d.initial_state[1])) <= 5.0 for d in draws)
    assert {d.reference for d in draws} == set(rig.RIG_REFERENCE_KINDS)
    om = np.array([d.omega for d in draws])
    assert np.all((np.abs(om) >= 0.5) & (np.abs(om) <= 1.5)) and (om[:, 0] * om[:, 1] < 0).any()
    for d in draws:
        if d.fault in ("bias_step", "paper_bias"):
            b = d.fault_params.get("bias_v", d.fault_params.get("amplitude_v"))
            assert max(abs(v) for v in b) <= 3.0
        if d.fault == "loe":
            assert min(d.fault_params["rho"]) >= 0.7
        if d.reference == "step":
            a = d.reference_params["amplitude_deg"]
            assert abs(a[0]) <= 20.0 and abs(a[1]) <= 60.0
            assert 0.5 <= d.reference_params["rise_time_s"] <= 2.0
    bad = [d for d in draws if not d.feasible]
    assert bad and all("needs" in d.infeasible_reason for d in bad)
    cfg = scenario_config(load_config(QUANSER), spec, draws[3])
    assert cfg["plant_sim"]["initial_state"] == list(draws[3].initial_state)
    build_scenario(cfg, "adaptive", mode="sampled")  # a valid config
    with pytest.raises(HeliInputError, match=r"--profile: expected one of default, rig, got 'lab'"):
        CampaignSpec(3, 0, 1000.0, 30.0, profile="lab").validated()
    with pytest.raises(HeliInputError, match=r"--references: expected a comma-separated list of step, square"):
        CampaignSpec(3, 0, 1000.0, 30.0, references=("chirp",), onset_s=(8.0, 12.0), profile="rig").validated()


def test_feasibility_counts_the_hover_voltage_the_fault_and_the_margin():
    base = dict(index=0, delta_f=(0.0, 0.0), delta_g=0.0, onset_s=10.0, reference="step",
                reference_params={"type": "step", "amplitude_deg": [10.0, 0.0], "offset_deg": [0.0, 0.0]},
                plant_seed=0, initial_state=(0.0, 0.0, 0.0, 0.0))
    hover = QP.M * QP.g * QP.L / QP.Kpp  # 12.4 V at level
    ok, why = rig.feasibility(ScenarioDraw(omega=(1.0, 1.0), fault="bias_step",
                                           fault_params={"bias_v": [3.0, 0.0]}, **base))
    assert ok and hover + 3.0 <= 24.0 - 3.0
    ok, why = rig.feasibility(ScenarioDraw(omega=(0.55, 1.0), fault="loe", fault_params={"rho": [0.75, 1.0]}, **base))
    assert not ok and why.startswith("pitch needs") and hover / 0.55 > 0.75 * 21.0


def _square_draw(rise_s: float, **kw) -> ScenarioDraw:
    ref = {"type": "square", "amplitude_deg": [5.0, 30.0], "offset_deg": [0.0, 0.0], "period_s": 10.0,
           "rise_time_s": rise_s}
    args = dict(index=0, omega=(1.0, -0.9), delta_f=(0.1, -0.1), delta_g=-0.1, onset_s=10.0, reference="square",
                reference_params=ref, plant_seed=0, initial_state=(0.0, 0.0, 0.0, 0.0), fault="loe",
                fault_params={"rho": [0.9, 0.95]})
    return ScenarioDraw(**{**args, **kw})


def test_the_follow_voltage_is_eq_4_solved_for_the_input_along_the_reference():
    from heli_reference.references import reference_from_config
    from heli_sim.dynamics import Uncertainty, derivative

    d = _square_draw(1.0)
    t, u = rig.follow_voltage(d, 12.0)
    assert t[0] == 0.0 and t[-1] == pytest.approx(12.0) and u.shape == (t.size, 2)
    yd, yd_dot, yd_ddot = reference_from_config(d.reference_params)(t)
    unc = Uncertainty(delta_f=np.array(d.delta_f), delta_g=d.delta_g, omega=np.array(d.omega))
    xdot = derivative(np.concatenate([yd, yd_dot], axis=1), u, QP, unc)
    assert np.allclose(xdot[:, 2:], yd_ddot, rtol=0.0, atol=1e-9)  # the plant follows yd exactly
    # between the edges, at rest: the hover voltage at that pitch and the yaw motor's share
    rest = np.flatnonzero((np.abs(yd_dot).max(axis=1) == 0.0) & (np.abs(yd_ddot).max(axis=1) == 0.0))
    assert rest.size > 100
    th = yd[rest, 0]
    hover = (1.0 + d.delta_f[0]) * QP.M * QP.g * QP.L * np.cos(th) / (QP.Kpp * d.omega[0] * (1.0 + d.delta_g))
    det = QP.Kpp * QP.Kyy - QP.Kpy * QP.Kyp
    assert np.allclose(u[rest, 0], hover * QP.Kpp * QP.Kyy / det, rtol=1e-9)
    assert np.allclose(u[rest, 1], -hover * QP.Kpp * QP.Kyp / det, rtol=1e-9)


def test_feasibility_counts_the_voltage_of_the_references_own_motion():
    fast, slow = _square_draw(0.5), _square_draw(2.0)
    ok, why = rig.feasibility(fast)
    # 60 deg of yaw in 0.5 s: a peak acceleration of 5.77 * 60 / 0.5^2 deg/s^2, beyond 15 V
    yaw = [part for part in why.split("; ") if part.startswith("yaw needs")]
    assert not ok and yaw and "(t = " in yaw[0], why
    assert float(yaw[0].split()[2]) > 3 * 0.95 * (15.0 - 2.0)
    assert rig.feasibility(slow) == (True, "")
    # the margin counts: the same edge is infeasible once its need exceeds rho (limit - margin)
    _, u = rig.follow_voltage(slow)
    peak = np.abs(u).max(axis=0)
    assert peak[1] < 0.95 * 13.0
    weak = _square_draw(2.0, fault_params={"rho": [0.9, 0.99 * peak[1] / 13.0]})
    ok, why = rig.feasibility(weak)
    assert not ok and why.startswith("yaw needs") and "pitch" not in why, why
    # a stuck actuator or a reversal: the reference alone, rho = 1 and no bias (a stuck run is
    # checked again on the value it held, by stuck_feasibility)
    for fault in ("stuck", "reversal"):
        ok, why = rig.feasibility(_square_draw(0.5, fault=fault, fault_params={"actuators": ["yaw"]}))
        assert not ok and "yaw needs" in why and "of 13.0 V" in why, why
        assert rig.feasibility(_square_draw(2.0, fault=fault, fault_params={"actuators": ["yaw"]})) == (True, "")


def test_the_rigs_yaw_governor_rate_is_its_steady_yaw_rate_within_the_margin():
    """config/quanser.yaml's governor: the yaw at the rate the nominal rig holds against the
    yaw's friction with the yaw motor at its range less its margin, turning against the pitch
    motor's yaw torque while the pitch motor holds the pitch at level (eq. (4) at rest in
    pitch, at a steady yaw rate), rounded to 2 %."""
    cfg = load_config(QUANSER)["adaptive_controller"]
    v_y = -(rig.VOLTAGE_LIMIT_V[1] - rig.MARGIN_V[1])
    v_p = (QP.M * QP.g * QP.L - QP.Kpy * v_y) / QP.Kpp  # the pitch row: hover with the yaw motor's share
    rate = math.degrees(abs(QP.Kyp * v_p + QP.Kyy * v_y) / QP.mu_y)  # the yaw row: torque = friction
    assert 100.0 < rate < 130.0
    assert cfg["governor_rate_max"][1] == pytest.approx(rate, rel=0.02)


def test_batch_metrics_of_the_rig_campaigns(tmp_path):
    cfg = apply_overrides(load_config(QUANSER), ["plant_sim.duration_s=2.0", "plant_sim.omega=[1.0,-0.8]"])
    res = run_batch([build_scenario(cfg, "adaptive", mode="sampled")], 1000.0, record=True, tail_s=0.5, search_s=1.0)
    tr = res.trajectory(0)
    e = np.rad2deg(tr.y[:, :2] - tr.yd)
    t = np.arange(len(tr.t)) * 1e-3
    tail = t >= t[-1] - 0.5
    assert np.allclose(res.rms_tail_deg[0], np.sqrt((e[tail] ** 2).mean(0)), rtol=1e-12)
    assert np.array_equal(res.sat_frac[0], (np.abs(tr.u) >= [24.0, 15.0]).mean(0))
    assert res.sat_frac[0, 0] > 0.0 and np.all(np.abs(tr.u) <= [24.0, 15.0])
    early = t < 1.0
    assert np.allclose(res.excursion_deg[0], np.maximum((np.abs(e[early]) - np.abs(e[0])).max(0), 0.0))
    free = run_batch([build_scenario(apply_overrides(load_config(REALTIME), ["plant_sim.duration_s=0.2"]), "adaptive",
                                     mode="sampled")], 1000.0)
    assert np.all(np.isnan(free.sat_frac))  # no amplifier, no saturated time


def test_rig_campaign_report_counts_feasible_required_draws_only():
    from heli_2dof.campaign.engine import run_campaign
    from heli_2dof.campaign.summary import markdown, summary_dict

    spec = CampaignSpec(8, 0, 500.0, 1.0, faults=("paper_bias", "loe", "bias_step", "stuck"),
                        references=rig.RIG_REFERENCE_KINDS, onset_s=(0.5, 0.8), profile="rig").validated()
    res = run_campaign(load_config(QUANSER), spec, ("adaptive", "lqr_i"), workers=1)
    st = rig.rig_stats(res)
    draws = [res.draws[i] for i in range(8)]
    assert st["infeasible"] == sum(not d.feasible for d in draws)
    assert st["counted"] == sum(d.feasible and d.fault in rig.REQUIRED for d in draws)
    assert st["controllers"]["adaptive"]["n"] == st["counted"]
    kept, why = rig.feasible_runs(res, "adaptive")
    assert not np.any(kept & ~np.array([d.feasible for d in draws]))  # a draw's check first ...
    stuck = [w for w in why if draws[w["index"]].feasible]  # ... then a stuck run's, on what it held
    assert all(draws[w["index"]].fault == "stuck" for w in stuck)
    assert st["stuck_infeasible"]["adaptive"]["n"] == len(stuck)
    assert sum(x["n"] for x in st["by_fault"] if x["controller"] == "adaptive") == int(kept.sum())
    assert {a["check"] for a in st["acceptance"]} >= {"divergences (adaptive)", "peak command pitch [V]"}
    a = st["controllers"]["adaptive"]
    for axis in ("pitch", "yaw"):  # the tail's quantiles, in order
        q = [a[f"rms_tail_{k}_{axis}_deg"] for k in ("median", "p90", "p95", "worst")]
        assert all(np.isfinite(q)) and q == sorted(q), q
    md = markdown(summary_dict(res, {"config": "config/quanser.yaml"}))
    assert "## Rig campaign\n" in md and "By fault kind" in md
    assert "| p90 | p95 | worst |" in md


@pytest.mark.parametrize("actuator, held, feasible, why", [
    ("pitch", [51.0, 0.0], True, ""),  # the amplifier passes 24 V: the yaw rotor needs 7.3 V of 13
    ("yaw", [0.0, -2.6], True, ""),  # the pitch rotor's 8.5 V leaves the pitch below level
    ("yaw", [0.0, -4.0], False, "would lift the pitch above level"),  # its 13.2 V would not
    ("yaw", [0.0, 2.6], True, ""),  # -8.5 V pushes the pitch down
    ("yaw", [0.0, -9.0], False, "the pitch rotor needs 29.6 V of 21.0 V"),
    ("yaw", [0.0, float("nan")], False, "no sample after the onset"),
])
def test_a_stuck_rotor_is_within_reach_if_the_other_can_hold_against_it(actuator, held, feasible, why):
    from heli_2dof.campaign.engine import ScenarioDraw

    draw = ScenarioDraw(index=0, omega=(1.0, 1.0), delta_f=(0.0, 0.0), delta_g=0.0, fault="stuck", onset_s=10.0,
                        fault_params={"actuators": [actuator]}, reference="step", reference_params={},
                        plant_seed=0)
    ok, reason = rig.stuck_feasibility(draw, np.array(held))
    assert ok is feasible and why in reason and (reason == "") == feasible, reason


def test_rig_sweep_has_one_verdict_from_the_rig_checks(tmp_path, capsys):
    """--profile rig: the printed checks are the rig's, and the printed verdict, summary.md's
    heading, summary.json's verdict and --check's exit status agree."""
    import json

    from heli_2dof.cli.main import main

    out = tmp_path / "rig"
    code = main(["sweep", "--config", str(QUANSER), "--profile", "rig", "--scenarios", "6", "--seed", "1", "--rate",
                 "500", "--duration", "1", "--onset", "0.5,0.8", "--faults", "paper_bias,loe,bias_step", "--no-bags",
                 "--workers", "1", "--out", str(out), "--check"])
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    rig_checks = summary["rig"]["acceptance"]
    assert rig_checks and [c["check"] for c in summary["acceptance"]] == [c["check"] for c in rig_checks]
    assert all(c["scope"] == "rig" and c["required"] for c in summary["acceptance"])
    expected = "PASS" if all(c["passed"] for c in rig_checks) else "FAIL"
    assert summary["verdict"] == expected
    assert f"acceptance (rig profile): {expected}" in printed
    assert "median post-fault RMS" not in printed  # the default profile's checks are not the rig's
    assert f"## Acceptance: {expected}\n" in (out / "summary.md").read_text()
    assert not ISSUE_REF.search((out / "summary.md").read_text())  # results, not history
    assert code == (0 if expected == "PASS" else 1), printed
