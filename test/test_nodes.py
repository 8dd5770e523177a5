"""The nodes as separate processes over real DDS (loopback only, the worker's private domain).

* a controller SIGKILLed in a real-time run: the plant applies 0 V within its command timeout,
  and the loop resumes when the controller is started again;
* input guards: NaN / Inf / wrong-length / wrong-name messages on every subscribed topic are
  rejected and counted (``/diagnostics``), and no node publishes a non-finite value;
* an invalid params file makes every executable exit 2 naming the parameter;
* runtime gain changes through rclpy's parameter client (accepted / refused);
* SIGINT to ``heli run`` ends the whole graph and leaves a readable bag.

The processes are started with :class:`heli_2dof.ros.launcher.Graph` and the params of
:func:`heli_2dof.ros.launcher.node_params`, exactly as ``heli run`` does, in the environment of
:func:`heli_2dof.ros.launcher.graph_env` with the ``ROS_DOMAIN_ID`` that ``conftest.py`` chose for
this worker.  Every process is ended by PID (and waited for) in a fixture's teardown.  Waits
poll for a condition with generous deadlines: the machine may be a loaded 2-core box.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_2dof.sim.config import apply_overrides, load_config
from heli_2dof.ros.launcher import node_params
from heli_sim.grid import control_period_ns
from heli_2dof.ros.nodes.qos import QOS_LOOP, QOS_STATUS
from test.graphs import Nodes, Probe, Status, UP_TIMEOUT_S
from test.helpers import PAPER, child_pids, poll, proc_alive, proc_cmdline

#: Every test here simulates long runs or starts ROS 2 processes (`pytest -m "not slow"` leaves them out).
pytestmark = [pytest.mark.slow, pytest.mark.graph]

RATE_HZ = 200.0
PERIOD_NS = control_period_ns(RATE_HZ)
#: Diagnostics come once per second of wall time (docs/nodes.md).
DIAG_PERIOD_S = 1.0
#: Fast DDS's default participant lease: how long a SIGKILLed node's participant stays known.
KILLED_LEASE_S = 20.0
#: frame_id of every message this test publishes, so the output monitor can tell them apart.
TAG = "heli_test_input"
NAN, INF = math.nan, math.inf


# --------------------------------------------------------------------------- helpers














def graph_params(tmp: Path, controller: str = "lqr", *, plant: dict | None = None, ctrl: dict | None = None,
                 mode: str = "realtime", duration_s: float = 60.0) -> dict:
    """The merged params of ``heli run`` (config/paper.yaml as base), with overrides.  A
    real-time plant's ``stall_limit_s`` is 30 s unless given: what these graphs test is not a
    stall, and a loaded machine can starve a process for more than the default second."""
    params = node_params(load_config(PAPER), controller, mode=mode, rate_hz=RATE_HZ, duration_s=duration_s,
                         bag=tmp / "bag", overwrite=False)
    params["plant_sim"]["ros__parameters"].update({"stall_limit_s": 30.0} if mode == "realtime" else {})
    params["plant_sim"]["ros__parameters"].update(plant or {})
    ctrl_node = "lqr_controller" if controller.startswith("lqr") else "adaptive_controller"
    params[ctrl_node]["ros__parameters"].update(ctrl or {})
    return params


def wait_acked(*pubs, timeout: float = 20.0) -> None:
    """Wait until every matched reader acknowledged what ``pubs`` published so far.

    ``get_subscription_count()`` is the writer's side of the match; the reader may match the
    writer a little later and then misses what was published before (volatile durability).
    An acknowledgement proves both sides.  Fast DDS acknowledges on its heartbeat (~3 s), so
    the publishers are waited for in parallel, once per test.
    """
    from rclpy.duration import Duration

    results: list[bool] = []
    threads = [threading.Thread(target=lambda p=p: results.append(p.wait_for_all_acked(Duration(seconds=timeout))))
               for p in pubs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout + 5)
    assert results == [True] * len(pubs), f"not acknowledged within {timeout} s: {[p.topic_name for p in pubs]}"


def wait_matched(pub, n: int, nodes_: Nodes, topic: str, timeout: float = UP_TIMEOUT_S) -> None:
    poll(lambda: pub.get_subscription_count() >= n, timeout,
         lambda: f"{n} subscriptions on {topic} (have {pub.get_subscription_count()})\n{nodes_.logs()}",
         alive=nodes_.check_alive)


# ============================================================ 1. controller killed mid-run
COMMAND_TIMEOUT_S = 0.3
#: Slack on top of command_timeout_s + one diagnostics period for the 0 V to be *reported*.
REPORT_SLACK_S = 4.0


def _applied(st: Status) -> tuple[float, float]:
    return st.num("applied_pitch_v"), st.num("applied_yaw_v")


def _timeline(statuses: list[Status], t0: float) -> str:
    keys = ("steps", "command_timeouts", "deadline_misses", "command_age_s", "applied_pitch_v", "applied_yaw_v",
            "steps_per_wall_s", "state")
    return "\n".join(f"  {st.rx - t0:+7.3f} s " + " ".join(f"{k}={st.values.get(k)}" for k in keys) for st in statuses)


def test_controller_killed_plant_applies_zero_then_loop_resumes(nodes: Nodes, probe: Probe, tmp_path: Path) -> None:
    # With 0 V the helicopter falls and would leave the paper's +-90 deg pitch bound in ~1 s,
    # which ends the run; the bounds are widened so that the plant keeps stepping.  Arming is
    # not what this test is about (arm_samples: 0, engage at once): on a slow host with the
    # other worker's graph running, 50 consecutive answers within 5 ms did not come in 30 s.
    params = graph_params(tmp_path, "lqr", plant=dict(
        autostart=True, wait_for_subscribers=1, command_timeout_s=COMMAND_TIMEOUT_S, command_timeout_action="zero",
        position_limit_deg=[720.0, 7200.0], velocity_limit_deg_s=[1.0e4, 1.0e4], arm_samples=0))
    pfile = nodes.params_file(params)
    for name in ("plant_sim", "reference", "fault_injector"):
        nodes.start(name, pfile)
    ctrl = nodes.start("lqr_controller", pfile)

    def closed_loop() -> Status | None:
        hist = probe.history("heli/plant_sim")
        c = probe.latest("heli/lqr_controller")
        if len(hist) < 2 or c is None:
            return None
        prev, st = hist[-2:]
        if (st.values.get("state") != "running" or st.num("steps") < 2 * RATE_HZ or c.num("steps") < RATE_HZ
                or not st.num("command_age_s") < 0.1 or _applied(st) == (0.0, 0.0)
                or st.num("command_timeouts") != prev.num("command_timeouts")
                or st.num("steps") - prev.num("steps") < RATE_HZ / 2):
            return None
        return st

    # 1. the loop runs: the plant has stepped >= 2 s, the last second with fresh, non-zero
    #    commands and no command timeout
    before = poll(closed_loop, UP_TIMEOUT_S + 10,
                  lambda: f"a running closed loop; last plant status {probe.latest('heli/plant_sim')}\n{nodes.logs()}",
                  alive=nodes.check_alive)
    timeouts0 = before.num("command_timeouts")

    # 2. SIGKILL the controller by PID
    t_kill = time.monotonic()
    os.kill(ctrl.proc.pid, signal.SIGKILL)
    assert ctrl.proc.wait(timeout=10) == -signal.SIGKILL

    def zero_applied(since: float) -> Status | None:
        st = probe.latest("heli/plant_sim", since)
        if st is not None and _applied(st) == (0.0, 0.0) and st.num("command_timeouts") > timeouts0:
            return st
        return None

    limit = COMMAND_TIMEOUT_S + DIAG_PERIOD_S + REPORT_SLACK_S
    zero = poll(lambda: zero_applied(t_kill), limit + 5.0,
                lambda: f"0 V after the kill; plant statuses since: {probe.history('heli/plant_sim', t_kill)}",
                alive=lambda: nodes.check_alive(ctrl))
    report_delay = zero.rx - t_kill
    assert report_delay <= limit, f"0 V reported {report_delay:.3f} s after the kill; plant statuses (time from " \
        f"the kill):\n{_timeline(probe.history('heli/plant_sim', t_kill - 3.0), t_kill)}"
    # The command it last got is older than the timeout, and the plant is still stepping.
    assert zero.num("command_age_s") > COMMAND_TIMEOUT_S, zero
    assert zero.values["state"] == "running", zero
    # It keeps stepping with 0 V (one timeout per step) until a controller is back.
    later = poll(lambda: (lambda s: s if s and s.num("steps") > zero.num("steps") else None)(
        probe.latest("heli/plant_sim", zero.rx + 1e-6)), 10.0, "a second plant status after the timeout",
        alive=lambda: nodes.check_alive(ctrl))
    assert _applied(later) == (0.0, 0.0), later
    assert later.num("command_timeouts") - zero.num("command_timeouts") >= later.num("steps") - zero.num("steps") - 2

    # 3. restart the controller (same params file): the loop resumes
    t_restart = time.monotonic()
    ctrl2 = nodes.start("lqr_controller", pfile, log_dir=tmp_path / "logs_restart")

    def resumed() -> Status | None:
        st = probe.latest("heli/plant_sim", t_restart)
        c = probe.latest("heli/lqr_controller", t_restart)
        if (st is not None and c is not None and c.num("steps") > 0 and st.num("command_age_s") < 0.1
                and _applied(st) != (0.0, 0.0) and st.values.get("state") == "running"):
            return st
        return None

    # The killed controller's DDS participant stays in the others' discovery until its lease
    # runs out (20 s in Fast DDS).  In one CI run on a slow, loaded host the restarted one sent
    # no command for the whole 30 s; the cause is not known, so the wait covers the lease too,
    # and the message shows the controller's own statuses (did it get states at all?).
    back = poll(resumed, UP_TIMEOUT_S + KILLED_LEASE_S,
                lambda: f"the loop to resume; plant statuses since restart: {probe.history('heli/plant_sim', t_restart)}"
                        f"\ncontroller statuses since restart: {probe.history('heli/lqr_controller', t_restart)}"
                        f"\n{nodes.logs()}", alive=lambda: nodes.check_alive(ctrl))
    # ... and is closed again: a whole status period with fresh commands and no command timeout
    # (polled for: on a loaded machine a stall right after the restart may still time out).
    def clean_second() -> bool:
        hist = probe.history("heli/plant_sim", back.rx)
        return any(b.num("command_timeouts") == a.num("command_timeouts") and b.num("steps") > a.num("steps")
                   and b.num("command_age_s") < 0.1 and _applied(b) != (0.0, 0.0) for a, b in zip(hist, hist[1:]))

    poll(clean_second, 60.0, lambda: "a second without command timeouts after the restart:\n"
         + _timeline(probe.history("heli/plant_sim", back.rx), t_restart), alive=lambda: nodes.check_alive(ctrl))

    # Between the kill and the restart no command can arrive: once the plant has timed out
    # after its last command, it stays at 0 V.  "After its last command": more timeouts than
    # any status that still had a fresh command (a transient timeout before the kill, under
    # load, is not one).  Not asserted by command age alone: a status is a snapshot, and a
    # plant stalled by a loaded machine can report an old age before its next step.
    before_restart = [st for st in probe.history("heli/plant_sim") if st.rx < t_restart]
    base = max(st.num("command_timeouts") for st in before_restart if st.num("command_age_s") < COMMAND_TIMEOUT_S)
    timed_out = [st for st in before_restart if st.rx >= t_kill and st.num("command_timeouts") > base]
    assert zero in timed_out
    for st in timed_out:
        assert _applied(st) == (0.0, 0.0), _timeline(before_restart, t_kill)
    assert ctrl2.proc.poll() is None
    # When the first 0 V step came: the timeout steps so far at the plant's mean step rate
    # before the status (an estimate; the status itself comes once a second).
    onset = zero.num("command_age_s") - (zero.num("command_timeouts") - timeouts0) / zero.num("steps_per_wall_s")
    print(f"\n0 V reported {report_delay:.3f} s after the kill (command age then {zero.values['command_age_s']} s, "
          f"first 0 V step ~{onset:.3f} s after the last command); loop resumed {back.rx - t_restart:.3f} s after "
          f"the restart")


# ============================================================ 2. input guards
def _voltage(effort, names=tp.JOINT_NAMES, ns: int = 0) -> JointState:
    msg = JointState()
    msg.header.stamp, msg.header.frame_id = m.stamp(ns), TAG
    msg.name, msg.effort = list(names), [float(v) for v in effort]
    return msg


def _state(position=(0.05, -0.1), velocity=(0.0, 0.0), names=tp.JOINT_NAMES, ns: int = 0) -> JointState:
    msg = JointState()
    msg.header.stamp, msg.header.frame_id = m.stamp(ns), TAG
    msg.name = list(names)
    msg.position, msg.velocity = [float(v) for v in position], [float(v) for v in velocity]
    return msg


def _reference(positions=(0.1, 0.2), velocities=(0.0, 0.0), accelerations=(0.0, 0.0), names=tp.JOINT_NAMES,
               n_points: int = 1, ns: int = 0) -> JointTrajectory:
    msg = JointTrajectory()
    msg.header.stamp, msg.header.frame_id = m.stamp(ns), TAG
    msg.joint_names = list(names)
    msg.points = [JointTrajectoryPoint(positions=[float(v) for v in positions],
                                       velocities=[float(v) for v in velocities],
                                       accelerations=[float(v) for v in accelerations]) for _ in range(n_points)]
    return msg


BAD_VOLTAGES = [
    _voltage([NAN, 0.0]), _voltage([0.0, INF]), _voltage([-INF, 1.0]), _voltage([1.0]), _voltage([1.0, 2.0, 3.0]),
    _voltage([]), _voltage([1.0, 2.0], names=["pitch", "roll"]),
]
BAD_STATES = [
    _state(position=[NAN, 0.0]), _state(velocity=[0.0, INF]), _state(position=[-INF, 0.0]), _state(position=[0.1]),
    _state(velocity=[0.0, 0.0, 0.0]), _state(velocity=[]), _state(names=["yaw", "pitch"]),
]
BAD_REFERENCES = [
    _reference(positions=[NAN, 0.0]), _reference(velocities=[INF, 0.0]), _reference(accelerations=[0.0, -INF]),
    _reference(accelerations=[0.0]), _reference(positions=[0.1, 0.2, 0.3]), _reference(names=["pitch", "roll"]),
    _reference(n_points=0), _reference(n_points=2),
]
BAD_CLOCKS = [Clock(clock=Time(sec=1, nanosec=1_000_000_000)), Clock(clock=Time(sec=0, nanosec=4_294_967_295))]
CONTROLLERS = ("adaptive_controller", "lqr_controller")


def _non_finite_in(topic: str, msg) -> list[str]:
    """Descriptions of the non-finite values in an output message (empty if none)."""
    bad = []
    if isinstance(msg, JointState):
        for f in ("position", "velocity", "effort"):
            if not all(math.isfinite(v) for v in getattr(msg, f)):
                bad.append(f"{topic} {f} {list(getattr(msg, f))}")
    elif isinstance(msg, JointTrajectory):
        for p in msg.points:
            for f in ("positions", "velocities", "accelerations", "effort"):
                if not all(math.isfinite(v) for v in getattr(p, f)):
                    bad.append(f"{topic} point {f} {list(getattr(p, f))}")
    elif isinstance(msg, DiagnosticArray):  # values are text; `end_s: inf` means "no end" (heli_faults)
        for st in msg.status:
            for kv in st.values:
                v = kv.value.lower()
                if "nan" in v or ("inf" in v and kv.key != "end_s"):
                    bad.append(f"{topic} {st.name} {kv.key}={kv.value}")
    return bad


def test_input_guards_reject_and_count_bad_messages_and_outputs_stay_finite(nodes: Nodes, probe: Probe,
                                                                          tmp_path: Path) -> None:
    params = graph_params(tmp_path, "lqr")  # autostart false: the plant never starts
    params["adaptive_controller"] = graph_params(tmp_path, "adaptive")["adaptive_controller"]
    # This test publishes beside the graph's writers: the recorder records (and checks) what
    # arrives instead of stopping at the first foreign writer.
    params["recorder"]["ros__parameters"]["foreign_publishers"] = "record"
    pfile = nodes.params_file(params)
    names = ("plant_sim", "reference", "fault_injector", *CONTROLLERS, "recorder")
    children = {name: nodes.start(name, pfile) for name in names}

    outputs = {tp.JOINT_STATES: JointState, tp.REFERENCE: JointTrajectory, tp.VOLTAGE_CMD: JointState,
               tp.VOLTAGE_APPLIED: JointState, tp.CONTROLLER_STATE: JointState, tp.FAULT_STATE: DiagnosticArray}
    for topic, typ in outputs.items():
        probe.watch(topic, typ, QOS_STATUS if typ is DiagnosticArray or topic == tp.CONTROLLER_STATE else QOS_LOOP)
    pubs = {tp.VOLTAGE_APPLIED: probe.node.create_publisher(JointState, tp.VOLTAGE_APPLIED, QOS_LOOP),
            tp.VOLTAGE_CMD: probe.node.create_publisher(JointState, tp.VOLTAGE_CMD, QOS_LOOP),
            tp.JOINT_STATES: probe.node.create_publisher(JointState, tp.JOINT_STATES, QOS_LOOP),
            tp.REFERENCE: probe.node.create_publisher(JointTrajectory, tp.REFERENCE, QOS_LOOP),
            tp.CLOCK: probe.node.create_publisher(Clock, tp.CLOCK, QOS_LOOP)}
    # Subscribers each publisher must be matched with: the nodes (+ recorder) + the probe's own monitor.
    need = {tp.VOLTAGE_APPLIED: 3, tp.VOLTAGE_CMD: 3, tp.JOINT_STATES: 4, tp.REFERENCE: 4,
            tp.CLOCK: 2}  # reference and recorder: the use_sim_time nodes' clocks follow their samples' stamps
    for topic, pub in pubs.items():
        wait_matched(pub, need[topic], nodes, topic)
        infos = probe.node.get_subscriptions_info_by_topic(topic)
        assert len(infos) == need[topic], (topic, sorted(i.node_name for i in infos))  # no stranger on this domain
    for name in names[:-1]:
        poll(lambda: probe.latest(f"heli/{name}"), UP_TIMEOUT_S, f"the first heli/{name} status", alive=nodes.check_alive)
    # The nodes' publishers reach the probe's monitor (their outputs are counted below); each
    # topic also has the probe's own publisher.  (Whether node A's writer has matched node B's
    # reader cannot be seen from here, so node-to-node traffic is not counted exactly.)
    monitor = {s.topic_name: s for s in probe.node.subscriptions}
    for topic, n_pub in ((tp.VOLTAGE_CMD, 3), (tp.VOLTAGE_APPLIED, 2), (tp.REFERENCE, 2), (tp.CONTROLLER_STATE, 2)):
        poll(lambda: monitor[topic].get_publisher_count() >= n_pub, UP_TIMEOUT_S, f"the publishers of {topic}",
             alive=nodes.check_alive)

    def send(topic: str, msgs) -> None:
        # Reliable, depth 10 >= any burst here, every reader matched: nothing is lost.  (No
        # wait_for_all_acked: it waits for Fast DDS's heartbeat period, ~3 s per call.)
        for msg in msgs:
            pubs[topic].publish(msg)

    # Bad input on every subscribed topic: the first of each, acknowledged by every reader (so
    # both sides of every match are up), then the rest.
    bad_inputs = {tp.VOLTAGE_APPLIED: BAD_VOLTAGES, tp.VOLTAGE_CMD: BAD_VOLTAGES, tp.JOINT_STATES: BAD_STATES,
           tp.REFERENCE: BAD_REFERENCES, tp.CLOCK: BAD_CLOCKS}
    for topic, msgs in bad_inputs.items():
        send(topic, msgs[:1])
    wait_acked(*pubs.values())
    for topic, msgs in bad_inputs.items():
        send(topic, msgs[1:])
    # Good input too: it is not counted, and it makes every node publish something.
    send(tp.CLOCK, [m.clock(1_000_000_000)])  # -> one reference at t = 1 s
    s2, s3 = 2_000_000_000, 2_000_000_000 + PERIOD_NS
    cmds = probe.messages[tp.VOLTAGE_CMD]

    def commands(ns: int) -> list[JointState]:
        return [msg for _, msg in list(cmds) if msg.header.frame_id != TAG and m.stamp_ns(msg.header.stamp) == ns]

    # A state and its reference (the controller pairs them whichever arrives first).
    send(tp.REFERENCE, [_reference(ns=s2)])
    send(tp.JOINT_STATES, [_state(ns=s2)])
    poll(lambda: len(commands(s2)) >= 2, 15.0, "both controllers' commands for a valid state", alive=nodes.check_alive)
    # Finite but huge: the control law overflows; the controller must command 0 V, not NaN / Inf.
    send(tp.REFERENCE, [_reference(ns=s3)])
    send(tp.JOINT_STATES, [_state(position=(1e308, -1e308), velocity=(1e308, 1e308), ns=s3)])
    poll(lambda: len(commands(s3)) >= 2, 15.0, "both controllers' commands for a huge state", alive=nodes.check_alive)
    assert [list(msg.effort) for msg in commands(s3)] == [[0.0, 0.0], [0.0, 0.0]]
    t_last = time.monotonic()

    nv, ns_, nr, nc = len(BAD_VOLTAGES), len(BAD_STATES), len(BAD_REFERENCES), len(BAD_CLOCKS)
    expected = {
        "heli/plant_sim": {"rejected__heli_voltage_applied": nv, "rejected_total": nv, "steps": 0},
        "heli/fault_injector": {"rejected__heli_voltage_cmd": nv, "rejected_total": nv, "non_finite": 0},
        "heli/reference": {"rejected__clock": nc, "rejected_total": nc, "published": 1, "non_finite": 0},
        **{f"heli/{c}": {"rejected__heli_joint_states": ns_, "rejected__heli_reference": nr,
                         "rejected_total": ns_ + nr, "steps": 1, "non_finite": 1} for c in CONTROLLERS},
    }

    def diag_matches() -> bool:
        for name, want in expected.items():
            st = probe.latest(name)
            if st is None or any(st.values.get(k) != str(v) for k, v in want.items()):
                return False
        return True

    poll(diag_matches, 60.0, lambda: "the rejection counters; latest: " + "; ".join(
        f"{n}: { {k: (probe.latest(n) or Status(0, '', 0, '', {})).values.get(k) for k in w} }"
        for n, w in expected.items()), alive=nodes.check_alive)
    for name in expected:
        assert probe.latest(name).level == int.from_bytes(m.WARN, "little")  # rejected_total > 0: WARN

    # A fault-injector status from well after the last command: its count is final.
    fi = poll(lambda: probe.latest("heli/fault_injector", t_last + 1.5), 10.0, "a late fault_injector status",
              alive=nodes.check_alive)
    forwarded = int(fi.values["commands"])  # of the 4 commands (if its reader had matched them all)
    # Nothing non-finite on any output topic (the probe's own inputs carry TAG and are skipped).
    seen = {topic: [msg for _, msg in list(probe.messages[topic])
                    if not (hasattr(msg, "header") and msg.header.frame_id == TAG)] for topic in outputs}
    bad = [b for topic, msgs in seen.items() for msg in msgs for b in _non_finite_in(topic, msg)]
    assert not bad, bad
    assert (len(seen[tp.REFERENCE]), len(seen[tp.VOLTAGE_CMD]), len(seen[tp.CONTROLLER_STATE])) == (1, 4, 2), \
        {t: len(v) for t, v in seen.items()}
    assert len(seen[tp.VOLTAGE_APPLIED]) == forwarded <= 4
    # No fault is active before 5 s: u_f = u, stamp for stamp.
    sent = {(m.stamp_ns(c.header.stamp), tuple(c.effort)) for c in seen[tp.VOLTAGE_CMD]}
    assert all((m.stamp_ns(a.header.stamp), tuple(a.effort)) in sent for a in seen[tp.VOLTAGE_APPLIED])
    assert not seen[tp.JOINT_STATES]  # the plant was never started

    # Every node survived; the recorder rejects the invalid clocks (the only invalid stamps) too.
    nodes.check_alive()
    nodes.graph.stop()
    assert {c.name: c.returncode for c in nodes.graph.children} == {n: 0 for n in names}, nodes.logs()
    assert f"messages, {nc} rejected" in children["recorder"].log.read_text(), children["recorder"].tail(5)


# ============================================================ 3. invalid params files
INVALID = [
    ("plant_sim", {"omega": [1.0, 0.0]}, "plant_sim.omega"),
    ("adaptive_controller", {"k1": [25.0, -1.0]}, "adaptive_controller.k1"),
    ("adaptive_controller", {"lambda": 1e-300}, "adaptive_controller.lambda"),  # lambda^2 underflows
    ("adaptive_controller", {"theta_hat0": 1e306}, "adaptive_controller.theta_hat0"),  # with lambda 0.01
    ("lqr_controller", {"r": [1.0, 0.0]}, "lqr_controller.r"),
    ("reference", {"amplitude_deg": [10.0]}, "reference.amplitude_deg"),
    ("fault_injector", {"faults": {"x": {"type": "nonsense"}}}, "fault_injector.faults.x.type"),
    ("recorder", {"compression": "rar"}, "recorder.compression"),
]


def test_invalid_params_file_exits_2_naming_the_parameter(nodes: Nodes, tmp_path: Path) -> None:
    from heli_2dof.ros.launcher import node_command

    base = graph_params(tmp_path, "lqr")
    base["adaptive_controller"] = graph_params(tmp_path, "adaptive")["adaptive_controller"]
    runs = []
    for i, (exe, change, text) in enumerate(INVALID):
        params = {exe: {"ros__parameters": {**base[exe]["ros__parameters"], **change}}}
        runs.append((exe, text, nodes.params_file(params, f"bad_{i}_{exe}.yaml")))
    unparsable = tmp_path / "unparsable.yaml"
    unparsable.write_text("plant_sim:\n  ros__parameters: {omega: [1.0,\n")
    runs += [(exe, "", unparsable) for exe in ("plant_sim", "recorder")]
    # In parallel (each is a short-lived process), output to files, not pipes.
    procs = []
    for i, (exe, text, pfile) in enumerate(runs):
        out = open(tmp_path / f"run{i}.err", "wb")  # noqa: SIM115 - closed below
        procs.append((exe, text, pfile, out, subprocess.Popen(node_command(exe) + ["--ros-args", "--params-file", str(pfile)],
                                                              env=nodes.env, stdout=out, stderr=out,
                                                              stdin=subprocess.DEVNULL)))
    try:
        for exe, text, pfile, out, proc in procs:
            try:
                rc = proc.wait(timeout=60)
            finally:
                out.close()
            err = Path(out.name).read_text(errors="replace")
            assert rc == 2, (exe, pfile.name, rc, err)
            if text:
                lines = [ln for ln in err.splitlines() if ln.startswith("error: ")]
                assert len(lines) == 1 and lines[0].startswith(f"error: {text}:"), (exe, err)
            else:
                assert "error:" in err and "params file" in err, (exe, err)
    finally:
        for *_, out, proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)
            out.close()
    assert not (tmp_path / "bag").exists()  # the recorder created no bag


def test_a_node_exits_0_when_ctrl_c_repeats_during_its_shutdown(nodes: Nodes, tmp_path: Path) -> None:
    """Ctrl-C at a terminal reaches every process of the group, and ``ros2 launch`` forwards a
    second SIGINT: a node signalled again while it closes still exits 0, and says nothing."""
    from heli_2dof.ros.launcher import node_command

    pfile = nodes.params_file(graph_params(tmp_path, "lqr"), "params.yaml")
    for exe in ("plant_sim", "fault_injector"):
        log = tmp_path / f"{exe}.log"
        with open(log, "wb") as out:
            proc = subprocess.Popen(node_command(exe) + ["--ros-args", "--params-file", str(pfile)], env=nodes.env,
                                    stdout=out, stderr=out, stdin=subprocess.DEVNULL)
        try:
            poll(lambda: b"INFO" in log.read_bytes(), UP_TIMEOUT_S, f"{exe} to log that it is up",
                 alive=lambda: None if proc.poll() is None else pytest.fail(log.read_text(errors="replace")))
            deadline = time.monotonic() + 60
            while proc.poll() is None and time.monotonic() < deadline:  # SIGINT every 10 ms until it exits
                proc.send_signal(signal.SIGINT)
                time.sleep(0.01)
            rc = proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        text = log.read_text(errors="replace")
        assert rc == 0, (exe, rc, text)
        assert "Traceback" not in text and "error" not in text.lower(), (exe, text)


# ============================================================ the reference's preview
@pytest.mark.parametrize("preview", [True, False])
def test_reference_answers_each_clock_and_previews_the_next_sample(nodes: Nodes, probe: Probe, tmp_path: Path,
                                                                    preview: bool) -> None:
    """With ``preview`` the reference of the next sample goes out with each /clock, stamped
    with the clock plus the shortest step seen; a clock already answered ahead is not answered
    again, a repeated clock is (with its preview).  Without it, each clock gets its own."""
    from heli_reference.references import reference_from_config

    params = graph_params(tmp_path)
    params["reference"]["ros__parameters"]["preview"] = preview
    nodes.start("reference", nodes.params_file(params))
    clock_pub = probe.node.create_publisher(Clock, tp.CLOCK, QOS_LOOP)
    refs = probe.watch(tp.REFERENCE, JointTrajectory)
    wait_matched(clock_pub, 1, nodes, tp.CLOCK)
    poll(lambda: refs.get_publisher_count() >= 1, UP_TIMEOUT_S, "the reference's publisher", alive=nodes.check_alive)
    # Sample 0 until its reference comes back (both matches are up; a repeat of sample 0, as in
    # arming, changes nothing in the node), then the sequence.
    deadline = time.monotonic() + UP_TIMEOUT_S
    while not probe.messages[tp.REFERENCE]:
        assert time.monotonic() < deadline, "no reference for /clock 0"
        nodes.check_alive()
        clock_pub.publish(m.clock(0))
        time.sleep(0.2)
    time.sleep(0.5)
    probe.messages[tp.REFERENCE].clear()
    P = PERIOD_NS
    clocks = [0, P, 2 * P, 2 * P, 4 * P]  # sample 0 again, a repeat of sample 2 (a resend), a skip
    for ns in clocks:
        clock_pub.publish(m.clock(ns))
    # preview: 0 (no step seen yet) | P and 2P ahead | 3P ahead | 2P, 3P again | 4P, 5P ahead
    want = [0, P, 2 * P, 3 * P, 2 * P, 3 * P, 4 * P, 5 * P] if preview else clocks
    got = poll(lambda: (lambda ms: ms if len(ms) >= len(want) else None)(list(probe.messages[tp.REFERENCE])),
               15.0, lambda: f"{len(want)} references (have {len(probe.messages[tp.REFERENCE])})",
               alive=nodes.check_alive)
    time.sleep(0.5)  # nothing more comes
    msgs = [msg for _, msg in list(probe.messages[tp.REFERENCE])]
    assert [m.stamp_ns(msg.header.stamp) for msg in msgs] == want
    reference = reference_from_config(load_config(PAPER)["reference"], "reference")
    for msg in msgs:  # each the reference at its own stamp, as heli sim evaluates it
        yd, yd1, yd2 = reference(m.stamp_ns(msg.header.stamp) * 1e-9)
        point = msg.points[0]
        assert list(point.positions) == [float(v) for v in yd]
        assert list(point.velocities) == [float(v) for v in yd1]
        assert list(point.accelerations) == [float(v) for v in yd2]
    assert got


# ============================================================ 4. runtime gain changes
def _wait_future(fut, timeout: float, what: str):
    poll(fut.done, timeout, what)
    return fut.result()


def test_runtime_gain_change_adaptive_controller(nodes: Nodes, probe: Probe, tmp_path: Path) -> None:
    from rclpy.parameter import Parameter, parameter_value_to_python
    from rclpy.parameter_client import AsyncParameterClient

    from heli_2dof.sim.scenario import build_controller
    from heli_controller.base import RefSample
    from heli_reference.references import reference_from_config

    # A long state timeout: this test answers one state at a time, at its own pace.
    pfile = nodes.params_file(graph_params(tmp_path, "adaptive", ctrl=dict(state_timeout_s=60.0)))
    nodes.start("adaptive_controller", pfile)
    state_pub = probe.node.create_publisher(JointState, tp.JOINT_STATES, QOS_LOOP)
    ref_pub = probe.node.create_publisher(JointTrajectory, tp.REFERENCE, QOS_LOOP)
    cmd_sub = probe.watch(tp.VOLTAGE_CMD, JointState)
    wait_matched(state_pub, 1, nodes, tp.JOINT_STATES)
    wait_matched(ref_pub, 1, nodes, tp.REFERENCE)
    poll(lambda: cmd_sub.get_publisher_count() >= 1, UP_TIMEOUT_S, "the controller's command publisher",
         alive=nodes.check_alive)

    # The reference computation: the controller of `heli sim` (same config, same period).
    cfg = load_config(PAPER)
    h = PERIOD_NS * 1e-9
    ours = build_controller(cfg, "adaptive", h)
    c = ours.initial_state()
    reference = reference_from_config(cfg["reference"], "reference")
    k2_new = [30.0, 60.0]

    def step(k: int) -> tuple[np.ndarray, np.ndarray, tuple]:
        """Send sample k to the node; return (its command, ours, the inputs of our step)."""
        nonlocal c
        ns = k * PERIOD_NS
        t = ns * 1e-9
        yd, yd1, yd2 = reference(t)
        y = np.array([0.02 * math.sin(3 * t) + 0.01 * k, -0.03 * math.cos(2 * t), 0.1 - 0.01 * k, 0.05])
        ref_pub.publish(m.reference(ns, yd, yd1, yd2))
        state_pub.publish(m.joint_state(ns, y[:2], y[2:]))
        if k == 0:
            wait_acked(ref_pub, state_pub)  # the controller's readers have matched our writers
        inputs = (t, y, RefSample(np.asarray(yd), np.asarray(yd1), np.asarray(yd2)), c)
        u_ref, c = ours.step(*inputs, h)
        got = poll(lambda: [msg for _, msg in list(probe.messages[tp.VOLTAGE_CMD])
                            if m.stamp_ns(msg.header.stamp) == ns], 15.0, f"the command of sample {k}",
                   alive=nodes.check_alive)
        assert len(got) == 1
        return np.array(got[0].effort), u_ref, inputs

    for k in range(3):
        u_node, u_ref, _ = step(k)
        assert np.array_equal(u_node, u_ref), (k, u_node, u_ref)

    client = AsyncParameterClient(probe.node, "adaptive_controller")
    assert client.wait_for_services(timeout_sec=UP_TIMEOUT_S)

    def call(make, what: str):
        # A first service call can be lost while the response path is still being matched: retry.
        for _ in range(3):
            fut = make()
            try:
                return _wait_future(fut, 10.0, what)
            except AssertionError:
                nodes.check_alive()
        raise AssertionError(f"no answer to {what}")

    def get(name: str):
        res = call(lambda: client.get_parameters([name]), f"get {name}")
        return list(parameter_value_to_python(res.values[0]))

    k1_before = get("k1")
    # A valid change: accepted, and applied at the next control step.
    res = call(lambda: client.set_parameters([Parameter("k2", value=k2_new)]), "set k2")
    assert res.results[0].successful, res.results[0].reason
    assert get("k2") == k2_new
    ours.set_gains(k2=list(k2_new))  # as the node applies it (ctrl.set_gains(**changes))
    unchanged = build_controller(cfg, "adaptive", h)  # what the node would command without the change
    for k in range(3, 6):
        u_node, u_ref, inputs = step(k)
        assert np.array_equal(u_node, u_ref), (k, u_node, u_ref)
        if k == 3:  # the change made a difference: K2 enters the command directly (eq. 18)
            u_old, _ = unchanged.step(*inputs, h)
            assert not np.allclose(u_node, u_old), (u_node, u_old)
    poll(lambda: (lambda s: s and s.values.get("gain_updates") == "1" and s.values.get("pending_gain_changes") == "0")(
        probe.latest("heli/adaptive_controller")), 10.0, "gain_updates == 1", alive=nodes.check_alive)

    # An invalid change: refused with a reason naming k1; nothing changes, the node keeps running.
    res = call(lambda: client.set_parameters([Parameter("k1", value=[1.0, -1.0])]), "set k1")
    assert not res.results[0].successful
    assert "k1" in res.results[0].reason, res.results[0].reason
    assert get("k1") == k1_before
    assert get("k2") == k2_new
    t_refused = time.monotonic()
    for k in range(6, 9):
        u_node, u_ref, _ = step(k)
        assert np.array_equal(u_node, u_ref), (k, u_node, u_ref)
    st = poll(lambda: probe.latest("heli/adaptive_controller", t_refused + 0.05), 10.0, "a status after the refusal",
              alive=nodes.check_alive)
    assert st.values["gain_updates"] == "1" and st.values["pending_gain_changes"] == "0", st
    assert st.values["steps"] == "9" and st.values["state_timeouts"] == "0", st
    print(f"\nrefused: {res.results[0].reason}")


# ============================================================ 5. SIGINT to `heli run`










def test_sigint_to_heli_run_stops_the_graph_and_closes_the_bag(heli_run, probe: Probe, tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader as RosbagsReader
    from rosbags.typesys import Stores, get_typestore

    bag = tmp_path / "run_bag"
    probe.watch(tp.JOINT_STATES, JointState)
    states = probe.messages[tp.JOINT_STATES]
    # Wide state bounds: on a loaded machine the first commands can come later than the ~1.1 s
    # in which 0 V lets the pitch fall out of the paper's +-90 deg, and then the run would end
    # (state_bounds) before the SIGINT.  This test is about the SIGINT, not about tracking.
    proc, log = heli_run("--config", PAPER, "--controller", "lqr", "--realtime", "--rate", "200", "--duration", "60",
                         "--bag", str(bag), "--domain-id", os.environ["ROS_DOMAIN_ID"],
                         "--set", "plant_sim.position_limit_deg=[720.0,7200.0]",
                         "--set", "plant_sim.velocity_limit_deg_s=[10000.0,10000.0]")

    def up() -> bool:
        assert proc.poll() is None, f"heli run exited early ({proc.returncode}):\n{log.read_text(errors='replace')}"
        return len(states) >= 2 * RATE_HZ and any(bag.glob("*.mcap"))  # the plant has run >= 2 s

    poll(up, UP_TIMEOUT_S + 15, lambda: f"the run to be under way ({len(states)} states seen)\n"
                                        f"{log.read_text(errors='replace')}")
    kids = child_pids(proc.pid)
    cmdlines = " | ".join(proc_cmdline(pid) for pid in kids)
    # heli run's default: the loop's nodes in one container, the recorder alone.
    for exe in ("recorder", "heli_container", "--nodes plant_sim,reference,fault_injector,lqr_controller"):
        assert exe in cmdlines, (exe, cmdlines)
    assert len(kids) == 2, cmdlines

    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGINT)  # heli run's PID only, not its process group
    rc = proc.wait(timeout=30)
    took = time.monotonic() - t0
    out = log.read_text(errors="replace")
    assert rc == 130, (rc, out)
    assert "interrupted" in out, out
    left = {pid: proc_cmdline(pid) for pid, st in kids.items() if proc_alive(pid, st)}
    assert not left, left

    assert (bag / "metadata.yaml").is_file(), list(bag.iterdir())
    store = get_typestore(Stores.ROS2_JAZZY)
    with RosbagsReader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == tp.JOINT_STATES]
        assert conns and conns[0].msgtype == "sensor_msgs/msg/JointState"
        n = sum(c.msgcount for c in conns)
        assert n > 0
        decoded = [store.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
        diag = [c for c in reader.connections if c.topic == tp.DIAGNOSTICS]
        runs = [st for c, _, raw in reader.messages(connections=diag)
                for st in store.deserialize_cdr(raw, c.msgtype).status if st.name == "heli/run"]
    assert len(decoded) == n and all(len(msg.position) == 2 for msg in decoded)
    # The plant reports the run it was cut out of as interrupted (best effort, but the
    # recorder is stopped last, so it sees it).
    assert runs and {kv.key: kv.value for kv in runs[-1].values}["status"] == "interrupted", runs[-1:]
    print(f"\nheli run exited {took:.2f} s after SIGINT; {n} joint states in the bag")


def test_node_params_give_the_controller_the_plants_model(tmp_path):
    """As heli sim: without its own param_set the controller knows the plant's nominal model."""
    cfg = apply_overrides(load_config(PAPER), ["plant_sim.param_set=quanser"])
    for section in ("adaptive_controller", "lqr_controller"):  # the packaged configs state it
        cfg[section].pop("param_set")
    for controller, node in (("adaptive", "adaptive_controller"), ("lqr_i", "lqr_controller")):
        p = node_params(cfg, controller, mode="lockstep", rate_hz=1000.0, duration_s=1.0, bag=tmp_path / "b",
                        overwrite=False)
        assert p[node]["ros__parameters"]["param_set"] == "quanser"
    cfg = apply_overrides(cfg, ["adaptive_controller.param_set=paper"])
    p = node_params(cfg, "adaptive", mode="lockstep", rate_hz=1000.0, duration_s=1.0, bag=tmp_path / "b",
                    overwrite=False)
    assert p["adaptive_controller"]["ros__parameters"]["param_set"] == "paper"  # its own choice wins


def test_a_stopped_recorder_holds_the_lockstep_plant_and_the_bag_stays_complete(heli_run, probe: Probe,
                                                                                 tmp_path: Path) -> None:
    """The recorder's process is stopped (SIGSTOP) in the middle of a lockstep run: the plant
    holds within ``recorder_window`` samples of the recorder's progress instead of running on
    (which overflowed the 1000-sample histories and lost samples), and resumes with it; the
    run completes with every sample in the bag (heli run checks it, else it exits 1)."""
    from heli_2dof.ros.launcher import RECORDER_WINDOW
    from test.helpers import plant_status

    bag = tmp_path / "held"
    # 10000 samples: ten 1000-sample histories, and room for a plant that ran on to pass the
    # 3000 samples beyond the stop (at 2000 or a few hundred later) before the run ends
    proc, log = heli_run("--config", PAPER, "--controller", "lqr", "--lockstep", "--rate", "1000",
                         "--duration", "10", "--bag", str(bag), "--domain-id", os.environ["ROS_DOMAIN_ID"])

    def plant() -> list[int]:
        return [int(s.values["steps"]) for s in list(probe.statuses) if s.name == "heli/plant_sim"]

    def steps() -> int:
        assert proc.poll() is None, f"heli run exited early ({proc.returncode}):\n{log.read_text(errors='replace')}"
        seen = plant()
        return seen[-1] if seen else -1

    poll(lambda: steps() >= 2000, UP_TIMEOUT_S + 60, lambda: f"the run to be under way\n{log.read_text()}")
    kids = child_pids(proc.pid)
    recorder = [pid for pid in kids if "heli_container" not in proc_cmdline(pid) and "recorder" in proc_cmdline(pid)]
    assert len(recorder) == 1, {pid: proc_cmdline(pid) for pid in kids}
    os.kill(recorder[0], signal.SIGSTOP)
    try:
        before = len(plant())
        # The baseline: the plant's first status sent after the stop (an older one may lag by a second).
        poll(lambda: len(plant()) > before and steps() >= 0, 30.0, "a plant status after the stop", interval=0.05)
        before = len(plant())
        at_stop = plant()[before - 1]

        def held_or_ran_on() -> bool:  # three statuses after the stop without a new step, or 3000 steps on
            after = plant()[before:]
            return steps() - at_stop >= 3000 or (len(after) >= 3 and len(set(after[-3:])) == 1)

        poll(held_or_ran_on, 60.0, "the plant to hold or to run on", interval=0.2)
        ran_on = steps() - at_stop
    finally:
        os.kill(recorder[0], signal.SIGCONT)
    assert ran_on < 3000, f"the plant ran {ran_on} samples on with the recorder stopped"
    rc = proc.wait(timeout=300)
    out = log.read_text(errors="replace")
    assert rc == 0, (ran_on, out)
    assert int(plant_status(bag)["recorder_waits"]) >= 1
    # It held within its window of what the recorder had written (the plant is never behind the recorder).
    assert ran_on <= RECORDER_WINDOW + 2, ran_on
