"""The real-time closed loop through the node graph (docs/nodes.md, "Real time").

* the adaptive controller in real time, composed (heli run's default), at a rate with
  margin: it must complete without divergence, record from sample 0 and arm first; the
  assertions are on divergence and counters, not on latency, so that a loaded 2-core
  machine under ``pytest -n 2`` cannot make it flake;
* a double SIGINT to the process group of ``heli run`` (Ctrl-C at a terminal, then launch's
  forwarded second one): every process exits 0 and the bag is complete;
* the component container: several nodes in one process, bad ``--nodes`` exit 2;
* the real-time settings: validated with one-line errors, refused settings warn.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from heli_2dof.contract import topics as tp
from heli_2dof.contract.realtime import RealtimeSettings
from heli_2dof.analysis.bagdata import last_statuses
from heli_bag import BagReader
from test.helpers import PAPER, ROOT, child_pids, plant_status, poll, proc_alive

pytestmark = pytest.mark.graph  # starts node processes that talk over DDS: `make test-graph`

UP_TIMEOUT_S = 60.0


def _run_status(bag: Path) -> dict[str, str]:
    return last_statuses(bag, [tp.RUN_STATUS]).get(tp.RUN_STATUS, ({}, ""))[0]


def _state_stamps(bag: Path) -> list[int]:
    with BagReader(bag) as reader:
        return [t for _topic, t, _msg in reader.messages(tp.JOINT_STATES)]


def heli(*args, timeout=900):
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    return subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)


def test_realtime_adaptive_graph_completes_armed_from_sample_0(tmp_path):
    """config/realtime.yaml (adaptive, per-axis Nussbaum) through the composed graph in real
    time: the design at 500 Hz (its lowest rate: h = 2 ms), paced at half speed
    (real_time_factor 0.5, a 4 ms wall period), so a loaded machine has margin.  (At 250 Hz
    the sampled design itself is below its range and can diverge.)"""
    bag = tmp_path / "rt"
    r = heli("run", "--realtime", "--rate", "500", "--duration", "3", "--bag", str(bag),
             "--set", "plant_sim.real_time_factor=0.5",
             # 10 periods in a row within 4 ms, with two minutes to find them: a loaded machine
             # delays the start, not the verdict.
             "--set", "plant_sim.arm_samples=10", "--set", "plant_sim.arm_timeout_s=120.0")
    assert r.returncode == 0, r.stdout + r.stderr
    ps, run = plant_status(bag), _run_status(bag)
    assert run["status"] == "completed", run
    assert ps["state"] == "completed" and ps["mode"] == "realtime", ps
    n = 3 * 500
    assert int(ps["steps"]) == n and int(ps["samples"]) == n, ps
    assert int(ps["non_finite"]) == 0
    # Armed before the first step: the command for sample 0 came back arm_samples times in a row.
    assert int(ps["arm_pings"]) >= int(ps["arm_samples"]) == 10, ps
    assert ps["arm_s"] != "n/a"
    # Recorded from sample 0, every sample once (the arming pings repeat sample 0: recorded once).
    stamps = _state_stamps(bag)
    assert stamps[0] == 0
    assert stamps == [k * 2_000_000 for k in range(n)], (len(stamps), stamps[:3], stamps[-3:])
    # Latency is reported; the misses are counted (no bound here: the machine may be loaded).
    assert float(ps["latency_median_ms"]) > 0.0
    assert 0 <= int(ps["deadline_misses"]) <= n


def _start_run(bag: Path, log: Path, rate: str, duration: str) -> subprocess.Popen:
    """``heli run --realtime`` (paper.yaml, LQR, wide state bounds: on a loaded machine the
    first commands may come late, and these tests are about signals, not tracking) in its own
    process group, as a terminal's job."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    with open(log, "wb") as fh:
        return subprocess.Popen([sys.executable, "-m", "heli_2dof.cli.main", "run", "--config", PAPER,
                                 "--controller", "lqr", "--realtime", "--rate", rate, "--duration", duration,
                                 "--bag", str(bag), "--set", "plant_sim.position_limit_deg=[720.0,7200.0]",
                                 "--set", "plant_sim.velocity_limit_deg_s=[10000.0,10000.0]"],
                                cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)


def _wait_under_way(proc: subprocess.Popen, log: Path, kids: dict[int, str]) -> None:
    """Until the run shows progress of 1 s of sample time and both processes (``kids``, filled in)."""
    def up() -> bool:
        assert proc.poll() is None, log.read_text(errors="replace")
        kids.update(child_pids(proc.pid))
        shown = re.findall(r"\(t=(\d+\.\d)/", log.read_text(errors="replace"))  # progress lines, every 5 s
        return len(kids) >= 2 and bool(shown) and float(shown[-1]) >= 1.0

    poll(up, UP_TIMEOUT_S, lambda: f"the run to be under way\n{log.read_text(errors='replace')}", interval=0.2)


def test_double_sigint_to_the_process_group_leaves_every_node_exiting_0_and_a_complete_bag(tmp_path):
    bag = tmp_path / "sigint"
    log = tmp_path / "heli_run.log"
    proc = _start_run(bag, log, "200", "60")
    kids: dict[int, str] = {}
    try:
        _wait_under_way(proc, log, kids)
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: every process of the group
        time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)  # and a second one while they close
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    out = log.read_text(errors="replace")
    assert rc == 130, out
    assert "terminate called" not in out and "Traceback" not in out, out
    line = [ln for ln in out.splitlines() if "exit status of each process" in ln]
    assert line, out
    statuses = dict(item.rsplit(" ", 1) for item in line[-1].split(": ", 2)[-1].split(", "))
    assert statuses == {"recorder": "0", "loop": "0"}, line
    assert not [pid for pid, st in kids.items() if proc_alive(pid, st)]
    # A complete bag: metadata, readable to the end, the run's status, from sample 0.
    assert (bag / "metadata.yaml").is_file()
    assert _run_status(bag)["status"] == "interrupted"
    stamps = _state_stamps(bag)
    assert stamps[0] == 0 and len(stamps) > 200
    assert stamps == [k * 5_000_000 for k in range(len(stamps))]


def _workdirs(pids) -> set[str]:
    """The heli_run_* work folders named in the command lines of ``pids`` (their params file)."""
    from test.helpers import proc_cmdline

    return {m.group(1) for pid in pids for m in [re.search(r"--params-file (\S+)/params\.yaml", proc_cmdline(pid))] if m}


@pytest.mark.parametrize("target", ["pid", "group"])
def test_sighup_to_heli_run_stops_the_graph_closes_the_bag_and_removes_the_work_folder(tmp_path, target):
    """SIGHUP (a closed terminal, a dropped SSH session) is handled as SIGTERM: by ``heli run``
    alone (its PID) and by every process of its group (the terminal's job)."""
    from heli_bag.info import bag_info

    bag = tmp_path / f"hup_{target}"
    log = tmp_path / "heli_run.log"
    proc = _start_run(bag, log, "200", "60")
    kids: dict[int, str] = {}
    try:
        _wait_under_way(proc, log, kids)
        workdirs = _workdirs(kids)
        assert len(workdirs) == 1 and Path(next(iter(workdirs))).is_dir(), workdirs
        if target == "pid":
            os.kill(proc.pid, signal.SIGHUP)
        else:
            os.killpg(proc.pid, signal.SIGHUP)
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        for pid, st in kids.items():
            if proc_alive(pid, st):
                os.kill(pid, signal.SIGKILL)
    out = log.read_text(errors="replace")
    left = [pid for pid, st in kids.items() if proc_alive(pid, st)]
    assert rc == 130, out  # heli run's status for a stop signal (docs/nodes.md, "Shutdown")
    assert "interrupted" in out and "Traceback" not in out, out
    assert not left, (left, out)
    line = [ln for ln in out.splitlines() if "exit status of each process" in ln]
    assert line, out
    statuses = dict(item.rsplit(" ", 1) for item in line[-1].split(": ", 2)[-1].split(", "))
    assert statuses == {"recorder": "0", "loop": "0"}, line
    assert not Path(next(iter(workdirs))).exists(), workdirs
    assert (bag / "metadata.yaml").is_file(), list(bag.iterdir())
    info = bag_info(bag, verify=True)  # raises on a damaged file
    assert {t["name"] for t in info["topics"]} >= {tp.JOINT_STATES, tp.CLOCK}
    assert _run_status(bag)["status"] == "interrupted"
    stamps = _state_stamps(bag)
    assert stamps == [k * 5_000_000 for k in range(len(stamps))] and len(stamps) > 200


def test_heli_start_stops_cleanly_on_sighup_and_sigterm(tmp_path):
    """heli_start (the handshake under ros2 launch) ends with one line, not by the signal."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    for sig in (signal.SIGHUP, signal.SIGTERM):
        proc = subprocess.Popen([sys.executable, "-c", "from heli_2dof.ros.launcher import start_console; "
                                 "start_console()", "--timeout", "120"], cwd=ROOT, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            # Its handlers are installed once /proc shows the signal caught (SigCgt).
            poll(lambda: _catches(proc.pid, sig), 60.0,
                 f"heli_start to handle {sig.name}", alive=lambda: proc.poll() is None or pytest.fail("exited"))
            proc.send_signal(sig)
            out, _ = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        assert proc.returncode >= 0, (sig.name, proc.returncode, out)  # not killed by the signal
        assert b"Traceback" not in out, out


LOST_SIGNAL = """
import gc, os, signal, types, weakref
from heli_2dof.ros.launcher import Supervisor, stop_on_signals

stop_on_signals()
class Thing:
    pass
def callback(_ref):  # the signal's KeyboardInterrupt is raised in here, where Python ignores it
    os.kill(os.getpid(), signal.SIGTERM)
    for _ in range(1000):
        pass
thing = Thing()
ref = weakref.ref(thing, callback)
del thing
gc.collect()
print("went on", flush=True)
spun = []
fake = types.SimpleNamespace(rclpy=types.SimpleNamespace(spin_once=lambda *a, **k: spun.append(1)), node=None)
try:
    Supervisor.spin_once(fake)
except KeyboardInterrupt:
    print("raised at the next spin, spun", len(spun), flush=True)
"""


def test_a_stop_signal_that_python_ignored_is_raised_at_the_next_spin():
    """A SIGTERM whose KeyboardInterrupt lands in a callback that Python cannot raise from (an
    import's module-lock callback, a weakref callback) must not be lost: heli_start and
    heli run would wait on."""
    res = subprocess.run([sys.executable, "-c", LOST_SIGNAL], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "Exception ignored" in res.stderr and "KeyboardInterrupt" in res.stderr, res.stderr  # the lost raise
    assert res.stdout.splitlines() == ["went on", "raised at the next spin, spun 0"], (res.stdout, res.stderr)


def _catches(pid: int, sig: int) -> bool:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = int(re.search(r"^SigCgt:\s*([0-9a-f]+)", text, re.M).group(1), 16)
    return bool(mask >> (int(sig) - 1) & 1)


def test_a_stopped_loop_fails_a_realtime_run_as_stalled(tmp_path):
    """A 2 s SIGSTOP of the loop's container in a 500 Hz run: the plant's first step after it
    runs 2 s late, beyond ``stall_limit_s`` (1 s), and the run fails as stalled (docs/security.md)."""
    from test.helpers import proc_cmdline

    bag = tmp_path / "stop"
    log = tmp_path / "heli_run.log"
    proc = _start_run(bag, log, "500", "20")
    kids: dict[int, str] = {}
    try:
        _wait_under_way(proc, log, kids)
        loop = [pid for pid in kids if "heli_container" in proc_cmdline(pid)]
        assert len(loop) == 1, {pid: proc_cmdline(pid) for pid in kids}
        os.kill(loop[0], signal.SIGSTOP)
        try:
            time.sleep(2.0)
        finally:
            os.kill(loop[0], signal.SIGCONT)
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    out = log.read_text(errors="replace")
    assert rc == 1, out
    assert "run did not complete" in out and "stall_limit_s" in out, out
    assert _run_status(bag)["status"] == "stalled"
    assert int(plant_status(bag)["stalls"]) == 1


def test_container_rejects_bad_node_lists_in_one_line():
    for nodes, expect in (("plant_sim,bogus", "unknown node 'bogus'"), ("plant_sim,plant_sim", "listed twice"),
                          ("adaptive_controller,lqr_controller", "compose one of them"), (",", "empty list")):
        r = subprocess.run([sys.executable, "-m", "heli_2dof.ros.container", "--nodes", nodes], capture_output=True,
                           text=True, timeout=120, cwd=ROOT)
        assert r.returncode == 2, (nodes, r.stderr)
        assert expect in r.stderr and len(r.stderr.strip().splitlines()) == 1, (nodes, r.stderr)


def test_container_names_a_bad_parameter_of_a_composed_node(tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("plant_sim:\n  ros__parameters:\n    rt_priority: 120\n")
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    r = subprocess.run([sys.executable, "-m", "heli_2dof.ros.container", "--nodes", "plant_sim,reference",
                        "--ros-args", "--params-file", str(params)], capture_output=True, text=True, timeout=120,
                       cwd=ROOT, env=env)
    assert r.returncode == 2, r.stderr
    assert "plant_sim.rt_priority" in r.stderr and "[0, 99]" in r.stderr, r.stderr


def test_ctrl_c_stops_a_container_spinning_a_busy_lockstep_loop(tmp_path):
    """Hang: rclpy's EventsExecutor ends a spin slice at its timeout only when it runs out of
    work, so a container spinning a lockstep loop (always busy) never looked at its stop flag:
    `ros2 run heli_2dof heli_container` ignored Ctrl-C until the run's end.  The signal now
    ends the slice: exit 0, promptly."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    log = tmp_path / "log"
    with open(log, "w") as out:
        p = subprocess.Popen([sys.executable, "-m", "heli_2dof.ros.container", "--ros-args", "--params-file",
                              str(ROOT / "config" / "realtime.yaml"), "-p", "plant_sim:duration_s:=600.0"],
                             cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while "run started" not in log.read_text():
            assert p.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        time.sleep(1.0)  # stepping: the executor has work all the time
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=60) == 0, log.read_text()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.mark.parametrize(("args", "expect"), [
    (["--rt-priority", "100"], "--rt-priority: expected an integer in [0, 99], got 100"),
    (["--cpu-dma-latency", "-5"], "--cpu-dma-latency: expected an integer in [-1, 2000000] (us), got -5"),
    (["--cpu-affinity", "0,x"], "--cpu-affinity: expected comma-separated CPU numbers"),
    (["--cpu-affinity", "4096"], "--cpu-affinity: CPU 4096 does not exist"),
])
def test_heli_run_rejects_bad_realtime_settings(tmp_path, args, expect):
    r = heli("run", "--realtime", "--duration", "1", "--bag", str(tmp_path / "b"), *args, timeout=120)
    assert r.returncode == 2, r.stderr
    assert expect in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "b").exists()


def test_realtime_settings_refused_by_the_os_warn_or_fail(monkeypatch):
    from heli_2dof.ros import rt
    from heli_common.errors import HeliRunError

    def refuse(*_a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(rt.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(rt.gc, "freeze", lambda: None)
    monkeypatch.setattr(rt.gc, "disable", lambda: None)
    warned: list[str] = []
    problems = rt.apply(RealtimeSettings(priority=50, gc="auto"), log=warned.append)
    assert len(problems) == 1 and warned == problems
    assert "rt_priority 50: SCHED_FIFO not permitted" in problems[0] and "CAP_SYS_NICE" in problems[0]
    with pytest.raises(HeliRunError, match="rt_strict"):
        rt.apply(RealtimeSettings(priority=50, gc="auto", strict=True))


def test_realtime_settings_merge_to_the_strictest():
    from heli_2dof.contract.realtime import settings_from

    a = settings_from("plant_sim", {"rt_priority": 10, "cpu_affinity": "0", "gc": "auto"})
    b = settings_from("reference", {"rt_priority": 40, "lock_memory": True})
    m = a.merge(b)
    assert m == RealtimeSettings(priority=40, affinity=(0,), lock_memory=True, gc="manual", strict=False)


def test_latency_histogram_percentiles():
    from heli_2dof.ros.rt import LatencyHistogram

    h = LatencyHistogram()
    assert h.percentile_ms(99) == "n/a"
    for _ in range(990):
        h.add(0.000_205)  # bin 20: (200, 210] us
    for _ in range(10):
        h.add(0.004)
    assert h.percentile_ms(50) == "0.210"
    assert h.percentile_ms(99) == "0.210"  # 990 of 1000 at or below 210 us
    assert h.percentile_ms(100) == "4.000"
    h.add(1.0)  # beyond the last bin: the exact maximum
    assert h.max_ms() == "1000.000" and h.percentile_ms(100) == "1000.000"


@pytest.mark.parametrize("ready", [False, True])
def test_recorder_loss_counters_are_exact_on_an_injected_gap(tmp_path, ready):
    """Stamps 3..49 ms at 1 kHz with samples 10-12 and 30 left out and sample 20 sent twice:
    4 missing on that topic (not 5: a repeat is not a loss), 0 lost, in the status, in the
    bag's metadata and in `heli bag info`.  Once the recorder has answered ``~/ready`` (the
    run starts after it, at sample 0) the 3 samples missing before the first one count too."""
    import uuid

    from std_srvs.srv import Trigger

    import rclpy
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from heli_2dof.contract import messages as m
    from heli_2dof.ros.nodes.qos import QOS_RECORD
    from heli_2dof.ros.nodes.recorder import Recorder
    from heli_bag.info import bag_info, format_info, losses

    js = "/heli/joint_states"
    topic = f"/test_rt_{os.getpid()}_{uuid.uuid4().hex[:8]}/joint_states"
    bag = tmp_path / "gaps"
    context = Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    pub_node = rclpy.create_node("test_rt_gap_publisher", context=context)
    node = Recorder(context=context, cli_args=["--ros-args", "-r", f"{js}:={topic}"], parameter_overrides=[
        Parameter("bag", value=str(bag)), Parameter("topics", value=[js]), Parameter("control_rate_hz", value=1000.0)])
    try:
        pub = pub_node.create_publisher(JointState, topic, QOS_RECORD)
        deadline = time.monotonic() + 60.0
        while pub.get_subscription_count() < 1:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        if ready:
            assert node._on_ready(Trigger.Request(), Trigger.Response()).success
        sent = [k for k in range(3, 50) if k not in (10, 11, 12, 30)]
        sent.insert(sent.index(20) + 1, 20)
        for k in sent:
            pub.publish(m.joint_state(k * 1_000_000, [0.0, 0.0], [0.0, 0.0]))
        assert pub.wait_for_all_acked(Duration(seconds=60.0))
        node.close()  # never spun: every message comes from the drain, in order
        counters = node.loss_counters()
    finally:
        node.close()
        node.destroy_node()
        pub_node.destroy_node()
        rclpy.try_shutdown(context=context)
    key, gaps = topic.replace("/", "_"), "7" if ready else "4"
    assert counters[f"gaps_{key}"] == gaps and counters["gaps_total"] == gaps, counters
    assert counters[f"lost_{key}"] in ("0", "n/a") and node.duplicates == 1
    info = bag_info(bag)
    assert losses(info["custom_data"])[topic]["gaps"] == gaps
    assert info["custom_data"]["loss.period_ns"] == "1000000"
    assert f"Topic: {topic} | Missing (stamp gaps): {gaps}" in format_info(info)
    with BagReader(bag) as reader:
        assert len(list(reader.messages([topic]))) == 43  # 44 sent: the repeat is recorded once


def test_cpu_dma_latency_is_held_while_the_process_runs_or_refused_with_the_remedy(monkeypatch, tmp_path):
    """The PM QoS request is written as a 32-bit value and its file kept open (the request
    ends when it closes); a device that cannot be opened is a warning naming the remedy."""
    import struct

    from heli_2dof.ros import rt

    monkeypatch.setattr(rt.gc, "freeze", lambda: None)
    monkeypatch.setattr(rt.gc, "disable", lambda: None)
    fake = tmp_path / "cpu_dma_latency"
    fake.write_bytes(b"")
    monkeypatch.setattr(rt, "DMA_LATENCY_DEVICE", str(fake))
    monkeypatch.setattr(rt, "_DMA_LATENCY_FD", [])
    assert rt.apply(RealtimeSettings(gc="auto", dma_latency_us=0)) == []
    assert fake.read_bytes() == struct.pack("i", 0) and len(rt._DMA_LATENCY_FD) == 1
    os.fstat(rt._DMA_LATENCY_FD[0])  # still open
    first = rt._DMA_LATENCY_FD[0]
    rt.apply(RealtimeSettings(gc="auto", dma_latency_us=20))  # a second request replaces the first
    assert len(rt._DMA_LATENCY_FD) == 1 and rt._DMA_LATENCY_FD[0] != first
    with pytest.raises(OSError):
        os.fstat(first)
    os.close(rt._DMA_LATENCY_FD.pop())
    monkeypatch.setattr(rt, "DMA_LATENCY_DEVICE", str(tmp_path / "missing" / "cpu_dma_latency"))
    warned: list[str] = []
    problems = rt.apply(RealtimeSettings(gc="auto", dma_latency_us=0), log=warned.append)
    assert len(problems) == 1 and warned == problems
    assert problems[0].startswith("cpu_dma_latency_us 0:") and "root or write access" in problems[0]
    assert rt.apply(RealtimeSettings(gc="auto")) == []  # -1: the device is not touched


def test_cpu_dma_latency_merges_to_the_lowest_request():
    from heli_2dof.contract.realtime import settings_from

    a = settings_from("plant_sim", {"cpu_dma_latency_us": 50})
    b = settings_from("reference", {"cpu_dma_latency_us": 0})
    assert a.merge(b).dma_latency_us == 0 and b.merge(a).dma_latency_us == 0
    assert a.merge(RealtimeSettings()).dma_latency_us == 50
    assert RealtimeSettings().merge(RealtimeSettings()).dma_latency_us == -1
    with pytest.raises(Exception, match=r"plant_sim.cpu_dma_latency_us.*\[-1, 2000000\]"):
        settings_from("plant_sim", {"cpu_dma_latency_us": -2})


def test_a_stamp_clock_replaces_the_nodes_clock_subscription_and_follows_the_stamps(monkeypatch):
    """A loop node's sim time comes from its samples' stamps: no /clock reader of its own,
    the clock reads the newest stamp (in a container once the loop has closed for the
    sample), and use_sim_time still switches it to wall time."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from heli_2dof.ros.nodes.status import StampClock
    from heli_2dof.ros.rt import DEFERRED

    monkeypatch.setattr(DEFERRED, "closer", False)  # no plant_sim in this process: at once

    context = Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("stamp_clock", context=context,
                                 parameter_overrides=[Parameter("use_sim_time", value=True)])
        assert node._time_source._clock_sub is not None  # rclpy's own /clock reader
        clock = StampClock(node)
        assert node._time_source._clock_sub is None
        assert not [s for s in node.subscriptions if s.topic_name == "/clock"]
        assert node.get_clock().now().nanoseconds == 0  # no sample yet, as before the first /clock
        clock.stamp(1_234_000_005_000)
        assert node.get_clock().now().nanoseconds == 1_234_000_005_000
        clock.stamp(-1)  # not a sample time: ignored
        assert node.get_clock().now().nanoseconds == 1_234_000_005_000
        node.set_parameters([Parameter("use_sim_time", value=False)])
        assert abs(node.get_clock().now().nanoseconds - time.time_ns()) < 60e9  # wall time
        assert node._time_source._clock_sub is None  # and no reader comes back with sim time
        node.set_parameters([Parameter("use_sim_time", value=True)])
        assert node._time_source._clock_sub is None
        clock.stamp(2_000_000_000)
        assert node.get_clock().now().nanoseconds == 2_000_000_000
        monkeypatch.setattr(DEFERRED, "closer", True)  # a container: plant_sim runs the deferred work
        monkeypatch.setattr(DEFERRED, "queue", type(DEFERRED.queue)())
        clock.stamp(3_000_000_000)
        assert node.get_clock().now().nanoseconds == 2_000_000_000  # the loop has not closed yet
        DEFERRED.run()
        assert node.get_clock().now().nanoseconds == 3_000_000_000
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_a_container_takes_clock_once_and_every_composed_node_follows_it():
    """rclpy gives each node its own /clock subscription: three per sample in heli run's
    container.  share_clock leaves one; the other nodes' clocks still follow /clock."""
    import uuid

    import rclpy
    from rclpy.clock import ClockType
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock

    from heli_2dof.ros.container import share_clock

    clock_topic = f"/test_rt_{os.getpid()}_{uuid.uuid4().hex[:8]}/clock"
    args = ["--ros-args", "-r", f"/clock:={clock_topic}"]
    context = Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        nodes = [rclpy.create_node(f"share_clock_{i}", context=context, cli_args=args,
                                   parameter_overrides=[Parameter("use_sim_time", value=i < 3)]) for i in range(4)]
        source = rclpy.create_node("share_clock_source", context=context)
        assert sum(n._time_source._clock_sub is not None for n in nodes) == 3
        assert share_clock(nodes) == 2
        assert [n._time_source._clock_sub is not None for n in nodes] == [True, False, False, False]
        pub = source.create_publisher(Clock, clock_topic, 10)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        for n in nodes:
            executor.add_node(n)
        deadline = time.monotonic() + 60.0
        stamp = Clock()
        stamp.clock.sec, stamp.clock.nanosec = 1234, 5000
        while nodes[2].get_clock().now().nanoseconds != 1234_000_005_000:
            assert time.monotonic() < deadline, "the composed nodes' clocks did not follow /clock"
            pub.publish(stamp)
            executor.spin_once(timeout_sec=0.05)
        assert [n.get_clock().now().nanoseconds for n in nodes[:3]] == [1234_000_005_000] * 3
        assert nodes[3].get_clock().ros_time_is_active is False  # wall time: use_sim_time false
        assert all(n.get_clock().clock_type == ClockType.ROS_TIME for n in nodes)
        executor.shutdown()
    finally:
        rclpy.try_shutdown(context=context)
