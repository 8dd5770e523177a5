"""Tests of the ``recorder`` node: the CDR stamp parser, and real recordings over DDS.

The multi-process tests start the ``recorder`` console script as its own process (loopback
DDS, the worker's private ROS_DOMAIN_ID from conftest.py), publish JointStates with known
stamps from an in-test node, end the recorder with SIGINT or SIGTERM, and read the bag with
heli_bag.BagReader and with the independent ``rosbags`` reader.
"""

from __future__ import annotations

import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Reader as RosbagsReader
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from heli_2dof.contract import messages as m
from heli_2dof.contract.topics import TYPES
from heli_2dof.ros.nodes.recorder import cdr_stamp_ns
from heli_bag import BagReader
from test.graphs import UP_TIMEOUT_S
from test.helpers import private_topic, recorder_command, ros_env, stop_process

pytestmark = pytest.mark.graph  # starts node processes that talk over DDS: `make test-graph`

T0_NS = 1_700_000_000_123_456_789  # far from zero: catches float truncation and sec overflow bugs
STEP_NS = 1_000_000
N_MSGS = 50
JS = "/heli/joint_states"


# ------------------------------------------------------------------------- stamp parser
def _joint_state(ns: int) -> JointState:
    return m.joint_state(ns, [0.1, -0.2], [1.0, 2.0])


def _trajectory(ns: int) -> JointTrajectory:
    msg = JointTrajectory()
    msg.header.stamp = m.stamp(ns)
    msg.header.frame_id = "base"
    msg.joint_names = ["pitch", "yaw"]
    msg.points = [JointTrajectoryPoint(positions=[0.1, 0.2], velocities=[0.0, 0.0], accelerations=[1.0, 1.0])]
    return msg


def _diagnostics(ns: int) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = m.stamp(ns)
    msg.status = [DiagnosticStatus(level=DiagnosticStatus.WARN, name="heli/x", message="m",
                                   values=[KeyValue(key="k", value="v")])]
    return msg


BUILDERS = {
    "JointState": _joint_state,
    "voltage": lambda ns: m.voltage(ns, [1.5, -2.5]),
    "controller_state": lambda ns: m.named_values(ns, {"theta_hat": 0.5, "kappa": 1.0}),
    "JointTrajectory": _trajectory,
    "reference": lambda ns: m.reference(ns, [0.1, 0.2], [0.0, 0.0], [0.0, 0.0]),
    "DiagnosticArray": _diagnostics,
    "Clock": m.clock,
}


@pytest.mark.parametrize("ns", [0, 1, 999_999_999, 1_000_000_000, T0_NS, (2**31 - 1) * 1_000_000_000 + 999_999_999])
@pytest.mark.parametrize("kind", sorted(BUILDERS))
def test_cdr_stamp_ns_reads_header_stamp(kind: str, ns: int) -> None:
    assert cdr_stamp_ns(serialize_message(BUILDERS[kind](ns))) == ns


def test_cdr_stamp_ns_big_endian_and_memoryview() -> None:
    le = serialize_message(Clock(clock=Time(sec=7, nanosec=8)))
    assert cdr_stamp_ns(memoryview(le)) == 7_000_000_008
    be = b"\x00\x00\x00\x00" + (7).to_bytes(4, "big") + (8).to_bytes(4, "big")
    assert cdr_stamp_ns(be) == 7_000_000_008


@pytest.mark.parametrize("data, match", [
    (b"", "too short"),
    (b"\x00\x01\x00\x00\x01\x00\x00\x00", "too short"),
    (b"\x00\x07\x00\x00" + bytes(8), "encapsulation"),
    (b"\x00\x01\x00\x00" + (1).to_bytes(4, "little") + (10**9).to_bytes(4, "little"), "nanosec"),
    (b"\x00\x01\x00\x00" + (-1).to_bytes(4, "little", signed=True) + bytes(4), "negative"),
])
def test_cdr_stamp_ns_rejects_bad_data(data: bytes, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        cdr_stamp_ns(data)


# ---------------------------------------------------------------- recorder over DDS








@dataclass
class RecorderProcess:
    proc: subprocess.Popen
    bag: Path
    log_path: Path

    def log(self) -> str:
        """Everything the recorder printed so far (stdout and stderr)."""
        return self.log_path.read_text(errors="replace")


@pytest.fixture
def recorder(tmp_path: Path):
    """Start the recorder on a fresh bag path; always end it (by PID) in teardown."""
    started: list[RecorderProcess] = []

    def start(*extra: str) -> RecorderProcess:
        bag, log_path = tmp_path / f"bag{len(started)}", tmp_path / f"recorder{len(started)}.log"
        with open(log_path, "wb") as log:  # a file, not a pipe: a full pipe would block the node
            proc = subprocess.Popen(
                [*recorder_command(), "--ros-args", "-p", f"bag:={bag}", "-p", "flush_period_s:=0.01", *extra],
                env=ros_env(), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        started.append(RecorderProcess(proc, bag, log_path))
        return started[-1]

    try:
        yield start
    finally:
        for rec in started:
            if rec.proc.poll() is None:
                rec.proc.kill()
            rec.proc.wait(timeout=10)


def _wait_until_up(rec: RecorderProcess, timeout: float = UP_TIMEOUT_S) -> None:
    """Wait for the line the recorder logs once its bag and subscriptions exist."""
    deadline = time.monotonic() + timeout
    while "recording " not in rec.log():
        assert rec.proc.poll() is None, f"recorder exited early ({rec.proc.returncode}): {rec.log()}"
        assert time.monotonic() < deadline, f"the recorder did not come up within {timeout} s: {rec.log()}"
        time.sleep(0.02)


def _publish_and_stop(ros_node, rec: RecorderProcess, sig: int, topic: str) -> str:
    from rclpy.duration import Duration

    from heli_2dof.ros.nodes.qos import QOS_RECORD

    # History deep enough for the burst: a keep-last-10 writer may overwrite samples that
    # are not acknowledged yet while the recorder's reader is still matching this writer.
    pub = ros_node.create_publisher(JointState, topic, QOS_RECORD)
    deadline = time.monotonic() + UP_TIMEOUT_S
    while pub.get_subscription_count() < 1:
        assert rec.proc.poll() is None, f"recorder exited early ({rec.proc.returncode}): {rec.log()}"
        assert time.monotonic() < deadline, \
            f"the recorder's subscription was not discovered within {UP_TIMEOUT_S:g} s: {rec.log()}"
        time.sleep(0.02)
    for k in range(N_MSGS):
        pub.publish(_joint_state(T0_NS + k * STEP_NS))
    # Every sample is in the recorder's reader history (depth 1000) once acknowledged; the
    # recorder drains what its executor has not taken yet before it closes the bag.
    assert pub.wait_for_all_acked(Duration(seconds=UP_TIMEOUT_S))
    code = stop_process(rec.proc, sig)
    assert code == 0, rec.log()
    return rec.log()


def _check_bag(bag: Path, topic: str = JS) -> None:
    want = [T0_NS + k * STEP_NS for k in range(N_MSGS)]
    assert (bag / "metadata.yaml").is_file()
    with BagReader(bag) as reader:
        got = [(t, msg) for _, t, msg in reader.messages([topic])]
    assert [t for t, _ in got] == want
    assert [m.stamp_ns(msg.header.stamp) for _, msg in got] == want
    assert all(list(msg.position) == [0.1, -0.2] and list(msg.name) == ["pitch", "yaw"] for _, msg in got)

    store = get_typestore(Stores.ROS2_JAZZY)
    with RosbagsReader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        assert [c.msgtype for c in conns] == ["sensor_msgs/msg/JointState"]
        assert conns[0].msgcount == N_MSGS
        rows = [(t, store.deserialize_cdr(raw, c.msgtype)) for c, t, raw in reader.messages(connections=conns)]
    assert [t for t, _ in rows] == want
    assert [msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec for _, msg in rows] == want


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_recorder_closes_bag_on_signal(recorder, ros_node, sig: int) -> None:
    """Also covers remapping: the bag names the topic as remapped."""
    topic = private_topic()
    rec = recorder("-p", f"topics:=[{JS}]", "-r", f"{JS}:={topic}")
    out = _publish_and_stop(ros_node, rec, sig, topic)
    assert f"closed {rec.bag}: {N_MSGS} messages" in out
    assert "rosout" not in out  # no complaints about logging after the context is shut down
    with BagReader(rec.bag) as reader:
        assert reader.topics == {topic: "sensor_msgs/msg/JointState"}
    _check_bag(rec.bag, topic)


def test_recorder_records_every_contract_topic_by_default(recorder) -> None:
    rec = recorder()
    _wait_until_up(rec)
    assert stop_process(rec.proc, signal.SIGINT) == 0, rec.log()
    with BagReader(rec.bag) as reader:
        assert reader.topics == TYPES


@pytest.mark.slow
def test_recorder_bad_parameters_exit_2(tmp_path: Path) -> None:
    base = [*recorder_command(), "--ros-args"]
    cases = [
        ([], "recorder.bag: expected a bag directory path"),
        (["-p", f"bag:={tmp_path / 'b'}", "-p", "compression:=xz"], "recorder.compression"),
        (["-p", f"bag:={tmp_path / 'b'}", "-p", "topics:=[/nope]"], "recorder.topics"),
        (["-p", f"bag:={tmp_path / 'b'}", "-p", "flush_period_s:=0.0"], "recorder.flush_period_s"),
        (["-p", f"bag:={tmp_path / 'b'}", "-p", "bogus:=1"], "unknown parameter 'bogus'"),
    ]
    for args, text in cases:
        res = subprocess.run(base + args, env=ros_env(), capture_output=True, text=True, timeout=30)
        assert res.returncode == 2 and text in res.stderr, (args, res.returncode, res.stderr)
    assert not (tmp_path / "b").exists()


def test_close_drains_delivered_messages_and_is_idempotent(ros_node, tmp_path: Path) -> None:
    """Messages DDS delivered but the executor never took (a signal came first) reach the bag."""
    from rclpy.duration import Duration
    from rclpy.parameter import Parameter

    from heli_2dof.ros.nodes.qos import QOS_RECORD
    from heli_2dof.ros.nodes.recorder import Recorder

    bag, topic = tmp_path / "drained", private_topic()
    node = Recorder(context=ros_node.context, cli_args=["--ros-args", "-r", f"{JS}:={topic}"], parameter_overrides=[
        Parameter("bag", value=str(bag)), Parameter("topics", value=[JS]), Parameter("compression", value="lz4")])
    try:
        pub = ros_node.create_publisher(JointState, topic, QOS_RECORD)
        deadline = time.monotonic() + UP_TIMEOUT_S
        while pub.get_subscription_count() < 1:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        for k in range(N_MSGS):
            pub.publish(_joint_state(T0_NS + k * STEP_NS))
        assert pub.wait_for_all_acked(Duration(seconds=UP_TIMEOUT_S))
        node.close()  # never spun: every message comes from the drain
        node.close()
    finally:
        node.close()
        node.destroy_node()
    _check_bag(bag, topic)
