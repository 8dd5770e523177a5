"""Tests of heli_bag: rosbag2 MCAP bags written by BagWriter, read back three ways.

Bags are read with (1) heli_bag.BagReader, (2) the independent pure-Python ``rosbags``
reader and (3) ``mcap`` + ``mcap_ros2`` decoding from the embedded schemas, and every
payload value, count and log time is compared with what was written.  No test starts DDS:
rclpy serialisation needs no ``rclpy.init()``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader as RosbagsReader
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from heli_bag.errors import BagError
from heli_common.errors import HeliInputError
from heli_bag import QOS_RELIABLE, QOS_SENSOR, BagReader, BagWriter, qos_profile
from heli_bag.cdr import cdr_length_function
from heli_bag.schema import DEFINITION_SEPARATOR, find_msg_file, message_class, message_definition

from test.bags import (CLOCK, DIAG, JS, N_CLOCK, N_DIAG, N_JS, N_TRAJ, STEP_NS, T0_NS, TRAJ, TYPES, clock,
                        diagnostics, expected_messages, joint_state, trajectory, write_standard_bag)


@pytest.fixture
def bag(tmp_path: Path) -> Path:
    return write_standard_bag(tmp_path / "run1")


# ------------------------------------------------------------------------ BagReader
def test_bagreader_round_trip(bag: Path) -> None:
    expected = expected_messages()
    with BagReader(bag) as reader:
        assert reader.topics == TYPES
        assert reader.message_counts == {JS: N_JS, CLOCK: N_CLOCK, TRAJ: N_TRAJ, DIAG: N_DIAG}
        assert reader.start_time_ns == T0_NS
        assert reader.end_time_ns == max(t for _, t, _ in expected)
        assert reader.duration_ns == reader.end_time_ns - T0_NS
        got = list(reader.messages())
    assert [(topic, t) for topic, t, _ in got] == [(topic, t) for topic, t, _ in expected]
    for (_, _, msg), (_, _, want) in zip(got, expected):
        assert type(msg) is type(want)
        assert msg == want
    first_js = next(m for topic, _, m in got if topic == JS)
    assert list(first_js.position) == [0.0, -0.5]
    assert first_js.header.stamp.sec == T0_NS // 1_000_000_000


def test_bagreader_topic_filter_and_raw(bag: Path) -> None:
    with BagReader(bag) as reader:
        js = list(reader.messages(topics=[JS]))
        assert len(js) == N_JS
        assert [t for _, t, _ in js] == [joint_state(i)[0] for i in range(N_JS)]
        raw = list(reader.raw_messages(topics=CLOCK))
        assert [data for _, _, data in raw] == [serialize_message(clock(i)[1]) for i in range(N_CLOCK)]
        with pytest.raises(BagError, match="unknown topic '/nope'"):
            reader.messages(topics=["/nope"])


def test_bagreader_accepts_the_mcap_file(bag: Path, tmp_path: Path) -> None:
    with BagReader(bag / "run1_0.mcap") as reader:
        assert reader.metadata == BagReader(bag).metadata
        assert len(list(reader.raw_messages())) == len(expected_messages())
    # A bare .mcap without metadata.yaml: the embedded rosbag2 record stands in for it.
    lone = tmp_path / "elsewhere" / "copy.mcap"
    lone.parent.mkdir()
    shutil.copy(bag / "run1_0.mcap", lone)
    with BagReader(lone) as reader:
        assert reader.topics == TYPES
        assert reader.message_counts[JS] == N_JS
        assert reader.start_time_ns == T0_NS
        assert len(list(reader.messages())) == len(expected_messages())


# ------------------------------------------------------------------------ metadata.yaml
def test_metadata_yaml_fields(bag: Path) -> None:
    doc = yaml.safe_load((bag / "metadata.yaml").read_text())
    assert list(doc) == ["rosbag2_bagfile_information"]
    info = doc["rosbag2_bagfile_information"]
    expected = expected_messages()
    end = max(t for _, t, _ in expected)
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["run1_0.mcap"]
    assert info["message_count"] == len(expected)
    assert info["starting_time"] == {"nanoseconds_since_epoch": T0_NS}
    assert info["duration"] == {"nanoseconds": end - T0_NS}
    assert info["files"] == [
        {
            "path": "run1_0.mcap",
            "starting_time": {"nanoseconds_since_epoch": T0_NS},
            "duration": {"nanoseconds": end - T0_NS},
            "message_count": len(expected),
        }
    ]
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert info["custom_data"] == {"run": "unit-test"}
    assert info["ros_distro"] == "jazzy"
    topics = {e["topic_metadata"]["name"]: e for e in info["topics_with_message_count"]}
    assert set(topics) == set(TYPES)
    for name, entry in topics.items():
        meta = entry["topic_metadata"]
        assert meta["type"] == TYPES[name]
        assert meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"] == ""
        # Version 9 stores the QoS list itself (Jazzy's reader rejects a string here).
        assert isinstance(meta["offered_qos_profiles"], list)
    js_qos = topics[JS]["topic_metadata"]["offered_qos_profiles"]
    assert js_qos == yaml.safe_load(QOS_SENSOR)
    assert js_qos[0]["reliability"] == "best_effort" and js_qos[0]["depth"] == 5
    clock_qos = topics[CLOCK]["topic_metadata"]["offered_qos_profiles"][0]
    assert (clock_qos["reliability"], clock_qos["durability"], clock_qos["depth"]) == (
        "reliable", "volatile", 10,
    )
    assert topics[TRAJ]["message_count"] == N_TRAJ and topics[DIAG]["message_count"] == N_DIAG


def test_metadata_yaml_only_after_close(tmp_path: Path) -> None:
    path = tmp_path / "run"
    writer = BagWriter(path)
    writer.add_topic(CLOCK, TYPES[CLOCK])
    writer.write(CLOCK, clock(0)[1], 5)
    assert (path / "run_0.mcap").is_file()
    assert not (path / "metadata.yaml").exists()
    with pytest.raises(BagError, match="no metadata.yaml"):
        BagReader(path)
    writer.close()
    assert (path / "metadata.yaml").is_file()
    with BagReader(path) as reader:
        assert reader.start_time_ns == 5 and reader.duration_ns == 0  # caller's clock, not wall


# ------------------------------------------------------------------------ rosbags
def test_rosbags_reader(bag: Path) -> None:
    store = get_typestore(Stores.ROS2_JAZZY)
    expected = expected_messages()
    with RosbagsReader(bag) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TYPES
        assert {c.topic: c.msgcount for c in reader.connections} == {
            JS: N_JS, CLOCK: N_CLOCK, TRAJ: N_TRAJ, DIAG: N_DIAG,
        }
        assert reader.message_count == len(expected)
        assert reader.start_time == T0_NS
        assert reader.ros_distro == "jazzy"
        js_conn = next(c for c in reader.connections if c.topic == JS)
        assert js_conn.ext.offered_qos_profiles[0].depth == 5
        got = [
            (c.topic, t, store.deserialize_cdr(raw, c.msgtype)) for c, t, raw in reader.messages()
        ]
    assert [(topic, t) for topic, t, _ in got] == [(topic, t) for topic, t, _ in expected]
    for (topic, t, msg), (_, _, want) in zip(got, expected):
        if topic == JS:
            assert list(msg.position) == list(want.position)
            assert list(msg.effort) == list(want.effort)
            assert msg.name == want.name
            assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (
                want.header.stamp.sec, want.header.stamp.nanosec,
            )
        elif topic == CLOCK:
            assert msg.clock.sec * 1_000_000_000 + msg.clock.nanosec == t
        elif topic == TRAJ:
            assert msg.joint_names == want.joint_names
            assert [list(p.positions) for p in msg.points] == [list(p.positions) for p in want.points]
            assert msg.points[1].time_from_start.sec == 1
            assert msg.points[1].time_from_start.nanosec == 500_000_000
        else:
            status = msg.status[0]
            assert status.level == want.status[0].level[0]
            assert (status.name, status.message) == (want.status[0].name, want.status[0].message)
            assert (status.values[0].key, status.values[0].value) == (
                "tracking_error_rad", want.status[0].values[0].value,
            )


# ------------------------------------------------------------------------ mcap_ros2
def test_mcap_ros2_decoding(bag: Path) -> None:
    expected = expected_messages()
    with open(bag / "run1_0.mcap", "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == "ros2"
        assert "heli_2dof" in header.library
        got = list(reader.iter_decoded_messages())
        summary = reader.get_summary()
        records = [r for r in reader.iter_metadata() if r.name == "rosbag2"]
    assert [(c.topic, m.log_time) for _, c, m, _ in got] == [(topic, t) for topic, t, _ in expected]
    for schema, channel, message, decoded in got:
        assert schema.encoding == "ros2msg"
        assert schema.name == TYPES[channel.topic]
        assert channel.message_encoding == "cdr"
        assert message.publish_time == message.log_time
    by_topic = {}
    for _, channel, _, decoded in got:
        by_topic.setdefault(channel.topic, []).append(decoded)
    assert [list(m.position) for m in by_topic[JS]] == [
        list(joint_state(i)[1].position) for i in range(N_JS)
    ]
    assert [m.clock.nanosec for m in by_topic[CLOCK]] == [
        clock(i)[1].clock.nanosec for i in range(N_CLOCK)
    ]
    assert by_topic[TRAJ][2].points[1].positions == pytest.approx([1.2, -0.2])
    assert by_topic[DIAG][1].status[0].message == "step 1"
    assert by_topic[DIAG][1].status[0].values[0].value == "0.010"
    # Channel QoS is the YAML string; the summary is complete; chunks are compressed.
    channels = {c.topic: c for c in summary.channels.values()}
    assert channels[JS].metadata["offered_qos_profiles"] == QOS_SENSOR
    assert channels[CLOCK].metadata["offered_qos_profiles"] == QOS_RELIABLE
    assert summary.statistics.message_count == len(expected)
    assert summary.chunk_indexes and all(ci.compression == "zstd" for ci in summary.chunk_indexes)
    assert all(ci.message_index_offsets for ci in summary.chunk_indexes)
    # The rosbag2 record holds the same metadata as metadata.yaml.
    assert len(records) == 1
    embedded = yaml.safe_load(records[0].metadata["serialized_metadata"])
    on_disk = yaml.safe_load((bag / "metadata.yaml").read_text())
    assert embedded == on_disk["rosbag2_bagfile_information"]


# ------------------------------------------------------------------------ schemas
def test_schema_text_sections() -> None:
    text = message_definition("sensor_msgs/msg/JointState")
    own = find_msg_file("sensor_msgs/msg/JointState").read_text()
    assert text.startswith(own.rstrip("\n") + "\n" + DEFINITION_SEPARATOR + "\n")
    assert len(DEFINITION_SEPARATOR) == 80 and set(DEFINITION_SEPARATOR) == {"="}
    headers = [line for line in text.splitlines() if line.startswith("MSG: ")]
    assert headers == ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
    assert text.count(DEFINITION_SEPARATOR + "\nMSG: ") == 2
    assert "uint32 nanosec" in text.split("MSG: builtin_interfaces/Time\n", 1)[1]

    traj = message_definition("trajectory_msgs/msg/JointTrajectory")
    traj_headers = [line for line in traj.splitlines() if line.startswith("MSG: ")]
    assert sorted(traj_headers) == sorted(
        [
            "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time",
            "MSG: trajectory_msgs/JointTrajectoryPoint", "MSG: builtin_interfaces/Duration",
        ]
    )
    diag = message_definition("diagnostic_msgs/msg/DiagnosticArray")
    assert "MSG: diagnostic_msgs/DiagnosticStatus" in diag and "MSG: diagnostic_msgs/KeyValue" in diag
    assert "MSG: std_msgs/Header" in diag and "MSG: builtin_interfaces/Time" in diag


def test_schema_in_bag_matches_definition(bag: Path) -> None:
    with open(bag / "run1_0.mcap", "rb") as stream:
        schemas = {s.name: s.data.decode() for s in make_reader(stream).get_summary().schemas.values()}
    assert set(schemas) == set(TYPES.values())
    for name, data in schemas.items():
        assert data == message_definition(name)
    assert "MSG: std_msgs/Header" in schemas[TYPES[JS]]
    assert "MSG: builtin_interfaces/Time" in schemas[TYPES[CLOCK]]


def test_schema_search_honours_ament_prefix_path(tmp_path: Path, monkeypatch) -> None:
    msg_dir = tmp_path / "share" / "heli_test_msgs" / "msg"
    msg_dir.mkdir(parents=True)
    (msg_dir / "Sample.msg").write_text(
        "# a test type\nHeader header\nInner[2] inner  # same package\nstring<=8 label\n"
        "uint8 MODE_A=1\n"
    )
    (msg_dir / "Inner.msg").write_text("float64 value\nbuiltin_interfaces/Duration age\n")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path))
    text = message_definition("heli_test_msgs/msg/Sample")
    assert [line for line in text.splitlines() if line.startswith("MSG: ")] == [
        "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time",
        "MSG: heli_test_msgs/Inner", "MSG: builtin_interfaces/Duration",
    ]
    with pytest.raises(BagError, match="heli_test_msgs/msg/Missing"):
        find_msg_file("heli_test_msgs/msg/Missing")


def test_schema_unknown_type_names_the_type() -> None:
    with pytest.raises(BagError, match="no_such_pkg/msg/Thing"):
        message_definition("no_such_pkg/msg/Thing")
    with pytest.raises(BagError, match="expected a name of the form 'pkg/msg/Type'"):
        message_definition("sensor_msgs.msg.JointState")


# ------------------------------------------------------------------------ CDR trimming
CDR_CASES = [
    ("sensor_msgs/msg/JointState", JointState()),
    ("sensor_msgs/msg/JointState", JointState(name=["a", "bc"], position=[1.0, 2.0])),
    ("sensor_msgs/msg/JointState", joint_state(3)[1]),
    ("trajectory_msgs/msg/JointTrajectory", trajectory(2)[1]),
    ("trajectory_msgs/msg/JointTrajectory", JointTrajectory(points=[JointTrajectoryPoint()] * 3)),
    ("diagnostic_msgs/msg/DiagnosticArray", diagnostics(1)[1]),
    ("diagnostic_msgs/msg/DiagnosticArray", DiagnosticArray()),
    ("rosgraph_msgs/msg/Clock", clock(5)[1]),
]


@pytest.mark.parametrize(("type_name", "msg"), CDR_CASES)
def test_cdr_length_matches_rosbags_and_rclpy(type_name: str, msg: object) -> None:
    data = serialize_message(msg)
    end = cdr_length_function(type_name)(data)
    store = get_typestore(Stores.ROS2_JAZZY)
    msgdef = store.get_msgdef(type_name)
    _, consumed = msgdef.deserialize_cdr_le(data[4:], 0, msgdef.cls, store)
    assert end == consumed + 4 <= len(data)
    assert deserialize_message(data[:end], type(msg)) == msg


def _rclpy_cdr(type_name: str, msg: object) -> bytes:
    """rclpy's CDR of ``msg``, trimmed to the message and with its padding zeroed."""
    from heli_bag.cdr import cdr_padding_function

    data = bytearray(serialize_message(msg))
    data = data[:cdr_length_function(type_name)(bytes(data))]
    for a, b in cdr_padding_function(type_name)(bytes(data)):
        data[a:b] = bytes(b - a)
    return bytes(data)


def _random_messages(seed: int):
    """Messages of the topic contract's types with random sizes, strings (UTF-8 too) and
    values, and a few other types (fixed arrays, bytes, bool, an empty message)."""
    import array
    import random

    import numpy as np
    from heli_bag.schema import message_class

    from heli_2dof.contract import messages as m

    rng = random.Random(seed)
    for _ in range(40):
        ns, n = rng.randrange(0, 10**12), rng.randrange(0, 4)
        yield "sensor_msgs/msg/JointState", m.joint_state(ns, [rng.random(), -1.0], [rng.random(), 2.0])
        yield "sensor_msgs/msg/JointState", JointState(
            name=["x" * rng.randrange(0, 9) for _ in range(n)], position=[rng.random() for _ in range(n)])
        yield "sensor_msgs/msg/JointState", m.named_values(ns, {f"k{i}": rng.random() for i in range(rng.randrange(12))})
        yield "trajectory_msgs/msg/JointTrajectory", m.reference(ns, (rng.random(), 1.0), (0.5, 0.0), (rng.random(), 0.0))
        yield "rosgraph_msgs/msg/Clock", m.clock(ns)
        da = DiagnosticArray()
        for j in range(rng.randrange(3)):
            st = DiagnosticStatus(level=bytes([rng.randrange(3)]), name="heli/x" * j, message="é" * rng.randrange(3))
            st.values = [KeyValue(key="k" * q, value=str(rng.random())) for q in range(rng.randrange(4))]
            da.status.append(st)
        yield "diagnostic_msgs/msg/DiagnosticArray", da
    cov = message_class("geometry_msgs/msg/PoseWithCovariance")()
    cov.covariance, cov.pose.position.x = np.arange(36.0), 1.5
    image = message_class("sensor_msgs/msg/Image")()
    image.data, image.encoding, image.height = array.array("B", [1, 2, 3, 4, 5]), "rgb8", 3
    yield "geometry_msgs/msg/PoseWithCovariance", cov
    yield "sensor_msgs/msg/Image", image
    yield "std_msgs/msg/Bool", message_class("std_msgs/msg/Bool")(data=True)
    yield "std_msgs/msg/String", message_class("std_msgs/msg/String")(data="héllo")
    yield "std_msgs/msg/Empty", message_class("std_msgs/msg/Empty")()


def test_the_cdr_serializer_equals_rclpy_byte_for_byte() -> None:
    """heli_bag.cdr.cdr_serializer (no rclpy: heli sim does not load it) writes what
    rclpy's serialize_message writes, without its trailing bytes and with the padding that
    rclpy leaves uninitialised zeroed."""
    from heli_bag.cdr import cdr_serializer

    cases = list(_random_messages(1))
    assert len(cases) > 200
    for type_name, msg in cases:
        assert cdr_serializer(type_name)(msg) == _rclpy_cdr(type_name, msg), (type_name, msg)
    with pytest.raises(ValueError, match="expected 36 elements, got 3"):
        cdr_serializer("geometry_msgs/msg/PoseWithCovariance")(
            type("Bad", (), {"pose": cases[-5][1].pose, "covariance": [1.0, 2.0, 3.0]})())


def test_a_raw_sample_is_the_message_it_stands_for_byte_for_byte() -> None:
    """The nodes publish their per-sample messages as CDR bytes refilled in place
    (heli_2dof.contract.messages.RawSample): the bytes of each fill equal the serialised message
    built with the same stamp and values, for every per-sample topic of the contract."""
    import random

    from heli_2dof.contract import messages as m
    from heli_bag.cdr import cdr_serializer

    names = [f"signal_{i}" for i in range(11)]
    builders = [
        ("rosgraph_msgs/msg/Clock", lambda ns, v: m.clock(ns), 0),
        ("sensor_msgs/msg/JointState", lambda ns, v: m.joint_state(ns, v[:2], v[2:]), 4),
        ("sensor_msgs/msg/JointState", m.voltage, 2),
        ("trajectory_msgs/msg/JointTrajectory", lambda ns, v: m.reference(ns, v[:2], v[2:4], v[4:]), 6),
        ("sensor_msgs/msg/JointState", lambda ns, v: m.named_values(ns, dict(zip(names, v))), len(names)),
    ]
    rng = random.Random(5)
    for type_name, make, n in builders:
        raw = m.RawSample(type_name, make, n)
        for _ in range(50):
            ns = rng.randrange(0, 2**31 * 10**9)
            values = [rng.uniform(-1e3, 1e3) for _ in range(n)]
            data = raw.fill(ns, values)
            assert data == raw.data == cdr_serializer(type_name)(make(ns, values))
            assert deserialize_message(data, message_class(type_name)) == make(ns, values)


def test_the_same_run_makes_the_same_bag_byte_for_byte(tmp_path: Path) -> None:
    """Reproducible bags: rclpy left process memory in the alignment padding of the
    /heli/fault_state and /diagnostics messages, so two bags of one run differed."""
    from heli_2dof.sim.config import load_config
    from heli_2dof.sim.record import write_trajectory
    from heli_2dof.sim.runs import simulate

    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "realtime.yaml")
    scn, traj = simulate(cfg, "adaptive", mode="sampled", duration_s=1.0)
    files = []
    for where in ("a", "b"):
        write_trajectory(traj, scn, tmp_path / where / "run")
        files.append((tmp_path / where / "run" / "run_0.mcap").read_bytes())
    assert files[0] == files[1]


def test_rclpy_trailing_junk_is_not_stored(tmp_path: Path) -> None:
    msg = JointState(name=["pitch", "yaw"], position=[0.1, 0.2], velocity=[0.0, 0.0])  # no effort
    data = serialize_message(msg)
    end = cdr_length_function("sensor_msgs/msg/JointState")(data)
    assert end < len(data)  # rclpy over-allocates for the empty float64[] (if fixed: drop this)
    with BagWriter(tmp_path / "j") as writer:
        writer.add_topic(JS, TYPES[JS])
        writer.write(JS, msg, 1)
        writer.write_serialized(JS, data + b"junk", 2)
        for cut in (2, end - 8, end - 1):
            with pytest.raises(BagError, match="not a complete CDR sensor_msgs/msg/JointState"):
                writer.write_serialized(JS, data[:cut], 3)
    with BagReader(tmp_path / "j") as reader:
        stored = [raw for _, _, raw in reader.raw_messages()]
        # write() serialises msg again: rclpy leaves alignment padding uninitialised, so only
        # the length and the decoded message of that copy are reproducible, not its bytes.
        assert len(stored[0]) == end and stored[1] == data[:end]
        assert [m for _, _, m in reader.messages()] == [msg, msg]
    store = get_typestore(Stores.ROS2_JAZZY)
    with RosbagsReader(tmp_path / "j") as reader:
        for connection, _, raw in reader.messages():
            assert list(store.deserialize_cdr(raw, connection.msgtype).velocity) == [0.0, 0.0]


# ------------------------------------------------------------------------ writer behaviour
def test_close_is_idempotent_and_final(tmp_path: Path) -> None:
    writer = BagWriter(tmp_path / "b")
    writer.add_topic(CLOCK, TYPES[CLOCK])
    writer.write(CLOCK, clock(0)[1], 10)
    writer.close()
    mtime = (tmp_path / "b" / "metadata.yaml").stat().st_mtime_ns
    size = (tmp_path / "b" / "b_0.mcap").stat().st_size
    writer.close()
    assert writer.closed
    assert (tmp_path / "b" / "metadata.yaml").stat().st_mtime_ns == mtime
    assert (tmp_path / "b" / "b_0.mcap").stat().st_size == size
    with pytest.raises(BagError, match="writer is closed"):
        writer.write(CLOCK, clock(1)[1], 11)
    with pytest.raises(BagError, match="writer is closed"):
        writer.add_topic(JS, TYPES[JS])
    assert BagReader(tmp_path / "b").message_counts == {CLOCK: 1}


def test_context_manager_closes_on_exception(tmp_path: Path) -> None:
    path = tmp_path / "crashy"
    with pytest.raises(RuntimeError, match="boom"):
        with BagWriter(path) as writer:
            writer.add_topic(JS, TYPES[JS])
            for i in range(3):
                writer.write(JS, joint_state(i)[1], joint_state(i)[0])
            raise RuntimeError("boom")
    assert writer.closed
    with BagReader(path) as reader:
        assert [m.position[0] for _, _, m in reader.messages()] == [0.0, 0.001, 0.002]


def test_refuses_to_overwrite(tmp_path: Path) -> None:
    path = write_standard_bag(tmp_path / "run1")
    with pytest.raises(BagError, match="not empty"):
        BagWriter(path)
    assert BagReader(path).message_counts[JS] == N_JS  # untouched
    with BagWriter(path, overwrite=True) as writer:
        writer.add_topic(CLOCK, TYPES[CLOCK])
        writer.write(CLOCK, clock(0)[1], 1)
    with BagReader(path) as reader:
        assert reader.topics == {CLOCK: TYPES[CLOCK]}
        assert reader.message_counts == {CLOCK: 1}
    # Never delete a directory that holds something else than a bag.
    other = tmp_path / "home"
    other.mkdir()
    (other / "thesis.tex").write_text("precious")
    with pytest.raises(BagError, match="non-bag entries: thesis.tex"):
        BagWriter(other, overwrite=True)
    assert (other / "thesis.tex").read_text() == "precious"
    (tmp_path / "afile").write_text("x")
    with pytest.raises(BagError, match="not a directory"):
        BagWriter(tmp_path / "afile")
    BagWriter(tmp_path / "empty_dir_is_fine").close()


def test_flush_puts_data_on_disk(tmp_path: Path) -> None:
    path = tmp_path / "live"
    writer = BagWriter(path)
    try:
        writer.add_topic(JS, TYPES[JS])
        for i in range(25):
            writer.write(JS, joint_state(i)[1], joint_state(i)[0])
        writer.flush()
        # What a crash now would leave behind: a readable prefix of 25 messages.
        seen = []
        with open(path / "live_0.mcap", "rb") as stream:
            with pytest.raises(EndOfFile):  # the unfinished file ends without a footer
                for _, channel, message in NonSeekingReader(stream).iter_messages(
                    log_time_order=False
                ):
                    seen.append((channel.topic, message.log_time))
        assert seen == [(JS, joint_state(i)[0]) for i in range(25)]
    finally:
        writer.close()
    assert BagReader(path).message_counts == {JS: 25}


def test_write_serialized_equals_write_and_lz4(tmp_path: Path) -> None:
    t, msg = joint_state(7)
    with BagWriter(tmp_path / "a", compression="lz4") as writer:
        writer.add_topic(JS, TYPES[JS])
        writer.write(JS, msg, t)
        writer.write_serialized(JS, serialize_message(msg), t + 1)
    with BagReader(tmp_path / "a") as reader:
        (_, t1, d1), (_, t2, d2) = list(reader.raw_messages())
        assert (t1, t2) == (t, t + 1)
        # the same message; write() zeroes the padding that rclpy leaves as it finds it
        assert d1 == _rclpy_cdr(TYPES[JS], msg) and deserialize_message(d2, JointState) == msg
    with open(tmp_path / "a" / "a_0.mcap", "rb") as stream:
        assert {ci.compression for ci in make_reader(stream).get_summary().chunk_indexes} == {"lz4"}


def test_compression_keeps_files_small(tmp_path: Path) -> None:
    sizes = {}
    for compression in ("zstd", "none"):
        path = tmp_path / compression
        with BagWriter(path, compression=compression, chunk_size=1 << 16) as writer:
            writer.add_topic(JS, TYPES[JS])
            for i in range(5000):
                t, msg = joint_state(i % 50)
                writer.write(JS, msg, T0_NS + i * STEP_NS)
        sizes[compression] = (path / f"{compression}_0.mcap").stat().st_size
        with BagReader(path) as reader:
            assert reader.duration_ns == 4999 * STEP_NS
            assert reader.message_counts == {JS: 5000}
    # Message indexes (16 bytes per message) stay uncompressed; the chunks shrink a lot.
    assert sizes["zstd"] < 0.5 * sizes["none"]


def test_writer_bad_inputs(tmp_path: Path) -> None:
    writer = BagWriter(tmp_path / "w")
    try:
        with pytest.raises(BagError, match="unknown message type 'no_such_pkg/msg/Thing'"):
            writer.add_topic("/x", "no_such_pkg/msg/Thing")
        with pytest.raises(BagError, match="sensor_msgs/msg/NoSuchType"):
            writer.add_topic("/x", "sensor_msgs/msg/NoSuchType")
        with pytest.raises(BagError, match="pkg/msg/Type"):
            writer.add_topic("/x", "JointState")
        with pytest.raises(BagError, match="not added"):
            writer.write_serialized("/never_added", b"\x00\x01\x00\x00", 1)
        writer.add_topic(JS, TYPES[JS])
        writer.add_topic(JS, TYPES[JS])  # same again: fine
        with pytest.raises(BagError, match="already added as sensor_msgs/msg/JointState"):
            writer.add_topic(JS, TYPES[CLOCK])
        with pytest.raises(BagError, match="integer nanoseconds, got float"):
            writer.write(JS, joint_state(0)[1], 1.5)
        with pytest.raises(BagError, match="0 <= t < 2\\*\\*64"):
            writer.write(JS, joint_state(0)[1], -1)
        with pytest.raises(BagError, match="QoS reliability"):
            qos_profile(reliability="sometimes")
        with pytest.raises(BagError, match="offered_qos_profiles"):
            writer.add_topic("/q", TYPES[CLOCK], qos="not: [a, list")
    finally:
        writer.close()
    with pytest.raises(BagError, match="compression"):
        BagWriter(tmp_path / "c", compression="gzip")
    assert issubclass(BagError, HeliInputError)


# ------------------------------------------------------------------------ reader errors
def _copy_bag(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_error_missing_path(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="no such file or directory"):
        BagReader(tmp_path / "nothing_here")


def test_error_directory_without_metadata(tmp_path: Path, bag: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="no metadata.yaml"):
        BagReader(tmp_path / "empty")
    broken = _copy_bag(bag, tmp_path / "broken")
    (broken / "metadata.yaml").unlink()
    with pytest.raises(BagError, match="no metadata.yaml"):
        BagReader(broken)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("rosbag2_bagfile_information: [unclosed\n", "not valid YAML"),
        ("just a string\n", "rosbag2_bagfile_information"),
        ("rosbag2_bagfile_information:\n  version: 9\n", "missing key 'storage_identifier'"),
    ],
)
def test_error_bad_metadata_yaml(tmp_path: Path, bag: Path, text: str, match: str) -> None:
    broken = _copy_bag(bag, tmp_path / "broken")
    (broken / "metadata.yaml").write_text(text)
    with pytest.raises(BagError, match=match):
        BagReader(broken)


def test_error_metadata_disagrees_with_file(tmp_path: Path, bag: Path) -> None:
    broken = _copy_bag(bag, tmp_path / "broken")
    doc = yaml.safe_load((broken / "metadata.yaml").read_text())
    doc["rosbag2_bagfile_information"]["topics_with_message_count"][0]["message_count"] += 1
    (broken / "metadata.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(BagError, match="metadata says 41 messages, the file holds 40"):
        BagReader(broken)


def test_error_mcap_file_missing(tmp_path: Path, bag: Path) -> None:
    broken = _copy_bag(bag, tmp_path / "broken")
    (broken / "run1_0.mcap").unlink()
    with pytest.raises(BagError, match="storage file run1_0.mcap is missing"):
        BagReader(broken)


@pytest.mark.parametrize("cut", [0, 5, 8, 40, 0.5, -1, -8, -30])
def test_error_truncated_mcap(tmp_path: Path, bag: Path, cut) -> None:
    broken = _copy_bag(bag, tmp_path / "broken")
    mcap = broken / "run1_0.mcap"
    data = mcap.read_bytes()
    keep = int(len(data) * cut) if isinstance(cut, float) else cut % len(data) if cut < 0 else cut
    assert keep < len(data)
    mcap.write_bytes(data[:keep])
    with pytest.raises(BagError, match="truncated|not an MCAP file"):
        BagReader(broken)


def test_error_corrupt_chunk(tmp_path: Path, bag: Path) -> None:
    broken = _copy_bag(bag, tmp_path / "broken")
    mcap = broken / "run1_0.mcap"
    with open(mcap, "rb") as stream:
        chunk = make_reader(stream).get_summary().chunk_indexes[0]
    data = bytearray(mcap.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle:middle + 16] = bytes(b ^ 0xFF for b in data[middle:middle + 16])
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match="corrupt"):
        with BagReader(broken) as reader:
            list(reader.messages())


def test_error_not_a_bag(tmp_path: Path) -> None:
    text_file = tmp_path / "notes.txt"
    text_file.write_text("this is not a bag\n" * 10)
    with pytest.raises(BagError, match="not an MCAP file"):
        BagReader(text_file)
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "metadata.yaml").write_text("some_other_tool: {version: 1}\n")
    with pytest.raises(BagError, match="no top-level key 'rosbag2_bagfile_information'"):
        BagReader(fake)


def test_error_unknown_type_when_reading(tmp_path: Path, bag: Path) -> None:
    broken = _copy_bag(bag, tmp_path / "broken")
    meta = broken / "metadata.yaml"
    meta.write_text(meta.read_text().replace("rosgraph_msgs/msg/Clock", "ghost_msgs/msg/Clock"))
    # The schema in the file still says rosgraph_msgs/msg/Clock: the reader notices.
    with pytest.raises(BagError, match="ghost_msgs/msg/Clock"):
        BagReader(broken)


def test_error_message_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(BagError) as info:
        BagReader(tmp_path / "nothing")
    assert "\n" not in str(info.value)


def test_empty_bag_is_valid(tmp_path: Path) -> None:
    with BagWriter(tmp_path / "empty") as writer:
        writer.add_topic(JS, TYPES[JS])
    with BagReader(tmp_path / "empty") as reader:
        assert reader.topics == {JS: TYPES[JS]}
        assert reader.message_counts == {JS: 0}
        assert (reader.start_time_ns, reader.duration_ns) == (0, 0)
        assert list(reader.messages()) == []
    with RosbagsReader(tmp_path / "empty") as reader:
        assert reader.message_count == 0 and [c.topic for c in reader.connections] == [JS]
