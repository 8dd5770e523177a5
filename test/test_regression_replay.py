"""Controller regression replay: ``heli replay BAG --through NAME --config FILE``.

* A lockstep adaptive run (``heli run --lockstep``, the node graph over loopback DDS in the
  worker's private domain) replayed through the same controller and config reproduces every
  recorded command exactly (max difference 0.0, exit 0); one gain changed is detected (exit
  1, the report names the channel); a wide ``--tolerance`` accepts it.
* An ``heli sim --mode sampled`` lqr_i bag at 200 Hz replays exactly too (the discrete LQR
  design uses the bag's period), and through another controller the report notes it.
* Samples without a recorded command or reference are handled as documented, and the two
  reasons for skipping a state are counted and reported apart.
* A single-state bag takes its period from the ``rate_hz`` of its ``heli/run`` status; a
  missing and an invalid ``rate_hz`` are told apart.
* Bad input exits 2 with one line: a missing --config, a continuous-mode bag, an unknown
  controller, a bag missing a topic, playback options with --through.
* ``--through`` starts no DDS participant (rclpy is never initialised, rclpy.node never imported).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from heli_2dof.contract import topics as tp
from heli_2dof.sim.config import apply_overrides, load_config
from heli_bag.errors import BagError
from heli_common.errors import ConfigError
from heli_2dof.analysis.regression import format_report, load_recording, replay_through
from heli_controller.base import guarded_step
from heli_2dof.sim.runs import simulate_to_bag
from heli_2dof.sim.scenario import build_controller
from heli_bag import BagReader, BagWriter
from heli_controller.base import RefSample
from test.helpers import PAPER, ROOT, heli

LAMBDA = ["--set", "adaptive_controller.lambda=0.1"]
K2 = ["--set", "adaptive_controller.k2=[46.0,45.0]"]


@pytest.fixture(scope="module")
def lockstep_bag(tmp_path_factory) -> Path:
    """300 samples of the adaptive controller through the node graph in lockstep (1 kHz, 0.3 s)."""
    bag = tmp_path_factory.mktemp("regression") / "lockstep"
    r = heli("run", "--config", PAPER, *LAMBDA, "--lockstep", "--rate", "1000", "--duration", "0.3",
             "--bag", str(bag))
    assert r.returncode == 0, r.stdout + r.stderr
    return bag


@pytest.fixture(scope="module")
def sampled_bag(tmp_path_factory) -> Path:
    """An in-process sampled lqr_i run at 200 Hz (its discrete design depends on the period)."""
    bag = tmp_path_factory.mktemp("regression") / "sampled_lqr_i"
    simulate_to_bag(load_config(PAPER), "lqr_i", mode="sampled", rate_hz=200.0, duration_s=0.5, bag=bag)
    return bag


def _cfg(*overrides: str):
    return apply_overrides(load_config(PAPER), [o for o in overrides if o != "--set"])


# ---------------------------------------------------------------------------- lockstep
@pytest.mark.slow
def test_lockstep_run_replays_exactly(lockstep_bag: Path) -> None:
    r = heli("replay", str(lockstep_bag), "--through", "adaptive", "--config", PAPER, *LAMBDA)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PASS" in r.stdout and "recorded: adaptive, mode lockstep, 1000 Hz): 300 samples" in r.stdout, r.stdout
    rep = replay_through(lockstep_bag, _cfg(*LAMBDA), "adaptive")
    assert rep.samples == 300 and rep.period_ns == 1_000_000
    assert [c.max_abs_v for c in rep.channels] == [0.0, 0.0]  # bit-identical commands
    assert [c.rms_v for c in rep.channels] == [0.0, 0.0]
    assert rep.passed and rep.skipped_states == rep.approx_refs == rep.non_finite == 0
    # the comparison is not vacuous: the run commands large, changing voltages
    with BagReader(lockstep_bag) as bag:
        u = np.array([list(m.effort) for _, _, m in bag.messages([tp.VOLTAGE_CMD])])
    assert np.ptp(u[:, 0]) > 1.0 and np.ptp(u[:, 1]) > 1.0


@pytest.mark.slow
def test_one_gain_changed_is_detected(lockstep_bag: Path) -> None:
    r = heli("replay", str(lockstep_bag), "--through", "adaptive", "--config", PAPER, *LAMBDA, *K2)
    assert r.returncode == 1, r.stdout + r.stderr
    fail = [line for line in r.stdout.splitlines() if line.startswith("FAIL")]
    assert len(fail) == 1 and "Vp" in fail[0] and "exceed" in fail[0], r.stdout
    rep = replay_through(lockstep_bag, _cfg(*LAMBDA, *K2), "adaptive")
    assert not rep.passed
    k, t, channel, du = rep.first_exceed
    assert channel == "Vp"  # k2 of pitch changed: pitch's command departs first
    assert du > 1e-9 and t == pytest.approx(k * 1e-3) and rep.channels[0].max_abs_v >= du
    # the same change within a wide tolerance passes
    wide = heli("replay", str(lockstep_bag), "--through", "adaptive", "--config", PAPER, *LAMBDA, *K2,
                "--tolerance", "1e4")
    assert wide.returncode == 0 and "PASS" in wide.stdout, wide.stdout + wide.stderr


# ---------------------------------------------------------------------------- sampled
@pytest.mark.slow
def test_sampled_lqr_i_bag_replays_exactly(sampled_bag: Path) -> None:
    r = heli("replay", str(sampled_bag), "--through", "lqr_i", "--config", PAPER)
    assert r.returncode == 0, r.stdout + r.stderr
    rep = replay_through(sampled_bag, load_config(PAPER), "lqr_i")
    assert rep.samples == 100 and rep.period_ns == 5_000_000 and rep.max_abs_v == 0.0
    # the discrete design depends on h: another period would not reproduce the bag
    rec = load_recording(sampled_bag)
    ctrl = build_controller(load_config(PAPER), "lqr_i", 1e-3)
    c = ctrl.initial_state()
    u_1khz = []
    for k in range(rec.n):
        ref = RefSample(rec.yd[k], rec.yd_dot[k], rec.yd_ddot[k])
        u, c, _ = guarded_step(ctrl, int(rec.stamp_ns[k]) * 1e-9, rec.y[k], ref, c, 1e-3)
        u_1khz.append(u)
    assert np.max(np.abs(np.array(u_1khz) - rec.u)) > 1e-6


@pytest.mark.slow
def test_other_controller_is_compared_and_noted(sampled_bag: Path) -> None:
    r = heli("replay", str(sampled_bag), "--through", "lqr", "--config", PAPER)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "note: the bag was recorded with lqr_i, replayed through lqr" in r.stdout


def _copy_without(src: Path, dst: Path, drop) -> None:
    """Copy ``src`` to a new bag, leaving out the messages for which ``drop(topic, k)`` is true."""
    with BagReader(src) as a, BagWriter(dst) as b:
        for topic, type_name in a.topics.items():
            b.add_topic(topic, type_name)
        seen: dict[str, int] = {}
        for topic, t, data in a.raw_messages():
            k = seen[topic] = seen.get(topic, -1) + 1
            if not drop(topic, k):
                b.write_serialized(topic, data, t)


def test_unanswered_states_and_missing_references(sampled_bag: Path, tmp_path: Path) -> None:
    # every 10th command missing: those states are skipped (the controller never answered them)
    gaps = tmp_path / "gaps"
    _copy_without(sampled_bag, gaps, lambda topic, k: topic == tp.VOLTAGE_CMD and k % 10 == 5)
    rec = load_recording(gaps)
    assert rec.n == 90 and rec.skipped_states == 10 and rec.period_ns == 5_000_000
    # references 3 and 4 missing: states 3 and 4 get reference 2, and are counted
    refs = tmp_path / "refs"
    _copy_without(sampled_bag, refs, lambda topic, k: topic == tp.REFERENCE and k in (3, 4))
    rep = replay_through(refs, load_config(PAPER), "lqr_i")
    assert rep.samples == 100 and rep.approx_refs == 2
    full = load_recording(sampled_bag)
    assert np.array_equal(load_recording(refs).yd[3], full.yd[2])
    assert "2 states without a reference of their stamp" in format_report(rep)
    assert not rep.passed and rep.first_exceed[0] == 3  # the replay departs exactly there


def test_skipped_states_are_counted_by_reason(sampled_bag: Path, tmp_path: Path) -> None:
    # the first two references and commands 50, 51, 52 missing: 2 states have no reference at
    # all, 3 no command; reported apart, neither counted as the other
    bag = tmp_path / "both"
    _copy_without(sampled_bag, bag, lambda topic, k: (topic == tp.REFERENCE and k < 2)
                  or (topic == tp.VOLTAGE_CMD and k in (50, 51, 52)))
    rec = load_recording(bag)
    assert (rec.n, rec.skipped_states, rec.no_reference_states, rec.approx_refs) == (95, 3, 2, 0)
    assert rec.stamp_ns[0] == 2 * 5_000_000  # stepping starts at the first state with a reference
    rep = replay_through(bag, load_config(PAPER), "lqr_i")
    assert (rep.samples, rep.skipped_states, rep.no_reference_states) == (95, 3, 2)
    notes = [line for line in format_report(rep).splitlines() if line.startswith("note:")]
    assert notes == ["note: 3 states without a recorded command (skipped)",
                     "note: 2 states without any reference at or before their stamp (skipped)"]
    # a state with neither counts once, as unanswered
    neither = tmp_path / "neither"
    _copy_without(sampled_bag, neither, lambda topic, k: topic in (tp.REFERENCE, tp.VOLTAGE_CMD) and k == 0)
    rec = load_recording(neither)
    assert (rec.n, rec.skipped_states, rec.no_reference_states) == (99, 1, 0)


def _single_state(src: Path, dst: Path, rate_hz: str | None) -> Path:
    """The first state, reference and command of ``src``, and a heli/run status with ``rate_hz``."""
    from heli_2dof.contract import messages as m

    with BagReader(src) as a, BagWriter(dst) as b:
        for topic, type_name in a.topics.items():
            b.add_topic(topic, type_name)
        for topic in (tp.JOINT_STATES, tp.REFERENCE, tp.VOLTAGE_CMD):
            _, t, data = next(iter(a.raw_messages([topic])))
            b.write_serialized(topic, data, t)
        values = {"status": "completed", "controller": "lqr_i", "mode": "sampled"}
        if rate_hz is not None:
            values["rate_hz"] = rate_hz
        b.write(tp.DIAGNOSTICS, m.diagnostic_array(0, [m.diagnostic_status("heli/run", m.OK, "completed", values)]),
                0)
    return dst


@pytest.mark.parametrize(("rate_hz", "needle"), [
    (None, "fewer than 2 state samples and no rate_hz in its heli/run status"),
    ("0", "the rate_hz of its heli/run status is invalid: rate_hz: expected a positive number (> 0), got 0.0"),
    ("fast", "the rate_hz of its heli/run status is invalid: rate_hz: expected a number, got 'fast'"),
    ("nan", "the rate_hz of its heli/run status is invalid: rate_hz: expected a finite number, got nan"),
])
def test_single_state_bag_needs_a_valid_rate(sampled_bag: Path, tmp_path: Path, rate_hz, needle) -> None:
    bag = _single_state(sampled_bag, tmp_path / "one", rate_hz)
    with pytest.raises(BagError) as err:
        load_recording(bag)
    assert needle in str(err.value) and str(err.value).startswith(f"bag {bag}: cannot tell the control rate")


def test_single_state_bag_uses_the_status_rate(sampled_bag: Path, tmp_path: Path) -> None:
    rec = load_recording(_single_state(sampled_bag, tmp_path / "one", "200"))
    assert rec.n == 1 and rec.period_ns == 5_000_000
    assert replay_through(tmp_path / "one", load_config(PAPER), "lqr_i").max_abs_v == 0.0


# ---------------------------------------------------------------------------- bad input
def _one_line_exit_2(r: subprocess.CompletedProcess, needle: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr


def test_missing_config_exits_2(sampled_bag: Path) -> None:
    _one_line_exit_2(heli("replay", str(sampled_bag), "--through", "lqr_i"), "--through: needs --config FILE")


def test_unknown_controller_exits_2(sampled_bag: Path) -> None:
    _one_line_exit_2(heli("replay", str(sampled_bag), "--through", "pid", "--config", PAPER),
                     "argument --through: invalid choice: 'pid'")
    with pytest.raises(ConfigError, match="--through: expected one of adaptive, conventional, lqr, lqr_i"):
        replay_through(sampled_bag, load_config(PAPER), "pid")


def test_continuous_bag_exits_2(tmp_path: Path) -> None:
    bag = tmp_path / "continuous"
    simulate_to_bag(load_config(PAPER), "lqr", mode="continuous", duration_s=0.02, bag=bag)
    _one_line_exit_2(heli("replay", str(bag), "--through", "lqr", "--config", PAPER),
                     "recorded in continuous mode")


@pytest.mark.slow
def test_bag_missing_a_topic_exits_2(sampled_bag: Path, tmp_path: Path) -> None:
    bag = tmp_path / "no_cmd"
    with BagReader(sampled_bag) as a, BagWriter(bag) as b:
        for topic in (tp.JOINT_STATES, tp.REFERENCE):
            b.add_topic(topic, a.topics[topic])
        for topic, t, data in a.raw_messages([tp.JOINT_STATES, tp.REFERENCE]):
            b.write_serialized(topic, data, t)
    _one_line_exit_2(heli("replay", str(bag), "--through", "lqr", "--config", PAPER),
                     f"missing topic {tp.VOLTAGE_CMD}; a regression replay needs")
    with pytest.raises(BagError, match="no such file"):
        replay_through(tmp_path / "nothing", load_config(PAPER), "lqr")


@pytest.mark.parametrize(("args", "needle"), [
    (["--set", "adaptive_controller.k2=[0.0,45.0]"], "adaptive_controller.k2: expected 2 positive"),
    (["--set", "adaptive_controller.bogus=1"], "adaptive_controller: unknown key 'bogus'"),
    (["--tolerance", "-1"], "--tolerance: expected a non-negative number"),
    (["--rate", "2"], "--rate: not an option of a regression replay"),
    (["--clock"], "--clock: not an option of a regression replay"),
])
@pytest.mark.slow
def test_bad_options_exit_2(sampled_bag: Path, args, needle) -> None:
    _one_line_exit_2(heli("replay", str(sampled_bag), "--through", "adaptive", "--config", PAPER, *args), needle)


def test_through_starts_no_dds(sampled_bag: Path) -> None:
    code = ("import sys; from heli_2dof.sim.config import load_config; from heli_2dof.analysis.regression import replay_through; "
            f"r = replay_through({str(sampled_bag)!r}, load_config({PAPER!r}), 'lqr_i'); "
            "import rclpy; print(r.passed, 'rclpy.node' in sys.modules, rclpy.ok())")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["True", "False", "False"]
