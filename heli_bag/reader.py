"""Reader for rosbag2 MCAP bags (docs/design.md section 7).

``BagReader(path)`` accepts a bag directory (with ``metadata.yaml``) or the ``.mcap`` file
itself.  Opening checks everything that can be checked without reading the messages:
``metadata.yaml`` (parsable, rosbag2 keys, storage ``mcap``, files present), the MCAP
magic at both ends (a truncated or unfinished file lacks the end magic), the header
profile ``ros2``, the summary section, and that the metadata's topics and counts agree with
the MCAP's channels and statistics, and the footer's summary CRC (so a flipped byte in the
summary or footer is caught at once).  Chunk CRCs are checked while reading messages.

Reading is bounded: before any chunk is read, the size each chunk declares (uncompressed, and
as stored) is checked against the file and against a :class:`ChunkLimit` (default
:data:`MAX_CHUNK_MB` MiB, set with ``--max-chunk-mb``); a chunk over it is refused, naming the
chunk, its declared size and the option.  A chunk is decompressed to at most its declared
size (a zstd frame that carries a larger content size of its own is refused, not expanded),
and messages are read chunk by chunk, so memory follows the largest chunk, not the bag.  Every
problem is a :class:`heli_bag.errors.BagError` with a one-line message; a bag that a crash
left unfinished (no ``metadata.yaml``, or an MCAP file without its end) is reported as such,
with the command that repairs it (``heli bag recover``, :mod:`heli_bag.recover`).
"""

from __future__ import annotations

import dataclasses
import heapq
import os
import shlex
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any, BinaryIO, TypeVar

import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Chunk, ChunkIndex, Message
from mcap.stream_reader import breakup_chunk

if TYPE_CHECKING:
    from heli_bag.columns import TopicColumns
from mcap.summary import Summary

from heli_common import yamlio
from heli_common.errors import ConfigError
from heli_bag.errors import BagError
from heli_bag.schema import cut_name, message_class

__all__ = ["MAX_CHUNK_MB", "MAX_CHUNK_MB_RANGE", "BagReader", "ChunkLimit", "ChunkTooLarge", "chunk_data"]

_T = TypeVar("_T")

#: The magic at the start and at the end of an MCAP file.
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: The MCAP footer record: opcode 0x02, length 20, summary_start u64, summary_offset_start
#: u64, summary_crc u32 (MCAP spec, "Footer").  It ends right before the end magic.
_FOOTER = struct.Struct("<BQQQI")
_FOOTER_OPCODE, _FOOTER_LENGTH = 0x02, 20
#: What the mcap library, zstandard and lz4 raise on damaged input.
READ_ERRORS: tuple[type[BaseException], ...] = (
    McapError, struct.error, ValueError, EOFError, OSError, KeyError, IndexError,
    RuntimeError, UnicodeDecodeError, MemoryError,
)
try:  # zstandard.ZstdError derives from Exception only
    import zstandard

    READ_ERRORS = (*READ_ERRORS, zstandard.ZstdError)
except ImportError:  # pragma: no cover - a dependency of mcap
    pass


#: The largest chunk (uncompressed, and as stored) a reader accepts by default, in MiB: the
#: project's writers make chunks of 1 MiB, rosbag2's MCAP plugin of at most a few MiB.
MAX_CHUNK_MB = 256
#: The limits ``--max-chunk-mb`` accepts, in MiB.  A chunk that declares more than the
#: largest of them cannot be read with any setting: it is damaged.
MAX_CHUNK_MB_RANGE = (1, 16384)
#: Output block of a chunk's decompression.
_BLOCK = 1 << 20
#: A Chunk record up to its compression name: opcode u8, record length u64, message start
#: and end time u64, uncompressed size u64, uncompressed CRC u32, name length u32.
_CHUNK_HEAD = struct.Struct("<BQQQQII")


class ChunkTooLarge(BagError):
    """A chunk (or record) that declares more bytes than the :class:`ChunkLimit`: ``detail``
    says which and how many; ``damaged`` is true when it declares more than any limit
    ``--max-chunk-mb`` accepts."""

    def __init__(self, where: str, detail: str, damaged: bool) -> None:
        super().__init__(f"{where}: {detail}")
        self.detail, self.damaged = detail, damaged


@dataclass(frozen=True)
class ChunkLimit:
    """The largest chunk a reader decompresses, and the option that sets it (named when a
    chunk is refused): ``mb`` MiB, an integer in :data:`MAX_CHUNK_MB_RANGE`."""

    mb: int = MAX_CHUNK_MB
    option: str = "--max-chunk-mb"

    def __post_init__(self) -> None:
        lo, hi = MAX_CHUNK_MB_RANGE
        if isinstance(self.mb, bool) or not isinstance(self.mb, int) or not lo <= self.mb <= hi:
            raise ConfigError(f"{self.option}: expected an integer number of MiB in [{lo}, {hi}], "
                              f"got {self.mb!r}")

    @property
    def bytes(self) -> int:
        return self.mb << 20

    def check(self, where: str, what: str, declared: int, kind: str = "") -> None:
        """Raise :class:`ChunkTooLarge` when ``what`` (e.g. ``chunk 3 (at byte 4711)``)
        declares more than the limit: ``declared`` bytes (``kind``: e.g. ``uncompressed``)."""
        if declared <= self.bytes:
            return
        hi = MAX_CHUNK_MB_RANGE[1]
        said = f"{what} declares {declared} bytes{' ' + kind if kind else ''}"
        if declared > hi << 20:
            raise ChunkTooLarge(where, f"{said}, more than any {self.option} (at most {hi} MiB) allows: damaged",
                                damaged=True)
        raise ChunkTooLarge(where, f"{said} ({declared / 2**20:.1f} MiB), more than the limit of {self.mb} MiB; "
                                   f"{self.option} raises it (at most {hi})", damaged=False)


def chunk_data(compression: str, body: bytes, size: int, crc: int) -> bytes:
    """The records of a chunk: ``body`` decompressed to its declared ``size`` (never more:
    the output stops one byte past it), checked against ``crc`` when that is non-zero.

    ``size`` must have passed a :class:`ChunkLimit`.  Raises ``ValueError`` for a chunk that
    decompresses to another size, fails its CRC or has an unknown compression."""
    if compression == "zstd":
        import zstandard

        reader = zstandard.ZstdDecompressor().stream_reader(body, read_across_frames=True)
        parts, got = [], 0
        try:
            while got <= size:  # in blocks: what is allocated follows the output, not the declared size
                part = reader.read(min(size + 1 - got, _BLOCK))
                if not part:
                    break
                parts.append(part)
                got += len(part)
        except zstandard.ZstdError as exc:
            raise ValueError(f"zstd: {first_line(exc)}") from None
        data = b"".join(parts)
    elif compression == "lz4":
        import lz4.frame

        lz4_reader = lz4.frame.LZ4FrameDecompressor()
        parts, got, pending = [], 0, bytes(body)
        try:
            while got <= size and not lz4_reader.eof:
                part = lz4_reader.decompress(pending, max_length=min(size + 1 - got, _BLOCK))
                pending = b""
                if not part:  # the input is used up
                    break
                parts.append(part)
                got += len(part)
        except RuntimeError as exc:
            raise ValueError(f"lz4: {first_line(exc)}") from None
        data = b"".join(parts)
    elif compression == "":
        data = bytes(body)
    else:
        raise ValueError(f"unsupported chunk compression {compression[:20]!r}")
    if len(data) != size:
        found = f"more than {size}" if len(data) > size else str(len(data))
        raise ValueError(f"chunk decompressed to {found} bytes, it declares {size}")
    if crc and zlib.crc32(data) != crc:
        raise ValueError(f"chunk CRC mismatch (0x{zlib.crc32(data):08x}, the chunk says 0x{crc:08x})")
    return data


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type's name if empty), at most 200
    characters: a message can quote bytes of a damaged file."""
    text = str(exc).strip()
    line = (text.splitlines()[0] if text else "") or type(exc).__name__
    return line if len(line) <= 200 else line[:197] + "..."


def recover_hint(path: str | os.PathLike[str]) -> str:
    """The advice appended to errors about a bag that a crash left unfinished."""
    return f"run `heli bag recover {shlex.quote(str(path))}`"


def _missing_metadata(directory: Path) -> str:
    """Why ``directory`` (which has no ``metadata.yaml``) is not a readable bag."""
    try:
        entries = sorted(p.name for p in directory.iterdir())
    except OSError as exc:
        return f"bag {directory}: cannot list directory: {first_line(exc)}"
    if not entries:
        return f"bag {directory}: empty directory, not a bag (no metadata.yaml, no .mcap file)"
    if any(name.endswith(".mcap") for name in entries):
        return (f"bag {directory}: unfinished recording (no metadata.yaml); "
                f"{recover_hint(directory)}")
    return f"bag {directory}: not a bag (no metadata.yaml and no .mcap file)"


def _require(info: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in info:
        raise BagError(f"{where}: missing key {key!r}")
    value = info[key]
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise BagError(f"{where}: {key!r} has unexpected value {value!r}")
    return value


def _check_info(info: Any, where: str) -> dict[str, Any]:
    """Check a ``rosbag2_bagfile_information`` mapping enough to trust what we use of it."""
    if not isinstance(info, dict):
        raise BagError(f"{where}: 'rosbag2_bagfile_information' is not a mapping")
    version = _require(info, "version", int, where)
    if not 1 <= version <= 9:
        raise BagError(f"{where}: rosbag2 metadata version {version} not supported (1..9)")
    storage = _require(info, "storage_identifier", str, where)
    if storage != "mcap":
        raise BagError(f"{where}: storage_identifier {storage!r} not supported, expected 'mcap'")
    files = _require(info, "relative_file_paths", list, where)
    if not files or not all(isinstance(f, str) for f in files):
        raise BagError(f"{where}: 'relative_file_paths' must be a non-empty list of file names")
    _require(info, "message_count", int, where)
    for key, sub in (("duration", "nanoseconds"), ("starting_time", "nanoseconds_since_epoch")):
        _require(_require(info, key, dict, where), sub, int, f"{where}: {key}")
    for entry in _require(info, "topics_with_message_count", list, where):
        if not isinstance(entry, dict):
            raise BagError(f"{where}: topics_with_message_count entry is not a mapping")
        meta = _require(entry, "topic_metadata", dict, where)
        _require(meta, "name", str, f"{where}: topic_metadata")
        _require(meta, "type", str, f"{where}: topic_metadata")
        _require(entry, "message_count", int, f"{where}: topic {meta['name']}")
    return info


#: Longest metadata.yaml (or embedded rosbag2 record) that is parsed: a bag's metadata is a
#: few kB per topic and per file; a larger one is refused as damaged (heli_common.yamlio).
METADATA_MAX_BYTES = 16 << 20


def _load_metadata(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BagError(f"bag metadata {path}: cannot read: {first_line(exc)}") from None
    try:
        doc = yamlio.load(text, max_bytes=METADATA_MAX_BYTES)
    except yaml.YAMLError as exc:
        raise BagError(f"bag metadata {path}: not valid YAML ({first_line(exc)})") from None
    if not isinstance(doc, dict) or "rosbag2_bagfile_information" not in doc:
        raise BagError(f"bag metadata {path}: no top-level key 'rosbag2_bagfile_information'")
    _check_info(doc["rosbag2_bagfile_information"], f"bag metadata {path}")
    return doc


class BagReader:
    """Read a rosbag2 MCAP bag written by :class:`heli_bag.BagWriter` or by rosbag2.

    Use as a context manager, or call :meth:`close`.

    Parameters
    ----------
    path : str or os.PathLike
        The bag directory (with ``metadata.yaml``), or one ``.mcap`` file; a bare file's
        embedded rosbag2 metadata stands in for ``metadata.yaml``.
    limit : ChunkLimit, optional
        The largest chunk to decompress (default :data:`MAX_CHUNK_MB` MiB).

    Attributes
    ----------
    topics : dict of str to str
        Topic -> type name.
    message_counts : dict of str to int
        Topic -> messages.
    message_count, start_time_ns, end_time_ns, duration_ns : int
        From the metadata; times in ns.
    metadata : dict
        The parsed ``metadata.yaml``, top key ``rosbag2_bagfile_information``.

    Raises
    ------
    BagError
        The path is unusable or missing; ``metadata.yaml`` is missing, not valid YAML or
        not rosbag2 metadata (version 1..9, storage ``mcap``, one file); the MCAP file is
        not MCAP, not profile ``ros2``, lacks its summary, is corrupt, or disagrees with
        the metadata.
    """

    def __init__(self, path: str | os.PathLike[str], *, limit: ChunkLimit | None = None) -> None:
        self._stream: BinaryIO | None = None
        self.limit = limit if limit is not None else ChunkLimit()
        self._checked = False  # check_chunks has passed
        given = Path(path)
        try:
            exists = given.exists()
        except (OSError, ValueError) as exc:  # a name too long, an embedded NUL byte
            raise BagError(f"bag {cut_name(str(given))}: unusable path: {first_line(exc)}") from None
        if not exists:
            raise BagError(f"bag {given}: no such file or directory")
        if given.is_dir():
            self.path = given
            meta_path = given / "metadata.yaml"
            if not meta_path.is_file():
                raise BagError(_missing_metadata(given))
            self.metadata = _load_metadata(meta_path)
            mcap_path = self._single_file(self.metadata, given)
        elif given.is_file():
            self.path = given.parent
            mcap_path = given
            sibling = given.parent / "metadata.yaml"
            self.metadata = {}
            if sibling.is_file():
                doc = _load_metadata(sibling)
                names = doc["rosbag2_bagfile_information"]["relative_file_paths"]
                if given.name in (Path(n).name for n in names):
                    self.metadata = doc
                    mcap_path = self._single_file(doc, given.parent)
        else:
            raise BagError(f"bag {given}: not a file or directory")
        self.mcap_path = mcap_path
        self._given = given
        self._open_mcap()
        if not self.metadata:  # a bare .mcap file: use its embedded rosbag2 metadata
            self.metadata = {"rosbag2_bagfile_information": self._embedded_info()}
        info = self.metadata["rosbag2_bagfile_information"]
        self.topics: dict[str, str] = {}
        self.message_counts: dict[str, int] = {}
        for entry in info["topics_with_message_count"]:
            name = entry["topic_metadata"]["name"]
            self.topics[name] = entry["topic_metadata"]["type"]
            self.message_counts[name] = entry["message_count"]
        self.start_time_ns: int = info["starting_time"]["nanoseconds_since_epoch"]
        self.duration_ns: int = info["duration"]["nanoseconds"]
        self.end_time_ns: int = self.start_time_ns + self.duration_ns
        self.message_count: int = info["message_count"]
        self._cross_check()

    # --------------------------------------------------------------------------- opening
    @staticmethod
    def _single_file(doc: dict[str, Any], directory: Path) -> Path:
        names = doc["rosbag2_bagfile_information"]["relative_file_paths"]
        if len(names) != 1:
            raise BagError(f"bag {directory}: split bags ({len(names)} files) are not supported")
        mcap_path = directory / Path(names[0]).name
        if not mcap_path.is_file():
            raise BagError(f"bag {directory}: storage file {mcap_path.name} is missing")
        return mcap_path

    def _fail(self, what: str) -> BagError:
        self.close()
        return BagError(f"bag file {self.mcap_path}: {what}")

    def _open_mcap(self) -> None:
        try:
            self._stream = open(self.mcap_path, "rb")  # noqa: SIM115 - closed in close()
            size = os.fstat(self._stream.fileno()).st_size
            head = self._stream.read(len(MCAP_MAGIC))
            if size >= len(MCAP_MAGIC):
                self._stream.seek(-len(MCAP_MAGIC), os.SEEK_END)
            tail = self._stream.read(len(MCAP_MAGIC))
            self._stream.seek(0)
        except OSError as exc:
            raise self._fail(f"cannot read: {first_line(exc)}") from None
        if head != MCAP_MAGIC:
            raise self._fail("not an MCAP file (bad or missing start magic)")
        if tail != MCAP_MAGIC or size < 2 * len(MCAP_MAGIC) + 9 + _FOOTER.size:
            raise self._fail(
                f"truncated or unfinished MCAP file (no end magic); {recover_hint(self._given)}"
            )
        self._check_footer(size)
        try:
            self._reader = SeekingReader(self._stream, validate_crcs=True)
            header = self._reader.get_header()
            summary = self._reader.get_summary()
        except READ_ERRORS as exc:
            raise self._fail(f"corrupt MCAP file ({first_line(exc)})") from None
        if header.profile != "ros2":
            raise self._fail(f"MCAP profile is {header.profile!r}, expected 'ros2'")
        if summary is None or summary.statistics is None:
            raise self._fail("MCAP file has no summary section or statistics")
        for channel in summary.channels.values():
            if channel.schema_id and channel.schema_id not in summary.schemas:
                raise self._fail(f"channel {channel.topic} refers to a missing schema")
        self._summary: Summary = summary

    def _check_footer(self, size: int) -> None:
        """The footer record before the end magic, and the summary CRC it carries."""
        stream = self._stream
        assert stream is not None
        footer_at = size - len(MCAP_MAGIC) - _FOOTER.size
        try:
            stream.seek(footer_at)
            opcode, length, summary_start, offsets_start, crc = _FOOTER.unpack(
                stream.read(_FOOTER.size)
            )
            if opcode != _FOOTER_OPCODE or length != _FOOTER_LENGTH:
                raise self._fail(
                    f"damaged footer (opcode 0x{opcode:02x}, length {length}; expected a Footer "
                    f"record 0x02 of length 20 before the end magic); {recover_hint(self._given)}"
                )
            if summary_start == 0:
                raise self._fail("MCAP file has no summary section or statistics")
            self._data_end = summary_start  # chunks lie before the summary
            if not len(MCAP_MAGIC) < summary_start < footer_at or not (
                offsets_start == 0 or summary_start <= offsets_start <= footer_at
            ):
                raise self._fail(
                    f"damaged footer (summary at byte {summary_start}, summary offsets at byte "
                    f"{offsets_start}; the file has {size} bytes); {recover_hint(self._given)}"
                )
            if crc:  # CRC32 from the summary start through the footer's summary_offset_start
                stream.seek(summary_start)
                found = zlib.crc32(stream.read(footer_at + _FOOTER.size - 4 - summary_start))
                if found != crc:
                    raise self._fail(
                        f"damaged summary or footer (summary CRC 0x{found:08x}, footer says "
                        f"0x{crc:08x}); {recover_hint(self._given)}"
                    )
            stream.seek(0)
        except OSError as exc:
            raise self._fail(f"cannot read: {first_line(exc)}") from None

    def _embedded_info(self) -> dict[str, Any]:
        """Metadata of a bare .mcap file: its ``rosbag2`` record, else built from the summary."""
        try:
            for record in self._reader.iter_metadata():
                if record.name == "rosbag2" and "serialized_metadata" in record.metadata:
                    try:
                        info = yamlio.load(record.metadata["serialized_metadata"],
                                           max_bytes=METADATA_MAX_BYTES)
                    except yaml.YAMLError as exc:
                        raise self._fail(
                            f"rosbag2 metadata record is not valid YAML ({first_line(exc)})"
                        ) from None
                    return _check_info(info, f"bag file {self.mcap_path}: rosbag2 record")
        except READ_ERRORS as exc:
            raise self._fail(f"corrupt MCAP file ({first_line(exc)})") from None
        stats = self._summary.statistics
        assert stats is not None
        schemas = self._summary.schemas
        topics = []
        for cid, channel in self._summary.channels.items():
            schema = schemas.get(channel.schema_id)
            topics.append(
                {
                    "topic_metadata": {
                        "name": channel.topic,
                        "type": schema.name if schema else "",
                        "serialization_format": channel.message_encoding,
                        "offered_qos_profiles": channel.metadata.get("offered_qos_profiles", ""),
                        "type_description_hash": "",
                    },
                    "message_count": stats.channel_message_counts.get(cid, 0),
                }
            )
        start = stats.message_start_time if stats.message_count else 0
        duration = stats.message_end_time - start if stats.message_count else 0
        return {
            "version": 9,
            "storage_identifier": "mcap",
            "relative_file_paths": [self.mcap_path.name],
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": stats.message_count,
            "topics_with_message_count": topics,
        }

    def _cross_check(self) -> None:
        """The metadata must describe this MCAP file: same topics, types and counts."""
        stats = self._summary.statistics
        assert stats is not None
        by_topic = {c.topic: (cid, c) for cid, c in self._summary.channels.items()}
        for topic, type_name in self.topics.items():
            if topic not in by_topic:
                raise self._fail(f"metadata lists topic {cut_name(topic)} but the file has no such channel")
            cid, channel = by_topic[topic]
            schema = self._summary.schemas.get(channel.schema_id)
            if schema is not None and schema.name != type_name:
                raise self._fail(
                    f"topic {cut_name(topic)}: metadata says {cut_name(type_name)}, the file's schema says "
                    f"{cut_name(schema.name)}"
                )
            found = stats.channel_message_counts.get(cid, 0)
            if found != self.message_counts[topic]:
                raise self._fail(
                    f"topic {topic}: metadata says {self.message_counts[topic]} messages, "
                    f"the file holds {found}"
                )
        if stats.message_count != self.message_count:
            raise self._fail(
                f"metadata says {self.message_count} messages, the file holds {stats.message_count}"
            )
        self._channel_topic = {cid: c.topic for cid, c in self._summary.channels.items()}

    # --------------------------------------------------------------------------- reading
    def _select(self, topics: Iterable[str] | str | None) -> list[str] | None:
        if self._stream is None:
            raise BagError(f"bag {self.path}: reader is closed")
        if topics is None:
            return None
        wanted = [topics] if isinstance(topics, str) else list(topics)
        unknown = [t for t in wanted if t not in self.topics]
        if unknown:
            raise BagError(
                f"bag {self.path}: unknown topic {unknown[0]!r}; topics are: "
                f"{', '.join(self.topics) or '(none)'}"
            )
        return wanted

    def raw_messages(
        self, topics: Iterable[str] | str | None = None
    ) -> Iterator[tuple[str, int, bytes]]:
        """The serialised messages in log-time order (file order for a file without chunk
        indexes), one chunk decompressed at a time (more only where chunks overlap in time).

        Parameters
        ----------
        topics : str or iterable of str, optional
            The topics to read; all when None.

        Returns
        -------
        iterator of (str, int, bytes)
            ``(topic, log_time_ns, cdr_bytes)``.

        Raises
        ------
        BagError
            The reader is closed or a topic is unknown (at the call); while iterating, a
            chunk fails :meth:`check_chunks` or its data are corrupt.
        """
        selected = self._select(topics)
        return self._iter_raw(selected)

    def check_chunks(self) -> None:
        """Check every chunk's declared sizes before anything is decompressed.

        Each chunk index must point at a Chunk record inside the data section whose data
        fit in it, and the chunk's uncompressed and stored sizes must be within
        :attr:`limit`.  Done once; the message readers call it themselves.

        Raises
        ------
        ChunkTooLarge
            A chunk declares more bytes than :attr:`limit`.
        BagError
            A chunk index does not match the file, or the file cannot be read.
        """
        if self._checked or self._stream is None:
            return
        stream, where = self._stream, f"bag file {self.mcap_path}"
        indexes = sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset)

        def within(what: str, declared: int, kind: str) -> None:
            try:
                self.limit.check(where, what, declared, kind)
            except ChunkTooLarge as exc:
                if not exc.damaged:
                    raise
                raise ChunkTooLarge(where, f"{exc.detail}; {recover_hint(self._given)} to keep the intact part",
                                    damaged=True) from None
        try:
            for n, ci in enumerate(indexes, 1):
                what = f"chunk {n} of {len(indexes)} (at byte {ci.chunk_start_offset})"
                damaged = BagError(f"{where}: {what}: its index does not match the file; "
                                   f"{recover_hint(self._given)} to keep the intact part")
                if not (len(MCAP_MAGIC) <= ci.chunk_start_offset
                        and ci.chunk_length >= _CHUNK_HEAD.size + 8
                        and ci.chunk_start_offset + ci.chunk_length <= self._data_end):
                    raise damaged
                stream.seek(ci.chunk_start_offset)
                head = stream.read(_CHUNK_HEAD.size)
                if len(head) != _CHUNK_HEAD.size:
                    raise damaged
                opcode, length, _, _, size, _, name_length = _CHUNK_HEAD.unpack(head)
                if opcode != 0x06 or length != ci.chunk_length - 9:
                    raise damaged
                within(what, size, "uncompressed")
                if _CHUNK_HEAD.size + name_length + 8 > ci.chunk_length:
                    raise damaged
                stream.seek(name_length, os.SEEK_CUR)
                stored = struct.unpack("<Q", stream.read(8))[0]
                within(what, stored, "compressed")
                if _CHUNK_HEAD.size + name_length + 8 + stored > ci.chunk_length:
                    raise damaged
        except OSError as exc:
            raise BagError(f"{where}: cannot read: {first_line(exc)}") from None
        self._checked = True

    def _chunk_messages(self, ci: ChunkIndex, wanted: set[int] | None, marker: bytes | None) -> list[Message]:
        """The messages of the chunk of ``ci`` on the channels ``wanted`` (all: None), in file
        order; with ``marker``, only those whose data contain it (no chunk without it is parsed)."""
        assert self._stream is not None
        self._stream.seek(ci.chunk_start_offset + 9)
        chunk = Chunk.read(ReadDataStream(self._stream))
        data = chunk_data(chunk.compression, chunk.data, chunk.uncompressed_size, chunk.uncompressed_crc)
        if marker is not None and marker not in data:
            return []
        records = breakup_chunk(dataclasses.replace(chunk, compression="", data=data, uncompressed_crc=0))
        return [r for r in records if isinstance(r, Message) and (wanted is None or r.channel_id in wanted)
                and (marker is None or marker in r.data)]

    def _iter_raw(self, selected: list[str] | None, *, reverse: bool = False,
                  marker: bytes | None = None) -> Iterator[tuple[str, int, bytes]]:
        """Messages in log-time order (``reverse``: from the last), as the ``mcap`` reader
        orders them: by log time, then chunk, then place in the chunk; chunks are read when
        their first (``reverse``: last) log time is due."""
        self.check_chunks()
        channel_topic = self._channel_topic
        wanted = None if selected is None else {cid for cid, t in channel_topic.items() if t in selected}
        sign = -1 if reverse else 1
        try:
            if not self._summary.chunk_indexes:
                yield from self._iter_unindexed(wanted, marker)
                return
            heap: list[tuple[tuple[int, int, int], Any]] = [
                ((sign * (ci.message_end_time if reverse else ci.message_start_time), sign * ci.chunk_start_offset,
                  -sign), ci)
                for ci in self._summary.chunk_indexes
                if wanted is None or not ci.message_index_offsets or wanted & ci.message_index_offsets.keys()]
            heapq.heapify(heap)
            while heap:
                _, item = heapq.heappop(heap)
                if isinstance(item, ChunkIndex):
                    for i, message in enumerate(self._chunk_messages(item, wanted, marker)):
                        if message.channel_id not in channel_topic:
                            raise ValueError(f"a message on channel {message.channel_id}, which the summary lacks")
                        key = (sign * message.log_time, sign * item.chunk_start_offset, sign * i)
                        heapq.heappush(heap, (key, message))
                else:
                    yield channel_topic[item.channel_id], item.log_time, item.data
        except BagError:
            raise
        except READ_ERRORS as exc:
            raise BagError(
                f"bag file {self.mcap_path}: corrupt data ({first_line(exc)}); "
                f"{recover_hint(self._given)} to keep the intact part"
            ) from None

    def _iter_unindexed(self, wanted: set[int] | None, marker: bytes | None) -> Iterator[tuple[str, int, bytes]]:
        """The messages of a file without chunk indexes, in file order, through the bounded
        scan of :class:`heli_bag.recover.McapScanner`; a damaged part is an error."""
        from heli_bag.recover import Definitions, McapScanner

        scanner = McapScanner(self.mcap_path, limit=self.limit,
                              summary=Definitions(self._summary.schemas, self._summary.channels))
        for block in scanner:
            if scanner.skipped:
                raise ValueError(scanner.skipped[0].reason)
            for record in block.records:
                if isinstance(record, Message) and (wanted is None or record.channel_id in wanted) and (
                        marker is None or marker in record.data):
                    yield self._channel_topic[record.channel_id], record.log_time, record.data
        assert scanner.stop is not None
        if not scanner.stop.complete or scanner.unresolved:
            raise ValueError(scanner.stop.reason if not scanner.stop.complete else "messages on unknown channels")

    def messages_containing(self, topic: str, marker: bytes) -> Iterator[tuple[str, int, Any]]:
        """:meth:`messages` of ``topic`` whose CDR bytes contain ``marker``.

        No other message is decoded, and a chunk without ``marker`` is not parsed.

        Parameters
        ----------
        topic : str
            One topic of the bag.
        marker : bytes
            Bytes the serialised message must contain.

        Returns
        -------
        iterator of (str, int, message)
            ``(topic, log_time_ns, message)``.

        Raises
        ------
        BagError
            As :meth:`messages`.
        """
        selected = self._select(topic)
        classes = {topic: message_class(self.topics[topic])}
        return ((t, log_time, self._decode(t, log_time, data, classes))
                for t, log_time, data in self._iter_raw(selected, marker=marker))

    def last_matching(self, topic: str, marker: bytes, accept: Callable[[Any], _T | None]) -> _T | None:
        """The value ``accept`` gives for the last message of ``topic`` that it accepts.

        Messages are taken in the order of :meth:`raw_messages`, read from the end of the
        bag, so that typically one chunk is decompressed and one message decoded; a
        message without ``marker`` is never decoded.

        Parameters
        ----------
        topic : str
            One topic of the bag.
        marker : bytes
            Bytes the serialised message must contain.
        accept : callable
            ``accept(message)``: a value, or None to pass on to the message before.

        Returns
        -------
        object or None
            The first value (from the end) that is not None; None when there is none.

        Raises
        ------
        BagError
            As :meth:`messages`.
        """
        selected = self._select(topic)
        classes = {topic: message_class(self.topics[topic])}
        if not self._summary.chunk_indexes:  # file order: the last accepted one counts
            found = None
            for _, log_time, data in self._iter_raw(selected, marker=marker):
                value = accept(self._decode(topic, log_time, data, classes))
                found = found if value is None else value
            return found
        for _, log_time, data in self._iter_raw(selected, reverse=True, marker=marker):
            value = accept(self._decode(topic, log_time, data, classes))
            if value is not None:
                return value
        return None

    def messages(
        self, topics: Iterable[str] | str | None = None, progress: Callable[[int], None] | None = None,
    ) -> Iterator[tuple[str, int, Any]]:
        """The messages in log-time order, deserialised with rclpy.

        Parameters
        ----------
        topics : str or iterable of str, optional
            The topics to read; all when None.
        progress : callable, optional
            ``progress(log_time_ns)``, called before each message.

        Returns
        -------
        iterator of (str, int, message)
            ``(topic, log_time_ns, message)``.

        Raises
        ------
        BagError
            The reader is closed, a topic is unknown or its type is not installed (at the
            call); while iterating, as :meth:`raw_messages`, or a message does not
            deserialise as its type.
        """
        selected = self._select(topics)
        classes = {t: message_class(self.topics[t]) for t in (selected or self.topics)}
        return self._iter_decoded(selected, classes, progress)

    def _iter_decoded(
        self, selected: list[str] | None, classes: dict[str, type], progress: Callable[[int], None] | None = None,
    ) -> Iterator[tuple[str, int, Any]]:
        for topic, log_time, data in self._iter_raw(selected):
            if progress is not None:
                progress(log_time)
            yield topic, log_time, self._decode(topic, log_time, data, classes)

    def _decode(self, topic: str, log_time: int | None, data: bytes, classes: dict[str, type]) -> Any:
        from rclpy.serialization import deserialize_message

        try:
            return deserialize_message(data, classes[topic])
        except Exception as exc:  # rclpy raises its own C-level error types
            at = "" if log_time is None else f" at {log_time} ns"
            raise BagError(
                f"bag file {self.mcap_path}: topic {cut_name(topic)}{at}: cannot "
                f"deserialise as {cut_name(self.topics[topic])} ({first_line(exc)})"
            ) from None

    def columns(self, topics: Iterable[str] | str, whole: Iterable[str] = (),
                progress: Callable[[int], None] | None = None) -> dict[str, TopicColumns] | None:
        """The messages of ``topics`` as numpy columns (:func:`heli_bag.columns.read_columns`).

        The same values as :meth:`messages`, in the same order per topic, without decoding
        every message.

        Parameters
        ----------
        topics : str or iterable of str
            The topics to read.
        whole : iterable of str
            Topics whose messages are all decoded (kept as message objects).
        progress : callable, optional
            ``progress(log_time_ns)``, called after each chunk.

        Returns
        -------
        dict of str to TopicColumns or None
            Per topic; None for a bag this path cannot read (then use :meth:`messages`).

        Raises
        ------
        BagError
            As :meth:`messages`, and as :meth:`check_chunks`.
        """
        from heli_bag.columns import read_columns

        selected = self._select(topics) or []
        self.check_chunks()
        classes = {t: message_class(self.topics[t]) for t in selected}
        return read_columns(self, selected, lambda topic, data: self._decode(topic, None, data, classes),
                            frozenset(whole), progress)

    # --------------------------------------------------------------------------- closing
    def close(self) -> None:
        """Close the file. Idempotent."""
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"BagReader({str(self.path)!r}, {len(self.topics)} topics, "
            f"{self.message_count} messages)"
        )
