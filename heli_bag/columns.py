"""Bulk decoding of a bag's fixed-layout messages into numpy columns.

A recorded run holds tens of thousands of messages per topic that differ only in their
stamp and their float64 values: every ``/heli/joint_states`` message has the same names,
the same sequence lengths and so the same CDR layout.  Decoding each one with rclpy (and
the ``mcap`` reader's per-record objects) makes reading a long run back slow
(benchmarks/bagread.py measures it).  :func:`read_columns` instead

1. reads each chunk once (CRC checked, as :class:`heli_bag.BagReader` does) and finds every
   message through the chunk's message index, with numpy: the record at each indexed offset
   must be a Message record of that channel and log time inside the chunk, or the fast
   path is refused (``None``) and the caller decodes message by message;
2. orders each topic's messages by (log time, chunk, offset), the order of
   ``BagReader.messages`` (the ``mcap`` reader's log-time order);
3. groups the messages of a topic by layout: the walk of :func:`layout` over the first
   message of a group gives where its stamp and float64 fields sit and which bytes are
   padding; every message of the same length whose other bytes (length prefixes, strings,
   the other fields) equal the first one's has that layout, and its stamp and values are
   read as columns.  The first message of each group is decoded with rclpy (its strings,
   e.g. JointState names, are those of the whole group).  Messages of no group after
   ``MAX_GROUPS`` groups are decoded one by one with rclpy.

The result equals decoding every message with rclpy (test_bag checks it on recorded and
hand-built bags).  Only the fields the caller needs are columns: the header stamp and the
float64 sequences and arrays, by path (``position``, ``points[0].positions``).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from heli_bag.reader import chunk_data
from heli_bag.schema import message_fields

__all__ = ["Group", "TopicColumns", "layout", "read_columns"]

#: Distinct layouts per topic read as columns; the rest is decoded message by message.
MAX_GROUPS = 8
_SIZES = {
    "bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2,
    "int32": 4, "uint32": 4, "float32": 4, "int64": 8, "uint64": 8, "float64": 8,
}
_U32 = struct.Struct("<I")
_MSG_HEAD = 31  # Message record: opcode u8, length u64, channel u16, sequence u32, log u64, publish u64


class _Layout(Exception):
    pass


@dataclass
class Layout:
    """Where one message's fields sit (offsets into its CDR bytes, header included)."""

    stamp: tuple[int, int] | None  # offsets of header.stamp.sec (int32) and .nanosec (uint32)
    floats: dict[str, tuple[int, int]]  # path -> (offset, count) of a float64 sequence / array
    padding: list[tuple[int, int]]  # alignment padding (start, end)


def layout(type_name: str, data: bytes) -> Layout:
    """The :class:`Layout` of ``data``, a little-endian CDR message of ``type_name``.

    Raises ``ValueError`` if the bytes are not a complete message of that type, or the type
    has fields this walk does not handle (``wstring``).
    """
    if len(data) < 4 or data[:2] != b"\x00\x01":
        raise ValueError("not little-endian CDR")
    out = Layout(None, {}, [])
    buf = memoryview(data)[4:]
    try:
        end = _walk(type_name, buf, 0, "", out, ())
    except (_Layout, struct.error, IndexError) as exc:
        raise ValueError(f"not a complete {type_name}: {exc}") from None
    if end > len(buf):
        raise ValueError(f"not a complete {type_name}")
    return out


def _align(pos: int, size: int, out: Layout) -> int:
    new = (pos + size - 1) & -size
    if new > pos:
        out.padding.append((pos + 4, new + 4))
    return new


def _walk(type_name: str, buf, pos: int, path: str, out: Layout, stack: tuple[str, ...]) -> int:
    if type_name in stack:
        raise _Layout(f"recursive type {type_name}")
    fields = message_fields(type_name)
    if not fields:  # ROS adds 'uint8 structure_needs_at_least_one_member'
        return pos + 1
    stack = (*stack, type_name)
    for name, base, array in fields:
        here = f"{path}{name}"
        if array is None:
            pos = _element(base, buf, pos, here, out, stack)
            continue
        if array == -1:
            pos = _align(pos, 4, out)
            count = _U32.unpack_from(buf, pos)[0]
            pos += 4
        else:
            count = array
        if base in _SIZES:
            if count:
                pos = _align(pos, _SIZES[base], out)
                if base == "float64":
                    out.floats[here] = (pos + 4, count)
                pos += _SIZES[base] * count
                if pos > len(buf):
                    raise _Layout("a sequence runs past the end")
        else:
            for i in range(count):
                pos = _element(base, buf, pos, f"{here}[{i}]", out, stack)
    return pos


def _element(base: str, buf, pos: int, path: str, out: Layout, stack: tuple[str, ...]) -> int:
    if base == "wstring":
        raise _Layout("wstring")
    if base == "string":
        pos = _align(pos, 4, out)
        n = _U32.unpack_from(buf, pos)[0]
        pos += 4 + n
        if pos > len(buf):
            raise _Layout("a string runs past the end")
        return pos
    if base in _SIZES:
        pos = _align(pos, _SIZES[base], out)
        if base == "float64":
            out.floats[path] = (pos + 4, 1)
        return pos + _SIZES[base]
    pkg, _, name = base.partition("/")
    full = f"{pkg}/msg/{name}"
    start = (pos + 3) & -4  # where a Time's int32 sec sits once aligned
    pos = _walk(full, buf, pos, path + ".", out, stack)
    if path == "header.stamp" and full == "builtin_interfaces/msg/Time":
        out.stamp = (start + 4, start + 8)  # int32 sec, uint32 nanosec (after the 4-byte CDR header)
    return pos


@dataclass
class Group:
    """Messages of one topic with one layout: ``rows`` index the topic's messages."""

    rows: np.ndarray
    stamps: np.ndarray | None  # header.stamp in int64 ns, or None without a header
    floats: dict[str, np.ndarray]  # path -> (len(rows), count) float64
    first: Any  # the first message of the group, decoded (its strings hold for the group)


@dataclass
class TopicColumns:
    """One topic's messages in log-time order: ``log_times`` and how each one decodes."""

    log_times: np.ndarray
    groups: list[Group] = field(default_factory=list)
    others: list[tuple[int, Any]] = field(default_factory=list)  # (row, decoded message)

    def __len__(self) -> int:
        return int(self.log_times.size)


def _chunk_records(stream, index) -> bytes | None:
    """The decompressed records of the chunk of ``index`` (a ChunkIndex), CRC checked; its
    declared sizes were checked by :meth:`heli_bag.BagReader.check_chunks`."""
    stream.seek(index.chunk_start_offset)
    raw = stream.read(index.chunk_length)
    if len(raw) != index.chunk_length or raw[0] != 0x06:
        return None
    pos = 9 + 24  # opcode, record length; message start / end time, uncompressed size
    size = struct.unpack_from("<Q", raw, 9 + 16)[0]
    crc = _U32.unpack_from(raw, pos)[0]
    pos += 4
    n = _U32.unpack_from(raw, pos)[0]
    compression = raw[pos + 4:pos + 4 + n].decode("utf-8", "replace")
    pos += 4 + n
    length = struct.unpack_from("<Q", raw, pos)[0]
    pos += 8
    body = raw[pos:pos + length]
    if len(body) != length or compression not in ("zstd", ""):  # lz4 and others: message by message
        return None
    try:
        return chunk_data(compression, body, size, crc)
    except ValueError:  # damaged: the message-by-message path names it
        return None


def _message_index(stream, offset: int, end: int) -> dict[int, np.ndarray]:
    """The message index records between ``offset`` and ``end``: channel -> (n, 2) uint64."""
    stream.seek(offset)
    raw = stream.read(end - offset)
    out: dict[int, np.ndarray] = {}
    pos = 0
    while pos + 9 <= len(raw):
        opcode, length = struct.unpack_from("<BQ", raw, pos)
        body = pos + 9
        if opcode == 0x07 and length >= 6 and body + length <= len(raw):
            cid = struct.unpack_from("<H", raw, body)[0]
            n = _U32.unpack_from(raw, body + 2)[0]
            if n % 16 or 6 + n > length:
                raise _Layout("a message index of the wrong size")
            out[cid] = np.frombuffer(raw, dtype="<u8", count=n // 8, offset=body + 6).reshape(-1, 2)
        pos = body + length
    return out


def _gather(data: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    """``data[s:s + width]`` for every ``s`` of ``starts``, as rows of a new array."""
    return np.lib.stride_tricks.sliding_window_view(data, width)[starts]


def read_columns(reader, topics: list[str], decode, whole: frozenset[str] = frozenset(),
                 progress: Callable[[int], None] | None = None) -> dict[str, TopicColumns] | None:
    """``{topic: TopicColumns}`` of an open, checked :class:`heli_bag.BagReader`, one chunk at a time.

    Parameters
    ----------
    reader, topics, decode, whole, progress : BagReader, list of str, callable, frozenset of str, callable or None
        ``decode(topic, cdr_bytes)`` decodes one message (rclpy; BagError when it cannot); the messages of the
        topics in ``whole`` are all decoded, into ``others``; ``progress(log_time_ns)`` is called after each chunk.

    Returns
    -------
    dict of str to TopicColumns or None
        None where the bag cannot be read so (no chunk or message index, lz4 chunks, an index that misses its chunk).
    """
    summary = reader._summary  # noqa: SLF001 - heli_bag's own reader
    stream = reader._stream  # noqa: SLF001
    channels = {c.topic: cid for cid, c in summary.channels.items()}
    wanted = {channels[t]: t for t in topics if t in channels}
    counts = summary.statistics.channel_message_counts
    if not wanted or not summary.chunk_indexes:
        return None
    buffers: list[np.ndarray] = []
    found: dict[int, list[np.ndarray]] = {cid: [] for cid in wanted}  # (log time, data start, size) rows
    base = 0
    try:
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if progress is not None:
                progress(ci.message_end_time)
            offsets = {cid: off for cid, off in ci.message_index_offsets.items() if cid in wanted}
            if not offsets:
                continue
            data = _chunk_records(stream, ci)
            if data is None:
                return None
            start = min(ci.message_index_offsets.values())
            index = _message_index(stream, start, start + ci.message_index_length)
            arr = np.frombuffer(data, dtype=np.uint8)
            parts: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []  # cid, log, data start, size
            for cid in offsets:
                entries = index.get(cid)
                if entries is None:
                    return None
                log, off = entries[:, 0].astype(np.int64), entries[:, 1].astype(np.int64)
                if off.size and (off.min() < 0 or off.max() + _MSG_HEAD > arr.size
                                 or np.unique(off).size != off.size):
                    return None
                head = _gather(arr, off, _MSG_HEAD)
                length = head[:, 1:9].copy().view("<u8")[:, 0].astype(np.int64)
                if not (np.all(head[:, 0] == 0x05)
                        and np.all(head[:, 9:11].copy().view("<u2")[:, 0] == cid)
                        and np.all(head[:, 15:23].copy().view("<u8")[:, 0].astype(np.int64) == log)
                        and np.all(length >= 22) and np.all(off + 9 + length <= arr.size)):
                    return None
                order = np.argsort(off, kind="stable")  # file order: the tie-break of equal log times
                parts.append((cid, log[order], (off + _MSG_HEAD)[order], (length - 22)[order]))
            # keep the wanted messages' data only; rows: log time, data start in the kept buffers, size
            view = memoryview(data)
            kept = np.frombuffer(b"".join(view[a:a + n] for _, _, start, size in parts
                                          for a, n in zip(start.tolist(), size.tolist())), dtype=np.uint8)
            at = base
            for cid, log, _, size in parts:
                firsts = at + np.cumsum(size) - size
                found[cid].append(np.stack([log, firsts, size], axis=1))
                at += int(size.sum())
            buffers.append(kept)
            base += kept.size
    except (_Layout, struct.error, ValueError, OSError):
        return None
    if not buffers:
        return None
    blob = np.concatenate(buffers)
    out: dict[str, TopicColumns] = {}
    for cid, topic in wanted.items():
        rec = np.concatenate(found[cid]) if found[cid] else np.empty((0, 3), dtype=np.int64)
        if rec.shape[0] != counts.get(cid, 0):
            return None
        rec = rec[np.lexsort((rec[:, 1], rec[:, 0]))]  # log time, then file position (kept in file order)
        out[topic] = _decode_topic(reader.topics[topic], topic, blob, rec, decode, 0 if topic in whole else MAX_GROUPS)
    return out


def _decode_topic(type_name: str, topic: str, blob: np.ndarray, rec: np.ndarray, decode,
                  max_groups: int) -> TopicColumns:
    cols = TopicColumns(rec[:, 0].copy())
    todo = np.arange(rec.shape[0])
    while todo.size:
        if len(cols.groups) >= max_groups:
            break
        i0 = int(todo[0])
        start, size = int(rec[i0, 1]), int(rec[i0, 2])
        first_bytes = blob[start:start + size].tobytes()
        try:
            lay = layout(type_name, first_bytes)
        except ValueError:
            lay = None
        first = decode(topic, first_bytes)
        if lay is None:
            cols.others.append((i0, first))
            todo = todo[1:]
            continue
        same_size = todo[rec[todo, 2] == size]
        rows = _gather(blob, rec[same_size, 1], size)
        mask = np.ones(size, dtype=bool)  # the bytes that must equal the first message's
        if lay.stamp is not None:
            mask[lay.stamp[0]:lay.stamp[0] + 8] = False
        for off, count in lay.floats.values():
            mask[off:off + 8 * count] = False
        for a, b in lay.padding:
            mask[a:b] = False
        match = ~np.any((rows != rows[0]) & mask, axis=1)
        members, rows = same_size[match], rows[match]
        stamps = None
        if lay.stamp is not None:
            s = lay.stamp[0]
            sec = rows[:, s:s + 4].copy().view("<i4")[:, 0].astype(np.int64)
            nsec = rows[:, s + 4:s + 8].copy().view("<u4")[:, 0].astype(np.int64)
            stamps = sec * 1_000_000_000 + nsec
        floats = {path: rows[:, off:off + 8 * count].copy().view("<f8").reshape(-1, count)
                  for path, (off, count) in lay.floats.items()}
        cols.groups.append(Group(members, stamps, floats, first))
        todo = np.setdiff1d(todo, members, assume_unique=True)
    for i in todo.tolist():
        start, size = int(rec[i, 1]), int(rec[i, 2])
        cols.others.append((i, decode(topic, blob[start:start + size].tobytes())))
    return cols
