"""The standard bag of the bag tests: joint states, clocks, references and diagnostics,
written interleaved and partly out of order, and the messages it holds."""

from __future__ import annotations

from pathlib import Path

from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from heli_2dof import RECORDER
from heli_bag import QOS_RELIABLE, QOS_SENSOR, BagWriter

T0_NS = 1_700_000_000_123_456_789  # a sim clock far from zero, to catch truncation to float
STEP_NS = 1_000_000  # 1 kHz
N_JS = 40
N_CLOCK = 40
N_TRAJ = 3
N_DIAG = 4

JS, TRAJ, DIAG, CLOCK = "/heli/joint_states", "/heli/reference", "/diagnostics", "/clock"
TYPES = {
    JS: "sensor_msgs/msg/JointState",
    TRAJ: "trajectory_msgs/msg/JointTrajectory",
    DIAG: "diagnostic_msgs/msg/DiagnosticArray",
    CLOCK: "rosgraph_msgs/msg/Clock",
}


def _stamp(t_ns: int) -> Time:
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def joint_state(i: int) -> tuple[int, JointState]:
    t = T0_NS + i * STEP_NS
    msg = JointState()
    msg.header.stamp = _stamp(t)
    msg.header.frame_id = "base"
    msg.name = ["pitch", "yaw"]
    msg.position = [0.001 * i, -0.5 + 0.25 * i]
    msg.velocity = [float(i), -float(i)]
    msg.effort = [1.5, -2.25 * i]
    return t, msg


def clock(i: int) -> tuple[int, Clock]:
    t = T0_NS + i * STEP_NS + 1  # 1 ns after the joint state of the same step
    return t, Clock(clock=_stamp(t))


def trajectory(i: int) -> tuple[int, JointTrajectory]:
    t = T0_NS + 10 * i * STEP_NS + 2
    msg = JointTrajectory()
    msg.header.stamp = _stamp(t)
    msg.joint_names = ["pitch", "yaw"]
    msg.points = [
        JointTrajectoryPoint(
            positions=[0.1 * i + k, -0.1 * i], velocities=[0.0, 1.0 * k],
            time_from_start=Duration(sec=k, nanosec=500_000_000),
        )
        for k in range(2)
    ]
    return t, msg


def diagnostics(i: int) -> tuple[int, DiagnosticArray]:
    t = T0_NS + 10 * i * STEP_NS + 3
    status = DiagnosticStatus(
        level=DiagnosticStatus.WARN if i % 2 else DiagnosticStatus.OK,
        name="heli/controller", message=f"step {i}", hardware_id="sim",
        values=[KeyValue(key="tracking_error_rad", value=f"{0.01 * i:.3f}")],
    )
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = _stamp(t)
    return t, msg


def expected_messages() -> list[tuple[str, int, object]]:
    """Everything the standard bag holds, in log-time order."""
    rows = [(JS, *joint_state(i)) for i in range(N_JS)]
    rows += [(CLOCK, *clock(i)) for i in range(N_CLOCK)]
    rows += [(TRAJ, *trajectory(i)) for i in range(N_TRAJ)]
    rows += [(DIAG, *diagnostics(i)) for i in range(N_DIAG)]
    return sorted(rows, key=lambda row: row[1])


def write_standard_bag(path: Path, **kwargs) -> Path:
    """Write the standard bag; topics are written interleaved and partly out of order."""
    with BagWriter(path, custom_data={"run": "unit-test"}, recorder=RECORDER, **kwargs) as bag:
        bag.add_topic(JS, TYPES[JS], qos=QOS_SENSOR)
        bag.add_topic(CLOCK, TYPES[CLOCK])
        bag.add_topic(TRAJ, TYPES[TRAJ], qos=QOS_RELIABLE)
        bag.add_topic(DIAG, TYPES[DIAG])
        for i in range(N_TRAJ):
            bag.write(TRAJ, *reversed(trajectory(i)))
        for i in range(N_JS):
            t, msg = joint_state(i)
            bag.write(JS, msg, t)
            t, msg = clock(i)
            bag.write_serialized(CLOCK, serialize_message(msg), t)
        for i in range(N_DIAG):
            bag.write(DIAG, *reversed(diagnostics(i)))
    return path


def bomb_bag(path: Path, extra: int, chunk_size: int = 2000) -> Path:
    """The standard bag whose first chunk is a zstd frame of the chunk's records followed by
    ``extra`` zero bytes, with that larger content size in its frame header: the chunk declares
    its true size (a few kB) and the file is small, but ``zstandard.decompress`` expands the
    frame to its own content size, whatever the chunk says."""
    import mcap.writer
    import zstandard

    class Bomb:
        def __init__(self) -> None:
            self.done = False

        def compress(self, data: bytes) -> bytes:
            if self.done:
                return zstandard.compress(data)
            self.done = True
            c = zstandard.ZstdCompressor().compressobj(size=len(data) + extra)
            out, zeros, left = [c.compress(data)], bytes(1 << 20), extra
            while left:
                out.append(c.compress(zeros[:min(left, len(zeros))]))
                left -= min(left, len(zeros))
            return b"".join([*out, c.flush()])

    original = mcap.writer.zstandard
    mcap.writer.zstandard = Bomb()
    try:
        return write_standard_bag(path, chunk_size=chunk_size)
    finally:
        mcap.writer.zstandard = original
