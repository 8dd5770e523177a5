"""The fault-tolerance supervisor (heli_controller.supervisor, docs/fault_tolerance.md).

Closed-loop runs of ``heli sim``'s sampled loop with the supervisor on and off: what it
detects (events and modes, counted from its recorded columns), when (in sim time), and what
the trajectories do.  No wall-clock budget anywhere.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from heli_2dof.sim import compiled_loop
from heli_2dof.sim.config import apply_overrides, load_config
from heli_2dof.sim.runs import simulate
from heli_common.errors import ConfigError
from heli_controller import supervisor as S
from heli_controller.supervisor import noise_sigma

CONFIG = Path(__file__).resolve().parents[1] / "config"
REALTIME, QUANSER = CONFIG / "realtime.yaml", CONFIG / "quanser.yaml"
ON = "adaptive_controller.supervisor=true"
OFF = "adaptive_controller.supervisor=false"
COL = {name: i for i, (name, _) in enumerate(S.RECORD)}


def _fault(kind: str, actuator: str, start_s: float = 5.0, extra: str = "") -> str:
    return f"fault_injector.faults={{f: {{type: {kind}, actuators: [{actuator}], start_s: {start_s}{extra}}}}}"


def _run(config: Path, *sets: str, duration_s: float = 8.0):
    cfg = apply_overrides(load_config(config), [f"plant_sim.duration_s={duration_s}", *sets])
    return simulate(cfg, "adaptive", mode="sampled")[1]


def _events(traj):
    """``(t, mode, hypothesis, actuator)`` at each reconfiguration (the counter's steps)."""
    sv = traj.supervisor
    n = sv[:, COL["sup_reconfigurations"]]
    ks = np.flatnonzero(np.diff(np.concatenate([[0.0], n])) != 0)
    return [(float(traj.t[k]), S.MODE_NAMES[int(sv[k, COL["sup_mode"]])],
             S.HYPOTHESIS_NAMES[int(sv[k, COL["sup_hypothesis"]])], S.AXES[int(sv[k, COL["sup_actuator"]])])
            for k in ks]


def _rms_deg(traj, axis: int, t0: float, t1: float = np.inf) -> float:
    m = (traj.t >= t0) & (traj.t < t1)
    return float(np.sqrt(np.mean(np.rad2deg(traj.x[m, axis] - traj.yd[m, axis]) ** 2)))


def _same(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("t", "x", "y", "u", "u_f", "c"))


# ----------------------------------------------------------------------------- off: the law alone
def test_off_is_the_law_alone():
    """Off (the schema's default: paper.yaml does not name it) nothing of the supervisor runs;
    config/realtime.yaml ships it on."""
    paper = _run(CONFIG / "paper.yaml", duration_s=0.05)
    assert paper.supervisor is None
    off = _run(REALTIME, OFF, duration_s=2.0)
    assert off.supervisor is None
    assert _run(REALTIME, duration_s=0.05).supervisor is not None


def test_continuous_mode_refuses_the_supervisor():
    cfg = apply_overrides(load_config(REALTIME), [ON])
    with pytest.raises(ConfigError, match="adaptive_controller.supervisor: .*--mode sampled"):
        simulate(cfg, "adaptive", mode="continuous", duration_s=0.1)


@pytest.mark.parametrize("key, value, match", [
    ("supervisor_pitch_stops_deg", "[10.0, -10.0]", r"supervisor_pitch_stops_deg: expected \[lower, upper\]"),
    ("supervisor_rate_order", "3", r"supervisor_rate_order: expected an integer in \[0, 2\]"),
    ("supervisor_k_sigma", "0", r"supervisor_k_sigma: expected a positive number"),
    ("supervisor_on_lost", "land", r"supervisor_on_lost: expected one of hold, descend"),
])
def test_bad_values_name_the_key(key, value, match):
    cfg = apply_overrides(load_config(REALTIME), [ON, f"adaptive_controller.{key}={value}"])
    with pytest.raises(ConfigError, match=match):
        simulate(cfg, "adaptive", mode="sampled", duration_s=0.1)


def test_status_values_say_what_the_supervisor_did():
    row = np.zeros(S.N_RECORD)
    row[COL["sup_actuator"]] = row[COL["sup_lost_axis"]] = -1.0
    row[COL["sup_t_detect"]] = -1.0
    values, text = S.status_values(row)
    assert text == "" and values["supervisor_mode"] == "nominal" and values["supervisor_reconfigurations"] == "0"
    row[COL["sup_mode"]], row[COL["sup_hypothesis"]], row[COL["sup_actuator"]] = S.DEGRADED, S.LOST, 1
    row[COL["sup_t_detect"]], row[COL["sup_lost_axis"]], row[COL["sup_reconfigurations"]] = 5.25, 1, 2
    values, text = S.status_values(row)
    assert values["supervisor_detection_s"] == "5.2500" and values["supervisor_lost_axis"] == "yaw"
    assert text == ("supervisor: 2 reconfiguration(s); the last at 5.2500 s, yaw actuator lost: 0 V to it; "
                    "mode degraded, yaw axis lost")
    assert S.status_text(values) == text  # the controller node's /diagnostics values give the same line


# ----------------------------------------------------------------------------- the threshold's noise
def test_noise_sigma_follows_the_encoders_and_the_filters():
    h = 1e-3
    assert noise_sigma(0.0, 2, 200.0, 100.0, h, 1.0) == 1.0  # exact angles: the floor
    assert noise_sigma(4096.0, 0, 200.0, 100.0, h, 1.0) == 1.0  # true rates: the floor
    coarse, fine = (noise_sigma(c, 2, 200.0, 100.0, h, 1e-12) for c in (4096.0, 8192.0))
    assert coarse == pytest.approx(2 * fine, rel=1e-9)  # proportional to the quantum
    assert noise_sigma(4096.0, 2, 200.0, 30.0, h, 1e-12) < coarse  # a slower low-pass, less noise
    # against the quantisation of a moving angle through the same chain
    t = np.arange(200000) * h
    theta = 0.3 * np.sin(1.3 * t) + 0.2 * t
    q = 2 * np.pi / 4096
    e = np.round(theta / q) * q - theta
    x = np.diff(e, 2) / h**2
    from scipy.signal import lfilter

    for a in (np.exp(-200.0 * h), np.exp(-200.0 * h), np.exp(-100.0 * h)):
        x = lfilter([1 - a], [1, -a], x)
    assert np.std(x[1000:]) == pytest.approx(coarse, rel=0.2)  # the white-noise model of the quantum


# ----------------------------------------------------------------------------- reversals
@pytest.mark.parametrize("actuator", ["pitch", "yaw"])
def test_reversal_on_realtime_diverges_without_and_is_accommodated_with(actuator):
    fault = _fault("direction_reversal", actuator)
    without = _run(REALTIME, fault, OFF)
    assert without.status == "state_bounds" and without.t[-1] < 5.5
    with_ = _run(REALTIME, fault, ON)
    assert with_.status == "completed"
    events = _events(with_)
    assert [(m, hyp, act) for _, m, hyp, act in events] == [("accommodated", "reversed", actuator)]
    delay = events[0][0] - 5.0
    assert 0.0 < delay <= 0.1
    k = int(np.searchsorted(with_.t, events[0][0]))
    j = 0 if actuator == "pitch" else 1
    assert np.all(with_.u[k + 1:, j] == -with_.supervisor[k + 1:, COL[f"sup_u_ctrl_{actuator}"]])  # flipped
    assert np.all(with_.u[:k, j] == with_.supervisor[:k, COL[f"sup_u_ctrl_{actuator}"]])  # not before
    for axis in (0, 1):
        assert _rms_deg(with_, axis, 6.0) < 0.05


@pytest.mark.parametrize("rate_hz", [1000, 500])
@pytest.mark.parametrize("actuator", ["pitch", "yaw"])
def test_a_reversal_on_realtime_costs_no_more_than_three_times_the_paper_bias(actuator, rate_hz):
    """realtime.yaml's sensors are exact, so its supervisor has no low-pass and no persistence:
    a reversal is isolated within a few samples, and its post-fault RMS on each axis is within 3
    times what the paper's bias fault, from the same onset, leaves."""
    rate = f"plant_sim.control_rate_hz={rate_hz}"
    bias = _run(REALTIME, rate, duration_s=10.0)
    rev = _run(REALTIME, _fault("direction_reversal", actuator), rate, duration_s=10.0)
    assert bias.status == rev.status == "completed"
    events = _events(rev)
    assert [(m, hyp, act) for _, m, hyp, act in events] == [("accommodated", "reversed", actuator)]
    assert 0.0 < events[0][0] - 5.0 <= 10.0 / rate_hz
    for axis in (0, 1):
        assert _rms_deg(rev, axis, 5.0) < 3.0 * _rms_deg(bias, axis, 5.0)


@pytest.mark.parametrize("actuator", ["pitch", "yaw"])
def test_a_reversal_on_the_rig_at_1_khz_costs_no_more_than_three_times_the_paper_bias(actuator):
    """The rig's encoders, no persistence, and the reversal test that needs -1 to beat the band
    [0, 1] by k^2 only: at 1 kHz the reversal is isolated within some 40 ms, and its post-fault
    RMS on each axis is within 3 times what the paper's bias fault, from the same onset,
    leaves.  (At 500 Hz the pitch's is not: docs/fault_tolerance.md, "Limits that remain".)"""
    rate = "plant_sim.control_rate_hz=1000"
    bias = _run(QUANSER, "fault_injector.faults={b: {type: sinusoidal_bias, start_s: 5.0}}", rate, duration_s=10.0)
    rev = _run(QUANSER, _fault("direction_reversal", actuator), rate, duration_s=10.0)
    assert bias.status == rev.status == "completed"
    events = _events(rev)
    assert [(m, hyp, act) for _, m, hyp, act in events] == [("accommodated", "reversed", actuator)]
    assert 0.0 < events[0][0] - 5.0 <= 0.3
    for axis in (0, 1):
        assert _rms_deg(rev, axis, 5.0) < 3.0 * _rms_deg(bias, axis, 5.0)


@pytest.mark.parametrize("k", [3.0, 5.0])
def test_the_reversal_test_keeps_a_k_sigma_margin_from_the_lost_to_healthy_band(k):
    """-1 beats every value of [0, 1] by k^2 in the fit's residual ((x - s)^2 / se^2) when
    s < -1/2 - k^2 se^2 / 2; the test takes that, or the older s + k se < -1/2, whichever
    fires first.  Either way the threshold lies at least k standard errors below the band, so
    noise alone fires it with a probability below Phi(-k), whatever se; below se = 2 / k the
    first is the less conservative, by far where se is large against the fit's noise."""
    for se in np.geomspace(1e-3, 10.0, 400):
        s = -0.5 - min(k * se, 0.5 * k * k * se * se)  # the threshold
        assert (0.0 - s) / se >= k * (1.0 - 1e-9)
        assert S._reversed_beats_the_band(s - 1e-9, se, k) and not S._reversed_beats_the_band(s + 1e-9, se, k)
    se = 1.0 / k  # a reversal at s = -1 with this se: the band test fires, the older one did not
    assert S._reversed_beats_the_band(-1.0, se * 0.99, k) and not -1.0 + k * se * 0.99 < -0.5


@pytest.mark.parametrize("actuator", ["pitch", "yaw"])
def test_reversal_on_the_rig_is_isolated_and_shortens_the_excursion(actuator):
    fault = _fault("direction_reversal", actuator)
    without = _run(QUANSER, fault, OFF, duration_s=10.0)
    with_ = _run(QUANSER, fault, ON, duration_s=10.0)
    assert without.status == with_.status == "completed"
    events = _events(with_)
    assert [(m, hyp, act) for _, m, hyp, act in events] == [("accommodated", "reversed", actuator)]
    assert 0.0 < events[0][0] - 5.0 <= 0.3
    yaw_without, yaw_with = _rms_deg(without, 1, 5.0, 7.0), _rms_deg(with_, 1, 5.0, 7.0)
    assert yaw_with < 0.5 * yaw_without


# ----------------------------------------------------------------------------- no false alarms
@pytest.mark.parametrize("config, sets", [
    (REALTIME, ()),  # the paper's fault [5 cos t, -5 cos t] V from 5 s
    (REALTIME, ("fault_injector.faults={}",)),
    (REALTIME, (_fault("loss_of_effectiveness", "pitch, yaw", extra=", rho: [0.3, 0.7]"),)),
    (REALTIME, (_fault("bias_step", "pitch, yaw", extra=", bias_v: [5.0, -5.0]"),)),
    (QUANSER, ()),  # the rig's bias step [2, -2] V from 12 s
    (QUANSER, (_fault("loss_of_effectiveness", "pitch, yaw", extra=", rho: [0.7, 0.3]"),)),
    (QUANSER, ("plant_sim.omega=[-1.0, 1.0]", "fault_injector.faults={}")),
])
def test_fault_free_and_the_required_faults_give_no_reconfiguration(config, sets):
    duration = 15.0 if config == QUANSER else 10.0
    with_ = _run(config, *sets, ON, duration_s=duration)
    assert with_.status == "completed"
    assert _events(with_) == []
    assert np.all(with_.supervisor[:, COL["sup_mode"]] == S.NOMINAL)
    assert _same(with_, _run(config, *sets, OFF, duration_s=duration))  # the law's commands, untouched


# ----------------------------------------------------------------------------- lost actuators
@pytest.mark.parametrize("kind", ["stuck", "dropout"])
@pytest.mark.parametrize("actuator", ["pitch", "yaw"])
def test_a_lost_actuator_is_isolated_and_the_paper_rig_stays_up(kind, actuator):
    traj = _run(REALTIME, _fault(kind, actuator), ON, duration_s=10.0)
    assert traj.status == "completed"
    events = _events(traj)
    assert [(m, hyp, act) for _, m, hyp, act in events] == [("degraded", "lost", actuator)]
    t_detect = events[0][0]
    assert t_detect - 5.0 <= 0.3
    k = int(np.searchsorted(traj.t, t_detect))
    j = 0 if actuator == "pitch" else 1
    assert np.all(traj.u[k:, j] == 0.0)  # no more commands to it
    # the paper's rig: the healthy rotor holds the pitch (gravity), the yaw is lost
    assert S.AXES[int(traj.supervisor[-1, COL["sup_lost_axis"]])] == "yaw"
    assert _rms_deg(traj, 0, 7.0) < 2.0


def test_both_actuators_reversed_on_the_rig_are_not_taken_for_a_lost_one():
    """Both rotors reversed (omega -> -omega, the law's own case): the fast fit of the pitch
    rotor's effectiveness passes through 0 on its way to -1, where the lost test holds for a
    few samples; it must hold for the fast fit's time constant, so the supervisor leaves the
    flipped directions to the law's search, which recovers.  A rig campaign's draw (seed 71,
    #637) whose pitch estimate crosses the lost band: a lost pitch rotor declared there would
    leave the reversed yaw rotor driving the yaw into its bound."""
    from heli_2dof.campaign import rig
    from heli_2dof.campaign.engine import CampaignSpec, draw_scenario, scenario_config

    spec = CampaignSpec(1000, 71, 1000.0, 30.0, references=rig.RIG_REFERENCE_KINDS, onset_s=rig.ONSET_S,
                        profile="rig").validated()
    d = draw_scenario(spec, 637)
    assert d.fault == "reversal" and d.fault_params["actuators"] == ["pitch", "yaw"] and d.feasible
    cfg = apply_overrides(scenario_config(load_config(QUANSER), spec, d), [ON, "plant_sim.duration_s=14.0"])
    traj = simulate(cfg, "adaptive", mode="sampled")[1]
    assert traj.status == "completed", traj.message
    assert not any(hyp == "lost" for _, _, hyp, _ in _events(traj))
    after = traj.t >= d.onset_s + 2.0
    assert np.rad2deg(np.abs(traj.y[after, :2] - traj.yd[after])).max() < 5.0  # the law took the flip


@pytest.mark.parametrize("kind", ["stuck", "dropout"])
def test_a_lost_pitch_rotor_on_the_rig_leaves_the_yaw_held(kind):
    traj = _run(QUANSER, _fault(kind, "pitch"), ON, duration_s=20.0)
    without = _run(QUANSER, _fault(kind, "pitch"), OFF, duration_s=20.0)
    assert traj.status == "completed"
    events = _events(traj)
    # the lost pitch rotor, declared within 0.5 s (a dropout is first taken for a reversal: the
    # law's command ramps up as the pitch falls; the flip is undone when it is declared lost)
    assert events[-1][1:] == ("degraded", "lost", "pitch") and len(events) <= 2
    assert events[-1][0] - 5.0 <= 0.5
    assert S.AXES[int(traj.supervisor[-1, COL["sup_lost_axis"]])] == "pitch"
    assert _rms_deg(traj, 1, 10.0) < 1.0 < _rms_deg(without, 1, 10.0)


@pytest.mark.parametrize("start_s", [8.0, 9.0, 11.0])
def test_a_stuck_pitch_rotor_on_the_rig_is_declared_lost_within_half_a_second(start_s):
    """The rotor holds the command of its onset, which the law then moves away from slowly: the
    fast fit, pulled to its belief, leaves it late; the lost test's own fit, from the suspicion
    on, declares it within 0.5 s."""
    traj = _run(QUANSER, _fault("stuck", "pitch", start_s=start_s), ON, duration_s=start_s + 3.0)
    assert traj.status == "completed", traj.message
    events = _events(traj)
    assert [(m, hyp, act) for _, m, hyp, act in events] == [("degraded", "lost", "pitch")]
    assert 0.0 < events[0][0] - start_s <= 0.5


def test_a_long_suspicion_under_the_paper_bias_is_not_taken_for_a_lost_actuator():
    """A rig campaign's draw (seed 67, scenario 165 of 2000 at 1 kHz, the paper's bias on a
    step the yaw motor cannot follow): the fast fit stays off its belief for seconds, and the
    law's compensation of the 1 rad/s bias moves the pitch command with no effect on the
    acceleration.  Over the lost test's whole memory that reads as a lost pitch rotor; the
    test decides only within its window of the suspicion, and nothing is reconfigured."""
    from heli_2dof.campaign import engine, rig

    base = apply_overrides(load_config(QUANSER), [ON])
    spec = engine.CampaignSpec(2000, 67, 1000.0, 30.0, faults=("paper_bias", "loe", "bias_step"),
                               references=rig.RIG_REFERENCE_KINDS, onset_s=rig.ONSET_S, profile="rig").validated()
    draw = engine.draw_scenario(spec, 165)
    assert draw.fault == "paper_bias" and not draw.feasible
    traj = simulate(engine.scenario_config(base, spec, draw), "adaptive", mode="sampled")[1]
    assert traj.status == "completed", traj.message
    assert _events(traj) == []
    suspect = np.abs(traj.supervisor[:, COL["sup_s_pitch"]] - 1.0) > S.SUSPECT_SIGMA * traj.supervisor[:, COL["sup_se_pitch"]]
    assert np.any(np.convolve(suspect, np.ones(1000), "valid") == 1000), "a suspicion of a second or more"


def _rig_stuck_draw(index: int, seed: int = 89, rate_hz: float = 500.0, faults=("stuck",)):
    """Scenario ``index`` of a rig campaign (1000 scenarios; by default stuck actuators, seed 89,
    500 Hz), run with the supervisor: the draw and the trajectory."""
    from heli_2dof.campaign import engine, rig

    base = apply_overrides(load_config(QUANSER), [ON])
    spec = engine.CampaignSpec(1000, seed, rate_hz, 30.0, faults=faults, references=rig.RIG_REFERENCE_KINDS,
                               onset_s=rig.ONSET_S, profile="rig").validated()
    draw = engine.draw_scenario(spec, index)
    return draw, simulate(engine.scenario_config(base, spec, draw), "adaptive", mode="sampled")[1]


@pytest.mark.parametrize(("index", "seed", "rate_hz"), [(233, 89, 500.0), (401, 89, 500.0),
                                                     (494, 101, 1000.0), (22, 101, 1000.0)])
def test_a_stuck_pitch_rotor_that_looks_reversed_leaves_the_yaw_held(index, seed, rate_hz):
    """Stuck pitch rotors (on steps) whose held torque the law's moves made look like a
    reversal: of the pitch rotor, of the yaw rotor, or of both directions.  Each diverged, or
    ended with the yaw driven with the wrong sign, before the rules that a reversal's pattern
    must fit the window at least as well as each actuator's being lost, that a flip and its
    undoing spend an actuator's reversal test (no actuator is flipped more than twice), and
    that the flips of one misread episode are undone when an actuator is declared lost.  The
    run completes, the pitch rotor is declared lost, or its flip undone, or it is never
    suspected (the law alone then, the stuck torque in its bias), and the yaw rotor holds the
    yaw with its own sign: to within 1 deg RMS over the last 5 s."""
    draw, traj = _rig_stuck_draw(index, seed=seed, rate_hz=rate_hz, faults=("stuck",) if seed == 89 else
                                 ("stuck", "reversal"))
    assert draw.fault == "stuck" and draw.fault_params["actuators"] == ["pitch"] and draw.feasible
    assert traj.status == "completed", traj.message
    events = _events(traj)
    reversals = [act for _, _, hyp, act in events if hyp == "reversed"]
    assert all(reversals.count(a) <= S.MAX_REVERSALS for a in S.AXES)
    assert not events or events[-1][1:] in {("degraded", "lost", "pitch"), ("nominal", "reversed", "pitch")}
    assert _rms_deg(traj, 1, 25.0) < 1.0


def _episode(jh_keep: float, jh_undo: float, **entries) -> np.ndarray:
    """A supervisor state in which the pitch rotor is about to be declared lost: the patterns'
    residuals over the window (in sigma^2) are 100 but for the pitch rotor lost with the yaw
    rotor as believed (``jh_keep``) and with the yaw rotor's sign the opposite (``jh_undo``);
    ``entries``: state offsets (names of heli_controller.supervisor) and their values."""
    st = S.initial_state()
    jh = np.full(len(S.REV_PATTERNS), 100.0)
    jh[S.LOST_PATTERN], jh[S.LOST_OTHER_FLIPPED] = jh_keep, jh_undo
    st[S.HYP_SUMS + 4 * len(S.REV_PATTERNS)] = 2.0  # the window's weight
    for h, j in enumerate(jh):
        st[S.HYP_SUMS + 4 * h + 1] = j  # pitch's sum of squares; every sum of residuals 0
    st[S.REF_TH + 1], st[S.REF_TH + 4] = 2.0, 1.5  # the reference's gains
    for name, value in entries.items():
        offset, _, index = name.partition("__")
        st[getattr(S, offset) + int(index or 0)] = value
    assert np.allclose(S._pattern_residuals(st), jh)
    return st


def _declare_pitch_lost(st: np.ndarray) -> np.ndarray:
    config = S.SupervisorConfig(k_sigma=5.0)
    params = config.pack(np.zeros(1, S.PLANT).view(np.float64), 1e-3).view(S.SUP)[0]
    S._undo_flips_of_the_same_episode(params, st, 0)
    return st


@pytest.mark.parametrize(("jh_undo", "undone"), [(60.0, True), (74.0, True), (76.0, False)])
def test_a_flip_of_the_healthy_rotor_is_undone_unless_the_window_fits_it_by_k_squared(jh_undo, undone):
    """The pitch rotor is declared lost while the yaw rotor is believed reversed: the flip is
    undone unless the window fits it better than its undoing by k^2 = 25 (one fault, not two, is
    the simpler explanation)."""
    st = _declare_pitch_lost(_episode(50.0, jh_undo, S_BEL__1=-1.0, N_REVERSALS__1=1.0, T_FIRST_REV__1=1.0))
    assert st[S.S_BEL + 1] == (1.0 if undone else -1.0)


def test_the_flips_made_since_the_lost_rotors_own_first_flip_are_undone():
    """The pitch rotor was taken for reversed first (at 1.0 s), then the yaw rotor (1.2 s), and
    both directions (once since 1.0 s): all came from the misreading of one fault, so when the
    pitch rotor is declared lost the yaw rotor's flip is undone though the window fits it, and
    so is the directions' (the reference's gains negated back)."""
    st = _declare_pitch_lost(_episode(50.0, 100.0, S_BEL__1=-1.0, N_REVERSALS=1.0, T_FIRST_REV=1.0,
                                      N_REVERSALS__1=1.0, T_FIRST_REV__1=1.2, DIR_AT_FIRST_REV=0.0,
                                      N_DIRECTION=1.0))
    assert st[S.S_BEL + 1] == 1.0
    assert st[S.N_DIRECTION] == 2.0 and (st[S.REF_TH + 1], st[S.REF_TH + 4]) == (-2.0, -1.5)
    kept = _declare_pitch_lost(_episode(50.0, 100.0, S_BEL__1=-1.0, N_REVERSALS=1.0, T_FIRST_REV=1.0,
                                        N_REVERSALS__1=1.0, T_FIRST_REV__1=0.8))
    assert kept[S.S_BEL + 1] == -1.0  # flipped before the pitch rotor's first flip, and the window fits it


def _assert_yaw_lost_with_its_gain_held(index: int) -> None:
    """Scenario ``index`` of :func:`_rig_stuck_draw`, a stuck yaw rotor: the run completes, the
    first reconfiguration declares the yaw rotor lost, and the yaw's reference gain stays within
    half of its value at the onset."""
    draw, traj = _rig_stuck_draw(index)
    assert draw.fault_params["actuators"] == ["yaw"] and draw.feasible
    assert traj.status == "completed", traj.message
    events = _events(traj)
    assert events and events[0][2:] == ("lost", "yaw")
    w_yaw = traj.supervisor[:, COL["sup_w_yaw"]]
    onset = int(np.searchsorted(traj.t, draw.onset_s))
    assert np.all(np.abs(w_yaw[onset:] - w_yaw[onset]) < 0.5 * abs(w_yaw[onset]))


def test_a_fault_that_drags_the_reference_gain_along_is_caught():
    """A stuck yaw rotor (scenario 317, the yaw's reference fit not yet settled): the law's
    command moves far from the stuck value at once, and those samples, richer than the healthy
    past, would drag the yaw gain towards 0 while the fast fit, reading s against it, stays near
    1.  A gain that leaves its own standard errors of its copy a window old is a suspicion: the
    gain is set back, stays within half of its value at the onset, and the lost yaw rotor is
    declared."""
    _assert_yaw_lost_with_its_gain_held(317)


def test_a_fault_that_shrinks_a_reference_gain_does_not_disarm_the_supervisor():
    """A stuck yaw rotor (scenario 397, on a multisine) whose first samples shrink the yaw's
    reference gain: its relative standard error rises past ready_rel.  Were that to disarm the
    tests, nothing would hold the gain, which the fault's data would drag to 0, and the yaw would
    run into its bound.  Armed for good once the reference has been ready, the gain's move is a
    suspicion: the gain is set back, stays within half of its value at the onset, and the lost
    yaw rotor is declared."""
    _assert_yaw_lost_with_its_gain_held(397)


def test_a_rotor_whose_command_moves_only_later_in_the_suspicion_is_declared_lost():
    """A stuck yaw rotor (seed 101, scenario 328 at 500 Hz, on a sine) whose command moves little
    in the first window of the suspicion and swings between its limits afterwards: the lost
    test's fit starts afresh every window, so the later samples decide, and the yaw rotor is
    declared lost before the yaw reaches its bound."""
    draw, traj = _rig_stuck_draw(328, seed=101, faults=("stuck", "reversal"))
    assert draw.fault == "stuck" and draw.fault_params["actuators"] == ["yaw"] and draw.feasible
    assert traj.status == "completed", traj.message
    events = _events(traj)
    assert events and events[0][2:] == ("lost", "yaw")


def test_safe_descent_lands_the_rig_on_its_stop_and_stops_the_motors():
    traj = _run(QUANSER, _fault("dropout", "yaw"), ON, "adaptive_controller.supervisor_on_lost=descend",
                duration_s=12.0)
    assert traj.status == "completed"
    events = _events(traj)
    assert [(m, hyp, act) for _, m, hyp, act in events] == [("safe_descent", "lost", "yaw")]
    mode = traj.supervisor[:, COL["sup_mode"]]
    descent, rest = np.flatnonzero(mode == S.SAFE_DESCENT), np.flatnonzero(mode == S.AT_REST)
    assert descent.size and rest.size and descent[-1] + 1 == rest[0]  # descent, then at rest, for good
    assert np.all(mode[rest[0]:] == S.AT_REST)
    assert np.all(traj.u[rest[0]:] == 0.0)
    stop = np.deg2rad(-40.0)
    assert traj.x[-1, 0] == pytest.approx(stop, abs=1e-9)
    # the impact: the pitch rate at the last sample above the stop
    landed = int(np.flatnonzero(traj.x[descent[0]:, 0] <= stop + 1e-12)[0]) + descent[0]
    assert abs(np.rad2deg(traj.x[landed - 1, 2])) <= 30.0


def test_a_stuck_yaw_rotor_on_the_rig_is_landed_and_its_yaw_held_by_the_pitch_rotor():
    """The stuck yaw rotor's torque turns the yaw for good once the rig is down: after the
    coast the pitch rotor brakes it (the yaw brake), the yaw rotor at 0 V, the pitch below
    level and never above where the brake's command lets it settle.  The rotor holds -2.6 V,
    a torque that turns the yaw at rest (the value it latches at its onset depends on the run)."""
    traj = _run(QUANSER, _fault("stuck", "yaw", extra=", value_v: [0.0, -2.6]"), ON, duration_s=30.0)
    assert traj.status == "completed", traj.message
    events = _events(traj)
    assert [(m, hyp, act) for _, m, hyp, act in events] == [("safe_descent", "lost", "yaw")]
    mode = traj.supervisor[:, COL["sup_mode"]]
    rest = int(np.flatnonzero(mode == S.AT_REST)[0])
    assert traj.u_f[-1, 1] == -2.6
    t_rest = traj.t[rest]
    braking = traj.t >= t_rest + S.COAST_S
    assert np.any(traj.u[braking, 0] != 0.0) and np.all(traj.u[rest:, 1] == 0.0)
    assert np.all(traj.u[rest:traj.t.searchsorted(t_rest + S.COAST_S), 0] == 0.0)  # coasting: 0 V
    last = traj.t >= traj.t[-1] - 5.0
    assert np.ptp(np.rad2deg(traj.x[last, 1])) < 0.5  # the yaw held
    assert np.all(np.rad2deg(traj.x[rest:, 0]) < -10.0)  # the pitch stays well below level


# ----------------------------------------------------------------------------- one implementation
def test_the_python_loop_calls_the_same_supervisor(monkeypatch):
    sets = (_fault("direction_reversal", "pitch"), ON)
    compiled = _run(REALTIME, *sets, duration_s=5.2)
    monkeypatch.setattr(compiled_loop, "supports", lambda scn: False)
    python = _run(REALTIME, *sets, duration_s=5.2)
    assert _same(compiled, python)
    assert np.array_equal(compiled.supervisor, python.supervisor)
    assert len(_events(python)) == 1


def test_a_non_finite_supervised_command_ends_the_run_before_it_is_sent(monkeypatch):
    """No NaN reaches a command: a supervisor whose command is not finite stops the run as
    non_finite, and the sample is not recorded (as a controller's non-finite command)."""
    from heli_controller.supervisor import BoundSupervisor

    call = BoundSupervisor.__call__

    def poisoned(self, t, *args):
        u = call(self, t, *args)
        if t >= 0.5:
            u[0] = np.nan
        return u

    monkeypatch.setattr(compiled_loop, "supports", lambda scn: False)
    monkeypatch.setattr(BoundSupervisor, "__call__", poisoned)
    traj = _run(REALTIME, ON, duration_s=1.0)
    assert traj.status == "non_finite" and "supervisor" in traj.message, traj.message
    assert traj.t[-1] < 0.5 and np.all(np.isfinite(traj.u))


# ----------------------------------------------------------------------------- heli sweep
def test_the_sweep_summary_counts_what_the_supervisor_did_in_each_run(tmp_path, capsys):
    """The campaign's supervisor columns and statistics are what each draw's own run records:
    each draw re-run alone with heli sim's loop gives the row's reconfigurations, first
    detection and last mode; without the supervisor summary.csv has its usual columns only."""
    from heli_2dof.campaign.engine import CampaignSpec, draw_scenario, run_campaign, scenario_config
    from heli_2dof.campaign.summary import CSV_COLUMNS, SUPERVISOR_CSV_COLUMNS, csv_text, rows, supervisor_stats
    from heli_2dof.sim.scenario import build_scenario
    from heli_2dof.sim.loop import run_sampled
    from heli_2dof.cli.main import main

    spec = CampaignSpec(8, 5, 500.0, 7.0, faults=("reversal", "stuck", "bias_step"), onset_s=(4.0, 5.0))
    base = apply_overrides(load_config(REALTIME), [ON])
    result = run_campaign(base, spec, ["adaptive", "lqr_i"], workers=1)
    table = rows(result)
    header = csv_text(table).splitlines()[0].split(",")
    assert header == [*CSV_COLUMNS, *SUPERVISOR_CSV_COLUMNS]
    by_index = {r["index"]: r for r in table if r["controller"] == "adaptive"}
    assert all("sup_mode" not in r for r in table if r["controller"] == "lqr_i")
    for i in range(spec.scenarios):
        d = draw_scenario(spec.validated(), i)
        traj = run_sampled(build_scenario(scenario_config(base, spec.validated(), d), "adaptive", mode="sampled"),
                           spec.rate_hz)
        events = _events(traj)
        r = by_index[i]
        assert r["sup_reconfigurations"] == int(traj.supervisor[-1, COL["sup_reconfigurations"]])
        assert r["sup_mode"] == S.MODE_NAMES[int(traj.supervisor[-1, COL["sup_mode"]])]
        if events:
            assert (r["sup_first_hypothesis"], r["sup_first_actuator"]) == events[0][2:]
            assert r["sup_first_detection_s"] == pytest.approx(events[0][0], abs=1.5 / spec.rate_hz)
            assert r["sup_detection_delay_s"] == pytest.approx(r["sup_first_detection_s"] - d.onset_s)
        else:
            assert r["sup_first_hypothesis"] == "" and math.isnan(r["sup_first_detection_s"])
    stats = {g["fault"]: g for g in supervisor_stats(result)}
    kinds = [draw_scenario(spec.validated(), i).fault for i in range(spec.scenarios)]
    assert set(kinds) >= {"reversal", "stuck", "bias_step"}  # the seed draws every kind
    for fault, g in stats.items():
        mine = [r for r in by_index.values() if fault in (r["fault"], "required" if r["fault"] == "bias_step" else "")]
        assert g["n"] == len(mine)
        assert g["reconfigured"] == sum(r["sup_reconfigurations"] > 0 for r in mine)
        assert sum(g["modes"].values()) == g["n"]
    assert stats["bias_step"]["false_alarms"] == stats["bias_step"]["reconfigured"] == 0
    assert stats["stuck"]["reconfigured"] == stats["stuck"]["n"]  # realtime.yaml: every stuck rotor found
    args = ["sweep", "--config", str(REALTIME), "--set", ON, "--scenarios", str(spec.scenarios), "--seed", str(spec.seed),
            "--rate", "500", "--duration", "7", "--faults", "reversal,stuck,bias_step", "--onset", "4,5",
            "--controllers", "adaptive,lqr_i", "--workers", "1", "--no-bags", "--out", str(tmp_path / "sweep")]
    assert main(args) == 0
    printed = capsys.readouterr().out
    for g in stats.values():
        assert f"supervisor [{g['fault']}]: {g['reconfigured']} of {g['n']} runs reconfigured, " \
               f"{g['false_alarms']} false alarm(s)" in printed
    assert json.loads((tmp_path / "sweep" / "summary.json").read_text())["supervisor"][0]["fault"] == "reversal"
    assert "## Supervisor (adaptive)" in (tmp_path / "sweep" / "summary.md").read_text()
    assert (tmp_path / "sweep" / "summary.csv").read_text() == csv_text(table)
    off = run_campaign(apply_overrides(load_config(REALTIME), [OFF]), spec, ["adaptive"], workers=1)
    assert csv_text(rows(off)).splitlines()[0].split(",") == list(CSV_COLUMNS)
    assert supervisor_stats(off) == []


# ----------------------------------------------------------------------------- the node graph
@pytest.mark.slow
@pytest.mark.graph
@pytest.mark.parametrize("kind, actuator, mode", [("direction_reversal", "pitch", "accommodated"),
                                                  ("stuck", "pitch", "degraded")])
def test_lockstep_graph_with_the_supervisor_equals_heli_sim(tmp_path, kind, actuator, mode):
    """The controller node calls the core's supervisor as heli sim's loop does: a reconfiguring
    run through the graph is heli sim's, sample for sample, and says what the supervisor did."""
    from test.helpers import lockstep_and_sim

    common = ["--config", str(QUANSER), "--controller", "adaptive", "--rate", "1000", "--duration", "5.6",
              "--set", ON, "--set", _fault(kind, actuator)]
    graph, sim, r, s = lockstep_and_sim(tmp_path, common, timeout=900)
    assert len(graph.t) == len(sim.t) == 5600
    for f in ("t", "theta", "psi", "theta_dot", "psi_dot", "u"):
        assert np.array_equal(getattr(graph, f), getattr(sim, f)), f
    for name, _ in S.RECORD:
        assert np.array_equal(graph.controller_state[name], sim.controller_state[name]), name
    assert sim.controller_state["sup_reconfigurations"][-1] == 1
    assert S.MODE_NAMES[int(sim.controller_state["sup_mode"][-1])] == mode
    assert "supervisor: 1 reconfiguration(s)" in r.stdout and f"{actuator} actuator" in r.stdout
    assert "supervisor: 1 reconfiguration(s)" in s.stderr
