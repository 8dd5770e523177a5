"""``heli bag recover``: a crashed recording becomes a finished bag with every flushed message.

* acceptance: the real ``recorder`` executable, SIGKILLed by PID while recording;
  after ``heli bag recover`` everything except at most the last second of data reads back
  with heli_bag.BagReader and with the independent ``rosbags`` AnyReader, byte for byte;
* a BagWriter in a process that dies (``os._exit``) after a flush: everything up to the flush
  is recovered, nothing after it;
* in place (the damaged file kept as ``.damaged``) versus ``--out``, custom data and QoS
  carried over, an intact bag left alone, and the exit statuses of the bad cases (one line,
  nothing changed: a lone ``.mcap`` in an ordinary folder, an ``--out`` under a file, a
  ``.damaged`` name too long for the file system, ...);
* ``.`` for the bag directory (and for ``--out``) is resolved: the new file is named after it;
* a topic of a message type that is not installed (a synthetic MCAP written with the mcap
  library) is kept with the file's schema text and its bytes.

The recorder is started exactly as test/test_recorder.py starts it (its helpers), with the
node's default ``flush_period_s`` (1 s of data time), on the worker's private ROS domain.
"""

from __future__ import annotations

import os
import pickle
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader

from heli_2dof.contract import messages as m
from heli_2dof.cli.main import main
from heli_bag.errors import BagError
from heli_bag import BagReader
from heli_bag.recover import recover
from test.bags import JS, expected_messages, write_standard_bag
from test.helpers import private_topic
from test.helpers import recorder_command, ros_env

T0_NS = 1_700_000_000_000_000_000
DATA_RATE_HZ = 100
DATA_SPAN_S = 5
STEP_NS = 1_000_000_000 // DATA_RATE_HZ
N_PUBLISHED = DATA_SPAN_S * DATA_RATE_HZ


def _raw(bag: Path) -> list[tuple[str, int, bytes]]:
    with BagReader(bag) as reader:
        return list(reader.raw_messages())


def _rosbags_raw(bag: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([bag]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


# ----------------------------------------------------------------- SIGKILL acceptance
@pytest.fixture
def started(tmp_path: Path):
    """Processes started by a test; each is killed by PID (and waited for) in teardown."""
    procs: list[subprocess.Popen] = []
    yield procs
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)


def _wait_for_recorder_count(ros_node, bag: Path, count: int, proc: subprocess.Popen, log: Path) -> None:
    """Spin until the recorder's /diagnostics status says it wrote ``count`` messages."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    from heli_2dof.ros.nodes.qos import QOS_STATUS

    seen: list[str] = []

    def on_status(msg: DiagnosticArray) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if status.name == "heli/recorder" and values.get("bag") == str(bag):
                seen.append(values.get("messages", ""))

    sub = ros_node.create_subscription(DiagnosticArray, "/diagnostics", on_status, QOS_STATUS)
    executor = SingleThreadedExecutor(context=ros_node.context)
    executor.add_node(ros_node)
    try:
        deadline = time.monotonic() + 60.0
        while str(count) not in seen:
            assert proc.poll() is None, f"recorder exited early: {log.read_text(errors='replace')}"
            assert time.monotonic() < deadline, f"recorder status never reached {count}: {seen[-3:]}"
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.remove_node(ros_node)
        ros_node.destroy_subscription(sub)


def test_sigkilled_recorder_is_recovered_up_to_the_last_second(ros_node, started, tmp_path: Path, capsys) -> None:
    from rclpy.duration import Duration
    from sensor_msgs.msg import JointState

    from heli_2dof.ros.nodes.qos import QOS_RECORD

    bag, log = tmp_path / "killed", tmp_path / "recorder.log"
    topic = private_topic()
    with open(log, "wb") as out:  # default flush_period_s: 1 s of data time
        proc = subprocess.Popen(
            [*recorder_command(), "--ros-args", "-p", f"bag:={bag}", "-p", f"topics:=[{JS}]",
             "-r", f"{JS}:={topic}"],
            env=ros_env(), stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    started.append(proc)
    pub = ros_node.create_publisher(JointState, topic, QOS_RECORD)
    deadline = time.monotonic() + 60.0
    while pub.get_subscription_count() < 1:
        assert proc.poll() is None, log.read_text(errors="replace")
        assert time.monotonic() < deadline, "the recorder's subscription was not discovered"
        time.sleep(0.02)
    published: dict[int, bytes] = {}
    for k in range(N_PUBLISHED):  # 5 s of data at 100 Hz, published as fast as possible
        t = T0_NS + k * STEP_NS
        msg = m.joint_state(t, [0.001 * k, -0.002 * k], [float(k), 0.5])
        msg.effort = [1.5, -0.25 * k]  # no empty sequence: rclpy's buffer is then exactly the CDR
        published[t] = serialize_message(msg)
        pub.publish(published[t])  # these very bytes go on the wire (padding included)
    assert pub.wait_for_all_acked(Duration(seconds=60.0))
    _wait_for_recorder_count(ros_node, bag, N_PUBLISHED, proc, log)

    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=10) == -signal.SIGKILL
    assert not (bag / "metadata.yaml").exists()  # killed: the bag was never closed
    with pytest.raises(BagError, match=r"unfinished recording \(no metadata.yaml\); run `heli bag recover"):
        BagReader(bag)

    code, out, err = _run(capsys, "bag", "recover", str(bag))
    assert (code, err) == (0, ""), err
    assert "original kept as" in out and f"{JS}" not in out  # the bag names the remapped topic
    assert (bag / "killed_0.mcap.damaged").is_file()

    want = sorted(published)
    rows = _raw(bag)
    assert {r[0] for r in rows} == {topic}
    stamps = [t for _, t, _ in rows]
    assert stamps == want[:len(stamps)]  # a gap-free prefix of what was published
    assert stamps[-1] >= want[-1] - 1_000_000_000, (stamps[-1] - T0_NS, want[-1] - T0_NS)
    differ = [t for _, t, data in rows if data != published[t]]
    assert not differ, f"{len(differ)} payloads differ, first at {differ[:1]}"  # byte-identical
    assert _rosbags_raw(bag) == rows
    with AnyReader([bag]) as reader:
        decoded = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    assert [mm.header.stamp.sec * 1_000_000_000 + mm.header.stamp.nanosec for mm in decoded] == stamps


# ------------------------------------------------------------- crash of a BagWriter
_CRASHING_WRITER = """
import os, pickle, sys
sys.path.insert(0, {root!r})
from rclpy.serialization import serialize_message
from test.bags import JS, TYPES, joint_state
from heli_bag import BagWriter
rows = [(t, serialize_message(msg)) for t, msg in map(joint_state, range({written}))]
with open({rows_file!r}, "wb") as f:
    pickle.dump(rows, f)
writer = BagWriter({bag!r})
writer.add_topic(JS, TYPES[JS])
for t, data in rows[:{flushed}]:
    writer.write_serialized(JS, data, t)
writer.flush()
for t, data in rows[{flushed}:]:
    writer.write_serialized(JS, data, t)
os._exit(0)  # a crash: no close(), no finally, no atexit
"""


def test_writer_killed_after_flush_recovers_everything_flushed(tmp_path: Path) -> None:
    bag, rows_file, root = tmp_path / "crashed", tmp_path / "rows.pickle", str(Path(__file__).resolve().parents[1])
    script = _CRASHING_WRITER.format(root=root, bag=str(bag), rows_file=str(rows_file), flushed=25, written=40)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in bag.iterdir()) == ["crashed_0.mcap"]
    with open(rows_file, "rb") as f:
        written = pickle.load(f)  # (log time, CDR bytes) as the crashed process wrote them

    report = recover(bag)
    want = [(JS, t, data) for t, data in written[:25]]
    assert _raw(bag) == want  # all flushed messages, byte for byte; none of the 15 after
    assert _rosbags_raw(bag) == want
    assert report.messages == {JS: 25} and report.chunks == 1 and report.bytes_dropped == 0
    assert report.last_log_time_ns == written[24][0]
    assert "no footer" in report.stop_reason and not report.data_complete
    assert sorted(p.name for p in bag.iterdir()) == ["crashed_0.mcap", "crashed_0.mcap.damaged", "metadata.yaml"]


# ---------------------------------------------------------------- in place and --out
def _truncated_copy(src: Path, dst: Path, keep: int) -> Path:
    shutil.copytree(src, dst)
    mcap = next(dst.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[:keep if keep >= 0 else len(data) + keep])
    return dst


def _data_end(mcap: Path) -> int:
    """Offset of the summary section, which starts right after the DataEnd record (footer)."""
    data = mcap.read_bytes()
    opcode, _, summary_start, _, _ = struct.unpack_from("<BQQQI", data, len(data) - 8 - 29)
    assert opcode == 0x02 and 8 < summary_start < len(data)
    return summary_start


def test_summary_lost_keeps_all_data_custom_data_and_qos(tmp_path: Path) -> None:
    src = write_standard_bag(tmp_path / "run1", chunk_size=2000)
    original = _raw(src)
    cut = _data_end(src / "run1_0.mcap") + 25  # the data section is whole, the summary cut
    broken = _truncated_copy(src, tmp_path / "broken", cut)
    (broken / "metadata.yaml").unlink()  # as if the writer died between MCAP and metadata.yaml
    report = recover(broken)
    assert report.data_complete and report.message_count == len(expected_messages())
    assert _raw(broken) == original and _rosbags_raw(broken) == original
    info = yaml.safe_load((broken / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    ref = yaml.safe_load((src / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["custom_data"] == {"run": "unit-test"}  # from the file's rosbag2 record
    by_name = {e["topic_metadata"]["name"]: e for e in info["topics_with_message_count"]}
    for entry in ref["topics_with_message_count"]:
        got = by_name[entry["topic_metadata"]["name"]]
        assert got["topic_metadata"]["offered_qos_profiles"] == entry["topic_metadata"]["offered_qos_profiles"]
        assert got["topic_metadata"]["type"] == entry["topic_metadata"]["type"]
        assert got["message_count"] == entry["message_count"]
    assert (info["starting_time"], info["duration"]) == (ref["starting_time"], ref["duration"])


def test_out_leaves_the_original_untouched(tmp_path: Path, capsys) -> None:
    src = write_standard_bag(tmp_path / "run1", chunk_size=2000)
    broken = _truncated_copy(src, tmp_path / "broken", -100)
    before = {p.name: p.read_bytes() for p in broken.iterdir()}
    code, out, err = _run(capsys, "bag", "recover", str(broken), "--out", str(tmp_path / "fixed"))
    assert (code, err) == (0, "")
    assert {p.name: p.read_bytes() for p in broken.iterdir()} == before
    assert sorted(p.name for p in (tmp_path / "fixed").iterdir()) == ["fixed_0.mcap", "metadata.yaml"]
    assert _raw(tmp_path / "fixed") == _raw(src)  # a cut in the summary loses no message
    assert f"bag: {tmp_path / 'fixed'}" in out and "original kept" not in out
    # custom data from the old metadata.yaml, which the damaged bag still had
    info = yaml.safe_load((tmp_path / "fixed" / "metadata.yaml").read_text())
    assert info["rosbag2_bagfile_information"]["custom_data"] == {"run": "unit-test"}


def test_finished_bag_is_left_alone(tmp_path: Path, capsys) -> None:
    src = write_standard_bag(tmp_path / "run1")
    before = {p.name: p.read_bytes() for p in src.iterdir()}
    code, out, err = _run(capsys, "bag", "recover", str(src))
    assert (code, err) == (0, "") and f"already a finished bag ({len(expected_messages())} messages)" in out
    assert {p.name: p.read_bytes() for p in src.iterdir()} == before
    code, out, err = _run(capsys, "bag", "recover", str(src), "--out", str(tmp_path / "copy"))
    assert (code, err) == (0, "") and "already a finished bag; copied" in out
    assert _raw(tmp_path / "copy") == _raw(src)
    # ... and a repaired bag is finished: recovering it again changes nothing
    broken = _truncated_copy(src, tmp_path / "broken", -1)
    assert recover(broken).copied
    assert recover(broken).already_finished and not recover(broken).copied


def test_nothing_to_recover_is_exit_1_and_changes_nothing(tmp_path: Path, capsys) -> None:
    src = write_standard_bag(tmp_path / "run1", chunk_size=2000)
    broken = _truncated_copy(src, tmp_path / "broken", 200)  # inside the first chunk
    (broken / "metadata.yaml").unlink()
    before = {p.name: p.read_bytes() for p in broken.iterdir()}
    code, out, err = _run(capsys, "bag", "recover", str(broken))
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and "nothing to recover: no complete message" in err
    assert "incomplete CHUNK record" in err
    assert {p.name: p.read_bytes() for p in broken.iterdir()} == before  # no temporary left


BAD_INPUT = ["text", "bare_file", "lone_file", "would_replace", "out_not_empty", "out_under_a_file",
             "name_too_long", "damaged_exists", "missing"]


@pytest.mark.parametrize("case", BAD_INPUT)
def test_bad_input_is_exit_2(tmp_path: Path, capsys, case: str) -> None:
    src = write_standard_bag(tmp_path / "run1")
    cut = (src / "run1_0.mcap").read_bytes()[:-50]
    if case == "text":
        (tmp_path / "notes").mkdir()
        (tmp_path / "notes" / "notes_0.mcap").write_text("not a bag\n")
        argv, text = ["bag", "recover", str(tmp_path / "notes")], "not an MCAP file"
    elif case == "bare_file":
        shutil.copy(src / "run1_0.mcap", tmp_path / "loose.mcap")
        (tmp_path / "loose.mcap").write_bytes((tmp_path / "loose.mcap").read_bytes()[:-50])
        argv, text = ["bag", "recover", str(tmp_path / "loose.mcap")], "give --out DIR"
    elif case == "lone_file":  # alone in an ordinary folder: not turned into a bag in place
        (tmp_path / "dl").mkdir()
        (tmp_path / "dl" / "recording.mcap").write_bytes(cut)
        argv = ["bag", "recover", str(tmp_path / "dl" / "recording.mcap")]
        text = (f"bag file {tmp_path / 'dl' / 'recording.mcap'}: not inside a bag directory (not named "
                f"dl_0.mcap, no metadata.yaml beside it); give --out DIR")
    elif case == "would_replace":  # a second .mcap beside the bag's own: in place would replace it
        (src / "extra.mcap").write_bytes(cut)
        argv, text = ["bag", "recover", str(src / "extra.mcap")], "run1_0.mcap exists and is not the file"
    elif case == "out_not_empty":
        argv, text = ["bag", "recover", str(src), "--out", str(src)], "exists and is not an empty directory"
    elif case == "out_under_a_file":
        (tmp_path / "afile").write_text("x\n")
        broken = _truncated_copy(src, tmp_path / "broken", -50)
        argv = ["bag", "recover", str(broken), "--out", str(tmp_path / "afile" / "sub")]
        text = f"bag {tmp_path / 'afile' / 'sub'}: cannot create directory: Not a directory"
    elif case == "name_too_long":  # <name>_0.mcap.damaged is longer than a file name may be
        name = "b" * 243
        (tmp_path / name).mkdir()
        (tmp_path / name / f"{name}_0.mcap").write_bytes(cut)
        argv, text = ["bag", "recover", str(tmp_path / name)], "_0.mcap.damaged: File name too long; give --out DIR"
    elif case == "damaged_exists":
        broken = _truncated_copy(src, tmp_path / "broken", -50)
        (broken / "run1_0.mcap.damaged").write_bytes(b"earlier")
        argv, text = ["bag", "recover", str(broken)], "run1_0.mcap.damaged exists already"
    else:
        argv, text = ["bag", "recover", str(tmp_path / "nope")], "no such file or directory"
    before = _tree(tmp_path)
    code, out, err = _run(capsys, *argv)
    assert code == 2 and out == "", (code, out, err)
    assert err.count("\n") == 1 and err.startswith("heli bag: error: ") and text in err, err
    assert _tree(tmp_path) == before  # nothing changed, no directory or temporary left


def _tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its content (None for a directory)."""
    return {str(p.relative_to(root)): None if p.is_dir() else p.read_bytes() for p in root.rglob("*")}


def test_bare_file_with_out(tmp_path: Path) -> None:
    src = write_standard_bag(tmp_path / "run1")
    loose = tmp_path / "loose.mcap"
    loose.write_bytes((src / "run1_0.mcap").read_bytes()[:-50])
    report = recover(loose, tmp_path / "fixed")
    assert report.data_complete and report.output == tmp_path / "fixed"
    assert _raw(tmp_path / "fixed") == _raw(src)
    assert loose.is_file() and os.path.getsize(loose) == os.path.getsize(src / "run1_0.mcap") - 50


# ------------------------------------------------------------- which paths, in place
def test_recover_dot_from_inside_the_bag(tmp_path: Path, capsys, monkeypatch) -> None:
    """`.` (and a bare file name) resolve to the bag directory, whose name the new file takes."""
    src = write_standard_bag(tmp_path / "run1", chunk_size=2000)
    broken = _truncated_copy(src, tmp_path / "broken", -100)
    monkeypatch.chdir(broken)
    code, out, err = _run(capsys, "bag", "recover", ".")
    assert (code, err) == (0, ""), err
    assert sorted(os.listdir(broken)) == [
        "broken_0.mcap", "metadata.yaml", "metadata.yaml.damaged", "run1_0.mcap.damaged"]
    assert _raw(broken) == _raw(src) and f"bag: {broken}\n" in out

    again = _truncated_copy(src, tmp_path / "again", -100)
    monkeypatch.chdir(again)
    assert _run(capsys, "bag", "recover", "run1_0.mcap")[0] == 0  # beside its metadata.yaml
    assert sorted(os.listdir(again)) == [
        "again_0.mcap", "metadata.yaml", "metadata.yaml.damaged", "run1_0.mcap.damaged"]

    fixed = tmp_path / "fixed"
    fixed.mkdir()
    monkeypatch.chdir(fixed)
    code, out, err = _run(capsys, "bag", "recover", str(_truncated_copy(src, tmp_path / "third", -100)),
                          "--out", ".")
    assert (code, err) == (0, ""), err
    assert sorted(os.listdir(fixed)) == ["fixed_0.mcap", "metadata.yaml"]
    assert _raw(fixed) == _raw(src)


def test_a_bag_file_is_repaired_in_place(tmp_path: Path) -> None:
    """An .mcap file is repaired in place when it is <dir>/<dir>_0.mcap, with or without a
    metadata.yaml, and whatever else the directory holds."""
    src = write_standard_bag(tmp_path / "run1")
    bag = tmp_path / "rec"
    bag.mkdir()
    (bag / "rec_0.mcap").write_bytes((src / "run1_0.mcap").read_bytes()[:-50])
    (bag / "notes.txt").write_text("kept\n")
    report = recover(bag / "rec_0.mcap")
    assert report.output == bag and report.damaged_copy == bag / "rec_0.mcap.damaged"
    assert sorted(os.listdir(bag)) == ["metadata.yaml", "notes.txt", "rec_0.mcap", "rec_0.mcap.damaged"]
    assert _raw(bag) == _raw(src)


# ------------------------------------------------------------- types not installed here
FOO_TYPE = "my_pkg/msg/Foo"  # installed nowhere
FOO_DEFINITION = "# a custom message\nfloat64 x\nstring label\n"


def _foo_cdr(x: float, label: str) -> bytes:
    """CDR (little endian) of my_pkg/msg/Foo, with the 3 bytes of padding rclpy may add."""
    text = label.encode() + b"\0"
    return b"\x00\x01\x00\x00" + struct.pack("<dI", x, len(text)) + text + b"\0" * 3


def test_custom_type_is_kept_with_the_files_schema(tmp_path: Path) -> None:
    """A topic whose type is not installed is recovered with the schema text stored in the
    file and its bytes unchanged (padding included); an installed type beside it is recovered
    as recorded, trimmed of junk after its CDR end (which rosbags would reject)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter
    from mcap_ros2.decoder import DecoderFactory
    from rosgraph_msgs.msg import Clock

    from heli_bag import QOS_RELIABLE
    from heli_bag.schema import message_definition, message_class
    from test.bags import CLOCK, TYPES

    with pytest.raises(BagError, match="my_pkg"):
        message_class(FOO_TYPE)  # the premise: the type is not available here
    clock_cdr = serialize_message(Clock())
    assert len(clock_cdr) == 4 + 8  # header, sec, nanosec: rclpy appends nothing here
    bag = tmp_path / "custom"
    bag.mkdir()
    written: list[tuple[str, int, bytes]] = []
    with open(bag / "custom_0.mcap", "wb") as stream:
        mcap = McapWriter(stream, chunk_size=400, compression=CompressionType.ZSTD)
        mcap.start(profile="ros2", library="test")
        foo = mcap.register_channel("/custom/foo", "cdr", mcap.register_schema(
            FOO_TYPE, "ros2msg", FOO_DEFINITION.encode()), {"offered_qos_profiles": QOS_RELIABLE})
        clock = mcap.register_channel(CLOCK, "cdr", mcap.register_schema(
            TYPES[CLOCK], "ros2msg", message_definition(TYPES[CLOCK]).encode()), {"offered_qos_profiles": ""})
        for k in range(60):
            t = T0_NS + k * STEP_NS
            for channel, topic, data, kept in (
                    (foo, "/custom/foo", _foo_cdr(0.5 * k, f"n{k}"), _foo_cdr(0.5 * k, f"n{k}")),
                    (clock, CLOCK, clock_cdr + b"junk", clock_cdr)):
                mcap.add_message(channel, log_time=t, data=data, publish_time=t, sequence=k)
                written.append((topic, t, kept))
        mcap.finish()
    full = (bag / "custom_0.mcap").read_bytes()
    (bag / "custom_0.mcap").write_bytes(full[:len(full) // 2])  # truncated in the data section

    report = recover(bag)
    rows = _raw(bag)
    assert 0 < report.messages["/custom/foo"] < 60 and report.messages[CLOCK] > 0
    assert sorted(rows) == sorted(written[:len(rows)])  # a prefix of what was written, byte for byte
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert {e["topic_metadata"]["name"]: e["topic_metadata"]["type"] for e in info["topics_with_message_count"]} \
        == {"/custom/foo": FOO_TYPE, CLOCK: TYPES[CLOCK]}
    with open(bag / "custom_0.mcap", "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        schemas = {s.name: s.data for s in reader.get_summary().schemas.values()}
        decoded = [(c.topic, msg) for _, c, _, msg in reader.iter_decoded_messages()]
    assert schemas[FOO_TYPE] == FOO_DEFINITION.encode()  # the file's own text
    foo_msgs = [msg for topic, msg in decoded if topic == "/custom/foo"]
    assert [(msg.x, msg.label) for msg in foo_msgs] == [(0.5 * k, f"n{k}") for k in range(len(foo_msgs))]
    with AnyReader([bag]) as reader:  # rosbags takes the custom type from the file too
        labels = [reader.deserialize(raw, c.msgtype).label for c, _, raw in reader.messages()
                  if c.topic == "/custom/foo"]
    assert labels == [msg.label for msg in foo_msgs]
