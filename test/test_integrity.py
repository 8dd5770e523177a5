"""Loop integrity: bounded parsing, bags that decode only known message packages,
and the smaller defects found by an adversarial probe.  Each test names the attack it repeats.

Tests that would hang or exhaust memory without the defence run ``heli`` in a child process
with an address-space limit and a generous timeout, so that a regression fails the test
instead of the machine.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from heli_common.errors import ConfigError

pytestmark = pytest.mark.graph  # starts node processes that talk over DDS: `make test-graph`

ROOT = Path(__file__).resolve().parents[1]
PAPER = str(ROOT / "config" / "paper.yaml")
ZEN = "Beautiful is better than ugly"  # the first line of `import this`

#: Address space of a child process (numpy and the project import in well under this).
CHILD_AS_BYTES = 2 << 30
#: What a refused hostile config may cost beyond a plain bad value, whose peak RSS is the
#: interpreter, numpy, the compiled kernels and the CLI (100-160 MB here, more while numba
#: compiles on a cold cache); the 10^6-element omega cost 867 MB.
REFUSED_INPUT_EXTRA_RSS_MB = 50


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (CHILD_AS_BYTES, CHILD_AS_BYTES))


REALTIME = str(ROOT / "config" / "realtime.yaml")


def heli(*args: str, timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
    """``heli ARGS`` in a child process with a bounded address space."""
    return subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, preexec_fn=_limit_memory, **kwargs)


# Reports the child's own peak RSS after `heli ...` returns (RUSAGE_CHILDREN would mix in the
# other children of this test process).
_PEAK_RSS = ("import resource, sys\n"
             "from heli_2dof.cli.main import main\n"
             "try:\n    rc = main(sys.argv[1:])\n"
             "finally:\n    print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
             "sys.exit(rc)\n")


def heli_peak_rss(*args: str, timeout: float = 120) -> tuple[subprocess.CompletedProcess, float]:
    r = subprocess.run([sys.executable, "-c", _PEAK_RSS, *args], capture_output=True, text=True, timeout=timeout,
                       cwd=ROOT, preexec_fn=_limit_memory)
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("PEAK_RSS_KB")]
    assert lines, r.stderr
    r.stderr = "\n".join(ln for ln in r.stderr.splitlines() if not ln.startswith("PEAK_RSS_KB")) + "\n"
    return r, int(lines[-1].split()[1]) / 1024


def _one_line_error(r: subprocess.CompletedProcess, needle: str) -> str:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr[-2000:]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert needle in lines[0], lines[0]
    assert len(lines[0]) < 400, lines[0]
    return lines[0]


# ----------------------------------------------------------------------------- bounded parsing
def alias_bomb(levels: int = 9, width: int = 9) -> str:
    """The probe's YAML: ``[&a0 [1.0, ...], &a1 [*a0, ...], ...]``, ``width ** levels`` leaves."""
    parts = [f"&a0 [{', '.join(['1.0'] * width)}]"]
    for k in range(1, levels):
        parts.append(f"&a{k} [{', '.join([f'*a{k - 1}'] * width)}]")
    return "[" + ", ".join(parts) + "]"


def test_alias_bomb_in_set_is_refused_in_one_line(tmp_path):
    """Attack: `--set plant_sim.omega=[&a0 [...], ...]` (423 characters, 9^9 leaves); it used
    to take 45 s and end in a MemoryError traceback."""
    bomb = alias_bomb()
    assert 400 < len(bomb) < 500
    r = heli("sim", "--config", PAPER, "--mode", "sampled", "--duration", "0.01", "--bag", str(tmp_path / "b"),
             "--set", f"plant_sim.omega={bomb}")
    line = _one_line_error(r, "--set plant_sim.omega: YAML anchors and aliases")
    assert "not accepted" in line
    assert not (tmp_path / "b").exists()


def test_alias_bomb_in_a_config_file_is_refused(tmp_path):
    cfg = yaml.safe_load(Path(PAPER).read_text())
    text = yaml.safe_dump(cfg).replace("plant_sim:\n", f"plant_sim:\n  bomb: {alias_bomb()}\n", 1)
    (tmp_path / "bomb.yaml").write_text(text)
    r = heli("sim", "--config", str(tmp_path / "bomb.yaml"), "--mode", "sampled", "--bag", str(tmp_path / "b"))
    _one_line_error(r, "aliases")


def test_yaml_loader_refuses_container_aliases_and_keeps_everything_else():
    from heli_common import yamlio

    assert yamlio.load("a: [1, 2]\nb: {c: x}\n") == yaml.safe_load("a: [1, 2]\nb: {c: x}\n")
    assert yamlio.load("a: &s text\nb: *s\n") == {"a": "text", "b": "text"}  # a scalar alias is a leaf
    for text in ("a: &x [1]\nb: *x\n", "&r [*r]\n", "a: &m {k: 1}\nb: [*m]\n", alias_bomb(3, 3)):
        with pytest.raises(yamlio.YAMLAliasError):
            yamlio.load(text)
    with pytest.raises(yaml.YAMLError, match="more than the 100 accepted"):  # every caller catches YAMLError
        yamlio.load("x" * 101, max_bytes=100)


def test_error_formatting_builds_only_a_bounded_prefix():
    """`validate._fmt` (now `short_repr`) used to build the full repr of a value before cutting it to 80
    characters; a shared (alias) structure with 9^9 leaves never finished."""
    code = ("from heli_common.validate import short_repr\n"
            "v = [1.0] * 9\n"
            "for _ in range(9):\n    v = [v] * 9\n"
            "r = [1]; r.append(r)\n"
            "print(short_repr(v)); print(short_repr(r)); print(short_repr([0.5] * 10**6)); print(short_repr('x' * 10**7))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT,
                       preexec_fn=_limit_memory)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.splitlines()
    assert len(lines) == 4 and all(len(ln) == 80 and ln.endswith("...") for ln in lines), lines
    assert lines[0].startswith("[" * 10 + "1.0, 1.0")
    assert lines[1].startswith("[1, [1, [1, ")
    assert lines[2] == repr([0.5] * 30)[:77] + "..."
    assert lines[3] == "'" + "x" * 76 + "..."


@pytest.mark.parametrize("value", [
    1.5, -3, True, None, "text", [1, 2.5], (1,), (), {"a": [1, {"b": None}]}, [], {}, 2**70, [[1, 2], [3]],
    list(range(30)), {"k" * 50: "v" * 50}, "'quoted'", b"bytes",
])
def test_error_formatting_of_normal_values_is_unchanged(value):
    from heli_common.validate import short_repr

    text = repr(value)
    assert short_repr(value) == (text if len(text) <= 80 else text[:77] + "...")


def test_a_million_element_omega_is_refused_fast_and_lean(tmp_path):
    """A config file with a 10^6-element `plant_sim.omega` is refused by its size before it is
    read: one line, and no more memory than a short run of a small config."""
    cfg = yaml.safe_load(Path(PAPER).read_text())
    cfg["/**/plant_sim"]["ros__parameters"]["omega"] = "OMEGA"
    big = tmp_path / "big.yaml"
    # the list's flow text is written as such (yaml.safe_dump of 10^6 floats takes many seconds)
    big.write_text(yaml.safe_dump(cfg, default_flow_style=None).replace("OMEGA", f"[{', '.join(['1.0'] * 10**6)}]"))
    # The baseline first: if the kernels' cache is cold, it is this run that compiles them.
    _, base_mb = heli_peak_rss("sim", "--set", "plant_sim.omega=[1.0]", "--mode", "sampled", "--duration", "1",
                               "--bag", str(tmp_path / "b0"))
    r, peak_mb = heli_peak_rss("sim", "--config", str(big), "--mode", "sampled", "--bag", str(tmp_path / "b"))
    _one_line_error(r, "bytes of YAML, more than the 1048576 accepted")
    assert peak_mb < base_mb + REFUSED_INPUT_EXTRA_RSS_MB, (peak_mb, base_mb)


@pytest.mark.parametrize(("sets", "text"), [
    (["adaptive_controller.rbf_centers=[" + ",".join(["0.1"] * 20000) + "]"],
     "rbf_centers: expected at most 10000 RBF nodes, got 20000 centres = 20000 nodes"),
    (["adaptive_controller.rbf_layout=grid", "adaptive_controller.rbf_grid_inputs=[0,1,2,3,4]"],
     "rbf_centers: expected at most 10000 RBF nodes, got 7 centres ** 5 grid inputs = 16807 nodes"),
    (["adaptive_controller.lambda=4611686018427387904"],
     "adaptive_controller.lambda: expected a number in [1e-150, 1000.0], got 4611686018427387904"),
    # lambda^2 underflows: the NN gain 1/(2 lambda^2) is infinite and every command non-finite
    (["adaptive_controller.lambda=1.0e-300"], "adaptive_controller.lambda: expected a number in [1e-150, 1000.0], "
                                              "got 1e-300"),
    # theta_hat0 / (2 lambda^2) overflows: the first command is infinite or NaN
    (["adaptive_controller.theta_hat0=1.0e+307"], "adaptive_controller.theta_hat0: expected a number in "
                                                  "[0, 3.59539e+306] with lambda = 0.1"),
])
def test_network_size_and_lambda_have_limits_that_fit_their_meaning(tmp_path, sets, text):
    """Attack: 10^6 rbf_centers (or a grid that grows as centres ** inputs) and an integer
    lambda = 2**62 were accepted."""
    r = heli("sim", "--config", REALTIME, *[a for s in sets for a in ("--set", s)], "--mode", "sampled",
             "--duration", "0.1", "--bag", str(tmp_path / "b"))
    _one_line_error(r, text)


@pytest.mark.parametrize("command", ["sim", "run"])
def test_heli_sim_and_run_refuse_a_lambda_whose_square_underflows(tmp_path, command):
    """Attack: lambda = 1e-300 passed validation, and heli run reported 'completed' for a
    controller that gave no finite command at any step.  Both refuse it before anything runs."""
    mode = ("--mode", "sampled") if command == "sim" else ("--lockstep",)
    r = heli(command, "--config", REALTIME, "--set", "adaptive_controller.lambda=1.0e-300", *mode, "--duration", "1",
             "--bag", str(tmp_path / "b"))
    _one_line_error(r, "adaptive_controller.lambda: expected a number in [1e-150, 1000.0], got 1e-300")
    assert not (tmp_path / "b").exists()


def test_heli_sim_names_a_non_finite_state_as_such(tmp_path):
    """Attack: a command of 1e306 V (theta_hat0 = 1e306, valid with lambda 0.1) made the
    plant's state NaN, and heli sim reported it as 'state bounds'."""
    r = heli("sim", "--config", REALTIME, "--set", "adaptive_controller.theta_hat0=1.0e+306", "--mode", "sampled",
             "--duration", "1", "--bag", str(tmp_path / "b"))
    assert r.returncode == 1, r.stderr[-2000:]
    assert "heli sim: run did not complete: plant state became non-finite at t=" in r.stderr, r.stderr[-2000:]
    assert "non-finite state" in r.stdout and "state bounds" not in r.stdout, r.stdout


def test_vector_length_is_checked_before_any_conversion():
    from heli_common.validate import as_vector

    visited = []

    class Counted(list):  # counts the elements anything takes from it
        def __iter__(self):
            for x in super().__iter__():
                visited.append(x)
                yield x

    with pytest.raises(ConfigError, match=r"plant_sim.omega: expected 2 nonzero finite numbers, got 100000 value"):
        as_vector("plant_sim.omega", Counted([1.0] * 100_000), 2, nonzero=True)
    assert len(visited) < 30  # only the few that the message shows


# ----------------------------------------------------------------------------- bag type names
def _zen_bag(path: Path, *, truncate: bool = False) -> Path:
    """A bare .mcap whose one topic has the type `this/msg/Zen` (and a valid schema text)."""
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as stream:
        w = McapWriter(stream, chunk_size=200, compression=CompressionType.NONE)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("this/msg/Zen", "ros2msg", b"string text\n")
        cid = w.register_channel("/zen", "cdr", sid, {"offered_qos_profiles": ""})
        for k in range(50):
            text = f"line {k}".encode() + b"\0"
            data = b"\0\1\0\0" + len(text).to_bytes(4, "little") + text
            w.add_message(cid, log_time=10**9 + k * 10**6, data=data, publish_time=10**9 + k * 10**6, sequence=k)
        w.finish()
    if truncate:
        full = path.read_bytes()
        path.write_bytes(full[: len(full) // 2])
    return path


def test_a_bags_type_name_never_chooses_a_python_module(tmp_path):
    """Attack: a bag with a topic of type `this/msg/Zen`: decoding it imported `this`, which
    prints the Zen of Python (any module on the path would have run its import-time code)."""
    bag = _zen_bag(tmp_path / "zen" / "zen_0.mcap")
    code = ("import sys\n"
            "from heli_bag import BagReader\n"
            "from heli_bag.errors import BagError\n"
            "from heli_bag.schema import message_class\n"
            "for attempt in (lambda: message_class('this/msg/Zen'), lambda: list(BagReader(sys.argv[1]).messages())):\n"
            "    try:\n        attempt()\n    except BagError as exc:\n        print('BagError:', exc)\n"
            "print('imported this:', 'this' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code, str(bag)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert ZEN not in r.stdout and ZEN not in r.stderr
    assert "imported this: False" in r.stdout
    errors = [ln for ln in r.stdout.splitlines() if ln.startswith("BagError:")]
    assert len(errors) == 2 and all("unknown message type 'this/msg/Zen'" in e for e in errors), r.stdout


def test_recover_keeps_an_unknown_type_without_importing_it(tmp_path):
    """`heli bag recover` of a truncated bag with a `this/msg/Zen` topic keeps the topic with
    the file's schema, and imports nothing."""
    bag = _zen_bag(tmp_path / "zen" / "zen_0.mcap", truncate=True)
    r = heli("bag", "recover", str(bag.parent), "--out", str(tmp_path / "fixed"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert ZEN not in r.stdout and ZEN not in r.stderr
    info = yaml.safe_load((tmp_path / "fixed" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert [e["topic_metadata"]["type"] for e in info["topics_with_message_count"]] == ["this/msg/Zen"]


def test_known_packages_still_decode_and_long_type_names_are_cut():
    from heli_bag.errors import BagError
    from heli_bag.schema import MESSAGE_PACKAGES, message_class
    from heli_2dof.contract.topics import TYPES

    for type_name in TYPES.values():
        assert type_name.split("/")[0] in MESSAGE_PACKAGES
        assert message_class(type_name).__name__ == type_name.split("/")[-1]
    with pytest.raises(BagError) as err:
        message_class("sensor_msgs/msg/" + "J" * 10_000)
    assert len(str(err.value)) < 300
    with pytest.raises(BagError, match="expected a name of the form"):
        message_class("sensor_msgs/msg/JointState\n")


# ----------------------------------------------------------------------------- nodes, in process
@pytest.fixture
def ros_args(tmp_path):
    """``rclpy.init`` with a params file for one node (``ros_args(node, params)``); the nodes
    are built in this process and their callbacks called directly: no message crosses DDS."""
    import rclpy

    started = []

    def init(node: str, params: dict) -> None:
        path = tmp_path / f"{node}.yaml"
        path.write_text(yaml.safe_dump({node: {"ros__parameters": params}}))
        rclpy.init(args=["--ros-args", "--params-file", str(path)])
        started.append(True)

    yield init
    if started:
        rclpy.try_shutdown()


def _command(ns: int, effort) -> bytes:
    """A voltage command as the plant's raw subscription receives it (rclpy's CDR bytes)."""
    from rclpy.serialization import serialize_message

    from heli_2dof.contract import messages as m

    return serialize_message(m.voltage(ns, effort))


def test_plant_refuses_commands_beyond_its_limit(ros_args):
    """Attack: a 1e300 V command stamped with the current sample; the state became NaN."""
    from heli_2dof.ros.nodes.plant_sim import PlantSim
    from heli_2dof.contract.params import COMMAND_LIMIT_V

    ros_args("plant_sim", {"autostart": False, "duration_s": 0.01, "control_rate_hz": 1000.0})
    node = PlantSim()
    try:
        assert node.command_limit_v == COMMAND_LIMIT_V
        node.start()
        for effort in ([1e300, 0.0], [0.0, -1e300], [COMMAND_LIMIT_V * 1.0001, 0.0]):
            node._on_command(_command(0, effort))
        assert node.k == 0 and node.counts.steps == 0 and not node.finished  # nothing applied
        assert np.all(np.isfinite(node.x))
        c = node.counters()
        assert c["commands_over_limit"] == "3" and c["rejected_total"] == "3"
        node._on_command(_command(0, [1.0, -1.0]))  # the loop goes on
        assert node.counts.steps == 1 and node.k == 1 and node.status == "running"
        node._on_command(_command(node.period_ns, [COMMAND_LIMIT_V, -COMMAND_LIMIT_V]))  # at the limit: applied
        assert node.counts.steps == 2 and np.all(np.isfinite(node.x)) and node.counts.non_finite == 0
        assert node.status in ("running", "state_bounds")  # it may well leave the bounds, finitely
    finally:
        node.destroy_node()


def test_a_late_step_timer_is_caught_up_and_what_is_beyond_the_limit_counted(ros_args):
    """Real time: a tick more than one period late (rcl skips the periods in between) is
    followed at once by the steps of the skipped periods, up to CATCH_UP_MAX; the rest are
    counted as skipped (the plant fell behind the wall clock)."""
    import time

    from heli_2dof.ros.nodes.plant_run import CATCH_UP_MAX
    from heli_2dof.ros.nodes.plant_sim import PlantSim

    ros_args("plant_sim", {"autostart": False, "mode": "realtime", "arm_samples": 0, "duration_s": 10.0,
                           "control_rate_hz": 1000.0})
    node = PlantSim()
    try:
        node.start()
        period = node.h / node.real_time_factor
        assert node.counts.steps == 0 and node.k == 0
        node.realtime.due = time.monotonic() - period  # due now: on time
        node._on_tick()
        assert (node.counts.steps, node.counts.late_periods, node.counts.skipped_periods) == (1, 0, 0)
        node.realtime.due = time.monotonic() - 3.5 * period  # this tick is 2.5 periods late
        node._on_tick()
        assert (node.counts.steps, node.counts.late_periods, node.counts.skipped_periods) == (4, 2, 0)
        assert node.k == 4 and node.counts.deadline_misses == 4  # no command came: 0 V held, counted
        node.realtime.due = time.monotonic() - (CATCH_UP_MAX + 4.5) * period
        node._on_tick()
        assert (node.counts.steps, node.counts.late_periods, node.counts.skipped_periods) == (4 + 1 + CATCH_UP_MAX, 2 + CATCH_UP_MAX, 3)
        c = node.counters()
        assert c["late_periods"] == str(2 + CATCH_UP_MAX) and c["skipped_periods"] == "3"
    finally:
        node.destroy_node()


@pytest.mark.parametrize("warn", [0, 3])
def test_a_realtime_run_with_skipped_periods_is_reported_warn_and_a_stall_fails_it(ros_args, warn):
    """Skipped periods beyond warn_skipped_periods turn a completed run's heli/run status from OK
    to WARN with the counts; a step later than stall_limit_s ends the run as stalled (ERROR)."""
    import time

    from heli_2dof.analysis.metrics import status_text
    from heli_2dof.contract import messages as m
    from heli_2dof.ros.nodes.plant_run import CATCH_UP_MAX
    from heli_2dof.ros.nodes.plant_sim import PlantSim

    ros_args("plant_sim", {"autostart": False, "mode": "realtime", "arm_samples": 0, "duration_s": 10.0,
                           "control_rate_hz": 1000.0, "warn_skipped_periods": warn, "stall_limit_s": 0.5})
    node = PlantSim()
    try:
        node.start()
        period = node.h / node.real_time_factor
        node.realtime.due = time.monotonic() - (CATCH_UP_MAX + 4.5) * period  # 3 periods beyond the catch-up
        node._on_tick()
        assert node.counts.skipped_periods == 3 and node.status == "running"
        node.status = "completed"  # as _finish sets it at the last sample
        st = node.run_status()
        values = {kv.key: kv.value for kv in st.values}
        assert values["skipped_periods"] == "3"
        shown = status_text({"status": values["status"], "message": st.message})  # heli analyze's status column
        if warn == 0:
            assert st.level == m.WARN and "skipped_periods 3" in values["warnings"], (st.level, values)
            assert shown == "completed, WARN"
        else:
            assert st.level == m.OK and "warnings" not in values and shown == "completed"
        node.status = "running"
        node.realtime.due = time.monotonic() - 0.6 - period  # this step is 0.6 s late: beyond stall_limit_s
        node._on_tick()
        assert node.finished and node.status == "stalled" and node.counts.stalls == 1
        assert "stall_limit_s = 0.5 s" in node.message
        assert node.run_status().level == m.ERROR
    finally:
        node.destroy_node()


def test_plant_command_limit_is_a_checked_parameter(ros_args):
    from heli_2dof.ros.nodes.plant_sim import PlantSim

    ros_args("plant_sim", {"autostart": False, "command_limit_v": 24.0})
    node = PlantSim()
    try:
        node.start()
        node._on_command(_command(0, [24.5, 0.0]))
        assert node.counts.steps == 0 and node.counts.commands_over_limit == 1
    finally:
        node.destroy_node()


@pytest.mark.parametrize("bad", [0.0, -1.0, ".nan", "'big'"])
def test_plant_refuses_a_bad_command_limit(ros_args, bad):
    from heli_2dof.ros.nodes.plant_sim import PlantSim

    ros_args("plant_sim", {"autostart": False, "command_limit_v": yaml.safe_load(str(bad))})
    with pytest.raises(ConfigError, match=r"plant_sim.command_limit_v: expected"):
        PlantSim()


def _recording(sent: list):
    """A stand-in for a voltage publisher's ``publish``: appends ``(stamp ns, efforts)`` of
    each message to ``sent`` (the nodes publish CDR bytes, heli_2dof.contract.messages.RawSample)."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    def publish(data: bytes) -> None:
        msg = deserialize_message(data, JointState)
        sent.append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, list(msg.effort)))

    return publish


def test_fault_injector_keeps_a_stuck_actuator_stuck_under_an_old_stamp(ros_args):
    """Attack: a command stamped earlier than the last one reset the latched faults, so any
    peer could free a stuck actuator."""
    from heli_2dof.ros.nodes.fault_injector import FaultInjectorNode

    ros_args("fault_injector", {"faults": {"jam": {"type": "stuck", "start_s": 1.0, "actuators": ["pitch"]}}})
    node = FaultInjectorNode()
    sent: list[tuple[int, list[float]]] = []
    node.pub.publish = _recording(sent)
    try:
        s = 10**9
        node._on_command((0, np.array([1.0, 1.0])))
        node._on_command((s, np.array([2.0, 2.0])))  # onset: pitch latches 2 V
        node._on_command((2 * s, np.array([3.0, 3.0])))
        node._on_command((0, np.array([9.0, 9.0])))  # the attack: an old stamp
        node._on_command((3 * s, np.array([4.0, 4.0])))
        assert sent == [(0, [1.0, 1.0]), (s, [2.0, 2.0]), (2 * s, [2.0, 3.0]), (0, [9.0, 9.0]), (3 * s, [2.0, 4.0])]
        assert node._counters()["out_of_order"] == 1
    finally:
        node.destroy_node()


def test_a_resent_state_gets_the_same_command_again_without_a_control_step(ros_args):
    """Loss: lockstep re-sends an unanswered sample after 1 s, but the controller dropped the
    re-sent state as already answered, so a command lost after the controller was never
    recovered (the plant stepped with 0 V after 30 s).  Now the newest answered state gets
    the same command again, with no new control step: the adaptive states do not move, so
    the recovered run equals an undisturbed one."""
    from heli_2dof.ros.nodes.controllers import ADAPTIVE, ControllerNode

    ros_args("adaptive_controller", {"control_rate_hz": 1000.0})
    node = ControllerNode(ADAPTIVE)
    sent: list[tuple[int, list[float]]] = []
    node.cmd_pub.publish = _recording(sent)
    try:
        ref = (np.array([0.1, 0.2]), np.zeros(2), np.zeros(2))
        y = np.array([0.0, 0.0, 0.0, 0.0])
        node._on_reference((0, ref))
        node._on_state((0, y))
        c_after_step = node.c.copy()
        node._on_state((0, y))  # the plant's re-send of sample 0
        assert [ns for ns, _ in sent] == [0, 0] and sent[0][1] == sent[1][1]
        assert node.counts["steps"] == 1 and node.counts["repeated_answers"] == 1
        assert np.array_equal(node.c, c_after_step)
        period = node.period_ns
        node._on_reference((period, ref))
        node._on_state((period, y))  # the loop goes on
        assert node.counts["steps"] == 2 and [ns for ns, _ in sent] == [0, 0, period]
    finally:
        node.destroy_node()


def test_recorder_refuses_a_backward_clock_and_stamps_far_ahead_of_it(ros_args, tmp_path):
    """Attack: the recorder stored foreign messages at whatever stamp they carried (a bag's
    duration read 68 years, 2147483647.999999999 s), and a /clock going backwards was neither
    rejected nor counted."""
    from rclpy.serialization import serialize_message

    from heli_2dof.contract import messages as m
    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.nodes.recorder import Recorder
    from heli_bag.info import bag_info

    bag = tmp_path / "bag"
    ros_args("recorder", {"bag": str(bag), "control_rate_hz": 1000.0})
    node = Recorder()
    s = 10**9
    try:
        for topic, msg in ((tp.CLOCK, m.clock(s)), (tp.JOINT_STATES, m.joint_state(s, (0.0, 0.0), (0.0, 0.0))),
                           (tp.CLOCK, m.clock(2 * s)),
                           (tp.CLOCK, m.clock(s + s // 2)),  # backwards
                           (tp.JOINT_STATES, m.joint_state(2147483647 * s + 999999999, (0.0, 0.0), (0.0, 0.0))),
                           (tp.JOINT_STATES, m.joint_state(2 * s, (0.0, 0.0), (0.0, 0.0)))):
            node._record(topic, serialize_message(msg))
        rejected = node.guard.rejected
        assert rejected[tp.CLOCK] == 1 and rejected[tp.JOINT_STATES] == 1, dict(rejected)
        assert node.counts[tp.CLOCK] == 2 and node.counts[tp.JOINT_STATES] == 2
    finally:
        node.close()
        node.destroy_node()
    info = bag_info(bag)
    assert info["duration_ns"] == s, info["duration_ns"]  # 1 s to 2 s: nothing beyond the run's time


def test_recorder_is_ready_only_when_matched_on_every_recorded_loop_topic(ros_args, tmp_path):
    """Loss: one bag lacked the first 69 /heli/voltage_applied, because readiness checked
    discovery, not that the recorder was matched to every publisher.  heli run now waits for
    the recorder's ``~/ready`` before it starts the plant."""
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.nodes.qos import QOS_OUT
    from heli_2dof.ros.nodes.recorder import Recorder
    from test.helpers import poll

    ros_args("recorder", {"bag": str(tmp_path / "bag"), "topics": [tp.JOINT_STATES, tp.DIAGNOSTICS]})
    node = Recorder()
    try:
        answer = node._on_ready(Trigger.Request(), Trigger.Response())
        assert not answer.success and answer.message == f"no matched publisher yet on {tp.JOINT_STATES}"
        pub = node.create_publisher(JointState, tp.JOINT_STATES, QOS_OUT)
        poll(lambda: not node.unmatched(), 30, "the recorder to match the publisher")
        answer = node._on_ready(Trigger.Request(), Trigger.Response())
        assert answer.success, answer.message
        node.destroy_publisher(pub)
    finally:
        node.close()
        node.destroy_node()


def test_the_start_waits_until_every_writer_has_matched_the_graphs_subscribers(ros_args):
    """Loss: a lockstep bag lacked /heli/controller_state at t = 0 (1999 of 2000) on a loaded
    machine.  The recorder's reader had matched the controller's writer, but matching is not
    symmetric and the writer had not matched the reader yet.  Each writer of the loop now
    answers ``~/matched`` and heli run's start-up waits until it covers every subscription
    of the graph's nodes on its topic."""
    import json

    import rclpy
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.launcher import Supervisor
    from heli_2dof.ros.nodes.qos import QOS_OUT, QOS_RECORD
    from heli_2dof.ros.nodes.status import serve_matched
    from test.helpers import poll

    ros_args("lqr_controller", {})
    writer = rclpy.create_node("lqr_controller")
    recorder = rclpy.create_node("recorder")
    sup = Supervisor.__new__(Supervisor)  # its checks, on this process's context
    sup.node, sup.ctrl_node = rclpy.create_node("heli_run_supervisor"), "lqr_controller"
    try:
        assert set(sup.writers()["lqr_controller"]) == {tp.VOLTAGE_CMD, tp.CONTROLLER_STATE}
        pub = writer.create_publisher(JointState, tp.CONTROLLER_STATE, QOS_OUT)
        serve_matched(writer, pub, None)

        def answer() -> str:
            reply = writer._matched_srv.callback(Trigger.Request(), Trigger.Response())
            assert reply.success
            return reply.message

        assert json.loads(answer()) == {tp.CONTROLLER_STATE: 0}
        assert sup._unmatched("lqr_controller", answer()) == ""  # no subscriber in the graph yet
        recorder.create_subscription(JointState, tp.CONTROLLER_STATE, lambda _msg: None, QOS_RECORD)
        poll(lambda: sup.node.get_subscriptions_info_by_topic(tp.CONTROLLER_STATE), 30,
             "the recorder's subscription to be discovered")
        # the writer's side not matched yet: what the start waits for, named
        assert sup._unmatched("lqr_controller", json.dumps({tp.CONTROLLER_STATE: 0})) == \
            f"{tp.CONTROLLER_STATE}: 0 of 1 subscriptions matched"
        poll(lambda: sup._unmatched("lqr_controller", answer()) == "", 30, "the writer to match the recorder")
        assert json.loads(answer()) == {tp.CONTROLLER_STATE: 1}
    finally:
        for n in (sup.node, recorder, writer):
            n.destroy_node()


def test_rejections_are_counted_each_and_logged_once_per_throttle_period(ros_args):
    """Flood: every rejected message called rclpy's throttled logger, which costs about
    230 us even when it prints nothing; the guard now throttles before calling it."""
    import rclpy

    from heli_2dof.ros.nodes.inputs import InputGuard

    ros_args("guard_test", {})
    node = rclpy.create_node("guard_test")
    try:
        logged: list[str] = []
        node.get_logger = lambda: type("L", (), {"warning": staticmethod(logged.append)})()
        guard = InputGuard(node, throttle_s=60.0)
        for _ in range(1000):
            guard.reject("/heli/joint_states", "off the grid")
        guard.reject("/heli/reference", "off the grid")
        assert guard.rejected == {"/heli/joint_states": 1000, "/heli/reference": 1}
        assert logged == ["rejected a message on /heli/joint_states: off the grid (1 rejected so far)",
                          "rejected a message on /heli/reference: off the grid (1 rejected so far)"]
    finally:
        node.destroy_node()


# ----------------------------------------------------------------------------- smaller defects
def _fsize_limit(nbytes: int):
    def limit() -> None:
        _limit_memory()
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return limit


def test_disk_full_while_writing_a_bag_is_one_line_and_exit_1(tmp_path):
    """Attack: the disk fills while the bag is written (RLIMIT_FSIZE: writes fail with EFBIG,
    as with ENOSPC); it ended in an OSError traceback."""
    bag = tmp_path / "full"
    r = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "sim", "--config", PAPER, "--mode", "sampled",
                        "--controller", "lqr", "--rate", "500", "--duration", "6", "--bag", str(bag)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT, preexec_fn=_fsize_limit(64 * 1024))
    assert r.returncode == 1, r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln.lower() or "failed" in ln]
    assert errors == [f"heli sim: run failed: cannot write the bag {str(bag)!r}: File too large; what was written "
                      "is incomplete (heli bag recover can rebuild its complete chunks)"], r.stderr[-2000:]


_RECORDER_FULL = """
import sys, rclpy
from rclpy.serialization import serialize_message
from heli_2dof.contract import messages as m
from heli_2dof.ros.nodes.spin import run_node
from heli_2dof.ros.nodes.recorder import Recorder

holder = {}
def factory():
    node = holder['node'] = Recorder()
    # fill the bag from a timer: the executor of run_node calls it, as it calls subscriptions
    def fill():
        for k in range(200):
            holder['k'] = holder.get('k', 0) + 1
            node._record('/heli/joint_states', serialize_message(m.joint_state(holder['k'] * 1000000, [0.1, 0.2], [0.3, 0.4])))
    node.create_timer(0.001, fill)
    return node
rc = run_node(factory, ["recorder", "--ros-args", "--params-file", sys.argv[1]])
print("EXIT", rc, "WRITTEN", holder['node'].counts['/heli/joint_states'])
sys.exit(rc)
"""


def test_recorder_stops_cleanly_when_the_disk_is_full(tmp_path):
    """The recorder node under the same attack: one error line, exit status 1, no traceback."""
    params = tmp_path / "rec.yaml"
    params.write_text(yaml.safe_dump({"recorder": {"ros__parameters": {
        "bag": str(tmp_path / "bag"), "topics": ["/heli/joint_states"], "compression": "none",
        "flush_period_s": 0.01}}}))
    r = subprocess.run([sys.executable, "-c", _RECORDER_FULL, str(params)], capture_output=True, text=True,
                       timeout=120, cwd=ROOT, preexec_fn=_fsize_limit(256 * 1024))
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert r.returncode == 1, r.stdout + r.stderr[-2000:]
    assert "EXIT 1" in r.stdout and int(r.stdout.split("WRITTEN")[1]) > 0
    errors = [ln for ln in r.stderr.splitlines() if "[ERROR]" in ln]
    assert len(errors) == 1 and "cannot write the bag" in errors[0] and "File too large" in errors[0], r.stderr


def test_a_status_due_after_the_context_is_shut_down_publishes_nothing():
    """The recorder shuts its context down from a callback when the bag cannot be written; a
    status timer due in the same spin must not raise (it once did, under CI load, in the test
    above: "publisher's context is invalid" and a traceback instead of the one error line)."""
    import rclpy
    from rclpy.context import Context

    from heli_2dof.ros.nodes.inputs import GuardedInputs
    from heli_2dof.ros.nodes.status import StatusReporter

    ctx = Context()
    rclpy.init(args=[], context=ctx)
    node = rclpy.create_node("status_after_shutdown", context=ctx)
    try:
        reporter = StatusReporter(node, GuardedInputs(node), lambda: {"written": 1})
        published = []

        class Counting:  # the reporter's publisher, counting what reaches it
            def __init__(self, pub):
                self.pub = pub

            def publish(self, msg):
                published.append(msg)
                self.pub.publish(msg)

        reporter.pub = Counting(reporter.pub)
        reporter.publish()  # while the context is valid: published
        assert len(published) == 1 and published[0].status[0].values
        ctx.try_shutdown()
        reporter.publish()  # after: nothing, and no RCLError
        reporter.close()
        assert len(published) == 1
    finally:
        node.destroy_node()
        ctx.try_shutdown()


def _unwritable_dir(tmp_path: Path) -> Path:
    """A folder nobody may create entries in: a 0555 folder, or for root (who ignores the mode
    bits) sysfs, which refuses new entries to everyone."""
    if os.geteuid() == 0:
        return Path("/sys")
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    return d


@pytest.mark.parametrize("command", ["sim", "run"])
def test_a_read_only_bag_target_exits_2_before_anything_runs(tmp_path, command):
    """Attack: `--bag` in a read-only place; `heli run` exited 1 (the recorder failed) where
    the docs promise 2 for bad input."""
    target = _unwritable_dir(tmp_path) / "heli_bag_test"
    args = ["--mode", "sampled", "--config", PAPER] if command == "sim" else ["--lockstep"]
    r = heli(command, *args, "--duration", "0.1", "--bag", str(target))
    _one_line_error(r, f"--bag {str(target)!r}: cannot write there")
    assert not target.exists()


@pytest.mark.parametrize("frozen", [False, True])
def test_a_nodes_runtime_changes_are_recorded_and_refused_when_frozen(ros_args, frozen):
    """In process: an accepted change is counted and published as a heli/parameter_change
    status with the old and new value; with frozen_params every set is refused with the
    reason, the value stays, and the refusal is counted and published as well."""
    from rclpy.parameter import Parameter

    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.nodes.controllers import ADAPTIVE, ControllerNode

    ros_args("adaptive_controller", {"frozen_params": frozen})
    node = ControllerNode(ADAPTIVE)
    sent = []
    node.diagnostics_publisher().publish = sent.append  # what the node publishes, kept here
    try:
        result = node.set_parameters([Parameter("k1", value=[5.0, 5.0])])[0]
        assert result.successful != frozen, result.reason
        assert list(node.get_parameter("k1").value) == ([25.0, 25.0] if frozen else [5.0, 5.0])
        counters = node.parameter_counters()
        assert counters == {"parameter_changes": str(int(not frozen)), "parameter_changes_frozen": str(int(frozen))}
        assert node.status.message().status[0].values  # the periodic status carries them
        keys = {kv.key: kv.value for kv in node.status.message().status[0].values}
        assert keys["parameter_changes"] == counters["parameter_changes"], keys
        changes = [st for msg in sent for st in msg.status if st.name == tp.PARAMETER_CHANGE]
        assert len(changes) == 1, sent
        values = {kv.key: kv.value for kv in changes[0].values}
        assert (values["node"], values["parameter"], values["old"], values["new"]) == (
            "adaptive_controller", "k1", "[25.0, 25.0]", "[5.0, 5.0]"), values
        assert values["accepted"] == ("false" if frozen else "true"), values
        if frozen:
            assert "parameters are frozen for this run" in result.reason, result.reason
            assert node.set_parameters([Parameter("use_sim_time", value=False)])[0].successful is False
    finally:
        node.destroy_node()


_PARAM_STORM = """
import sys, time, rclpy
from rclpy.parameter import Parameter
from heli_2dof.ros.nodes.controllers import ADAPTIVE, ControllerNode

rclpy.init(args=["adaptive_controller"])
node = ControllerNode(ADAPTIVE)
refused = 0
t0 = time.monotonic()
for k in range(int(sys.argv[1])):
    result = node._on_set_parameters([Parameter("k1", value=[-1.0 - k, 1.0])])
    refused += (not result.successful) and "adaptive_controller.k1" in result.reason
print("REFUSED", refused, "COUNTED", node._counters()["parameter_changes_refused"], flush=True)
print("ELAPSED", time.monotonic() - t0, flush=True)
node.destroy_node()
rclpy.try_shutdown()
"""


def test_a_parameter_storm_does_not_flood_the_log(tmp_path):
    """Attack: a storm of refused parameter changes (1385 requests/s); each was logged, 5.7 MB
    in 40 s.  Every refusal is still answered with its reason and counted."""
    n = 3000
    logs = tmp_path / "ros_log"
    r = subprocess.run([sys.executable, "-c", _PARAM_STORM, str(n)], capture_output=True, text=True, timeout=300,
                       cwd=ROOT, env={**os.environ, "ROS_LOG_DIR": str(logs)})
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"REFUSED {n} COUNTED {n}" in r.stdout
    lines = [ln for ln in r.stderr.splitlines() if "refused parameter change" in ln]
    elapsed = float(r.stdout.split("ELAPSED")[1])
    assert 1 <= len(lines) <= 2 + elapsed / 2.0, (len(lines), elapsed)  # throttled: one per 2 s of wall time
    log_bytes = sum(f.stat().st_size for f in logs.rglob("*") if f.is_file())
    assert log_bytes < 50_000, log_bytes


def _heli_run_env(tmp: Path) -> dict:
    tmp.mkdir(parents=True, exist_ok=True)
    return {**os.environ, "TMPDIR": str(tmp), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}


#: With TMPDIR moved, heli run would reserve its domain among lock files of its own (they live
#: in the temporary folder), and could pick another test worker's domain: these runs take this
#: worker's own, reserved by conftest.
DOMAIN = ["--domain-id", os.environ.get("ROS_DOMAIN_ID", "0")]


@pytest.mark.parametrize("ending", ["completed", "failed"])
def test_heli_run_removes_its_work_folder(tmp_path, ending):
    """Attack: repeated runs; every `heli run` left a /tmp/heli_run_* folder behind."""
    tmp = tmp_path / "tmp"
    extra = [] if ending == "completed" else ["--set", "recorder.compression=bogus"]  # the recorder exits 2
    r = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "run", "--lockstep", "--controller", "lqr",
                        "--duration", "0.05", "--bag", str(tmp_path / "bag"), *DOMAIN, *extra], capture_output=True, text=True,
                       timeout=600, cwd=ROOT, env=_heli_run_env(tmp))
    assert r.returncode == (0 if ending == "completed" else 1), r.stderr[-2000:]
    if ending == "failed":
        assert "recorder" in r.stderr and "compression" in r.stderr
    assert list(tmp.glob("heli_run_*")) == []


def test_heli_run_removes_its_work_folder_after_ctrl_c(tmp_path):
    import signal

    tmp = tmp_path / "tmp"
    proc = subprocess.Popen([sys.executable, "-m", "heli_2dof.cli.main", "run", "--lockstep", "--controller", "lqr",
                             "--duration", "600", "--bag", str(tmp_path / "bag"), *DOMAIN], cwd=ROOT, env=_heli_run_env(tmp),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while len(list(tmp.glob("heli_run_*/*.log"))) < 2 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read()[-2000:]
        time.sleep(1.0)  # the nodes are up
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err[-2000:]
    assert list(tmp.glob("heli_run_*")) == []


# ----------------------------------------------------------------------------- heli sweep
#: Peak RSS of the `heli sweep` process (not its workers) for 10^7 scenarios, stopped early:
#: the interpreter, numpy and the campaign are about 95 MB; every scenario drawn up front
#: (1230 bytes each) would be 12 GB.
SWEEP_RSS_MB = 400


def _vm_hwm_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


def test_a_sweep_of_ten_million_scenarios_starts_at_once_and_stops_on_ctrl_c(tmp_path):
    """Attack: `heli sweep --scenarios 10000000` drew every scenario before running any
    (1230 bytes each), and a SIGINT in that phase wrote nothing.  Now the chunks are drawn as
    they are submitted: the campaign runs at once, in bounded memory, and Ctrl-C writes a
    partial summary marked INTERRUPTED."""
    import signal
    import threading

    import psutil

    out = tmp_path / "camp"
    p = subprocess.Popen(
        [sys.executable, "-m", "heli_2dof.cli.main", "sweep", "--config", REALTIME, "--scenarios", "10000000",
         "--seed", "0", "--duration", "1", "--onset", "0.2,0.5", "--chunk", "4", "--workers", "2", "--no-bags",
         "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=_limit_memory)
    err_lines: list[str] = []
    reader = threading.Thread(target=lambda: err_lines.extend(p.stderr), daemon=True)
    reader.start()
    label = "heli sweep (scenario-seconds):"
    children: list = []
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and p.poll() is None and not any(ln.startswith(label) for ln in err_lines):
            time.sleep(0.2)  # chunks finish and the progress line is shown
        assert p.poll() is None, "".join(err_lines)[-2000:]
        assert any(ln.startswith(label) for ln in err_lines), "no chunk finished"
        children = [c for c in psutil.Process(p.pid).children() if "python" in c.name()]
        peak_mb = _vm_hwm_mb(p.pid)
        p.send_signal(signal.SIGINT)
        p.wait(timeout=120)
        reader.join(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    stderr = "".join(err_lines)
    assert p.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr and "the summary is partial and marked INTERRUPTED" in stderr
    assert peak_mb < SWEEP_RSS_MB, peak_mb
    campaign = json.loads((out / "summary.json").read_text())["campaign"]
    assert campaign["interrupted"] is True and campaign["scenarios"] == 10_000_000
    finished = campaign["runs_finished"]
    assert finished > 0
    assert (out / "summary.csv").read_text().count("\n") == finished + 1  # a row per finished run only
    assert "INTERRUPTED: partial campaign" in (out / "summary.md").read_text()
    assert not psutil.wait_procs(children, timeout=10)[1], "orphaned workers"


# A Ctrl-C about 0.5 s after start arrives while the command imports and spawns its pool.
# It used to be lost now and then (the parent ignored SIGINT while it spawned the workers, and
# a BLAS thread could take the signal), or to end the process with status -2 after a clean
# 130 (CPython 3.11's exit path); both are fixed (heli_2dof.campaign.engine, cli.main).
@pytest.mark.parametrize("delay_s", [0.5, 2.0])
def test_ctrl_c_early_in_a_sweep_is_a_clean_message(tmp_path, delay_s):
    """Ctrl-C while the command starts (imports, config, checks, spawning workers): exit
    status 130 and one line, never a traceback."""
    import signal

    p = subprocess.Popen(
        [sys.executable, "-m", "heli_2dof.cli.main", "sweep", "--config", REALTIME, "--scenarios", "10000000",
         "--seed", "0", "--duration", "1", "--onset", "0.2,0.5", "--chunk", "4", "--workers", "2", "--no-bags",
         "--out", str(tmp_path / "camp")], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=_limit_memory)
    try:
        time.sleep(delay_s)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "interrupted" in err, err[-2000:]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the ignored interrupt
def test_a_ctrl_c_lost_in_a_c_callback_is_raised_again_and_stops_the_campaign():
    """Loss: a Ctrl-C 0.7 s into a loaded ``heli sweep`` was raised inside llvmlite's ctypes
    callback while numba loaded its cached kernels; Python printed "Exception ignored on
    calling ctypes callback function" and the sweep ran on for good.  heli_common.interrupts
    remembers it, and the campaign raises it again at its next finished chunk."""
    import ctypes
    import signal

    from heli_2dof.campaign.engine import CampaignSpec, run_campaign
    from heli_2dof.sim.config import load_config
    from heli_common import interrupts

    previous = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        interrupts.install()

        @ctypes.CFUNCTYPE(None)
        def callback():
            signal.raise_signal(signal.SIGINT)  # raised in here, then ignored by ctypes

        callback()  # nothing propagates: the interrupt would be lost
        assert interrupts.pending()
        with pytest.raises(KeyboardInterrupt):
            interrupts.check()
        spec = CampaignSpec(4, 0, 1000.0, 0.2, faults=("paper_bias",), onset_s=(0.1, 0.15))
        result = run_campaign(load_config(REALTIME), spec, ("lqr_i",), workers=1, chunk=1)
        assert result.interrupted and not result.done["lqr_i"].any()  # stopped before its first chunk
        assert not interrupts.pending()  # taken by the campaign
        interrupts.check()
    finally:
        interrupts.taken()
        signal.signal(signal.SIGINT, previous)


# ----------------------------------------------------------------------------- trusted sources
def _run_until_under_way(heli_run, probe, tmp_path, duration: str = "600", samples: int = 100, extra=()):
    """A lockstep `heli run` on this worker's domain, once the plant has stepped ``samples``."""
    from sensor_msgs.msg import JointState

    from heli_2dof.contract import topics as tp
    from test.graphs import UP_TIMEOUT_S
    from test.helpers import poll

    states = probe.watch(tp.JOINT_STATES, JointState) and probe.messages[tp.JOINT_STATES]
    proc, log = heli_run("--lockstep", "--controller", "lqr", "--duration", duration, "--bag", str(tmp_path / "bag"),
                         "--domain-id", os.environ["ROS_DOMAIN_ID"], *extra)

    def up() -> bool:
        assert proc.poll() is None, f"heli run exited early ({proc.returncode}):\n{log.read_text(errors='replace')}"
        return len(states) >= samples

    poll(up, UP_TIMEOUT_S + 30, "the run to be under way")
    return proc, log, states


def _publish_until_it_exits(proc, log, publish, period_s: float, timeout_s: float = 60) -> tuple[int, str]:
    """Call ``publish()`` every ``period_s`` while `heli run` ``proc`` runs (at most
    ``timeout_s``); its exit status and output."""
    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        publish()
        time.sleep(period_s)
    rc = proc.wait(timeout=120)
    return rc, log.read_text(errors="replace")


def test_a_forged_run_status_neither_ends_the_run_as_completed_nor_goes_unnoticed(heli_run, probe, tmp_path):
    """Attack: one DiagnosticArray 'heli/run completed' from another participant stopped the
    graph at t = 4 s and heli run exited 0.  Now the status lacks this run's id, and it comes
    while a /diagnostics writer outside the graph is matched: it is not believed, and the run
    ends as untrusted (exit 1), naming the participant."""
    from diagnostic_msgs.msg import DiagnosticArray

    from heli_2dof.contract import messages as m
    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.nodes.qos import QOS_STATUS

    proc, log, _ = _run_until_under_way(heli_run, probe, tmp_path)
    pub = probe.node.create_publisher(DiagnosticArray, tp.DIAGNOSTICS, QOS_STATUS)
    forged = m.diagnostic_array(0, [m.diagnostic_status(tp.RUN_STATUS, m.OK, "completed",
                                                        {"status": "completed", "controller": "lqr"})])
    rc, out = _publish_until_it_exits(proc, log, lambda: pub.publish(forged), 0.2)
    assert rc == 1, out
    assert "untrusted run" in out and f"/{probe.node.get_name()} on {tp.DIAGNOSTICS}" in out, out


def test_a_second_joint_state_stream_makes_the_run_untrusted(heli_run, probe, tmp_path):
    """Attack: a second /heli/joint_states publisher gave a 'completed' run, exit 0, with a
    pitch RMSE of 33 deg instead of 3.  Now a publisher outside the graph on a loop topic
    ends the run with exit 1, naming it."""
    from sensor_msgs.msg import JointState

    from heli_2dof.contract import messages as m
    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.nodes.qos import QOS_LOOP

    proc, log, _ = _run_until_under_way(heli_run, probe, tmp_path)
    pub = probe.node.create_publisher(JointState, tp.JOINT_STATES, QOS_LOOP)
    rc, out = _publish_until_it_exits(proc, log, lambda: pub.publish(m.joint_state(0, (0.5, 0.5), (0.0, 0.0))), 0.2)
    assert rc == 1, out
    assert "untrusted run" in out and f"/{probe.node.get_name()} on {tp.JOINT_STATES}" in out, out


def _lockstep_run(heli_run, tmp_path, duration: str, name: str = "bag", *extra: str):
    """`heli run --lockstep` of config/paper.yaml with the LQR at 500 Hz on this worker's domain."""
    bag = tmp_path / name
    proc, log = heli_run("--lockstep", "--config", PAPER, "--controller", "lqr", "--rate", "500",
                         "--duration", duration, "--bag", str(bag), "--domain-id", os.environ["ROS_DOMAIN_ID"], *extra)
    return proc, log, bag


def _trust_of(bag: Path) -> dict:
    from heli_bag.info import bag_info

    return bag_info(bag, verify=True)["custom_data"]


def test_an_intruders_loop_messages_never_reach_the_bag(heli_run, probe, tmp_path):
    """Attack: a peer published /heli/joint_states at (0.7, -2.0) rad and /heli/voltage_applied
    at 1e300 V, stamped with the current sample, during a lockstep run: the run failed as
    untrusted, but its bag held 193 foreign states and 192 foreign commands beside the graph's
    own, under the same stamps.  Now the recorder stops recording at the first message taken
    while a writer outside the graph is matched: every message of the bag is the graph's own
    (its trajectory equals `heli sim`'s to the last bit), the bag says it is untrusted, and
    the run still fails naming the peer."""
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from heli_2dof.analysis.metrics import load_run
    from heli_2dof.contract import messages as m
    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.nodes.qos import QOS_LOOP
    from test.graphs import UP_TIMEOUT_S
    from test.helpers import poll

    clocks = probe.watch(tp.CLOCK, Clock) and probe.messages[tp.CLOCK]
    proc, log, bag = _lockstep_run(heli_run, tmp_path, "600")
    poll(lambda: len(clocks) >= 100 or proc.poll() is not None, UP_TIMEOUT_S + 30, "the run to be under way")
    assert proc.poll() is None, log.read_text(errors="replace")
    states = probe.node.create_publisher(JointState, tp.JOINT_STATES, QOS_LOOP)
    applied = probe.node.create_publisher(JointState, tp.VOLTAGE_APPLIED, QOS_LOOP)
    sent, deadline = 0, time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        ns = m.stamp_ns(clocks[-1][1].clock)  # the current sample
        states.publish(m.joint_state(ns, (0.7, -2.0), (0.0, 0.0)))
        applied.publish(m.voltage(ns, (1e300, 1e300)))
        sent += 1
        time.sleep(0.002)
    rc = proc.wait(timeout=120)
    out = log.read_text(errors="replace")
    me = f"/{probe.node.get_name()}"
    assert rc == 1 and "untrusted run" in out and me in out, out
    assert sent > 0
    custom = _trust_of(bag)
    assert custom["trust"] == "untrusted" and me in custom["trust.reason"], custom
    g = load_run(bag)
    n = len(g.t)
    assert n > 0 and np.all(np.diff(g.stamp_ns) == 2_000_000), "one state per sample, no foreign one"
    sim = tmp_path / "sim"
    r = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "sim", "--config", PAPER, "--controller", "lqr",
                        "--mode", "sampled", "--rate", "500", "--duration", str(n // 500 + 1), "--bag", str(sim)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    s = load_run(sim)
    assert np.array_equal(g.stamp_ns, s.stamp_ns[:n])
    assert np.array_equal(np.column_stack([g.theta, g.psi]), np.column_stack([s.theta, s.psi])[:n])
    kept = ~np.isnan(g.u_f).any(axis=1)  # the last sample's applied command may be after the stop
    assert kept[:-1].all() and np.array_equal(g.u_f[kept], s.u_f[:n][kept])
    info = heli("bag", "info", str(bag))
    assert info.returncode == 0 and "UNTRUSTED" in info.stdout and me in info.stdout, info.stdout
    analyzed = heli("analyze", str(bag))
    assert "UNTRUSTED" in analyzed.stdout + analyzed.stderr, analyzed


def test_a_forged_fault_state_makes_the_run_untrusted(heli_run, probe, tmp_path):
    """Attack: a peer publishing only a forged "fault active at 0.5 s" on /heli/fault_state
    moved the metrics' fault onset from 5.0 s to 0.5 s, and `heli run --lockstep --duration 6`
    exited 0, "completed".  Now the fault state, the controller state and /diagnostics are
    checked as the loop topics are: the run fails as untrusted, naming the peer, and reports
    no metrics."""
    from diagnostic_msgs.msg import DiagnosticArray

    from heli_2dof.contract import messages as m
    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.nodes.qos import QOS_STATUS

    pub = probe.node.create_publisher(DiagnosticArray, tp.FAULT_STATE, QOS_STATUS)
    forged = m.fault_state(500_000_000, [{"name": "paper_bias", "type": "sinusoidal_bias", "active": True,
                                          "actuators": ["pitch", "yaw"], "values": {"start_s": 0.5}}])
    proc, log, bag = _lockstep_run(heli_run, tmp_path, "6")
    rc, out = _publish_until_it_exits(proc, log, lambda: pub.publish(forged), 0.05, timeout_s=300)
    assert rc == 1 and "untrusted run" in out and f"/{probe.node.get_name()} on {tp.FAULT_STATE}" in out, out
    assert "completed" not in out and "rmse" not in out.lower(), out


def _pending(pid: int, sig: int) -> bool:
    """True if ``sig`` is pending for process ``pid`` (sent to it and not yet delivered)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("ShdPnd:"):
            return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    return False


def test_forged_plant_statuses_do_not_hide_a_stopped_loop(heli_run, probe, tmp_path):
    """Attack: a peer publishing forged heli/plant_sim statuses (a fake progress) kept a run
    whose loop container was SIGSTOPped "alive" for 110 s.  Now a status on /diagnostics is
    believed only while every writer matched there is a graph node's: the run fails while
    the peer still publishes, naming the peer and the stall the graph's own statuses show."""
    import signal

    from diagnostic_msgs.msg import DiagnosticArray

    from heli_2dof.contract import messages as m
    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.launcher import STATUS_STALE_S
    from heli_2dof.ros.nodes.qos import QOS_STATUS
    from test.helpers import child_pids, proc_cmdline

    proc, log, _ = _run_until_under_way(heli_run, probe, tmp_path)
    loop = [pid for pid in child_pids(proc.pid) if "heli_container" in proc_cmdline(pid)]
    assert len(loop) == 1, {pid: proc_cmdline(pid) for pid in child_pids(proc.pid)}
    os.kill(loop[0], signal.SIGSTOP)
    stopping, forged = False, 0
    try:
        time.sleep(STATUS_STALE_S + 3)  # the plant's own status is stale by then, however loaded the machine
        pub = probe.node.create_publisher(DiagnosticArray, tp.DIAGNOSTICS, QOS_STATUS)
        deadline = time.monotonic() + 90
        while proc.poll() is None and time.monotonic() < deadline:
            if _pending(loop[0], signal.SIGINT):  # heli run is stopping its graph
                stopping = True
                break
            values = {"steps": str(1000 * (forged + 1)), "arm_pings": "0", "t": f"{forged + 1:.1f}"}
            pub.publish(m.diagnostic_array(0, [m.diagnostic_status("heli/plant_sim", m.OK, "ok", values)]))
            forged += 1
            time.sleep(0.2)
    finally:
        os.kill(loop[0], signal.SIGCONT)
    rc = proc.wait(timeout=120)
    out = log.read_text(errors="replace")
    assert stopping and forged > 0, f"the run was not stopped while forged statuses came ({forged}):\n{out}"
    assert rc == 1 and "untrusted run" in out and f"/{probe.node.get_name()} on {tp.DIAGNOSTICS}" in out, out
    # "... no status for N s" once its first status had come in before the stop, else "... no status"
    assert "no progress" in out and "plant_sim has published no status" in out, out


def test_a_hostile_matched_service_is_named_in_one_line(heli_run, probe, tmp_path):
    """Attack: a service on /plant_sim/matched answering every start-up handshake crashed
    `heli run` with a json.decoder.JSONDecodeError traceback.  Now the handshake takes
    answers only from the graph's own servers: the run fails before it starts, naming the
    server outside the graph."""
    from std_srvs.srv import Trigger

    def answer(_request, response):
        response.success, response.message = True, "{not json"
        return response

    probe.node.create_service(Trigger, "/plant_sim/matched", answer)
    proc, log, _ = _lockstep_run(heli_run, tmp_path, "1")
    rc = proc.wait(timeout=300)
    out = log.read_text(errors="replace")
    assert rc == 1 and "Traceback" not in out, out
    assert f"a server outside the graph answers /plant_sim/matched (/{probe.node.get_name()})" in out, out


def test_the_graphs_own_endpoints_are_told_from_the_others():
    """heli_2dof.ros.trust on endpoint lists as the graph API gives them: a writer of another
    node, or of a graph node's name in another namespace, is foreign; one whose node is not
    known yet leaves the verdict open; a name held twice is named."""
    from types import SimpleNamespace as Endpoint

    from heli_2dof.ros.trust import UNKNOWN_NAME, attribution, foreign, taken_names

    names = {"plant_sim", "recorder"}
    ours = [Endpoint(node_name="plant_sim", node_namespace="/"), Endpoint(node_name="recorder", node_namespace="/")]
    peer = Endpoint(node_name="peer", node_namespace="/")
    moved = Endpoint(node_name="plant_sim", node_namespace="/rig1")
    unknown = Endpoint(node_name=UNKNOWN_NAME, node_namespace="_NODE_NAMESPACE_UNKNOWN_")
    assert attribution(2, ours, names) is True and attribution(1, ours, names) is True
    assert attribution(3, [*ours, unknown], names) is None and attribution(3, ours, names) is None
    assert attribution(3, [*ours, peer], names) is False and attribution(3, [*ours, unknown, moved], names) is False
    assert foreign([*ours, peer, moved], names) == ["/peer", "/rig1/plant_sim"] and foreign(ours, names) == []
    assert taken_names([("recorder", "/"), ("recorder", "/"), ("plant_sim", "/"), ("peer", "/"), ("peer", "/"),
                        ("plant_sim", "/rig1")], names) == ["2 nodes named /recorder"]


def test_a_graph_participant_rediscovered_endpoints_first_is_not_an_intruder():
    """A graph node's process stopped past its DDS lease (SIGSTOP, a starved machine) is
    rediscovered with its endpoints before its node names: while the names read
    _NODE_NAME_UNKNOWN_, its endpoints are told by their participant (the GID prefix that a
    clean check saw holding the graph's nodes), and an unnamed endpoint of any other
    participant stays an intruder.  The same holds for the /diagnostics statuses."""
    from types import SimpleNamespace as Endpoint

    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.launcher import Supervisor
    from heli_2dof.ros.trust import UNKNOWN_NAME, attribution, single_writers

    def gid(participant: int, entity: int) -> list[int]:
        return [participant] * 12 + [0, 0, 0, entity]

    nodes = {"plant_sim": 1, "reference": 2, "lqr_controller": 3, "fault_injector": 4, "recorder": 5}
    writers = single_writers("lqr_controller")

    class Graph:
        unnamed: set[int] = set()  # participants whose node names the graph has forgotten
        extra: list = []

        def get_node_names_and_namespaces(self):
            return [(n, "/") for n in nodes]

        def get_publishers_info_by_topic(self, topic):
            owners = [writers[topic]] if topic in writers else list(nodes)
            out = [Endpoint(node_name=UNKNOWN_NAME if nodes[n] in self.unnamed else n,
                            node_namespace="_NODE_NAMESPACE_UNKNOWN_" if nodes[n] in self.unnamed else "/",
                            endpoint_gid=gid(nodes[n], k)) for k, n in enumerate(owners)]
            return out + (self.extra if topic == tp.DIAGNOSTICS else [])

    sup = object.__new__(Supervisor)
    sup.ctrl_node, sup.node, sup.namespace, sup.graph_participants = "lqr_controller", Graph(), "/", set()
    assert sup.intruders() == ""
    Graph.unnamed = {nodes["recorder"], nodes["plant_sim"]}
    assert sup.intruders() == ""
    # /diagnostics statuses stay attributed (a status the supervisor cannot attribute is
    # not believed: it would see no progress while the loop runs on).
    infos = sup.node.get_publishers_info_by_topic(tp.DIAGNOSTICS)
    assert attribution(len(nodes), infos, nodes, "/", sup.graph_participants) is True
    assert attribution(len(nodes), infos, nodes, "/") is None
    Graph.extra = [Endpoint(node_name=UNKNOWN_NAME, node_namespace="_NODE_NAMESPACE_UNKNOWN_", endpoint_gid=gid(9, 1))]
    assert sup.intruders() == f"_NODE_NAMESPACE_UNKNOWN_/{UNKNOWN_NAME} on {tp.DIAGNOSTICS}"
    fresh = object.__new__(Supervisor)  # no clean check yet: nothing unnamed is trusted
    fresh.ctrl_node, fresh.node, fresh.namespace, fresh.graph_participants = "lqr_controller", Graph(), "/", set()
    Graph.extra = []
    assert UNKNOWN_NAME in fresh.intruders()


def test_a_bad_matched_answer_is_one_line_naming_the_node():
    """A graph node's ~/matched answer that is not a JSON map of counts is refused, naming it."""
    from heli_2dof.ros.launcher import Supervisor
    from heli_common.errors import HeliRunError

    class NoGraph:
        def get_subscriptions_info_by_topic(self, _topic):
            return []

    sup = object.__new__(Supervisor)
    sup.ctrl_node, sup.node = "lqr_controller", NoGraph()
    assert sup._unmatched("plant_sim", json.dumps({"/clock": 2})) == ""
    for bad in ("{not json", "[1, 2]", json.dumps({"/clock": "all"}), "null"):
        with pytest.raises(HeliRunError, match=r"/plant_sim/matched answered .*expected a JSON map"):
            sup._unmatched("plant_sim", bad)


def test_a_silent_peer_under_a_graph_nodes_name_is_named_and_other_readers_are_harmless(heli_run, probe, tmp_path):
    """Attack: a node named `recorder` with TRANSIENT_LOCAL subscriptions, publishing nothing,
    made every run fail with "plant_sim has not matched every subscriber: /clock: 2 of 3".
    Now a second node under a graph node's name is named, as untrusted (it could publish or
    answer as that node); a reader under another name changes nothing and is named too."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from heli_2dof.contract import topics as tp
    from test.graphs import Probe

    peer = Probe("recorder")
    try:
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        for topic, kind in ((tp.CLOCK, Clock), (tp.JOINT_STATES, JointState)):
            peer.watch(topic, kind, qos)
        # a run long enough to end only by the trust check, whenever the discovery of the
        # peer reaches heli run (on a loaded machine, after the graph has started)
        proc, log, bag = _lockstep_run(heli_run, tmp_path, "600", "bag1")
        rc = proc.wait(timeout=300)
        out = log.read_text(errors="replace")
        assert rc == 1 and "untrusted run" in out and "2 nodes named /recorder" in out, out
        # The peer wrote nothing to the recorder; heli run told it the run is untrusted.
        assert _trust_of(bag)["trust"] == "untrusted", _trust_of(bag)
    finally:
        peer.close()
    probe.watch(tp.CLOCK, Clock)
    proc, log, bag = _lockstep_run(heli_run, tmp_path, "1", "bag2")
    rc = proc.wait(timeout=300)
    out = log.read_text(errors="replace")
    assert rc == 0 and "subscriptions outside the graph (they receive the run's data): " in out, out
    assert f"/{probe.node.get_name()} on {tp.CLOCK}" in out, out
    assert _trust_of(bag)["trust"] == "graph"  # a reader is no writer: the bag is the graph's


@pytest.mark.bench
def test_a_stalled_recorder_fails_the_run_instead_of_leaving_a_bag_with_holes(heli_run, probe, tmp_path):
    """A recorder stopped (SIGSTOP) while the loop runs 2000 samples on, more than the 1000
    its publishers keep for it, leaves a bag with a hole: heli run exits 1, naming the topics
    and their counts, instead of reporting 'completed'.  In `make bench`: how the domain sees
    a stopped process depends on the wall clock (its DDS lease expires if the loop is slow to
    run 2000 samples), so the failure may also come as a stall; the accounting itself is
    checked on crafted bags (test_a_bag_short_of_the_runs_steps_fails_the_run_naming_the_topics).
    The plant is told not to wait for the recorder (``recorder_window`` 0; heli run's default
    window holds it, test_nodes.py): this is the accounting that catches what is lost anyway."""
    import signal

    from heli_2dof.contract import topics as tp
    from test.helpers import child_pids, poll, proc_cmdline

    proc, log, states = _run_until_under_way(heli_run, probe, tmp_path, duration="8", samples=200,
                                             extra=("--set", "plant_sim.recorder_window=0"))
    recorder = [pid for pid in child_pids(proc.pid) if "recorder" in proc_cmdline(pid)]
    assert len(recorder) == 1, {pid: proc_cmdline(pid) for pid in child_pids(proc.pid)}
    from heli_2dof.contract.messages import stamp_ns

    def sample() -> int:  # the newest state the probe has (it may skip some: read the stamp)
        return stamp_ns(states[-1][1].header.stamp) // 1_000_000  # 1 kHz

    os.kill(recorder[0], signal.SIGSTOP)
    try:
        k = sample()
        # 2000 samples of the plant pass while the recorder is stopped, or the run ends
        # first; then the recorder is resumed with its stop request pending.
        poll(lambda: sample() >= k + 2000 or probe.latest("heli/run") is not None or proc.poll() is not None,
             120, "2000 samples more")
    finally:
        os.kill(recorder[0], signal.SIGCONT)
    rc = proc.wait(timeout=120)
    out = log.read_text(errors="replace")
    assert rc == 1, out
    assert "the bag is incomplete, the recorder missed samples" in out and f"{tp.JOINT_STATES} " in out, out
    # The bag's metadata holds the recorder's own count of the hole (docs/bags.md, "Losses"):
    # the samples overwritten while it was stopped lie between ones it received after.  The
    # middleware's message_lost total is recorded beside it; whether the middleware reports a
    # given overwrite depends on how far its retransmission had got, so only its presence is
    # a contract here.
    custom = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"][
        "custom_data"]
    assert int(custom[f"loss.{tp.JOINT_STATES}.gaps"]) > 0, custom
    assert int(custom[f"loss.{tp.JOINT_STATES}.lost"]) >= 0, custom


def _per_step_bag(path: Path, counts: dict[str, int], custom: dict[str, str] | None = None) -> Path:
    """A bag of /clock and /heli/joint_states, one message per step, ``counts[topic]`` steps."""
    from heli_bag.writer import BagWriter
    from test.bags import CLOCK, JS, TYPES, clock, joint_state

    with BagWriter(path, custom_data=custom or {}) as bag:
        for topic, make in ((CLOCK, clock), (JS, joint_state)):
            bag.add_topic(topic, TYPES[topic])
            for i in range(counts[topic]):
                t, msg = make(i)
                bag.write(topic, msg, t)
    return path


def test_a_bag_short_of_the_runs_steps_fails_the_run_naming_the_topics(tmp_path):
    """heli run's recorder accountability (docs/bags.md, "Losses"): every per-step topic holds
    one message per step of the plant's final status; a shortfall names each short topic with
    its count and the recorder's loss counters, a surplus (a sample written twice) fails too,
    and a complete bag passes."""
    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.launcher import check_bag_complete
    from heli_common.errors import HeliRunError

    topics = [tp.CLOCK, tp.JOINT_STATES]
    done = {"steps": "10", "status": "completed"}
    check_bag_complete(_per_step_bag(tmp_path / "whole", {tp.CLOCK: 10, tp.JOINT_STATES: 10}), done, "realtime", topics)
    short = _per_step_bag(tmp_path / "short", {tp.CLOCK: 10, tp.JOINT_STATES: 7},
                          {"loss.period_ns": "1000000", f"loss.{tp.JOINT_STATES}.gaps": "3",
                           f"loss.{tp.JOINT_STATES}.lost": "0"})
    with pytest.raises(HeliRunError) as err:
        check_bag_complete(short, done, "realtime", topics)
    assert ("the bag is incomplete, the recorder missed samples: "
            f"{tp.JOINT_STATES} 7 of 10 (stamp gaps 3, lost 0)") in str(err.value), err.value
    assert f"{tp.CLOCK} " not in str(err.value)
    twice = _per_step_bag(tmp_path / "twice", {tp.CLOCK: 11, tp.JOINT_STATES: 10})
    with pytest.raises(HeliRunError, match=f"the bag holds samples more than once: {tp.CLOCK} 11 for 10 steps"):
        check_bag_complete(twice, done, "realtime", topics)


# ----------------------------------------------------------------------------- the run's verdict
def _graph_run(tmp_path, *sets: str, duration: str = "1") -> subprocess.CompletedProcess:
    """A lockstep `heli run` (realtime.yaml, adaptive) on this worker's domain, to its end."""
    args = [a for s in sets for a in ("--set", s)]
    return heli("run", "--lockstep", "--duration", duration, *args, "--bag", str(tmp_path / "bag"),
                "--domain-id", os.environ["ROS_DOMAIN_ID"], timeout=300)


#: The recorder's topics of the reproducer: every topic but /heli/controller_state and
#: /heli/fault_state, so that no check of the bag's completeness stands in for the verdict.
_NO_CONTROLLER_STATE = "recorder.topics=[/heli/joint_states,/heli/reference,/heli/voltage_cmd,/heli/voltage_applied," \
                       "/diagnostics,/clock]"


@pytest.mark.parametrize("topics", [(), (_NO_CONTROLLER_STATE,)], ids=["default_topics", "no_controller_state"])
def test_a_controller_without_a_finite_command_fails_the_run_naming_it(tmp_path, topics):
    """Attack: a lambda at which every command is non-finite (1e-300, now refused) gave
    'completed', exit 0, V rms 0, and with the default topics a false diagnosis (the recorder
    missed /heli/controller_state).  lambda = 1e-150 is valid, and its NN gain 5e299 makes the
    second command infinite: the run fails there, naming the controller and what is non-finite."""
    r = _graph_run(tmp_path, "adaptive_controller.lambda=1.0e-150", *topics)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out[-3000:]
    assert "the controller gave no finite command: adaptive_controller: non-finite output at t=0.001000 s (u_" in out, \
        out[-3000:]
    assert "completed" not in r.stdout and "recorder missed samples" not in out, out[-3000:]
    assert "Traceback" not in out


def test_a_command_beyond_the_plants_limit_is_named_at_once(tmp_path):
    """Attack: theta_hat0 = 1e300 made every command exceed command_limit_v; the plant
    refused each, sent the sample again for 20 s, and the run failed with 'plant_sim stopped
    stepping ... although every node answered it'.  Now the plant's first refusal fails the
    run, naming the command and the limit, before any watchdog."""
    t0 = time.monotonic()
    r = _graph_run(tmp_path, "adaptive_controller.theta_hat0=1.0e+300")
    took = time.monotonic() - t0
    out = r.stdout + r.stderr
    assert r.returncode == 1, out[-3000:]
    assert "a command exceeds the plant's limit: plant_sim refused" in out, out[-3000:]
    assert "beyond command_limit_v = 1e+09 V" in out and "stopped stepping" not in out, out[-3000:]
    assert "no progress" not in out
    print(f"\nfailed after {took:.1f} s wall")


def test_a_sigint_to_the_loop_container_is_reported_as_an_interruption(heli_run, probe, tmp_path):
    """Attack: a SIGINT to the loop's container (not to heli run) was reported as 'the bag
    holds samples more than once: /clock 10131 for 10130 steps', although every stamp was
    unique: the sample published last, awaiting its command, is no repeat.  Now the run is
    reported interrupted, naming the signal and the process that got it."""
    import signal

    from test.helpers import child_pids, proc_cmdline

    proc, log, _ = _run_until_under_way(heli_run, probe, tmp_path, duration="60", samples=200)
    loop = [pid for pid in child_pids(proc.pid) if "heli_container" in proc_cmdline(pid)]
    assert len(loop) == 1, {pid: proc_cmdline(pid) for pid in child_pids(proc.pid)}
    os.kill(loop[0], signal.SIGINT)
    rc = proc.wait(timeout=120)
    out = log.read_text(errors="replace")
    assert rc == 1, out
    assert "more than once" not in out and "Traceback" not in out, out
    assert "interrupted" in out and f"process loop (plant_sim, reference, fault_injector, lqr_controller), pid " \
                                    f"{loop[0]} was stopped by a signal that heli run did not send" in out, out
    assert "interrupted by SIGINT at t=" in out or "run interrupted: " in out, out
    print(f"\n{out.splitlines()[-1]}")


@pytest.mark.parametrize(("status", "ok"), [("interrupted", True), ("arming_timeout", True), ("completed", False),
                                            ("state_bounds", False)])
def test_the_sample_a_run_cut_short_published_last_is_no_repeat(monkeypatch, tmp_path, status, ok):
    """A run cut short (interrupted, an arming timeout) published sample `steps` and never
    stepped it: one message more than its steps on a per-step topic is that sample.  A
    completed run, or one stopped at its bounds, publishes no sample it does not step."""
    import heli_bag.info

    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.launcher import check_bag_complete
    from heli_common.errors import HeliRunError

    counts = {tp.CLOCK: 11, tp.JOINT_STATES: 11}
    monkeypatch.setattr(heli_bag.info, "bag_info", lambda bag, verify=False: {
        "topics": [{"name": t, "count": n} for t, n in counts.items()], "custom_data": {}})
    run = {"status": status, "steps": "10"}
    if ok:
        check_bag_complete(tmp_path, run, "realtime", list(counts))
        counts[tp.CLOCK] = 12  # two more: a repeat
    with pytest.raises(HeliRunError, match="the bag holds samples more than once: /clock"):
        check_bag_complete(tmp_path, run, "realtime", list(counts))


def _set_parameter(probe, node: str, name: str, value):
    """Set ``node``'s ``name`` from the probe (another participant); the SetParametersResult."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from test.graphs import UP_TIMEOUT_S
    from test.helpers import poll

    client = AsyncParameterClient(probe.node, node)
    assert client.wait_for_services(timeout_sec=UP_TIMEOUT_S)
    for _ in range(3):  # a first call can be lost while the response path is still being matched
        fut = client.set_parameters([Parameter(name, value=value)])
        try:
            poll(fut.done, 30.0, f"the answer to setting {node}.{name}")
        except AssertionError:
            continue
        return fut.result().results[0]
    raise AssertionError(f"no answer to setting {node}.{name}")


@pytest.mark.parametrize(("name", "value", "frozen"), [("k1", [5.0, 5.0], False), ("k1", [5.0, 5.0], True),
                                                       ("k2", [1e6, 1e6], False)],
                         ids=["accepted", "frozen", "diverges"])
def test_a_runtime_gain_change_is_part_of_the_runs_result(heli_run, probe, tmp_path, name, value, frozen):
    """Attack: a peer set adaptive_controller.k1 = [5, 5] 2 s into a lockstep run; the run
    exited 0, 'completed', its yaw RMSE 4.6 times that of heli sim, and only gain_updates: 1
    in the bag showed it; with k2 = [1e6, 1e6] it diverged and the error blamed the state
    bounds alone.  Now the change is named in the summary (when, which node and parameter,
    old and new value), and a failure names it too; under --frozen-params the node refuses
    it (the reply says why), the gains stay, and the run fails, naming the attempt."""
    from test.graphs import UP_TIMEOUT_S
    from test.helpers import poll

    bag = tmp_path / "bag"
    proc, log = heli_run("--lockstep", "--duration", "10", "--bag", str(bag), "--domain-id", os.environ["ROS_DOMAIN_ID"],
                         *(("--frozen-params",) if frozen else ()))

    def steps() -> int:
        assert proc.poll() is None, f"heli run exited early ({proc.returncode}):\n{log.read_text(errors='replace')}"
        st = probe.latest("heli/plant_sim")
        return int(st.values.get("steps", "0")) if st is not None else 0

    poll(lambda: steps() >= 200, UP_TIMEOUT_S + 30, "the plant's status to count 200 steps")
    result = _set_parameter(probe, "adaptive_controller", name, value)
    rc = proc.wait(timeout=300)
    out = log.read_text(errors="replace")
    print(f"\n{out.strip().splitlines()[-1]}")
    change = f"adaptive_controller.{name} [{25.0 if name == 'k1' else 45.0}, {25.0 if name == 'k1' else 45.0}] -> " \
             f"{value!r}"
    if frozen:
        assert not result.successful and "parameters are frozen for this run" in result.reason, result.reason
        assert rc == 1, out
        assert "parameters were frozen (--frozen-params) and 1 runtime parameter change(s) refused: t=" in out, out
        assert f"{change} (refused: parameters frozen)" in out, out
        st = probe.latest("heli/adaptive_controller")
        assert st.values["gain_updates"] == "0" and st.values["parameter_changes_frozen"] == "1", st.values
        return
    assert result.successful, result.reason
    line = [ln for ln in out.splitlines() if ln.startswith("runtime parameter change: t=")]
    assert len(line) == 1 and line[0].endswith(change), out
    t = float(line[0].split("t=")[1].split(" s")[0])
    assert 0.2 <= t < 10.0, line  # after the 200 steps (1 kHz) the probe waited for
    if name == "k2":
        assert rc == 1, out
        assert f"; after 1 runtime parameter change(s): t={t:.3f} s: {change}" in out, out
        return
    assert rc == 0, out
    assert f"heli run: completed with 1 runtime parameter change(s): t={t:.3f} s: {change}" in out, out
    st = probe.latest("heli/adaptive_controller")
    assert st.values["gain_updates"] == "1" and st.values["parameter_changes"] == "1", st.values
    # heli analyze reads the change from the bag: the node's own status on /diagnostics
    a = heli("analyze", str(bag), "--report", str(tmp_path / "report"), timeout=300)
    assert a.returncode == 0, a.stderr
    assert f"runtime parameter change ({bag}): t={t:.3f} s: {change}" in a.stdout, a.stdout
    import html

    md, page = ((tmp_path / "report" / name).read_text() for name in ("report.md", "report.html"))
    assert "## Runtime parameter changes" in md and "adaptive_controller.k1 \\[25.0, 25.0\\] -\\> \\[5.0, 5.0\\]" in md, md
    assert f"<li>{html.escape(f'#1 bag: t={t:.3f} s: {change}')}</li>" in page, page[-3000:]


def _same_trajectory_as_heli_sim(bag: Path, sim_bag: Path, rate: float, duration: float):
    """Run `heli sim` (paper.yaml, LQR, sampled) and assert the graph's bag has the same
    samples and angles to the last bit; returns both runs (metrics.Run)."""
    from heli_2dof.analysis.metrics import load_run

    s = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "sim", "--config", PAPER, "--controller", "lqr",
                        "--mode", "sampled", "--rate", str(rate), "--duration", str(duration),
                        "--bag", str(sim_bag)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert s.returncode == 0, s.stderr
    g, r = load_run(bag), load_run(sim_bag)
    assert len(g.t) == len(r.t) == round(rate * duration) and np.array_equal(g.t, r.t)
    assert np.array_equal(np.column_stack([g.theta, g.psi]), np.column_stack([r.theta, r.psi]))
    return g, r


#: The hops of the lockstep loop: (topic, the node whose input it is, the message type).
HOPS = [
    ("/heli/joint_states", "lqr_controller"),  # plant -> controller
    ("/heli/reference", "lqr_controller"),  # reference -> controller
    ("/heli/voltage_cmd", "fault_injector"),  # controller -> fault injector
    ("/heli/voltage_applied", "plant_sim"),  # fault injector -> plant
]


@pytest.mark.parametrize(("topic", "receiver"), HOPS)
def test_a_message_lost_at_any_hop_is_recovered_bit_identically(nodes, probe, tmp_path, topic, receiver):
    """Loss: a loop message lost after the controller was never recovered: the controller
    dropped the re-sent state as answered, and the plant stepped with 0 V after 30 s.  Here
    the receiving node takes its input through a relay that drops the message of sample
    100; the plant re-sends that sample after 1 s, every node answers it again (the
    controller from its cache, without a second control step), and the run equals
    `heli sim` to the last bit."""
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from heli_2dof.contract import messages as m
    from heli_2dof.ros.launcher import Child, node_command, node_params
    from heli_2dof.ros.nodes.qos import QOS_LOOP
    from heli_2dof.sim.config import load_config
    from test.helpers import poll

    msg_type = JointTrajectory if topic == "/heli/reference" else JointState
    rate, duration = 500.0, 1.0
    period = round(1e9 / rate)
    bag = tmp_path / "graph"
    params = node_params(load_config(PAPER), "lqr", mode="lockstep", rate_hz=rate, duration_s=duration, bag=bag,
                         overwrite=False)
    params["plant_sim"]["ros__parameters"].update(autostart=True, wait_for_subscribers=2)
    pfile = nodes.params_file(params)
    relayed = "/heli_test" + topic
    relay_pub = probe.node.create_publisher(msg_type, relayed, QOS_LOOP)
    dropped: list[int] = []

    def relay(msg) -> None:
        ns = m.stamp_ns(msg.header.stamp)
        if ns == 100 * period and not dropped:
            dropped.append(ns)  # the loss
            return
        relay_pub.publish(msg)

    probe.node.create_subscription(msg_type, topic, relay, QOS_LOOP)
    (tmp_path / "logs").mkdir(exist_ok=True)
    for name in ("recorder", "reference", "lqr_controller", "fault_injector", "plant_sim"):
        if name != receiver:
            nodes.start(name, pfile)
            continue
        log = tmp_path / "logs" / f"{name}.log"
        with open(log, "wb") as fh:
            proc = subprocess.Popen(node_command(name) + ["--ros-args", "--params-file", str(pfile), "-r",
                                                      f"{topic}:={relayed}"],
                                    env=nodes.env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        nodes.graph.children.append(Child(name, proc, log))
    poll(lambda: probe.latest("heli/run") is not None, 300, lambda: f"the run's end\n{nodes.logs()}",
         alive=nodes.check_alive)
    run = probe.latest("heli/run").values
    plant = probe.latest("heli/plant_sim").values
    nodes.graph.stop()  # the recorder closes the bag
    assert dropped == [100 * period]
    assert run["status"] == "completed" and int(plant["resends"]) >= 1 and int(plant["command_timeouts"]) == 0, plant
    _same_trajectory_as_heli_sim(bag, tmp_path / "sim", rate, duration)


@pytest.mark.parametrize("mode", ["lockstep", pytest.param("realtime", marks=pytest.mark.bench)])
def test_a_flood_of_messages_off_the_sample_grid_changes_nothing_and_is_counted(nodes, probe, tmp_path, mode):
    """Flood: commands stamped off the sample grid made a lockstep run take 83 s instead of
    40 s (resends=29), and its trajectory departed from t = 3.534 s.  Now states, references,
    commands and applied commands off the grid, published throughout the run, are rejected
    and counted by the controller, the plant and the recorder (the fault injector's answers
    to them are off the grid too), lost genuine samples are re-sent, and a lockstep run equals
    `heli sim` to the last bit on every loop topic.  A real-time run, with the loop's nodes
    composed in one process as heli run starts them, completes (in `make bench`: whether a
    real-time loop arms under a flood depends on the machine's load)."""
    import threading

    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from heli_2dof.contract import messages as m
    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.launcher import Supervisor, node_params
    from heli_bag.info import bag_info
    from heli_2dof.ros.nodes.qos import QOS_LOOP
    from heli_2dof.sim.config import load_config
    from test.graphs import UP_TIMEOUT_S
    from test.helpers import poll

    rate, duration = 500.0, 1.0
    period = round(1e9 / rate)
    bag = tmp_path / "graph"
    params = node_params(load_config(PAPER), "lqr", mode=mode, rate_hz=rate, duration_s=duration, bag=bag,
                         overwrite=False)
    # The flood's publishers are matched with the recorder: it records what arrives (by
    # default it would record nothing from their match on, test_an_intruders_...), and what is
    # off the grid is rejected there.
    params["recorder"]["ros__parameters"]["foreign_publishers"] = "record"
    pfile = nodes.params_file(params)  # autostart false: started below as heli run starts it
    pubs = {t: probe.node.create_publisher(JointTrajectory if t == tp.REFERENCE else JointState, t, QOS_LOOP)
            for t in (tp.JOINT_STATES, tp.REFERENCE, tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED)}
    stop, sent = threading.Event(), [0]

    def flood() -> None:
        k = 0
        while not stop.is_set():
            ns = (k % 500) * period + period // 2  # between two samples of the run
            pubs[tp.JOINT_STATES].publish(m.joint_state(ns, (0.5, -0.5), (0.0, 0.0)))
            pubs[tp.REFERENCE].publish(m.reference(ns, (0.5, 0.5), (0.0, 0.0), (0.0, 0.0)))
            pubs[tp.VOLTAGE_CMD].publish(m.voltage(ns, (20.0, -20.0)))
            pubs[tp.VOLTAGE_APPLIED].publish(m.voltage(ns, (20.0, -20.0)))
            sent[0] += 4
            k += 1
            time.sleep(0.002)

    if mode == "lockstep":
        for name in ("recorder", "reference", "lqr_controller", "fault_injector", "plant_sim"):
            nodes.start(name, pfile)
    else:  # heli run's default composition: the loop in one container, the recorder alone
        # Paced at half speed (4 ms of wall time per sample), as the real-time graph test of
        # test_rt: a slower CI machine delays the start, not the verdict.
        params["plant_sim"]["ros__parameters"]["real_time_factor"] = 0.5
        pfile = nodes.params_file(params)
        nodes.start("recorder", pfile)
        nodes.graph.start("loop", pfile, nodes.env, tmp_path / "logs",
                          nodes=("plant_sim", "reference", "fault_injector", "lqr_controller"))
    # Every flood publisher matched with its loop subscriber and the recorder before the run
    # starts: on a loaded machine discovery can take longer than the short lockstep run.
    poll(lambda: all(pub.get_subscription_count() >= 2 for pub in pubs.values()), UP_TIMEOUT_S,
         lambda: f"the flood's publishers to be matched: {[p.get_subscription_count() for p in pubs.values()]}")
    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    try:
        sup = Supervisor("lqr_controller")  # heli run's start-up: the recorder ready, then /plant_sim/start
        sup.check_trust = False  # the flood's publishers are this test's own
        try:
            sup.start_plant(timeout=120)
        finally:
            sup.close()
        poll(lambda: probe.latest("heli/run") is not None, 300, lambda: f"the run's end\n{nodes.logs()}",
             alive=nodes.check_alive)
    finally:
        stop.set()
        thread.join(timeout=10)
    ended = probe.latest("heli/run").rx  # the nodes' statuses after the end carry the final counts
    plant = poll(lambda: probe.latest("heli/plant_sim", since=ended), 60, "the plant's status after the end").values
    ctrl = poll(lambda: probe.latest("heli/lqr_controller", since=ended), 60,
                "the controller's status after the end").values
    nodes.graph.stop()
    assert sent[0] > 100
    assert probe.latest("heli/run").values["status"] == "completed" and int(plant["command_timeouts"]) == 0, plant
    assert int(ctrl["rejected__heli_joint_states"]) > 0 and int(ctrl["rejected__heli_reference"]) > 0, ctrl
    assert int(plant["stale_commands"]) > 0, plant
    if mode == "realtime":
        assert int(plant["steps"]) == round(rate * duration), plant
        return
    g, r = _same_trajectory_as_heli_sim(bag, tmp_path / "sim", rate, duration)
    # Every other loop topic equals heli sim where the bag has it; what the recorder could not
    # keep up with under the flood is missing (NaN) and counted as such in the bag's metadata
    # (heli run fails such a run: test_a_stalled_recorder_...).
    gaps = bag_info(bag, verify=False)["custom_data"]
    for topic, ours, theirs in ((tp.VOLTAGE_CMD, g.u, r.u), (tp.VOLTAGE_APPLIED, g.u_f, r.u_f),
                                (tp.REFERENCE, g.yd, r.yd), (tp.REFERENCE, g.yd_dot, r.yd_dot)):
        kept = ~np.isnan(ours).any(axis=1)
        assert np.array_equal(ours[kept], theirs[kept]), topic
        assert int(np.count_nonzero(~kept)) == int(gaps.get(f"loss.{topic}.gaps", "0")), (topic, gaps)
    assert g.controller_state.keys() == r.controller_state.keys()
    for k in g.controller_state:
        kept = ~np.isnan(g.controller_state[k])
        assert np.array_equal(g.controller_state[k][kept], r.controller_state[k][kept]), k


def test_the_loop_reads_its_inputs_in_place_and_refuses_what_parse_refuses():
    """The loop's subscriptions are raw: CDR bytes of the contract's own layout are read in
    place (Wire), anything else is deserialised and parsed as before.  Both give the same
    value, and the same refusal, for every input; bytes that are no message are refused
    (counted), never passed on."""
    import math
    import random

    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from heli_2dof.contract import messages as m
    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.nodes.inputs import (
        InputRejected, parse_reference, parse_state, parse_voltage, reference_wire, state_wire, voltage_wire)
    from heli_bag.cdr import cdr_serializer

    def outcome(fn, arg):
        try:
            return "ok", fn(arg)
        except InputRejected as exc:
            return "refused", str(exc)

    def same(a, b):
        if isinstance(a, tuple):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
        if isinstance(a, np.ndarray):
            return np.array_equal(a, b, equal_nan=True)
        return a == b

    rng = random.Random(7)
    wires = [(state_wire(), parse_state, lambda ns, v: m.joint_state(ns, v[:2], v[2:4]), 4, tp.JOINT_STATES),
             (voltage_wire(tp.VOLTAGE_CMD), parse_voltage, lambda ns, v: m.voltage(ns, v[:2]), 2, tp.VOLTAGE_CMD),
             (reference_wire(), parse_reference, lambda ns, v: m.reference(ns, v[:2], v[2:4], v[4:6]), 6, tp.REFERENCE)]
    fast = 0
    for wire, parse, make, n, topic in wires:
        for k in range(60):
            values = [rng.choice([rng.uniform(-50, 50), math.nan, math.inf]) if k % 3 == 0 else rng.uniform(-50, 50)
                      for _ in range(n)]
            msg = make(rng.randrange(0, 10**15), values)
            if k % 5 == 1 and topic != tp.REFERENCE:
                msg.name = ["yaw", "pitch"]  # another layout: deserialised, refused by parse
            for data in (cdr_serializer(tp.TYPES[topic])(msg), bytes(serialize_message(msg))):
                got, want = outcome(wire, data), outcome(parse, msg)
                assert got[0] == want[0] and same(got[1], want[1]), (topic, values, got, want)
                fast += wire.reader.read(data) is not None
        for junk in (b"", b"\x00\x01\x00\x00", bytes(range(40)), b"\x00\x01\x00\x00" + b"\xff" * 64):
            kind, text = outcome(wire, junk)
            assert kind == "refused", (topic, junk)
    assert fast > 100  # most canonical inputs took the fast path
    assert outcome(state_wire(), serialize_message(JointState()))[0] == "refused"  # no positions: parse's refusal


def test_a_flood_of_parameter_requests_is_served_up_to_the_limit_and_the_rest_refused(ros_args):
    """Attack: thousands of describe/list/set requests on plant_sim, whose services share the
    loop's thread.  With the clock held still, exactly ``parameter_requests_per_s`` requests
    are served (the handler runs), every further one is refused at once (a set says why) and
    counted; a second later the bucket is full again."""
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType
    from rcl_interfaces.srv import DescribeParameters, ListParameters, SetParameters

    from heli_2dof.ros.nodes.plant_sim import PlantSim

    ros_args("plant_sim", {"autostart": False, "duration_s": 0.01, "control_rate_hz": 1000.0,
                           "parameter_requests_per_s": 20.0})
    node = PlantSim()
    try:
        now = [0.0]
        limit = node.parameter_limit
        limit.clock, limit._last = (lambda: now[0]), 0.0
        srv = {s.srv_name.rsplit("/", 1)[-1]: s for s in node.services}

        def describe():
            return srv["describe_parameters"].callback(DescribeParameters.Request(names=["command_timeout_s"]),
                                                       DescribeParameters.Response())

        def set_timeout(value: float):
            p = ParameterMsg(name="command_timeout_s")
            p.value.type, p.value.double_value = ParameterType.PARAMETER_DOUBLE, value
            return srv["set_parameters"].callback(SetParameters.Request(parameters=[p]), SetParameters.Response())

        answers = [len(describe().descriptors) for _ in range(15)]
        answers += [len(srv["list_parameters"].callback(ListParameters.Request(), ListParameters.Response())
                        .result.names) > 0 for _ in range(5)]
        assert all(answers), answers  # 20 served
        assert set_timeout(0.7).results[0].successful is False  # the 21st: refused, the value kept
        assert node.command_timeout_s == 0.5
        refused = [describe().descriptors for _ in range(2000)]
        assert not any(refused)
        assert (limit.served, limit.refused) == (20, 2001)
        c = node.counters()
        assert (c["parameter_requests_served"], c["parameter_requests_refused"]) == ("20", "2001")
        now[0] = 1.0  # a second later: served again
        result = set_timeout(0.7).results[0]
        assert result.successful, result.reason
        assert node.command_timeout_s == 0.7 and (limit.served, limit.refused) == (21, 2001)
    finally:
        node.destroy_node()
