"""Recover the intact part of an unfinished or damaged bag (``heli bag recover``).

A recording that ends without :meth:`heli_bag.BagWriter.close` (SIGKILL, power loss, a full
disk) leaves a bag directory without ``metadata.yaml`` and an MCAP file without summary,
footer and end magic; a file can also be truncated or damaged later.  Everything up to the
last :meth:`~heli_bag.BagWriter.flush` is still on disk as complete chunks.

:class:`McapScanner` walks the MCAP file from the start, record by record (MCAP spec: the
magic, then ``opcode u8, length u64, body``), and checks each one: its bytes are all there,
its body parses, a chunk decompresses to its stated size and matches its uncompressed CRC
(when non-zero), and every record inside a chunk is complete.  No record is read, and no
chunk decompressed, that declares more bytes than the scanner's
:class:`heli_bag.reader.ChunkLimit`: such a record is refused (:class:`~heli_bag.reader.ChunkTooLarge`,
naming the option that raises the limit), or, when it declares more than any limit allows,
treated as damaged.

* A record whose frame is incomplete (its length runs past the end of the file: a
  truncation) ends the scan; so does any other invalid record that is not a chunk.
* A chunk whose frame is complete but whose body is damaged (CRC, decompression, a record
  inside it) is skipped whole and listed in :attr:`McapScanner.skipped`; the scan goes on
  with the next record.
* A message must refer to a channel, and a channel to a schema, defined before it.  One
  that is not (its definition was in a skipped chunk) is resolved from the Schema and
  Channel records of the file's summary section when the scanner is given them
  (:func:`summary_definitions`); a message whose channel still cannot be resolved is
  dropped and counted in :attr:`McapScanner.unresolved`.

:func:`recover` writes the schemas, channels and messages of every accepted block into a
new bag with :class:`heli_bag.BagWriter` (same layout, ``metadata.yaml``, ``rosbag2``
metadata record, each channel's ``offered_qos_profiles``), with the original log times, CDR
bytes (``write_serialized``); a topic whose type is not installed here (or is defined
differently here) keeps the schema text stored in the file and its bytes unchanged.

Where the result goes:

* default, in place, for a bag directory, or for an ``.mcap`` file that is a bag's own file
  (``<dir>/<dir>_0.mcap``, or one beside a ``metadata.yaml``): the bag directory gets the
  recovered ``<dir>_0.mcap`` and ``metadata.yaml``; the damaged file is kept beside it as
  ``<file>.damaged`` (and an old ``metadata.yaml`` as ``metadata.yaml.damaged``), never
  deleted.  Any other ``.mcap`` file needs ``out``;
* ``out=DIR``: a new bag at DIR (which must not exist or be empty); the input is untouched.

Both paths are resolved first (``.`` names the current directory's bag).  The new bag is
written in a hidden temporary directory inside the target directory and moved into place
only once it is complete (``metadata.yaml`` last), so an interrupted recovery leaves the
input as it was.  A bag that is already finished and intact is left alone (with ``out`` it
is copied through the writer).  A file that is not an MCAP file at all, and a path that
cannot be read or written, is a :class:`~heli_bag.errors.BagError` (exit status 2); an MCAP
file with no complete message (nothing was flushed before the crash) is a
:class:`~heli_bag.errors.NothingToRecoverError` (a ``HeliRunError``, exit status 1) and changes nothing.
"""

from __future__ import annotations

import os
import shutil
import struct
import tempfile
import zlib
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema

from heli_common import yamlio
from heli_bag.errors import BagError, NothingToRecoverError
from heli_bag.reader import (
    MCAP_MAGIC, METADATA_MAX_BYTES, READ_ERRORS, BagReader, ChunkLimit, ChunkTooLarge, chunk_data, first_line,
)
from heli_bag.schema import message_class, message_definition
from heli_bag.writer import BagWriter

__all__ = [
    "DAMAGED_SUFFIX", "Block", "Definitions", "McapScanner", "RecoveryReport", "ScanStop",
    "Skipped", "in_bag_directory", "recover", "summary_definitions",
]

#: Suffix of the damaged original kept next to an in-place recovery.
DAMAGED_SUFFIX = ".damaged"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode u8, body length u64
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel_id u16, sequence u32, log_time u64, publish_time u64
_FOOTER_BODY = struct.Struct("<QQI")  # summary_start u64, summary_offset_start u64, summary_crc u32
_CHUNK_COMPRESSION_AT = 28  # body offset of a chunk's compression string: 3 x u64 + crc u32
_COMPRESSIONS = {"zstd": "zstd", "lz4": "lz4", "": "none"}  # chunk field -> BagWriter argument
_TMP_PREFIX = ".heli-recover-"
_LISTED_SKIPS = 5  # skipped chunks listed one per line in RecoveryReport.lines()


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"opcode 0x{opcode:02x}"


def _plural(count: int, word: str) -> str:
    return f"{count} {word}{'s' * (count != 1)}"


def _os_reason(exc: OSError) -> str:
    return exc.strerror or first_line(exc)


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
    """A record that is complete but not valid."""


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
class Skipped:
    """A complete record with a damaged body that the scan skipped: ``length`` bytes
    (record header included) at byte ``offset``, and why it is invalid."""

    offset: int
    length: int
    reason: str


@dataclass(frozen=True)
class Block:
    """One accepted top-level record at byte ``offset`` of the file.

    ``records`` holds what recovery keeps from it, in the order to write them: the Schema,
    Channel and Message records of a chunk (a schema or channel resolved from the summary
    comes right before the first record that needs it), or the record itself for a top-level
    Header, Schema, Channel, Message or Metadata; it is empty for indexes, summary records
    and chunks scanned with ``unpack=False``.
    """

    offset: int
    opcode: int
    records: tuple[Any, ...] = ()


@dataclass(frozen=True)
class Definitions:
    """Schema and Channel records by id, e.g. those of a file's summary section."""

    schemas: Mapping[int, Schema] = field(default_factory=dict)
    channels: Mapping[int, Channel] = field(default_factory=dict)


class McapScanner:
    """Walk an MCAP file from its start and validate each record (see the module docstring).

    Iterate to get the accepted :class:`Block` objects in file order; afterwards
    :attr:`stop` says where and why the scan ended, :attr:`skipped` lists the damaged
    chunks that were skipped and :attr:`unresolved` counts, per channel id, the messages
    dropped because their channel is defined nowhere the scan could see.  ``summary``
    supplies the definitions to fall back on (:func:`summary_definitions`).
    ``unpack=False`` checks chunks by their decompression and CRC only (a chunk without CRC
    is still parsed) and does not follow ids, which is faster and enough to verify a
    finished file.  ``limit`` bounds what a record may declare (module docstring).  Raises
    :class:`BagError` when the file cannot be read or does not start with the MCAP magic, and
    :class:`~heli_bag.reader.ChunkTooLarge` for a record over ``limit``.
    """

    def __init__(
        self, path: str | os.PathLike[str], *, unpack: bool = True, summary: Definitions | None = None,
        limit: ChunkLimit | None = None,
    ) -> None:
        self.path = Path(path)
        self.limit = limit if limit is not None else ChunkLimit()
        self.unpack = unpack
        self.summary = summary if summary is not None else Definitions()
        self.stop: ScanStop | None = None
        self.size = 0
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunks = 0  # complete, valid chunks accepted
        self.skipped: list[Skipped] = []  # complete chunks with a damaged body, not accepted
        self.unresolved: Counter[int] = Counter()  # channel id -> messages dropped
        self.from_summary: list[Channel] = []  # channels taken from the summary
        self.data_end = False  # the DataEnd record was reached: the data section is complete

    def __iter__(self) -> Iterator[Block]:
        try:
            with open(self.path, "rb") as stream:
                self.size = os.fstat(stream.fileno()).st_size
                yield from self._scan(stream)
        except OSError as exc:
            raise BagError(f"bag file {self.path}: cannot read: {first_line(exc)}") from None

    @property
    def bytes_skipped(self) -> int:
        """Bytes of the skipped chunks."""
        return sum(s.length for s in self.skipped)

    def _end(self, offset: int, reason: str, complete: bool = False) -> None:
        self.stop = ScanStop(offset, reason, complete)

    def _scan(self, stream: BinaryIO) -> Iterator[Block]:
        magic = stream.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(magic):  # a prefix of the magic: cut off at the very start
                self._end(0, f"end of file inside the start magic ({len(magic)} bytes)")
                return
            raise BagError(f"bag file {self.path}: not an MCAP file (bad start magic)")
        offset = len(MCAP_MAGIC)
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
            end = offset + _RECORD_HEAD.size + length
            try:
                block = self._accept(stream, offset, opcode, length)
            except ChunkTooLarge as exc:
                if not exc.damaged:
                    raise
                reason = f"invalid {name} record at byte {offset} ({exc.detail})"
                if opcode != Opcode.CHUNK:
                    self._end(offset, reason)
                    return
                self.skipped.append(Skipped(offset, end - offset, reason))
                stream.seek(end)
                offset = end
                continue
            except BagError:
                raise
            except (_Invalid, *READ_ERRORS) as exc:
                reason = f"invalid {name} record at byte {offset} ({first_line(exc)})"
                if opcode != Opcode.CHUNK:
                    self._end(offset, reason)
                    return
                self.skipped.append(Skipped(offset, end - offset, reason))  # the frame is whole
                stream.seek(end)
                offset = end
                continue
            if opcode == Opcode.FOOTER:
                if stream.read(len(MCAP_MAGIC)) == MCAP_MAGIC and end + len(MCAP_MAGIC) == self.size:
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
        where = f"bag file {self.path}"
        if opcode == Opcode.CHUNK:
            what = f"chunk {self.chunks + len(self.skipped) + 1} (at byte {offset})"
            if length >= _CHUNK_COMPRESSION_AT:  # its uncompressed size, before anything is read
                head = stream.read(_CHUNK_COMPRESSION_AT)
                stream.seek(-len(head), os.SEEK_CUR)
                if len(head) == _CHUNK_COMPRESSION_AT:
                    self.limit.check(where, what, struct.unpack_from("<Q", head, 16)[0], "uncompressed")
            self.limit.check(where, what, length, "compressed")
        else:
            self.limit.check(where, f"the {_opcode_name(opcode)} record at byte {offset}", length)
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
        return Block(offset, opcode, self._inner(opcode, body, length))

    def _chunk(self, chunk: Chunk) -> tuple[Any, ...]:
        """The records of a chunk, once it decompresses and its CRC matches."""
        size = chunk.uncompressed_size
        data = ReadDataStream(BytesIO(chunk_data(chunk.compression, chunk.data, size, chunk.uncompressed_crc)))
        records: list[Any] = []
        if self.unpack or chunk.uncompressed_crc == 0:
            # What the chunk defines and drops counts only once the whole chunk is valid.
            saved = (dict(self.schemas), dict(self.channels), Counter(self.unresolved),
                     list(self.from_summary))
            try:
                while data.count < size:
                    if size - data.count < _RECORD_HEAD.size:
                        raise _Invalid("ends inside a record header")
                    opcode, length = data.read1(), data.read8()
                    if length > size - data.count:
                        raise _Invalid(f"holds an incomplete {_opcode_name(opcode)} record")
                    body = _Body(data.read(length))
                    if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                        records.extend(self._inner(opcode, body, length))
            except BaseException:
                self.schemas, self.channels, self.unresolved, self.from_summary = saved
                raise
            if not self.unpack:
                records = []
        self.chunks += 1
        return tuple(records)

    def _inner(self, opcode: int, body: _Body, length: int) -> tuple[Schema | Channel | Message, ...]:
        """A Schema, Channel or Message record, preceded by the summary's definitions it needs;
        nothing for a message or channel that cannot be resolved (it is counted)."""
        check = self.unpack  # verification only (unpack=False) does not follow the ids
        if opcode == Opcode.MESSAGE:
            if length < _MESSAGE_HEAD.size:
                raise _Invalid(f"a MESSAGE record of {length} bytes")
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack(body.read(_MESSAGE_HEAD.size))
            message = Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                              publish_time=publish_time, data=body.read(length - _MESSAGE_HEAD.size))
            if not check or channel_id in self.channels:
                return (message,)
            channel = self.summary.channels.get(channel_id)
            needed = self._with_schema(channel) if channel is not None else None
            if channel is None or needed is None:
                self.unresolved[channel_id] += 1
                return ()
            self.channels[channel_id] = channel
            self.from_summary.append(channel)
            return (*needed, channel, message)
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(body)
            if check:
                if self.schemas.get(schema.id, schema) != schema:
                    raise _Invalid(f"schema {schema.id} redefined differently")
                self.schemas[schema.id] = schema
            return (schema,)
        channel = Channel.read(body)
        if not check:
            return (channel,)
        if self.channels.get(channel.id, channel) != channel:
            raise _Invalid(f"channel {channel.id} redefined differently")
        needed = self._with_schema(channel)
        if needed is None:  # its schema is lost: its messages are dropped as unresolved
            return ()
        self.channels[channel.id] = channel
        return (*needed, channel)

    def _with_schema(self, channel: Channel) -> tuple[Schema, ...] | None:
        """() when ``channel``'s schema is known (or it has none), (schema,) when it is taken
        from the summary now, None when it is defined nowhere."""
        if not channel.schema_id or channel.schema_id in self.schemas:
            return ()
        schema = self.summary.schemas.get(channel.schema_id)
        if schema is None:
            return None
        self.schemas[schema.id] = schema
        return (schema,)


@dataclass
class _Survey:
    """What a header-only walk of the file finds (see :func:`_survey`)."""

    custom_data: dict[str, str] = field(default_factory=dict)  # of the rosbag2 metadata record
    compression: str | None = None  # of the first chunk
    summary: Definitions = field(default_factory=Definitions)


def _survey(path: Path) -> _Survey:
    """Walk the record headers of ``path`` (bodies are skipped, not checked) for the
    ``custom_data`` of its ``rosbag2`` metadata record, its first chunk's compression and
    the definitions of its summary section (:func:`_summary_section`)."""
    found = _Survey()
    with open(path, "rb") as stream:
        size = os.fstat(stream.fileno()).st_size
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return found
        offset = len(MCAP_MAGIC)
        while offset + _RECORD_HEAD.size <= size:
            opcode, length = _RECORD_HEAD.unpack(stream.read(_RECORD_HEAD.size))
            if opcode == 0 or length > size - offset - _RECORD_HEAD.size:
                break
            offset += _RECORD_HEAD.size + length
            if opcode == Opcode.DATA_END:
                stream.seek(offset)
                found.summary = _summary_section(stream.read())
                break
            if opcode == Opcode.CHUNK and found.compression is None and length > _CHUNK_COMPRESSION_AT + 4:
                head = _Body(stream.read(min(length, _CHUNK_COMPRESSION_AT + 4 + 16)))
                head.read(_CHUNK_COMPRESSION_AT)
                name_length = head.read4()
                try:
                    found.compression = head.read(name_length).decode("utf-8") if name_length <= 16 else "?"
                except (EndOfFile, UnicodeDecodeError):
                    found.compression = "?"
            elif opcode == Opcode.METADATA:
                try:
                    record = Metadata.read(_Body(stream.read(length)))
                    info = yamlio.load(record.metadata.get("serialized_metadata", ""),
                                       max_bytes=METADATA_MAX_BYTES) if record.name == "rosbag2" else None
                    data = info.get("custom_data") if isinstance(info, dict) else None
                    if isinstance(data, dict):
                        found.custom_data = {str(k): str(v) for k, v in data.items()}
                except (*READ_ERRORS, yaml.YAMLError):
                    pass  # a damaged record: its custom data is lost, the messages are not
            stream.seek(offset)
    return found


def summary_definitions(path: str | os.PathLike[str]) -> Definitions:
    """The Schema and Channel records of the summary section of the MCAP file at ``path``:
    found by walking record headers to the DataEnd record, so that a damaged chunk whose
    frame is whole does not hide them; none when there is no summary or its CRC fails."""
    try:
        return _survey(Path(path)).summary
    except OSError as exc:
        raise BagError(f"bag file {path}: cannot read: {_os_reason(exc)}") from None


def _summary_section(data: bytes) -> Definitions:
    """The Schema and Channel records of a summary section (``data``: the bytes after the
    DataEnd record), or none when the footer's summary CRC says the section is damaged.

    A summary cut short (no footer) gives the records that are complete.
    """
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    at = 0
    while at + _RECORD_HEAD.size <= len(data):
        opcode, length = _RECORD_HEAD.unpack_from(data, at)
        body_at = at + _RECORD_HEAD.size
        if opcode == 0 or length > len(data) - body_at:
            break
        if opcode == Opcode.FOOTER:
            if length >= _FOOTER_BODY.size:
                crc = _FOOTER_BODY.unpack_from(data, body_at)[2]
                if crc and zlib.crc32(data[:body_at + _FOOTER_BODY.size - 4]) != crc:
                    return Definitions()
            break
        try:
            if opcode == Opcode.SCHEMA:
                schema = Schema.read(_Body(data[body_at:body_at + length]))
                schemas[schema.id] = schema
            elif opcode == Opcode.CHANNEL:
                channel = Channel.read(_Body(data[body_at:body_at + length]))
                channels[channel.id] = channel
        except READ_ERRORS:
            pass  # a damaged definition is not used
        at = body_at + length
    return Definitions(schemas, channels)


# --------------------------------------------------------------------------- recovery
@dataclass
class RecoveryReport:
    """What :func:`recover` did.

    ``source``: the MCAP file read; ``output``: the bag directory holding the result (both
    resolved); ``messages``: messages recovered per topic (topics without messages
    included); ``chunks``: complete, valid chunks kept; ``skipped``: the damaged chunks
    skipped; ``messages_unresolved``: messages dropped because their channel was defined
    only in a skipped chunk and not in a usable summary; ``topics_from_summary``: topics
    whose definition was taken from the summary; ``bytes_total`` / ``bytes_dropped``: size
    of the source and how many of its bytes were not accepted (the skipped chunks and
    everything after the point where the scan stopped); ``first_log_time_ns`` /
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
    skipped: list[Skipped] = field(default_factory=list)
    messages_unresolved: int = 0
    topics_from_summary: list[str] = field(default_factory=list)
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
        out = [f"recovered {_plural(self.message_count, 'message')} on "
               f"{_plural(len(self.messages), 'topic')} from {_plural(self.chunks, 'chunk')} "
               f"of {self.source}"]
        if self.already_finished:
            out.append("the source was already a finished bag; copied")
        else:
            if self.skipped:
                out.append(f"skipped {_plural(len(self.skipped), 'damaged chunk')} "
                           f"({sum(s.length for s in self.skipped)} bytes):")
                out += [f"  {s.reason}" for s in self.skipped[:_LISTED_SKIPS]]
                if len(self.skipped) > _LISTED_SKIPS:
                    out.append(f"  ... and {len(self.skipped) - _LISTED_SKIPS} more")
            if self.topics_from_summary:
                out.append(f"defined only in a skipped chunk, taken from the summary: "
                           f"{', '.join(self.topics_from_summary)}")
            if self.messages_unresolved:
                out.append(f"dropped {_plural(self.messages_unresolved, 'message')} on channels "
                           f"defined only in a skipped chunk (no usable summary)")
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


def in_bag_directory(mcap: Path) -> bool:
    """Whether the file ``mcap`` is its directory's bag file, to be repaired in place: it is
    named ``<dir>_0.mcap`` after its directory, or a ``metadata.yaml`` is beside it."""
    parent = mcap.resolve().parent
    return mcap.resolve().name == f"{parent.name}_0.mcap" or (parent / "metadata.yaml").exists()


def _resolved(path: str | os.PathLike[str], what: str) -> Path:
    try:
        return Path(path).resolve()
    except (OSError, RuntimeError) as exc:  # RuntimeError: a symlink loop
        raise BagError(f"{what} {path}: cannot resolve the path: {first_line(exc)}") from None


def _locate(path: Path) -> _Source:
    """The MCAP file to recover (``path`` is resolved) and the bag directory it belongs to."""
    try:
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
        return _Source(path, path.parent if in_bag_directory(path) else None)
    except OSError as exc:
        raise BagError(f"bag {path}: cannot read: {_os_reason(exc)}") from None


def _intact(source: _Source, limit: ChunkLimit | None) -> dict[str, int] | None:
    """Message counts of a finished bag whose every chunk reads back; None when it is not.
    A chunk over ``limit`` that is not damaged is refused (:class:`ChunkTooLarge`)."""
    try:
        with BagReader(source.bag if source.bag is not None else source.mcap, limit=limit) as reader:
            if reader.mcap_path.resolve() != source.mcap.resolve():
                return None
            for _ in reader.raw_messages():
                pass
            return dict(reader.message_counts)
    except ChunkTooLarge as exc:
        if not exc.damaged:
            raise
        return None
    except BagError:
        return None


def _metadata_custom_data(bag: Path | None) -> dict[str, str]:
    """``custom_data`` of an existing, parsable ``metadata.yaml`` (else empty)."""
    if bag is None or not (bag / "metadata.yaml").is_file():
        return {}
    try:
        doc = yamlio.load((bag / "metadata.yaml").read_text(encoding="utf-8"),
                          max_bytes=METADATA_MAX_BYTES)
        data = doc["rosbag2_bagfile_information"].get("custom_data")
    except (OSError, UnicodeDecodeError, yaml.YAMLError, TypeError, KeyError, AttributeError):
        return {}
    return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}


def _check_out(source: _Source, out: Path) -> None:
    try:
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise BagError(f"--out {out}: exists and is not an empty directory")
    except OSError as exc:
        raise BagError(f"--out {out}: cannot read: {_os_reason(exc)}") from None
    if source.bag is not None and out == source.bag:
        raise BagError(f"--out {out}: is the bag being recovered; omit --out to repair in place")


def _check_in_place(source: _Source) -> Path:
    if source.bag is None:
        raise BagError(f"bag file {source.mcap}: not inside a bag directory (not named "
                       f"{source.mcap.parent.name}_0.mcap, no metadata.yaml beside it); "
                       f"give --out DIR for the recovered bag")
    bag = source.bag
    new = bag / f"{bag.name}_0.mcap"
    if new != source.mcap and new.exists():
        raise BagError(f"bag {bag}: {new.name} exists and is not the file being recovered "
                       f"({source.mcap.name}); give --out DIR")
    for kept in (source.mcap, bag / "metadata.yaml"):
        damaged = kept.with_name(kept.name + DAMAGED_SUFFIX)
        try:
            found = damaged.exists() and kept.exists()
        except OSError as exc:  # e.g. a name too long for the file system
            raise BagError(f"bag {bag}: cannot keep {kept.name} as {damaged}: {_os_reason(exc)}; "
                           f"give --out DIR") from None
        if found:
            raise BagError(f"bag {bag}: {damaged.name} exists already (an earlier "
                           f"recovery?); move it away or give --out DIR")
    return bag


def recover(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None, *,
            limit: ChunkLimit | None = None) -> RecoveryReport:
    """Recover the intact part of the bag at ``path`` (see the module docstring).

    Parameters
    ----------
    path : str or os.PathLike
        A bag directory or an ``.mcap`` file.
    out : str or os.PathLike, optional
        A new or empty directory for the recovered bag; None repairs in place (only a
        bag directory or a bag's own ``.mcap`` file), keeping the damaged files as
        ``*.damaged``.
    limit : ChunkLimit, optional
        The largest chunk to decompress; a chunk that declares more than any limit allows
        is skipped as damaged.

    Returns
    -------
    RecoveryReport

    Raises
    ------
    BagError
        ``path`` is not a bag or not an MCAP file; ``out`` is unusable; a file or
        directory cannot be read or written; a channel is not ROS 2 CDR.
    ChunkTooLarge
        A chunk over ``limit`` that is not damaged.
    NothingToRecoverError
        The file holds no complete message (it is left as it was).
    """
    try:
        return _recover(path, out, limit)
    except OSError as exc:  # the checks below name their paths; this catches the rest
        where = exc.filename if exc.filename is not None else path
        raise BagError(f"bag {path}: cannot access {where}: {_os_reason(exc)}") from None


def _recover(path: str | os.PathLike[str], out: str | os.PathLike[str] | None,
             limit: ChunkLimit | None) -> RecoveryReport:
    source = _locate(_resolved(path, "bag"))
    out_path = _resolved(out, "--out") if out is not None else None
    if out_path is not None:
        _check_out(source, out_path)
    counts = _intact(source, limit)
    if counts is not None and out_path is None:
        return RecoveryReport(source=source.mcap, output=source.bag or source.mcap.parent,
                              messages=counts, bytes_total=source.mcap.stat().st_size,
                              stop_reason="a finished bag", data_complete=True,
                              already_finished=True)
    target = out_path if out_path is not None else _check_in_place(source)
    try:
        survey = _survey(source.mcap)
    except OSError as exc:
        raise BagError(f"bag file {source.mcap}: cannot read: {_os_reason(exc)}") from None
    custom = _metadata_custom_data(source.bag) or survey.custom_data
    compression = _COMPRESSIONS.get(survey.compression, "zstd") if survey.compression is not None else "zstd"
    made = _make_directory(target)
    try:
        try:
            tmp_root = Path(tempfile.mkdtemp(prefix=_TMP_PREFIX, dir=target))
        except OSError as exc:
            raise BagError(f"bag {target}: cannot create a temporary directory in it: "
                           f"{_os_reason(exc)}") from None
        try:
            report = _rewrite(source, tmp_root / target.name, custom, compression, survey.summary, limit)
            report.output, report.already_finished, report.copied = target, counts is not None, True
            report.damaged_copy = _install(tmp_root / target.name, target,
                                           source if out_path is None else None)
        except OSError as exc:  # writing the new bag (BagWriter reports its own paths)
            raise BagError(f"bag {target}: cannot write the recovered bag in {tmp_root}: "
                           f"{_os_reason(exc)}") from None
        finally:
            shutil.rmtree(tmp_root, ignore_errors=True)
    finally:
        for directory in made:  # nothing was recovered into the directories made for it
            try:
                directory.rmdir()
            except OSError:
                break
    return report


def _make_directory(target: Path) -> list[Path]:
    """Create ``target`` and its missing parents; the ones created, innermost first."""
    made = [p for p in (target, *target.parents) if not p.exists()]
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BagError(f"bag {target}: cannot create directory: {_os_reason(exc)}") from None
    return made


def _rewrite(source: _Source, bag: Path, custom: dict[str, str], compression: str,
             summary: Definitions, limit: ChunkLimit | None) -> RecoveryReport:
    """Scan ``source`` and write every accepted schema, channel and message to ``bag``."""
    scanner = McapScanner(source.mcap, summary=summary, limit=limit)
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
        report.chunks, report.skipped = scanner.chunks, list(scanner.skipped)
        report.messages_unresolved = sum(scanner.unresolved.values())
        report.topics_from_summary = [c.topic for c in scanner.from_summary]
        report.bytes_total = scanner.size
        report.bytes_dropped = scanner.size - stop.offset + scanner.bytes_skipped
        report.stop_reason, report.data_complete = stop.reason, scanner.data_end
        if report.message_count == 0:
            skipped = (f"{_plural(len(scanner.skipped), 'damaged chunk')} skipped, "
                       if scanner.skipped else "")
            raise NothingToRecoverError(f"bag file {source.mcap}: nothing to recover: no complete message "
                               f"in {scanner.size} bytes ({skipped}{stop.reason})")
    return report


def _add_topic(writer: BagWriter, channel: Channel, schema: Schema | None) -> None:
    """Declare ``channel``'s topic in ``writer``.

    A type installed here whose definition is the one stored in the file is declared as
    usual (its CDR bytes are trimmed of rclpy's junk, as when recording); any other type (not
    installed, or defined differently) keeps the file's schema text and its bytes unchanged.
    """
    if schema is None or schema.encoding != "ros2msg" or channel.message_encoding != "cdr":
        found = f"schema encoding {schema.encoding!r}" if schema is not None else "no schema"
        raise BagError(f"topic {channel.topic}: {found}, message encoding "
                       f"{channel.message_encoding!r}; only ROS 2 (ros2msg schemas, cdr) can be recovered")
    try:
        message_class(schema.name)
        local: bytes | None = message_definition(schema.name).encode("utf-8")
    except BagError:  # not installed here (or not a valid type name: add_topic says so)
        local = None
    writer.add_topic(channel.topic, schema.name, qos=channel.metadata.get("offered_qos_profiles", ""),
                     definition=None if local == schema.data else schema.data)


def _install(built: Path, target: Path, in_place: _Source | None) -> Path | None:
    """Move the finished bag ``built`` into ``target`` (``metadata.yaml`` last).

    In place, the damaged file (and an existing ``metadata.yaml``) are renamed with
    :data:`DAMAGED_SUFFIX` first.  Returns the damaged copy's path, or None.  When a move
    fails, the ones already made are undone and a :class:`BagError` names the file.
    """
    mcap = built / f"{built.name}_0.mcap"
    moves: list[tuple[Path, Path]] = []
    damaged = None
    if in_place is not None:
        damaged = in_place.mcap.with_name(in_place.mcap.name + DAMAGED_SUFFIX)
        moves.append((in_place.mcap, damaged))
        old_meta = target / "metadata.yaml"
        if old_meta.exists():
            moves.append((old_meta, old_meta.with_name(old_meta.name + DAMAGED_SUFFIX)))
    moves += [(mcap, target / mcap.name), (built / "metadata.yaml", target / "metadata.yaml")]
    done: list[tuple[Path, Path]] = []
    for src, dst in moves:
        try:
            os.replace(src, dst)
        except OSError as exc:
            undone = True
            for made_src, made_dst in reversed(done):
                try:
                    os.replace(made_dst, made_src)
                except OSError:
                    undone = False
            raise BagError(f"bag {target}: cannot move {src} to {dst.name}: {_os_reason(exc)}"
                           + ("; nothing changed" if undone else
                              "; the bag is left half moved, see the .damaged files")) from None
        done.append((src, dst))
    return damaged
