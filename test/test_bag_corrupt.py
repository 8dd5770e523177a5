"""Damaged bags: one-line errors with exit status 2, and recovery of every truncation.

The standard bag of test/test_bag.py (written with small chunks, so it has several) is
truncated at offsets inside the header, in the middle of the first chunk, between chunks,
inside the summary and around the end magic; bytes are flipped in the magic, in a chunk's
compressed data, in the summary and in the footer; and there are directories without
``metadata.yaml``, empty ones, files that are not bags and ``metadata.yaml`` that is not
YAML.  ``heli bag info`` and ``heli analyze`` must answer each with exit status 2 and
exactly one line on stderr (``heli_2dof.cli.main.main`` in-process for the whole matrix, the
real console script for a few).  Offsets come from the ``mcap`` library's own reader, not
from the code under test.  ``heli bag recover`` on every truncation keeps exactly the
chunks that end before the cut, and its bag reads back with ``rosbags``; with damaged
chunks (one, several, all) it skips those and keeps every other one, taking channels that
were defined only in a skipped chunk from the summary, or, without a usable summary (cut,
or failing its CRC), dropping and counting their messages.

``heli bag info`` on the intact bag prints the topics, types, counts, duration and start.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import struct
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, ChunkIndex
from mcap.stream_reader import StreamReader, breakup_chunk
from rosbags.highlevel import AnyReader

from heli_2dof.cli.main import main
from heli_common.errors import HeliRunError
from heli_bag import BagReader, BagWriter
from heli_bag.recover import recover
from test.bags import (
    CLOCK, DIAG, JS, N_CLOCK, N_DIAG, N_JS, N_TRAJ, T0_NS, TRAJ, TYPES, bomb_bag, expected_messages,
    write_standard_bag,
)

CHUNK_SIZE = 2000  # bytes: the standard bag then has several chunks
_MAGIC_LEN = 8
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary_start, summary_offset_start, crc


@pytest.fixture(scope="module")
def standard(tmp_path_factory) -> Path:
    return write_standard_bag(tmp_path_factory.mktemp("std") / "run1", chunk_size=CHUNK_SIZE)


def _layout(mcap: Path) -> dict[str, int]:
    """Offsets in the file, from the mcap library's reader and the footer bytes."""
    data = mcap.read_bytes()
    with open(mcap, "rb") as stream:
        chunks = sorted(make_reader(stream).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3
    _, _, summary_start, _, _ = _FOOTER.unpack_from(data, len(data) - _MAGIC_LEN - _FOOTER.size)
    first = chunks[0]
    return {
        "size": len(data),
        "chunk0_start": first.chunk_start_offset,
        "chunk0_middle": first.chunk_start_offset + first.chunk_length // 2,
        "chunk0_data": first.chunk_start_offset + first.chunk_length - 20,  # in the compressed data
        "chunk1_start": chunks[1].chunk_start_offset,
        "summary_start": summary_start,
    }


def _copy(src: Path, dst: Path) -> tuple[Path, Path]:
    shutil.copytree(src, dst)
    return dst, dst / f"{src.name}_0.mcap"


def _truncate(at: str, delta: int = 0) -> Callable[[Path, Path], Path]:
    def make(src: Path, tmp: Path) -> Path:
        bag, mcap = _copy(src, tmp / "bag")
        keep = _layout(mcap)[at] + delta if at != "header" else 20
        mcap.write_bytes(mcap.read_bytes()[:keep])
        return bag
    return make


def _flip(at: str, delta: int = 0) -> Callable[[Path, Path], Path]:
    def make(src: Path, tmp: Path) -> Path:
        bag, mcap = _copy(src, tmp / "bag")
        data = bytearray(mcap.read_bytes())
        where = {"magic": 2, "footer": len(data) - _MAGIC_LEN - 10}.get(at)
        where = where if where is not None else _layout(mcap)[at] + delta
        data[where] ^= 0xFF
        mcap.write_bytes(bytes(data))
        return bag
    return make


def _no_metadata(src: Path, tmp: Path) -> Path:
    bag, _ = _copy(src, tmp / "bag")
    (bag / "metadata.yaml").unlink()
    return bag


def _empty_dir(src: Path, tmp: Path) -> Path:
    (tmp / "empty").mkdir()
    return tmp / "empty"


def _text_file(src: Path, tmp: Path) -> Path:
    (tmp / "notes.txt").write_text("this is not a bag\n" * 20)
    return tmp / "notes.txt"


def _random_bytes(src: Path, tmp: Path) -> Path:
    data = bytearray(random.Random(7).randbytes(4096))
    data[0] = 0x42  # anything but the magic's first byte
    (tmp / "noise.mcap").write_bytes(bytes(data))
    return tmp / "noise.mcap"


def _random_storage_file(src: Path, tmp: Path) -> Path:
    bag, mcap = _copy(src, tmp / "bag")
    mcap.write_bytes(random.Random(8).randbytes(mcap.stat().st_size).replace(b"\x89", b"\x00"))
    return bag


def _bad_yaml(src: Path, tmp: Path) -> Path:
    bag, _ = _copy(src, tmp / "bag")
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n  version: 9\n")
    return bag


def _foreign_dir(src: Path, tmp: Path) -> Path:
    (tmp / "docs").mkdir()
    (tmp / "docs" / "readme.txt").write_text("hello\n")
    return tmp / "docs"


TRUNCATED = "truncated or unfinished MCAP file (no end magic); run `heli bag recover"
#: case -> (make the damaged input, expected text for `bag info`, for `analyze`)
CASES: dict[str, tuple[Callable[[Path, Path], Path], str, str]] = {
    "cut_in_header": (_truncate("header"), TRUNCATED, TRUNCATED),
    "cut_in_first_chunk": (_truncate("chunk0_middle"), TRUNCATED, TRUNCATED),
    "cut_between_chunks": (_truncate("chunk1_start"), TRUNCATED, TRUNCATED),
    "cut_in_summary": (_truncate("summary_start", 10), TRUNCATED, TRUNCATED),
    "cut_before_end_magic": (_truncate("size", -_MAGIC_LEN), TRUNCATED, TRUNCATED),
    "cut_in_end_magic": (_truncate("size", -3), TRUNCATED, TRUNCATED),
    "flip_in_magic": (_flip("magic"), "not an MCAP file", "not an MCAP file"),
    "flip_in_chunk_data": (_flip("chunk0_data"), "damaged at byte", "corrupt data"),
    "flip_in_summary": (_flip("summary_start", 30), "damaged summary or footer", "damaged summary or footer"),
    "flip_in_footer": (_flip("footer"), "damaged", "damaged"),
    "no_metadata_yaml": (_no_metadata, "unfinished recording (no metadata.yaml); run `heli bag recover",
                         "unfinished recording (no metadata.yaml); run `heli bag recover"),
    "empty_directory": (_empty_dir, "empty directory, not a bag", "empty directory, not a bag"),
    "text_file": (_text_file, "not an MCAP file", "not an MCAP file"),
    "random_bytes": (_random_bytes, "not an MCAP file", "not an MCAP file"),
    "random_storage_file": (_random_storage_file, "not an MCAP file", "not an MCAP file"),
    "metadata_not_yaml": (_bad_yaml, "metadata.yaml: not valid YAML", "metadata.yaml: not valid YAML"),
    "directory_of_other_files": (_foreign_dir, "not a bag (no metadata.yaml and no .mcap file)",
                                 "not a bag (no metadata.yaml and no .mcap file)"),
}


def _check_one_line(code: int, out: str, err: str, prefix: str, text: str) -> None:
    assert code == 2, (code, out, err)
    assert out == "", out
    assert err.endswith("\n") and err.count("\n") == 1, err  # exactly one line
    assert err.startswith(prefix) and "Traceback" not in err, err
    assert text in err, err


@pytest.mark.parametrize("case", sorted(CASES))
def test_damaged_input_is_one_line_and_exit_2(case: str, standard: Path, tmp_path: Path, capsys) -> None:
    make, info_text, analyze_text = CASES[case]
    path = make(standard, tmp_path)
    code = main(["bag", "info", str(path)])
    _check_one_line(code, *capsys.readouterr(), "heli bag: error: ", info_text)
    code = main(["analyze", str(path)])
    _check_one_line(code, *capsys.readouterr(), "heli analyze: error: ", analyze_text)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["cut_in_first_chunk", "flip_in_chunk_data", "metadata_not_yaml"])
def test_console_script_prints_no_traceback(case: str, standard: Path, tmp_path: Path) -> None:
    make, info_text, analyze_text = CASES[case]
    path = make(standard, tmp_path)
    heli = shutil.which("heli", path=str(Path(sys.executable).parent))
    base = [heli] if heli else [sys.executable, "-m", "heli_2dof.cli.main"]
    for argv, prefix, text in ((["bag", "info", str(path)], "heli bag: error: ", info_text),
                               (["analyze", str(path)], "heli analyze: error: ", analyze_text)):
        res = subprocess.run([*base, *argv], capture_output=True, text=True, timeout=60,
                             env={**os.environ, "MPLBACKEND": "Agg"})
        _check_one_line(res.returncode, res.stdout, res.stderr, prefix, text)


def test_info_no_verify_skips_the_chunk_scan(standard: Path, tmp_path: Path, capsys) -> None:
    """A damaged chunk is found only by reading it: --no-verify reads metadata and summary."""
    path = _flip("chunk0_data")(standard, tmp_path)
    assert main(["bag", "info", "--no-verify", str(path)]) == 0
    assert "Verified" not in capsys.readouterr().out


def test_analyze_names_the_missing_topic(tmp_path: Path, capsys) -> None:
    from test.bags import diagnostics

    with BagWriter(tmp_path / "partial") as bag:
        bag.add_topic(DIAG, TYPES[DIAG])
        bag.write(DIAG, *reversed(diagnostics(0)))
    code = main(["analyze", str(tmp_path / "partial")])
    out, err = capsys.readouterr()
    _check_one_line(code, out, err, "heli analyze: error: ", "missing topic /heli/joint_states")
    assert err.endswith(" (it has: /diagnostics)\n"), err


# ------------------------------------------------------------------ recover truncations
def _chunk_messages(mcap: Path) -> list[tuple[int, list[tuple[int, int, bytes]]]]:
    """(end offset, [(channel id, log time, data)]) of each chunk, from mcap's stream reader."""
    with open(mcap, "rb") as stream:
        chunks = sorted(make_reader(stream).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    with open(mcap, "rb") as stream:
        records = [r for r in StreamReader(stream, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(records) == len(chunks)
    return [(index.chunk_start_offset + index.chunk_length,
             [(r.channel_id, r.log_time, r.data) for r in breakup_chunk(chunk) if hasattr(r, "log_time")])
            for index, chunk in zip(chunks, records)]


@pytest.mark.slow
def test_recover_every_truncation(standard: Path, tmp_path: Path) -> None:
    mcap = standard / "run1_0.mcap"
    data = mcap.read_bytes()
    layout = _layout(mcap)
    with BagReader(standard) as reader:
        original = sorted(reader.raw_messages(), key=lambda r: (r[1], r[0]))
    by_time_and_data = {(t, d): topic for topic, t, d in original}
    per_chunk = _chunk_messages(mcap)
    cuts = sorted({*range(0, len(data), 499), *(v + d for v in layout.values() for d in (-1, 0, 1)),
                   len(data) - 1, 5, 8, 9})
    previous = -1
    for cut in (c for c in cuts if 0 <= c < len(data)):
        bag = tmp_path / f"cut{cut}"
        bag.mkdir()
        (bag / f"cut{cut}_0.mcap").write_bytes(data[:cut])
        want = sorted(((by_time_and_data[(t, d)], t, d) for end, msgs in per_chunk if end <= cut
                       for _, t, d in msgs), key=lambda r: (r[1], r[0]))
        try:
            report = recover(bag)
        except HeliRunError:
            assert want == [], cut  # exit 1 only when no chunk is complete
            count = 0
        else:
            with AnyReader([bag]) as reader:
                got = sorted(((c.topic, t, bytes(raw)) for c, t, raw in reader.messages()),
                             key=lambda r: (r[1], r[0]))
            assert got == want, cut  # exactly the chunks that end before the cut, byte for byte
            assert report.message_count == len(got) and report.bytes_total == cut
            count = len(got)
        assert count >= previous, cut  # never fewer messages from a longer file
        previous = count
    assert previous == len(original) == len(expected_messages())  # a cut in the summary loses nothing


def _chunk_indexes(mcap: Path) -> list[ChunkIndex]:
    with open(mcap, "rb") as stream:
        return sorted(make_reader(stream).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def _chunk_records(mcap: Path) -> list[list[object]]:
    """The records inside each chunk, in file order, from mcap's stream reader."""
    with open(mcap, "rb") as stream:
        return [list(breakup_chunk(r)) for r in StreamReader(stream, emit_chunks=True).records
                if isinstance(r, Chunk)]


def _chunk_intact(data: bytes | bytearray, start: int) -> bool:
    """Whether the Chunk record at ``start`` decompresses to its stored size and CRC (checked
    here with zstandard/lz4 and zlib, independently of the code under test)."""
    import zlib

    pos = start + 9 + 16
    size, crc = struct.unpack_from("<QI", data, pos)
    pos += 12
    (n,) = struct.unpack_from("<I", data, pos)
    compression = bytes(data[pos + 4:pos + 4 + n]).decode()
    pos += 4 + n
    (m,) = struct.unpack_from("<Q", data, pos)
    raw = bytes(data[pos + 8:pos + 8 + m])
    try:
        if compression == "zstd":
            import zstandard

            raw = zstandard.ZstdDecompressor().decompress(raw, max_output_size=size)
        elif compression == "lz4":
            import lz4.frame

            raw = lz4.frame.decompress(raw)
    except Exception:  # noqa: BLE001 - any decoding failure means damaged
        return False
    return len(raw) == size and zlib.crc32(raw) == crc


def _breaking_offset(data: bytearray, start: int) -> int:
    """An offset in the compressed bytes of the chunk at ``start`` where one flipped bit damages
    it.  The compressed content differs from run to run (rclpy leaves CDR padding bytes
    uninitialised), and now and then a flip near the end of a zstd frame still decodes to the
    same data; the search starts 20 bytes before the chunk's end, as the test always did."""
    (length,) = struct.unpack_from("<Q", data, start + 1)
    end = start + 9 + length
    for offset in range(end - 20, start + 9 + 40, -1):
        data[offset] ^= 0x01
        broken = not _chunk_intact(data, start)
        data[offset] ^= 0x01
        if broken:
            return offset
    raise AssertionError(f"no single-bit flip damages the chunk at byte {start}")


def _flip_chunks(src: Path, dst: Path, indexes: list[int], where: str = "compressed") -> Path:
    """A copy of the bag ``src`` (no metadata.yaml) with one byte flipped in each chunk of
    ``indexes``: in its compressed bytes (caught by decompression or the CRC), or in its
    stored uncompressed CRC (opcode u8, length u64, start/end time u64, size u64, then CRC)."""
    mcap = next(src.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    chunks = _chunk_indexes(mcap)
    for index in indexes:
        chunk = chunks[index]
        if where == "compressed":
            data[_breaking_offset(data, chunk.chunk_start_offset)] ^= 0x01
        else:
            data[chunk.chunk_start_offset + 9 + 24] ^= 0x01
    dst.mkdir(parents=True)
    (dst / f"{dst.name}_0.mcap").write_bytes(bytes(data))
    return dst


def _recovered(bag: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([bag]) as reader:
        return sorted(((c.topic, t, bytes(raw)) for c, t, raw in reader.messages()),
                      key=lambda r: (r[1], r[0], r[2]))


def _all_but(mcap: Path, lost: set[int]) -> list[tuple[str, int, bytes]]:
    """The messages of the intact bag file ``mcap`` outside the chunks ``lost``, with topics."""
    with open(mcap, "rb") as stream:
        summary = make_reader(stream).get_summary()
    return sorted(((summary.channels[c].topic, t, d) for i, (_, msgs) in enumerate(_chunk_messages(mcap))
                   if i not in lost for c, t, d in msgs), key=lambda r: (r[1], r[0], r[2]))


@pytest.mark.parametrize("index", [0, 1])
@pytest.mark.parametrize("where", ["compressed", "header"])
def test_recover_skips_a_damaged_chunk(where: str, index: int, standard: Path, tmp_path: Path) -> None:
    """A flipped byte in one chunk: that chunk is skipped, every other one is kept byte for
    byte; the first chunk defines the channels, which then come from the summary."""
    mcap = standard / "run1_0.mcap"
    chunks = _chunk_indexes(mcap)
    bag = _flip_chunks(standard, tmp_path / "flipped", [index], where)
    report = recover(bag)
    assert _recovered(bag) == _all_but(mcap, {index}) and report.message_count == len(_all_but(mcap, {index}))
    damaged = chunks[index]
    assert [(s.offset, s.length) for s in report.skipped] == [(damaged.chunk_start_offset, damaged.chunk_length)]
    assert f"invalid CHUNK record at byte {damaged.chunk_start_offset}" in report.skipped[0].reason
    assert report.chunks == len(chunks) - 1 and report.bytes_dropped == damaged.chunk_length
    assert report.stop_reason == "footer and end magic reached" and report.messages_unresolved == 0
    defined_there = [r.topic for r in _chunk_records(mcap)[index] if isinstance(r, Channel)]
    assert sorted(report.topics_from_summary) == sorted(defined_there)
    assert index != 0 or sorted(defined_there) == sorted(TYPES)  # the case the summary is needed for
    assert {e for e in report.messages} == set(TYPES)  # every topic is declared in the new bag


def test_info_then_recover_a_damaged_chunk(standard: Path, tmp_path: Path, capsys) -> None:
    """The reviewer's case through the CLI: `heli bag info` names the damage and the recover
    command; that command keeps every other chunk; the result verifies."""
    mcap = standard / "run1_0.mcap"
    chunks = _chunk_indexes(mcap)
    bag = _flip_chunks(standard, tmp_path / "flipped", [1])
    code = main(["bag", "info", str(bag / "flipped_0.mcap")])
    out, err = capsys.readouterr()
    _check_one_line(code, out, err, "heli bag: error: ", f"damaged at byte {chunks[1].chunk_start_offset} of ")
    # flipped/ has no metadata.yaml: info reads it as an unfinished recording; its file is damaged
    assert main(["bag", "info", str(bag)]) == 2 and "heli bag recover" in capsys.readouterr().err
    assert err.endswith(f"; run `heli bag recover {bag / 'flipped_0.mcap'}`\n"), err
    code = main(["bag", "recover", str(bag / "flipped_0.mcap")])
    out, err = capsys.readouterr()
    assert (code, err) == (0, ""), err
    lines = out.splitlines()
    assert f"skipped 1 damaged chunk ({chunks[1].chunk_length} bytes):" in lines
    assert any(line.startswith(f"  invalid CHUNK record at byte {chunks[1].chunk_start_offset} (") for line in lines)
    assert f"dropped {chunks[1].chunk_length} of {mcap.stat().st_size} bytes (the data section is complete)" in lines
    assert main(["bag", "info", "--json", str(bag)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["verified"] and info["message_count"] == len(_all_but(mcap, {1}))


def test_several_damaged_chunks(standard: Path, tmp_path: Path, capsys) -> None:
    mcap = standard / "run1_0.mcap"
    chunks = _chunk_indexes(mcap)
    bag = _flip_chunks(standard, tmp_path / "copy" / "run1", [1, 3])  # the name metadata.yaml has
    shutil.copy(standard / "metadata.yaml", bag / "metadata.yaml")
    code = main(["bag", "info", str(bag)])
    out, err = capsys.readouterr()
    _check_one_line(code, out, err, "heli bag: error: ",
                    f"damaged at byte {chunks[1].chunk_start_offset} of {mcap.stat().st_size} (invalid CHUNK")
    assert err.endswith(f"); 2 damaged chunks; run `heli bag recover {bag}`\n"), err
    report = recover(bag)
    assert [s.offset for s in report.skipped] == [chunks[1].chunk_start_offset, chunks[3].chunk_start_offset]
    assert report.bytes_dropped == chunks[1].chunk_length + chunks[3].chunk_length
    assert _recovered(bag) == _all_but(mcap, {1, 3})
    assert sorted(p.name for p in bag.iterdir()) == [
        "metadata.yaml", "metadata.yaml.damaged", "run1_0.mcap", "run1_0.mcap.damaged"]


def test_every_chunk_damaged_is_exit_1(standard: Path, tmp_path: Path, capsys) -> None:
    chunks = _chunk_indexes(standard / "run1_0.mcap")
    bag = _flip_chunks(standard, tmp_path / "all", list(range(len(chunks))))
    before = {p.name: p.read_bytes() for p in bag.iterdir()}
    code = main(["bag", "recover", str(bag)])
    out, err = capsys.readouterr()
    assert code == 1 and out == "" and err.count("\n") == 1, err
    assert "nothing to recover: no complete message in " in err
    assert f"({len(chunks)} damaged chunks skipped, footer and end magic reached)" in err
    assert {p.name: p.read_bytes() for p in bag.iterdir()} == before


def _late_topic_bag(path: Path) -> Path:
    """A bag whose DIAG channel is first defined in its second chunk (JS in its first)."""
    from test.bags import diagnostics, joint_state

    with BagWriter(path, chunk_size=CHUNK_SIZE) as bag:
        bag.add_topic(JS, TYPES[JS])
        for i in range(10):
            bag.write(JS, joint_state(i)[1], joint_state(i)[0])
        bag.flush()
        bag.add_topic(DIAG, TYPES[DIAG])
        for i in range(10, 40):
            bag.write(JS, joint_state(i)[1], joint_state(i)[0])
            if i % 10 == 0:
                bag.write(DIAG, *reversed(diagnostics(i // 10)))
            if i % 10 == 5:
                bag.flush()
    return path


@pytest.mark.parametrize("summary", ["intact", "cut", "damaged"])
def test_channel_defined_only_in_a_skipped_chunk(summary: str, tmp_path: Path) -> None:
    """Messages on a channel whose only definition was in a skipped chunk: taken from the
    summary when there is a usable one, else dropped and counted."""
    src = _late_topic_bag(tmp_path / "late")
    mcap = src / "late_0.mcap"
    records = _chunk_records(mcap)
    where = [i for i, recs in enumerate(records) if any(isinstance(r, Channel) and r.topic == DIAG for r in recs)]
    assert len(where) == 1 and where[0] > 0
    bag = _flip_chunks(src, tmp_path / "bag", where)
    data = (bag / "bag_0.mcap").read_bytes()
    summary_start = _FOOTER.unpack_from(data, len(data) - _MAGIC_LEN - _FOOTER.size)[2]
    if summary == "cut":  # the data section ends with DataEnd; the summary is gone
        (bag / "bag_0.mcap").write_bytes(data[:summary_start])
    elif summary == "damaged":  # the summary CRC in the footer no longer matches
        flipped = bytearray(data)
        flipped[summary_start + 30] ^= 0x01
        (bag / "bag_0.mcap").write_bytes(bytes(flipped))
    report = recover(bag)
    want = _all_but(mcap, set(where))
    later_diag = [r for r in want if r[0] == DIAG]
    assert later_diag  # the case under test: DIAG messages after the damaged chunk
    if summary == "intact":
        assert _recovered(bag) == want
        assert report.topics_from_summary == [DIAG] and report.messages_unresolved == 0
    else:
        assert _recovered(bag) == [r for r in want if r[0] != DIAG]
        assert report.topics_from_summary == [] and report.messages_unresolved == len(later_diag)
        assert report.messages == {JS: len(want) - len(later_diag)}
        assert (f"dropped {len(later_diag)} message{'s' * (len(later_diag) != 1)} on channels defined "
                f"only in a skipped chunk (no usable summary)") in report.lines()


# ---------------------------------------------------------------------- bag info output
def test_bag_info_output(standard: Path, capsys) -> None:
    rows = expected_messages()
    start, end = rows[0][1], rows[-1][1]
    assert main(["bag", "info", str(standard)]) == 0
    out = capsys.readouterr().out.splitlines()
    field = {line.split(":", 1)[0]: line.split(":", 1)[1].strip() for line in out if not line.startswith(" ")}
    assert field["Files"] == "run1_0.mcap"
    assert field["Storage id"] == "mcap" and field["ROS Distro"] == "jazzy"
    assert field["Messages"] == str(len(rows))
    duration = end - start
    assert field["Duration"] == f"{duration // 10**9}.{duration % 10**9:09d}s"
    # 1_700_000_000 s after the epoch is 2023-11-14 22:13:20 UTC
    assert field["Start"] == f"Nov 14 2023 22:13:20.{start % 10**9:09d} UTC ({start} ns)"
    assert field["End"] == f"Nov 14 2023 22:13:20.{end % 10**9:09d} UTC ({end} ns)"
    assert start == T0_NS
    size = (standard / "run1_0.mcap").stat().st_size
    assert field["Bag size"] == f"{size / 1024:.1f} KiB"
    topic_lines = [line.split("Topic: ", 1)[1] for line in out if "Topic: " in line]
    counts = {JS: N_JS, CLOCK: N_CLOCK, TRAJ: N_TRAJ, DIAG: N_DIAG}
    assert sorted(topic_lines) == sorted(
        f"{t} | Type: {TYPES[t]} | Count: {n} | Serialization Format: cdr" for t, n in counts.items())
    assert field["Verified"].startswith(f"{len(_chunk_messages(standard / 'run1_0.mcap'))} chunks")

    assert main(["bag", "info", "--json", str(standard / "run1_0.mcap")]) == 0  # the file itself
    info = json.loads(capsys.readouterr().out)
    assert (info["start_ns"], info["end_ns"], info["duration_ns"]) == (start, end, duration)
    assert {t["name"]: t["count"] for t in info["topics"]} == counts
    assert info["bag_size_bytes"] == size and info["custom_data"] == {"run": "unit-test"}


# --------------------------------------------------------------------------- bounded reading
#: Every command that reads a bag's chunks, with the prefix of its error line.
READERS = {
    "info": (["bag", "info"], "heli bag: error: "),
    "analyze": (["analyze"], "heli analyze: error: "),
    "replay": (["replay"], "heli replay: error: "),
    "recover": (["bag", "recover"], "heli bag: error: "),
}
_CHUNK_SIZE_AT = 9 + 16  # a Chunk record's uncompressed_size: after opcode, length, start and end time


def _declaring(src: Path, dst: Path, index: int, size: int) -> tuple[Path, ChunkIndex]:
    """A copy of the bag ``src`` whose chunk ``index`` declares ``size`` uncompressed bytes
    (only that field changes: the summary, its CRC and the chunk's data are intact)."""
    bag, mcap = _copy(src, dst)
    chunk = _chunk_indexes(mcap)[index]
    raw = bytearray(mcap.read_bytes())
    struct.pack_into("<Q", raw, chunk.chunk_start_offset + _CHUNK_SIZE_AT, size)
    mcap.write_bytes(bytes(raw))
    return bag, chunk


def _exit_status(argv: list[str]) -> int:
    """``main(argv)``; a usage error (argparse exits) gives its exit status."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def _refused(capsys, command: str, bag: Path, *args: str) -> str:
    argv, prefix = READERS[command]
    code = _exit_status([*argv, str(bag), *args])
    out, err = capsys.readouterr()
    usage = f"heli {' '.join(argv)}: error: argument "  # argparse's own line names the subcommand
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, (code, err)
    assert err.startswith(prefix) or err.startswith(usage), err
    return err


@pytest.mark.parametrize("command", sorted(READERS))
def test_a_chunk_declaring_more_than_the_limit_is_refused(command: str, standard: Path, tmp_path: Path,
                                                          capsys) -> None:
    """A chunk that declares 3 GiB (the default limit is 256 MiB) is refused before anything
    is decompressed: one line naming the chunk, its declared size and the option; nothing is
    written by recover.  (The chunk's real data are small: a reader that trusted the field
    and read on, as before, exited 0.)"""
    bag, chunk = _declaring(standard, tmp_path / "big", 1, 3 << 30)
    before = _tree_of(tmp_path)
    err = _refused(capsys, command, bag)
    assert f"chunk 2 of {len(_chunk_indexes(standard / 'run1_0.mcap'))} (at byte {chunk.chunk_start_offset})" in err \
        or f"chunk 2 (at byte {chunk.chunk_start_offset})" in err, err
    assert f"declares {3 << 30} bytes uncompressed (3072.0 MiB), more than the limit of 256 MiB; " \
           f"--max-chunk-mb raises it (at most 16384)" in err, err
    assert _tree_of(tmp_path) == before


def _tree_of(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_size for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("command", sorted(READERS))
def test_a_chunk_declaring_9e18_bytes_is_refused_or_skipped(command: str, standard: Path, tmp_path: Path,
                                                            capsys) -> None:
    """uncompressed_size 9.3e18 (more than any limit): was an OverflowError traceback in every
    command.  The readers refuse it as damaged, naming the chunk and the size, and recover
    skips it as a damaged chunk and keeps the others."""
    size = 9_300_000_000_000_000_000
    bag, chunk = _declaring(standard, tmp_path / "huge", 1, size)
    if command == "recover":
        code = main(["bag", "recover", str(bag), "--out", str(tmp_path / "out")])
        out, err = capsys.readouterr()
        assert code == 0 and err == "", (code, err)
        assert f"invalid CHUNK record at byte {chunk.chunk_start_offset} (chunk 2 (at byte " \
               f"{chunk.chunk_start_offset}) declares {size} bytes uncompressed, more than any --max-chunk-mb " \
               f"(at most 16384 MiB) allows: damaged)" in out, out
        assert _recovered(tmp_path / "out") == _all_but(standard / "run1_0.mcap", {1})
        return
    err = _refused(capsys, command, bag)
    assert f"(at byte {chunk.chunk_start_offset}) declares {size} bytes uncompressed" in err, err
    assert "damaged" in err and "heli bag recover" in err, err


@pytest.mark.parametrize("value", ["0", "16385", "-1", "1.5", "many"])
@pytest.mark.parametrize("command", sorted(READERS))
def test_max_chunk_mb_outside_its_range_is_one_line(command: str, value: str, standard: Path, capsys) -> None:
    err = _refused(capsys, command, standard, "--max-chunk-mb", value)
    assert "--max-chunk-mb" in err and ("[1, 16384]" in err or "invalid int value" in err), err


#: Zero bytes the bomb's frame expands to past its chunk's records (the compressed file stays
#: about 150 kB).
BOMB_EXTRA = 768 << 20


def _peak_rss_kib(argv: list[str], cwd: Path) -> tuple[subprocess.CompletedProcess, int]:
    """Run ``argv`` as the only child of a fresh Python and return it with its peak resident
    memory (ru_maxrss of RUSAGE_CHILDREN, KiB): no other child of the test counts."""
    probe = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
             "sys.stdout.write(repr((r.returncode, r.stdout, r.stderr, "
             "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)))")
    res = subprocess.run([sys.executable, "-c", probe, *argv], capture_output=True, text=True, timeout=300,
                         cwd=cwd, env={**os.environ, "MPLBACKEND": "Agg"})
    assert res.returncode == 0, res.stderr
    code, out, err, rss = eval(res.stdout)  # noqa: S307 - our own probe's repr
    return subprocess.CompletedProcess(argv, code, out, err), rss


@pytest.mark.slow
def test_a_decompression_bomb_is_refused_in_bounded_memory(standard: Path, tmp_path: Path) -> None:
    """A 150 kB bag whose first zstd chunk expands to 768 MiB more than it declares: every
    command stops at the declared size plus one byte.  Each one's peak memory is measured in
    its own process against the same command on the intact bag: a command that expanded the
    frame (as each did: 3 GB for a 3 GB frame) would need 768 MiB more; the bound allows 64 MiB
    for what differs between the two runs (the refused chunk is a few kB)."""
    bomb = bomb_bag(tmp_path / "bomb", BOMB_EXTRA, chunk_size=CHUNK_SIZE)
    assert sum(f.stat().st_size for f in bomb.iterdir()) < 400_000
    base = [sys.executable, "-m", "heli_2dof.cli.main"]
    for command, (argv, prefix) in sorted(READERS.items()):
        extra = ["--out", str(tmp_path / f"out-{command}")] if command == "recover" else []
        ref, ref_rss = _peak_rss_kib([*base, *argv, str(standard), *(
            ["--out", str(tmp_path / f"ref-{command}")] if command == "recover" else [])], tmp_path)
        res, rss = _peak_rss_kib([*base, *argv, str(bomb), *extra], tmp_path)
        assert rss < ref_rss + (64 << 10), (command, rss, ref_rss)
        assert "Traceback" not in res.stderr, res.stderr
        if command == "recover":  # the bomb chunk is skipped as damaged, the rest recovered
            assert res.returncode == 0 and "chunk decompressed to more than" in res.stdout, res
        else:
            lines = [line for line in res.stderr.splitlines() if "[replay]: replaying " not in line]
            assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith(prefix), res.stderr
            assert "chunk decompressed to more than" in lines[0], lines[0]


# --------------------------------------------------------------------------- unusable paths
def _long_paths(tmp_path: Path) -> dict[str, tuple[str, str]]:
    return {"path_max": (str(tmp_path / "/".join(["d" * 200] * 25)), "PATH_MAX"),
            "name_max": (str(tmp_path / ("n" * 300) / "bag"), "NAME_MAX")}


@pytest.mark.parametrize("kind", ["path_max", "name_max"])
@pytest.mark.parametrize("argv", [
    ["bag", "info", "{p}"], ["bag", "info", "{p}", "--no-verify"], ["analyze", "{p}"], ["analyze", "{std}", "{p}"],
    ["analyze", "{std}", "--report", "{p}"], ["analyze", "{std}", "--plots", "{p}"], ["replay", "{p}"],
    ["replay", "{p}", "--through", "adaptive", "--config", "config/realtime.yaml"],
    ["replay", "{std}", "--through", "adaptive", "--config", "{p}"],
    ["bag", "recover", "{p}"], ["bag", "recover", "{std}", "--out", "{p}"],
], ids=lambda a: "-".join(w.strip("{}-") for w in a))
def test_a_path_the_system_cannot_take_is_one_line(argv: list[str], kind: str, standard: Path, tmp_path: Path,
                                                   capsys) -> None:
    """Longer than PATH_MAX, or with a component longer than NAME_MAX: was an OSError
    traceback in bag info, analyze and replay; now one line naming the limit, exit 2, before
    anything is read or written."""
    path, limit = _long_paths(tmp_path)[kind]
    code = _exit_status([a.format(p=path, std=standard) for a in argv])
    out, err = capsys.readouterr()
    assert code == 2 and out == "" and err.count("\n") == 1 and "Traceback" not in err, (code, err)
    prog = " ".join(argv[:2] if argv[0] == "bag" else argv[:1])  # argparse names the subcommand
    assert err.startswith(f"heli {prog}: error: argument ") and limit in err, err


def _one_big_message(path: Path, chunked: bool) -> bytes:
    """Write a bag (``chunked``) or a bare unchunked ``.mcap`` file with one JointState of
    1.5 MiB at ``path``; its CDR bytes."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.position = [0.5] * (3 << 16)  # 196 608 float64: 1.5 MiB
    data = serialize_message(msg)
    if chunked:
        with BagWriter(path, chunk_size=4 << 20) as bag:
            bag.add_topic(JS, TYPES[JS])
            bag.write_serialized(JS, data, T0_NS)
        return data
    from mcap.writer import Writer

    from heli_bag.schema import message_definition

    with open(path, "wb") as fh:
        w = Writer(fh, use_chunking=False)
        w.start(profile="ros2", library="test")
        cid = w.register_channel(JS, "cdr", w.register_schema(TYPES[JS], "ros2msg",
                                                              message_definition(TYPES[JS]).encode()))
        w.add_message(cid, log_time=T0_NS, data=data, publish_time=T0_NS)
        w.finish()
    return data


@pytest.mark.parametrize("chunked", [True, False], ids=["chunk", "message_record"])
@pytest.mark.parametrize("command", ["info", "recover"])
def test_max_chunk_mb_sets_the_limit(command: str, chunked: bool, tmp_path: Path, capsys) -> None:
    """A 1.5 MiB chunk, or a message record of 1.5 MiB outside any chunk (a file without
    chunk indexes), is read with the default limit and refused with --max-chunk-mb 1."""
    bag = tmp_path / ("big" if chunked else "big.mcap")
    data = _one_big_message(bag, chunked)
    extra = ["--out", str(tmp_path / "out")] if command == "recover" else []
    err = _refused(capsys, command, bag, "--max-chunk-mb", "1", *extra)
    what = ("chunk 1 (at byte ", "chunk 1 of 1 (at byte ") if chunked else ("the MESSAGE record at byte ",)
    assert any(w in err for w in what) and "more than the limit of 1 MiB; --max-chunk-mb raises it" in err, err
    assert not (tmp_path / "out").exists()
    assert main([*READERS[command][0], str(bag), *extra]) == 0, capsys.readouterr()
    with BagReader(tmp_path / "out" if command == "recover" else bag) as reader:
        assert [(t, n, len(m.position)) for t, n, m in reader.messages()] == [(JS, T0_NS, 3 << 16)]
    assert len(data) > 1 << 20


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_chunk_data_stops_one_byte_past_the_declared_size(compression: str) -> None:
    """64 MiB of zeros in a frame (its content size in its header), declared as 1000 bytes:
    refused after at most 1001 bytes of output, and what Python allocates meanwhile stays
    within a few blocks (tracemalloc), not 64 MiB; declared as 64 MiB it is read whole."""
    import tracemalloc

    import lz4.frame
    import zstandard

    from heli_bag.reader import chunk_data

    zeros = bytes(64 << 20)
    body = zstandard.compress(zeros) if compression == "zstd" else lz4.frame.compress(zeros)
    del zeros
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="chunk decompressed to more than 1000 bytes, it declares 1000"):
            chunk_data(compression, body, 1000, 0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20, peak
    assert chunk_data(compression, body, 64 << 20, 0) == bytes(64 << 20)
