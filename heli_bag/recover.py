"""Recover the intact part of an unfinished or damaged bag (``heli bag recover``).

A recording that ends without :meth:`heli_bag.BagWriter.close` (SIGKILL, power loss, a full
disk) leaves a bag directory without ``metadata.yaml`` and an MCAP file without summary,
footer and end magic; a file can also be truncated or damaged later.  Everything up to the
last :meth:`~heli_bag.BagWriter.flush` is still on disk as complete chunks.

:class:`McapScanner` walks the MCAP file from the start, record by record (MCAP spec: the
magic, then ``opcode u8, length u64, body``), and checks each one: its bytes are all there,
its body parses, a chunk decompresses to its stated size and matches its uncompressed CRC
(when non-zero), every record inside a chunk is complete, and every message refers to a
channel and every channel to a schema seen before.  It stops at the first record that fails
and says why.  :func:`recover` writes the schemas, channels and messages of every block
accepted before that point into a new bag with :class:`heli_bag.BagWriter` (same layout,
``metadata.yaml``, ``rosbag2`` metadata record, each channel's ``offered_qos_profiles``),
with the original log times and CDR bytes (``write_serialized``).

Where the result goes:

* default, in place: the bag directory gets the recovered ``<name>_0.mcap`` and
  ``metadata.yaml``; the damaged file is kept beside it as ``<file>.damaged`` (and an old
  ``metadata.yaml`` as ``metadata.yaml.damaged``), never deleted;
* ``out=DIR``: a new bag at DIR (which must not exist or be empty); the input is untouched.

The new bag is written in a hidden temporary directory inside the target directory and moved
into place only once it is complete (``metadata.yaml`` last), so an interrupted recovery
leaves the input as it was.  A bag that is already finished and intact is left alone (with
``out`` it is copied through the writer).  A file that is not an MCAP file at all is a
:class:`~heli_2dof.errors.BagError` (exit status 2); an MCAP file with no complete message
(nothing was flushed before the crash) is a :class:`~heli_2dof.errors.HeliRunError` (exit
status 1) and changes nothing.
"""

from __future__ import annotations

import os
import shutil
import struct
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream

from heli_2dof.errors import BagError, HeliRunError
from heli_bag.reader import _MAGIC, _READ_ERRORS, BagReader, _first_line
from heli_bag.writer import BagWriter

__all__ = ["DAMAGED_SUFFIX", "Block", "McapScanner", "RecoveryReport", "ScanStop", "recover"]

#: Suffix of the damaged original kept next to an in-place recovery.
DAMAGED_SUFFIX = ".damaged"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode u8, body length u64
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel_id u16, sequence u32, log_time u64, publish_time u64
_CHUNK_COMPRESSION_AT = 28  # body offset of a chunk's compression string: 3 x u64 + crc u32
_COMPRESSIONS = {"zstd": "zstd", "lz4": "lz4", "": "none"}  # chunk field -> BagWriter argument
_TMP_PREFIX = ".heli-recover-"


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"opcode 0x{opcode:02x}"


class _Body(ReadDataStream):
    """A record body that raises on a short read (mcap's stream returns what is there)."""

    def __init__(self, data: bytes) -> None:
        super().__init__(BytesIO(data))

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile(f"field of {length} bytes, {len(data)} left in the record")
        return data


class _Invalid(Exception):
    """A record that is complete but not valid: the scan stops before it."""


# --------------------------------------------------------------------------- scanning
@dataclass(frozen=True)
class ScanStop:
    """Where and why a scan ended.

    ``offset`` is the first byte not accepted (the file size when the scan read it all);
    ``complete`` is true when the scan reached the footer and the end magic.
    """

    offset: int
    reason: str
    complete: bool


@dataclass(frozen=True)
class Block:
    """One accepted top-level record at byte ``offset`` of the file.

    ``records`` holds what recovery keeps from it: the Schema, Channel and Message records
    of a chunk, or the record itself for a top-level Header, Schema, Channel, Message or
    Metadata; it is empty for indexes, summary records and chunks scanned with
    ``unpack=False``.
    """

    offset: int
    opcode: int
    records: tuple[Any, ...] = ()


class McapScanner:
    """Walk an MCAP file from its start and validate each record; stop at the first bad one.

    Iterate to get the accepted :class:`Block` objects in file order; afterwards
    :attr:`stop` says where and why the scan ended.  ``unpack=False`` checks chunks by their
    decompression and CRC only (a chunk without CRC is still parsed), which is faster and
    enough to verify a finished file.  Raises :class:`BagError` when the file cannot be read
    or does not start with the MCAP magic.
    """

    def __init__(self, path: str | os.PathLike[str], *, unpack: bool = True) -> None:
        self.path = Path(path)
        self.unpack = unpack
        self.stop: ScanStop | None = None
        self.size = 0
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunks = 0  # complete, valid chunks accepted
        self.data_end = False  # the DataEnd record was reached: the data section is complete

    def __iter__(self) -> Iterator[Block]:
        try:
            with open(self.path, "rb") as stream:
                self.size = os.fstat(stream.fileno()).st_size
                yield from self._scan(stream)
        except OSError as exc:
            raise BagError(f"bag file {self.path}: cannot read: {_first_line(exc)}") from None

    def _end(self, offset: int, reason: str, complete: bool = False) -> None:
        self.stop = ScanStop(offset, reason, complete)

    def _scan(self, stream: BinaryIO) -> Iterator[Block]:
        magic = stream.read(len(_MAGIC))
        if magic != _MAGIC:
            if _MAGIC.startswith(magic):  # a prefix of the magic: cut off at the very start
                self._end(0, f"end of file inside the start magic ({len(magic)} bytes)")
                return
            raise BagError(f"bag file {self.path}: not an MCAP file (bad start magic)")
        offset = len(_MAGIC)
        while True:
            if offset == self.size:
                what = "the summary is cut short" if self.data_end else "an unfinished recording"
                self._end(offset, f"end of file after a complete record (no footer: {what})")
                return
            head = stream.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                self._end(offset, f"incomplete record header at byte {offset}")
                return
            opcode, length = _RECORD_HEAD.unpack(head)
            name = _opcode_name(opcode)
            available = self.size - offset - _RECORD_HEAD.size
            if opcode == 0:
                self._end(offset, f"invalid opcode 0x00 at byte {offset}")
                return
            if length > available:
                self._end(offset, f"incomplete {name} record at byte {offset} "
                                  f"({available} of {length} bytes)")
                return
            if self.header is None and opcode != Opcode.HEADER:
                self._end(offset, f"invalid file: {name} record at byte {offset} where the "
                                  f"Header record must be")
                return
            try:
                block = self._accept(stream, offset, opcode, length)
            except _Invalid as exc:
                self._end(offset, f"invalid {name} record at byte {offset} ({exc})")
                return
            except _READ_ERRORS as exc:
                self._end(offset, f"invalid {name} record at byte {offset} ({_first_line(exc)})")
                return
            end = offset + _RECORD_HEAD.size + length
            if opcode == Opcode.FOOTER:
                if stream.read(len(_MAGIC)) == _MAGIC and end + len(_MAGIC) == self.size:
                    self._end(self.size, "footer and end magic reached", complete=True)
                else:
                    self._end(end, f"footer at byte {offset} is not followed by the end magic")
                yield block
                return
            offset = end
            yield block

    def _accept(self, stream: BinaryIO, offset: int, opcode: int, length: int) -> Block:
        """Read and check one record whose bytes are all in the file (else raise)."""
        summary = self.data_end  # after DataEnd: the summary, checked by framing only
        if opcode in (Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT,
                      Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX, Opcode.STATISTICS,
                      Opcode.SUMMARY_OFFSET) or (summary and opcode != Opcode.FOOTER) or opcode > 0x0F:
            stream.seek(length, os.SEEK_CUR)  # indexes, attachments, unknown: not recovered
            return Block(offset, opcode)
        body = _Body(stream.read(length))
        if opcode == Opcode.HEADER:
            if self.header is not None:
                raise _Invalid("a second Header record")
            self.header = Header.read(body)
            return Block(offset, opcode, (self.header,))
        if opcode == Opcode.CHUNK:
            return Block(offset, opcode, self._chunk(Chunk.read(body)))
        if opcode == Opcode.DATA_END:
            self.data_end = True
            return Block(offset, opcode, (DataEnd.read(body),))
        if opcode == Opcode.FOOTER:
            return Block(offset, opcode, (Footer.read(body),))
        if opcode == Opcode.METADATA:
            return Block(offset, opcode, (Metadata.read(body),))
        return Block(offset, opcode, (self._inner(opcode, body, length),))

    def _chunk(self, chunk: Chunk) -> tuple[Any, ...]:
        """The records of a chunk, once it decompresses and its CRC matches."""
        data, size = get_chunk_data_stream(chunk, validate_crc=True)
        if size != chunk.uncompressed_size:
            raise _Invalid(f"decompressed to {size} bytes, the chunk says {chunk.uncompressed_size}")
        records: list[Any] = []
        if self.unpack or chunk.uncompressed_crc == 0:
            # Schemas and channels count only once the whole chunk is valid.
            schemas, channels = dict(self.schemas), dict(self.channels)
            while data.count < size:
                if size - data.count < _RECORD_HEAD.size:
                    raise _Invalid("ends inside a record header")
                opcode, length = data.read1(), data.read8()
                if length > size - data.count:
                    raise _Invalid(f"holds an incomplete {_opcode_name(opcode)} record")
                body = _Body(data.read(length))
                if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                    records.append(self._inner(opcode, body, length, schemas, channels))
            if self.unpack:
                self.schemas, self.channels = schemas, channels
            else:
                records = []
        self.chunks += 1
        return tuple(records)

    def _inner(
        self, opcode: int, body: _Body, length: int,
        schemas: dict[int, Schema] | None = None, channels: dict[int, Channel] | None = None,
    ) -> Schema | Channel | Message:
        """A Schema, Channel or Message record, checked against the ones seen before."""
        schemas = self.schemas if schemas is None else schemas
        channels = self.channels if channels is None else channels
        check = self.unpack  # verification only (unpack=False) does not follow the ids
        if opcode == Opcode.MESSAGE:
            if length < _MESSAGE_HEAD.size:
                raise _Invalid(f"a MESSAGE record of {length} bytes")
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack(body.read(_MESSAGE_HEAD.size))
            if check and channel_id not in channels:
                raise _Invalid(f"a message on channel {channel_id}, which is not defined before it")
            return Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                           publish_time=publish_time, data=body.read(length - _MESSAGE_HEAD.size))
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(body)
            if check and schemas.get(schema.id, schema) != schema:
                raise _Invalid(f"schema {schema.id} redefined differently")
            schemas[schema.id] = schema
            return schema
        channel = Channel.read(body)
        if check and channel.schema_id and channel.schema_id not in schemas:
            raise _Invalid(f"channel {channel.topic} refers to schema {channel.schema_id}, "
                           f"which is not defined before it")
        if check and channels.get(channel.id, channel) != channel:
            raise _Invalid(f"channel {channel.id} redefined differently")
        channels[channel.id] = channel
        return channel


def _framing(path: Path) -> tuple[dict[str, str], str | None]:
    """The ``custom_data`` of the file's ``rosbag2`` metadata record and its first chunk's
    compression, found by walking record headers only (bodies are skipped, not checked)."""
    custom: dict[str, str] = {}
    compression: str | None = None
    with open(path, "rb") as stream:
        size = os.fstat(stream.fileno()).st_size
        if stream.read(len(_MAGIC)) != _MAGIC:
            return custom, compression
        offset = len(_MAGIC)
        while offset + _RECORD_HEAD.size <= size:
            opcode, length = _RECORD_HEAD.unpack(stream.read(_RECORD_HEAD.size))
            if opcode in (0, Opcode.DATA_END) or length > size - offset - _RECORD_HEAD.size:
                break
            if opcode == Opcode.CHUNK and compression is None and length > _CHUNK_COMPRESSION_AT + 4:
                head = _Body(stream.read(min(length, _CHUNK_COMPRESSION_AT + 4 + 16)))
                head.read(_CHUNK_COMPRESSION_AT)
                name_length = head.read4()
                try:
                    compression = head.read(name_length).decode("utf-8") if name_length <= 16 else "?"
                except (EndOfFile, UnicodeDecodeError):
                    compression = "?"
            elif opcode == Opcode.METADATA:
                try:
                    record = Metadata.read(_Body(stream.read(length)))
                    info = yaml.safe_load(record.metadata.get("serialized_metadata", "")) \
                        if record.name == "rosbag2" else None
                    data = info.get("custom_data") if isinstance(info, dict) else None
                    if isinstance(data, dict):
                        custom = {str(k): str(v) for k, v in data.items()}
                except (*_READ_ERRORS, yaml.YAMLError):
                    pass  # a damaged record: its custom data is lost, the messages are not
            offset += _RECORD_HEAD.size + length
            stream.seek(offset)
    return custom, compression


# --------------------------------------------------------------------------- recovery
@dataclass
class RecoveryReport:
    """What :func:`recover` did.

    ``source``: the MCAP file read; ``output``: the bag directory holding the result;
    ``messages``: messages recovered per topic (topics without messages included);
    ``chunks``: complete, valid chunks kept; ``bytes_total`` / ``bytes_dropped``: size of
    the source and how many bytes at its end were not accepted; ``first_log_time_ns`` /
    ``last_log_time_ns``: range of the recovered log times (None without messages);
    ``stop_reason``: why the scan stopped; ``data_complete``: the whole data section was
    read (only the summary was missing or damaged); ``already_finished``: the bag was intact;
    ``copied``: a new bag was written (false for an intact bag repaired in place: nothing to
    do); ``damaged_copy``: where the original file was kept.
    """

    source: Path
    output: Path
    messages: dict[str, int] = field(default_factory=dict)
    chunks: int = 0
    bytes_total: int = 0
    bytes_dropped: int = 0
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None
    stop_reason: str = ""
    data_complete: bool = False
    already_finished: bool = False
    copied: bool = False
    damaged_copy: Path | None = None

    @property
    def message_count(self) -> int:
        return sum(self.messages.values())

    def lines(self) -> list[str]:
        """A human summary, one fact per line."""
        if not self.copied:
            return [f"{self.output}: already a finished bag ({self.message_count} messages); "
                    f"nothing to recover, nothing changed"]
        topics = len(self.messages)
        out = [f"recovered {self.message_count} messages on {topics} topic{'s' * (topics != 1)} "
               f"from {self.chunks} chunk{'s' * (self.chunks != 1)} of {self.source}"]
        if self.already_finished:
            out.append("the source was already a finished bag; copied")
        else:
            out.append(f"scan stopped: {self.stop_reason}")
            out.append(f"dropped {self.bytes_dropped} of {self.bytes_total} bytes"
                       + (" (the data section is complete)" if self.data_complete else ""))
        if self.last_log_time_ns is not None:
            out.append(f"log times {self.first_log_time_ns} .. {self.last_log_time_ns} ns")
        for topic, count in self.messages.items():
            out.append(f"  {topic}: {count}")
        out.append(f"bag: {self.output}")
        if self.damaged_copy is not None:
            out.append(f"original kept as: {self.damaged_copy}")
        return out


@dataclass(frozen=True)
class _Source:
    mcap: Path  # the file to read
    bag: Path | None  # the bag directory to repair in place (None: a bare file, out needed)


def _locate(path: Path) -> _Source:
    """The MCAP file to recover and the bag directory it belongs to."""
    if not path.exists():
        raise BagError(f"bag {path}: no such file or directory")
    if path.is_dir():
        mcaps = sorted(p for p in path.iterdir() if p.name.endswith(".mcap") and p.is_file())
        if not mcaps:
            raise BagError(f"bag {path}: no .mcap file to recover")
        if len(mcaps) > 1:
            raise BagError(f"bag {path}: {len(mcaps)} .mcap files (split bags are not supported)")
        return _Source(mcaps[0], path)
    if not path.is_file():
        raise BagError(f"bag {path}: not a file or directory")
    # In place only inside what looks like a bag directory: this file, and at most a
    # metadata.yaml and files kept by an earlier recovery.
    others = [p.name for p in path.parent.iterdir() if p.name != path.name]
    in_bag = all(name in ("metadata.yaml", "metadata.yaml.tmp") or name.endswith(DAMAGED_SUFFIX)
                 for name in others)
    return _Source(path, path.parent if in_bag else None)


def _intact(source: _Source) -> dict[str, int] | None:
    """Message counts of a finished bag whose every chunk reads back; None when it is not."""
    try:
        with BagReader(source.bag if source.bag is not None else source.mcap) as reader:
            if reader.mcap_path.resolve() != source.mcap.resolve():
                return None
            for _ in reader.raw_messages():
                pass
            return dict(reader.message_counts)
    except BagError:
        return None


def _metadata_custom_data(bag: Path | None) -> dict[str, str]:
    """``custom_data`` of an existing, parsable ``metadata.yaml`` (else empty)."""
    if bag is None or not (bag / "metadata.yaml").is_file():
        return {}
    try:
        doc = yaml.safe_load((bag / "metadata.yaml").read_text(encoding="utf-8"))
        data = doc["rosbag2_bagfile_information"].get("custom_data")
    except (OSError, UnicodeDecodeError, yaml.YAMLError, TypeError, KeyError, AttributeError):
        return {}
    return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}


def _check_out(source: _Source, out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise BagError(f"--out {out}: exists and is not an empty directory")
    if source.bag is not None and out.resolve() == source.bag.resolve():
        raise BagError(f"--out {out}: is the bag being recovered; omit --out to repair in place")


def _check_in_place(source: _Source) -> Path:
    if source.bag is None:
        raise BagError(f"bag file {source.mcap}: not inside a bag directory; give --out DIR "
                       f"for the recovered bag")
    for kept in (source.mcap, source.bag / "metadata.yaml"):
        damaged = kept.with_name(kept.name + DAMAGED_SUFFIX)
        if damaged.exists() and kept.exists():
            raise BagError(f"bag {source.bag}: {damaged.name} exists already (an earlier "
                           f"recovery?); move it away or give --out DIR")
    return source.bag


def recover(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> RecoveryReport:
    """Recover the bag (directory or ``.mcap`` file) at ``path``; see the module docstring.

    Returns a :class:`RecoveryReport`.  Raises :class:`BagError` for a path that is not a
    bag or not an MCAP file, an unusable ``out``, or channels that are not ROS 2 CDR; and
    :class:`HeliRunError` when the file holds no complete message.
    """
    source = _locate(Path(path))
    out_path = Path(out) if out is not None else None
    if out_path is not None:
        _check_out(source, out_path)
    counts = _intact(source)
    if counts is not None and out_path is None:
        return RecoveryReport(source=source.mcap, output=source.bag or source.mcap.parent,
                              messages=counts, bytes_total=source.mcap.stat().st_size,
                              stop_reason="a finished bag", data_complete=True,
                              already_finished=True)
    target = out_path if out_path is not None else _check_in_place(source)
    embedded, compression = _framing(source.mcap)
    custom = _metadata_custom_data(source.bag) or embedded
    created = not target.exists()
    target.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=_TMP_PREFIX, dir=target))
    try:
        report = _rewrite(source, tmp_root / target.name, custom,
                          _COMPRESSIONS.get(compression, "zstd") if compression is not None else "zstd")
        report.output, report.already_finished, report.copied = target, counts is not None, True
        report.damaged_copy = _install(tmp_root / target.name, target, source if out_path is None else None)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
        if created and target.is_dir() and not any(target.iterdir()):
            target.rmdir()  # nothing was recovered into the directory made for it
    return report


def _rewrite(source: _Source, bag: Path, custom: dict[str, str], compression: str) -> RecoveryReport:
    """Scan ``source`` and write every accepted schema, channel and message to ``bag``."""
    scanner = McapScanner(source.mcap)
    report = RecoveryReport(source=source.mcap, output=bag)
    topics: dict[int, str] = {}  # channel id -> topic
    with BagWriter(bag, compression=compression, custom_data=custom) as writer:
        for block in scanner:
            for record in block.records:
                if isinstance(record, Message):
                    topic = topics[record.channel_id]
                    writer.write_serialized(topic, record.data, record.log_time)
                    report.messages[topic] += 1
                    t = record.log_time
                    if report.first_log_time_ns is None or t < report.first_log_time_ns:
                        report.first_log_time_ns = t
                    if report.last_log_time_ns is None or t > report.last_log_time_ns:
                        report.last_log_time_ns = t
                elif isinstance(record, Channel) and record.id not in topics:
                    topics[record.id] = record.topic
                    _add_topic(writer, record, scanner.schemas.get(record.schema_id))
                    report.messages.setdefault(record.topic, 0)
        stop = scanner.stop
        assert stop is not None
        report.chunks = scanner.chunks
        report.bytes_total, report.bytes_dropped = scanner.size, scanner.size - stop.offset
        report.stop_reason, report.data_complete = stop.reason, scanner.data_end
        if report.message_count == 0:
            raise HeliRunError(f"bag file {source.mcap}: nothing to recover: no complete message "
                               f"in {scanner.size} bytes ({stop.reason})")
    return report


def _add_topic(writer: BagWriter, channel: Channel, schema: Schema | None) -> None:
    if schema is None or schema.encoding != "ros2msg" or channel.message_encoding != "cdr":
        found = f"schema encoding {schema.encoding!r}" if schema is not None else "no schema"
        raise BagError(f"topic {channel.topic}: {found}, message encoding "
                       f"{channel.message_encoding!r}; only ROS 2 (ros2msg schemas, cdr) can be recovered")
    writer.add_topic(channel.topic, schema.name, qos=channel.metadata.get("offered_qos_profiles", ""))


def _install(built: Path, target: Path, in_place: _Source | None) -> Path | None:
    """Move the finished bag ``built`` into ``target`` (``metadata.yaml`` last).

    In place, the damaged file (and an existing ``metadata.yaml``) are renamed with
    :data:`DAMAGED_SUFFIX` first.  Returns the damaged copy's path, or None.
    """
    mcap = built / f"{built.name}_0.mcap"
    damaged = None
    if in_place is not None:
        damaged = in_place.mcap.with_name(in_place.mcap.name + DAMAGED_SUFFIX)
        os.replace(in_place.mcap, damaged)
        old_meta = target / "metadata.yaml"
        if old_meta.exists():
            os.replace(old_meta, old_meta.with_name(old_meta.name + DAMAGED_SUFFIX))
    os.replace(mcap, target / mcap.name)
    os.replace(built / "metadata.yaml", target / "metadata.yaml")
    return damaged
