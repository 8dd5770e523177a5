"""The sampled-data design options (heli_controller.adaptive.DesignOptions, docs/sampled_data.md).

Unit checks of each option, then closed-loop checks at 1 kHz and 500 Hz with
config/realtime.yaml on the four sign patterns of omega (and a weak negative pitch
direction), the paper's fault from 5 s, and ablations: each option of realtime.yaml that is
switched off makes at least one of these runs diverge or miss the error bound.
"""

import math
from pathlib import Path

import numpy as np
import pytest

from heli_2dof.sim.config import apply_overrides, load_config
from heli_common.errors import ConfigError
from heli_2dof.sim.runs import simulate
from heli_controller.adaptive import AdaptiveNNFTC, ConventionalRBF, DesignOptions, adaptive_from_config
from heli_controller.base import RefSample
from heli_controller.nussbaum import nussbaum, nussbaum_gain
from heli_sim.params import PAPER

REALTIME = Path(__file__).resolve().parents[1] / "config" / "realtime.yaml"
PER_AXIS = DesignOptions(nussbaum_per_axis=True)
X = np.array([0.05, -0.1, 0.2, -0.3])
REF = RefSample(np.array([0.02, 0.03]), np.array([0.1, -0.1]), np.array([0.0, 0.2]))


def test_nussbaum_gain_scale_and_limit():
    k = np.linspace(-12.0, 12.0, 2001)
    assert np.array_equal(nussbaum_gain(k), nussbaum(k))  # defaults: eq. (17) exactly
    assert np.allclose(nussbaum_gain(k, scale=4.0), 4.0 * nussbaum(k))
    bounded = nussbaum_gain(k, scale=4.0, limit=3.0)
    assert np.max(np.abs(bounded)) <= 3.0
    assert np.array_equal(np.sign(bounded), np.sign(nussbaum(k)))  # same sign pattern
    small = np.abs(4.0 * nussbaum(k)) < 0.1
    assert np.allclose(bounded[small], 4.0 * nussbaum(k)[small], rtol=1e-3)  # ~identity near 0


def test_per_axis_kappa_layout_and_laws():
    shared = AdaptiveNNFTC(PAPER)
    per_axis = AdaptiveNNFTC(PAPER, design=PER_AXIS)
    assert shared.state_names == ("theta_hat", "eta_hat_pitch", "eta_hat_yaw", "kappa")
    assert per_axis.state_names == ("theta_hat", "eta_hat_pitch", "eta_hat_yaw", "kappa_pitch", "kappa_yaw")
    c_shared = np.array([0.5, 0.1, -0.2, 2.0])
    c_axis = np.array([0.5, 0.1, -0.2, 2.0, 2.0])
    u1, d1 = shared.rhs(0.0, X, REF, c_shared)
    u2, d2 = per_axis.rhs(0.0, X, REF, c_axis)
    assert np.allclose(u1, u2)  # equal kappas: the same command
    assert np.allclose(d1[:3], d2[:3])
    assert d2[3] + d2[4] == pytest.approx(d1[3], rel=1e-12)  # eq. (21) is the sum of the per-axis laws
    # Different kappas: each axis gets its own N.  G u = diag(N) Xi (G G^-1 = I).
    c_axis[4] = 3.0
    u3, _ = per_axis.rhs(0.0, X, REF, c_axis)
    from heli_sim import dynamics

    gu = dynamics.matvec(dynamics.G(X, PAPER), u3)
    xi_ratio = gu / dynamics.matvec(dynamics.G(X, PAPER), u2)
    assert xi_ratio[0] == pytest.approx(1.0)
    assert xi_ratio[1] == pytest.approx(nussbaum(3.0) / nussbaum(2.0))
    # batched states broadcast
    ub, db = per_axis.rhs(0.0, np.stack([X, X]), RefSample(*(np.stack([a, a]) for a in (REF.yd, REF.yd_dot, REF.yd_ddot))),
                          np.stack([c_axis, c_axis]))
    assert ub.shape == (2, 2) and db.shape == (2, 5) and np.allclose(ub[1], u3)


def test_conventional_per_axis_layout():
    conv = ConventionalRBF(PAPER, design=PER_AXIS)
    assert conv.state_names[:4] == ("eta_hat_pitch", "eta_hat_yaw", "kappa_pitch", "kappa_yaw")
    assert conv.n_states == 4 + 2 * conv.rbf.n_nodes
    c = np.zeros(conv.n_states)
    c[2:4] = [2.0, 2.5]
    u, d = conv.rhs(0.0, X, REF, c)
    assert np.all(np.isfinite(u)) and d.shape == c.shape


def test_kappa_rate_max_limits_the_per_sample_change():
    ctrl = AdaptiveNNFTC(PAPER, design=DesignOptions(kappa_rate_max=0.1))  # 1e-4 rad per 1 ms
    c = np.array([0.5, 0.0, 0.0, 1.0])
    big = np.array([0.5, -0.4, 3.0, -3.0])  # large errors: |h kappa'| >> 1e-4
    free = AdaptiveNNFTC(PAPER).step(0.0, big, REF, c, 1e-3)[1]
    _, c1 = ctrl.step(0.0, big, REF, c, 1e-3)
    assert abs(free[3] - 1.0) > 1e-3
    assert abs(c1[3] - 1.0) == pytest.approx(1e-4)
    assert np.array_equal(c1[:3], free[:3])  # the other states are untouched


def test_command_limit_and_anti_windup():
    opts = DesignOptions(nussbaum_per_axis=True, command_limit_v=5.0, anti_windup=True)
    ctrl = AdaptiveNNFTC(PAPER, design=opts)
    plain = AdaptiveNNFTC(PAPER, design=PER_AXIS)
    c = np.array([0.5, 0.1, -0.2, 2.0, 2.0])
    u_free, d_free = plain.rhs(0.0, X, REF, c)
    assert np.all(np.abs(u_free) > 5.0)  # both axes would be clipped
    u, d = ctrl.rhs(0.0, X, REF, c)
    assert np.array_equal(np.abs(u), [5.0, 5.0]) and np.array_equal(np.sign(u), np.sign(u_free))
    assert np.array_equal(d[1:], np.zeros(4))  # eta_hat and kappa frozen on clipped axes
    assert d[0] == min(d_free[0], 0.0)  # theta_hat may only decrease
    with pytest.raises(ConfigError, match="anti_windup: needs adaptive_controller.command_limit_v > 0"):
        adaptive_from_config({"anti_windup": True}, PAPER)


@pytest.mark.parametrize("key,value,match", [
    ("nussbaum_scale", 0.0, "nussbaum_scale"), ("nussbaum_limit", -1.0, "nussbaum_limit"),
    ("kappa_rate_max", math.nan, "kappa_rate_max"), ("nussbaum_per_axis", "maybe", "nussbaum_per_axis"),
])
def test_design_options_are_validated(key, value, match):
    with pytest.raises(ConfigError, match=f"adaptive_controller.{match}"):
        adaptive_from_config({key: value}, PAPER)


def test_kappa0_per_axis():
    ctrl = adaptive_from_config({"nussbaum_per_axis": True, "kappa0": [0.5, 1.5]}, PAPER)
    assert np.array_equal(ctrl.initial_state()[3:], [0.5, 1.5])
    ctrl = adaptive_from_config({"nussbaum_per_axis": True, "kappa0": 0.25}, PAPER)
    assert np.array_equal(ctrl.initial_state()[3:], [0.25, 0.25])
    with pytest.raises(ConfigError, match="kappa0"):
        adaptive_from_config({"kappa0": [0.5, 1.5]}, PAPER)


# ------------------------------------------------------------------------ closed loop
OMEGAS = [(1.0, 1.0), (-1.0, -1.0), (1.0, -1.0), (-0.5, 1.5)]


def _post_rms_deg(cfg, rate_hz, duration_s=8.0):
    _, traj = simulate(cfg, "adaptive", mode="sampled", rate_hz=rate_hz, duration_s=duration_s)
    if not traj.ok:
        return traj.status, None
    e = np.rad2deg(traj.y[:, :2] - traj.yd)
    return traj.status, np.sqrt(np.mean(e[traj.t >= 5.0] ** 2, axis=0))


def _cfg(omega, extra=()):
    over = [f"plant_sim.omega=[{omega[0]}, {omega[1]}]", "plant_sim.delta_f=[0.3, -0.3]", "plant_sim.delta_g=-0.3",
            *extra]
    return apply_overrides(load_config(REALTIME), over)


@pytest.mark.slow
@pytest.mark.parametrize("rate_hz", [1000.0, 500.0])
@pytest.mark.parametrize("omega", OMEGAS)
def test_realtime_design_tracks_every_direction_under_the_fault(omega, rate_hz):
    status, rms = _post_rms_deg(_cfg(omega), rate_hz)
    assert status == "completed"
    assert np.all(rms <= 0.02), rms  # the campaign's median bound, here per run


def test_paper_gains_diverge_at_1khz_where_realtime_tracks():
    cfg = apply_overrides(load_config(REALTIME.with_name("paper.yaml")), ["plant_sim.physics_rate_hz=1000"])
    status, _ = _post_rms_deg(cfg, 1000.0, duration_s=1.0)
    assert status != "completed"


@pytest.mark.parametrize("override,omega", [
    ("adaptive_controller.nussbaum_per_axis=false", (1.0, -1.0)),  # one kappa, opposite signs
    ("adaptive_controller.nussbaum_scale=1.0", (-0.5, 1.5)),  # weak first sign region
])
def test_ablation_without_option_diverges(override, omega):
    status, _ = _post_rms_deg(_cfg(omega, [override]), 1000.0)
    assert status != "completed"


@pytest.mark.slow
def test_ablation_paper_fault_gain_misses_the_bound():
    status, rms = _post_rms_deg(_cfg((1.0, 1.0), ["adaptive_controller.gamma1=[5.0, 5.0]"]), 1000.0)
    assert status == "completed" and np.max(rms) > 0.02, rms


def test_eta_hat_limit_projects_after_the_update():
    ctrl = AdaptiveNNFTC(PAPER, design=DesignOptions(eta_hat_limit=0.5))
    c = np.array([0.5, 0.45, -0.45, 1.0])
    big = np.array([0.5, -0.4, 3.0, -3.0])
    free = AdaptiveNNFTC(PAPER).step(0.0, big, REF, c, 1e-2)[1]
    assert abs(free[1]) > 0.5 and abs(free[2]) > 0.5
    _, c1 = ctrl.step(0.0, big, REF, c, 1e-2)
    assert np.array_equal(np.abs(c1[1:3]), [0.5, 0.5]) and np.array_equal(np.sign(c1[1:3]), np.sign(free[1:3]))
    assert c1[0] == free[0] and c1[3] == free[3]


def test_kappa_deadzone_stops_kappa_on_small_errors_only():
    ctrl = AdaptiveNNFTC(PAPER, design=DesignOptions(nussbaum_per_axis=True, kappa_deadzone=0.05))
    free = AdaptiveNNFTC(PAPER, design=PER_AXIS)
    c = np.array([0.5, 0.1, -0.2, 1.0, 1.0])
    # x chosen so that Z2 = X2 - alpha1 is [~0.0, large]
    ref = REF
    alpha1 = ref.yd_dot - 25.0 * (X[:2] - ref.yd)
    x = X.copy()
    x[2] = alpha1[0] + 0.01  # |Z2_p| = 0.01 < 0.05
    x[3] = alpha1[1] + 0.5  # |Z2_y| = 0.5 > 0.05
    _, d = ctrl.rhs(0.0, x, ref, c)
    _, d_free = free.rhs(0.0, x, ref, c)
    assert d_free[3] != 0.0 and d[3] == 0.0
    assert d[4] == d_free[4] != 0.0
    assert np.array_equal(d[:3], d_free[:3])


@pytest.mark.slow
def test_kappa_deadzone_prevents_the_slow_drift_to_the_zero_of_n():
    """Campaign seed 1, scenario 156 (found by `heli sweep`): omega = (-0.55, -0.79), LOE of
    50 % / 35 % from 7.76 s.  Without the dead zone kappa_pitch drifts from 0.88 to pi/2,
    where N = 0, and the loop diverges at 13.7 s; with it the run tracks to the end."""
    from heli_2dof.campaign.engine import CampaignSpec, draw_scenario, scenario_config

    spec = CampaignSpec(scenarios=200, seed=1, rate_hz=1000.0, duration_s=20.0,
                        faults=("paper_bias", "loe", "bias_step")).validated()
    draw = draw_scenario(spec, 156)
    assert draw.fault == "loe" and draw.omega[0] < 0 and draw.omega[1] < 0
    results = {}
    for dz in (0.0, 0.01):
        cfg = scenario_config(apply_overrides(load_config(REALTIME), [f"adaptive_controller.kappa_deadzone={dz}"]),
                              spec, draw)
        _, traj = simulate(cfg, "adaptive", mode="sampled", rate_hz=1000.0, duration_s=20.0)
        results[dz] = traj
    assert results[0.0].status == "state_bounds" and results[0.0].t[-1] > 10.0
    assert results[0.01].ok
    e = np.rad2deg(results[0.01].y[:, :2] - results[0.01].yd)
    assert np.max(np.sqrt(np.mean(e[results[0.01].t >= draw.onset_s] ** 2, axis=0))) < 0.1
