"""Reader for rosbag2 MCAP bags (docs/design.md section 7).

``BagReader(path)`` accepts a bag directory (with ``metadata.yaml``) or the ``.mcap`` file
itself.  Opening checks everything that can be checked without reading the messages:
``metadata.yaml`` (parsable, rosbag2 keys, storage ``mcap``, files present), the MCAP
magic at both ends (a truncated or unfinished file lacks the end magic), the header
profile ``ros2``, the summary section, and that the metadata's topics and counts agree with
the MCAP's channels and statistics, and the footer's summary CRC (so a flipped byte in the
summary or footer is caught at once).  Chunk CRCs are checked while reading messages.  Every
problem is a :class:`heli_bag.errors.BagError` with a one-line message; a bag that a crash
left unfinished (no ``metadata.yaml``, or an MCAP file without its end) is reported as such,
with the command that repairs it (``heli bag recover``, :mod:`heli_bag.recover`).
"""

from __future__ import annotations

import os
import shlex
import struct
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, BinaryIO

import yaml
from mcap.exceptions import McapError
from mcap.reader import SeekingReader

if TYPE_CHECKING:
    from heli_bag.columns import TopicColumns
from mcap.summary import Summary

from heli_common import yamlio
from heli_bag.errors import BagError
from heli_bag.schema import cut_name, message_class

__all__ = ["BagReader"]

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

    Attributes (all from the metadata): ``topics`` (topic -> type name),
    ``message_counts`` (topic -> int), ``start_time_ns``, ``end_time_ns``, ``duration_ns``
    and ``metadata`` (the parsed ``metadata.yaml``, top key ``rosbag2_bagfile_information``).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._stream: BinaryIO | None = None
        given = Path(path)
        if not given.exists():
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
        """Yield ``(topic, log_time_ns, cdr_bytes)`` in log-time order."""
        selected = self._select(topics)
        return self._iter_raw(selected)

    def _iter_raw(self, selected: list[str] | None) -> Iterator[tuple[str, int, bytes]]:
        channel_topic = self._channel_topic
        try:
            for _schema, channel, message in self._reader.iter_messages(
                topics=selected, log_time_order=True
            ):
                yield channel_topic.get(message.channel_id, channel.topic), message.log_time, message.data
        except READ_ERRORS as exc:
            raise BagError(
                f"bag file {self.mcap_path}: corrupt data ({first_line(exc)}); "
                f"{recover_hint(self._given)} to keep the intact part"
            ) from None

    def messages(
        self, topics: Iterable[str] | str | None = None
    ) -> Iterator[tuple[str, int, Any]]:
        """Yield ``(topic, log_time_ns, message)`` in log-time order, deserialised with rclpy.

        Raises :class:`BagError` for an unknown topic or a message type that is not installed.
        """
        selected = self._select(topics)
        classes = {t: message_class(self.topics[t]) for t in (selected or self.topics)}
        return self._iter_decoded(selected, classes)

    def _iter_decoded(
        self, selected: list[str] | None, classes: dict[str, type]
    ) -> Iterator[tuple[str, int, Any]]:
        for topic, log_time, data in self._iter_raw(selected):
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

    def columns(self, topics: Iterable[str] | str, whole: Iterable[str] = ()) -> dict[str, TopicColumns] | None:
        """The messages of ``topics`` as numpy columns (:func:`heli_bag.columns.read_columns`):
        the same values as :meth:`messages`, in the same order per topic, without decoding
        every message (those of the topics in ``whole`` are all decoded); ``None`` for a bag
        this path cannot read (then use :meth:`messages`)."""
        from heli_bag.columns import read_columns

        selected = self._select(topics) or []
        classes = {t: message_class(self.topics[t]) for t in selected}
        return read_columns(self, selected, lambda topic, data: self._decode(topic, None, data, classes),
                            frozenset(whole))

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
