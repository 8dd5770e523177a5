"""Writer for rosbag2 bags in the MCAP storage format (docs/design.md section 7).

A bag is a directory ``<dir>/`` holding ``<dir>_0.mcap`` and, once the writer is closed,
``metadata.yaml`` (rosbag2 metadata version 9).  ``metadata.yaml`` is written last and
atomically, so a directory without it is an unfinished recording.

The MCAP file has profile ``ros2``; one schema per message type (encoding ``ros2msg``, name
``pkg/msg/Type``, data = full definition from :mod:`heli_bag.schema`); one channel per topic
(message encoding ``cdr``, metadata ``offered_qos_profiles``); zstd- or lz4-compressed
chunks with message indexes; a ``rosbag2`` metadata record with ``serialized_metadata``;
and a summary (schemas, channels, statistics, chunk and metadata indexes) on close.

Log times are integer nanoseconds supplied by the caller from the run's clock (sim time in
sim runs); the writer never reads the wall clock.
"""

from __future__ import annotations

import os
import shutil
import struct
from collections.abc import Mapping
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import yaml
from mcap.opcode import Opcode
from mcap.records import MessageIndex as _MessageIndex
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from heli_bag.errors import BagError
from heli_bag.cdr import cdr_length_function
from heli_bag.qos import QOS_RELIABLE, parse_qos_profiles
from heli_bag.schema import message_class, message_definition, split_type_name

__all__ = ["METADATA_VERSION", "BagWriter"]

#: rosbag2 metadata version written (Jazzy).
METADATA_VERSION = 9
ROS_DISTRO = "jazzy"

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
# Files that ``overwrite=True`` may delete: what this writer (or rosbag2) leaves in a bag.
_BAG_FILE_SUFFIXES = (".mcap", ".yaml", ".tmp", ".db3", ".zstd")
_NO_TIME = 1 << 64  # above every valid uint64 log time


def _library_string(recorder: str) -> str:
    try:
        mcap_version = version("mcap")
    except PackageNotFoundError:  # pragma: no cover - mcap is a hard dependency
        mcap_version = "unknown"
    return f"{recorder} heli_bag; mcap-python {mcap_version}"


_SERIALIZERS: dict[type, Any] = {}


def _serialize(msg: Any) -> bytes:
    """CDR bytes of a ROS message object, alignment padding zeroed (so that the same messages
    make the same bag, byte for byte): :func:`heli_bag.cdr.cdr_serializer` of its type, which
    needs no rclpy; ``rclpy.serialization`` only for a type that it cannot walk (``wstring``,
    no ``.msg`` file), whose padding no walk can find either."""
    cls = msg.__class__
    fn = _SERIALIZERS.get(cls)
    if fn is None:
        fn = _SERIALIZERS[cls] = _serializer_of(cls)
    return fn(msg)


def _serializer_of(cls: type):
    from heli_bag.cdr import cdr_serializer

    parts = cls.__module__.split(".")
    type_name = f"{parts[0]}/{parts[1] if len(parts) > 1 else 'msg'}/{cls.__name__}"
    try:
        fn = cdr_serializer(type_name)
    except BagError:  # no .msg definition to walk
        fn = None
    if fn is None:
        from rclpy.serialization import serialize_message

        fn = serialize_message
    return fn


def dump_metadata_yaml(info: Mapping[str, Any]) -> str:
    """YAML text of a ``rosbag2_bagfile_information`` mapping, keys in rosbag2's order."""
    return yaml.safe_dump(dict(info), sort_keys=False, default_flow_style=False)


class _BulkMessageIndex(_MessageIndex):
    """A chunk's message index of one channel whose ``records`` may also hold ``(n, 2)``
    arrays of (log time, offset) rows (:meth:`BagWriter.write_rows`) beside ``mcap``'s own
    tuples (``add_message``), in order.  Written with one ``tobytes`` instead of two
    ``write8`` calls per message (``mcap``'s ``MessageIndex.write``): the same bytes."""

    def write(self, stream) -> None:
        parts: list[np.ndarray] = []
        tuples: list[tuple[int, int]] = []
        for r in self.records:
            if isinstance(r, np.ndarray):
                if tuples:
                    parts.append(np.array(tuples, dtype="<u8"))
                    tuples = []
                parts.append(r)
            else:
                tuples.append(r)
        if tuples:
            parts.append(np.array(tuples, dtype="<u8"))
        data = np.concatenate(parts).astype("<u8").tobytes() if parts else b""
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(data))
        stream.write(data)
        stream.finish_record()

class BagWriter:
    """Write one rosbag2 MCAP bag (one file ``<name>_0.mcap`` and ``metadata.yaml``).

    Use as a context manager, or call :meth:`close` in ``finally``; closing twice is fine.

    Parameters
    ----------
    path : str or os.PathLike
        The bag directory; it must not exist or be empty, unless ``overwrite``.
    overwrite : bool
        Remove an existing bag at ``path`` first.  A directory that holds entries other
        than bag files is never removed.
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    chunk_size : int
        Uncompressed chunk size in bytes, > 0.
    custom_data : mapping of str to str, optional
        Entries for the metadata's ``custom_data``.
    recorder : str
        The recording program (with its version), for the MCAP header's library field.

    Raises
    ------
    BagError
        A bad ``compression``, ``chunk_size`` or ``custom_data``; ``path`` is a symbolic
        link, not a directory, a non-empty directory without ``overwrite``, holds non-bag
        entries, or cannot be created.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        overwrite: bool = False,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        *,
        custom_data: Mapping[str, str] | None = None,
        recorder: str = "heli_bag",
    ) -> None:
        self._closed = True  # until the file is open, so close() is a no-op
        self._mcap: McapWriter | None = None
        self._stream: Any = None
        if compression not in _COMPRESSION:
            raise BagError(
                f"bag compression: expected one of {', '.join(_COMPRESSION)}, got {compression!r}"
            )
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size <= 0:
            raise BagError(f"bag chunk_size: expected a positive integer, got {chunk_size!r}")
        self._custom_data = self._check_custom_data(custom_data)
        self.path = Path(path)
        if not self.path.name or self.path.name in (".", ".."):
            self.path = self.path.resolve()
        self._prepare_directory(overwrite)
        self.mcap_path = self.path / f"{self.path.name}_0.mcap"
        self._compression = compression
        self._chunk_size = chunk_size
        try:
            self._stream = open(self.mcap_path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise BagError(f"bag {self.path}: cannot create {self.mcap_path.name}: {exc}") from None
        self._mcap = McapWriter(
            self._stream,
            chunk_size=chunk_size,
            compression=_COMPRESSION[compression],
            index_types=IndexType.ALL,
            repeat_channels=True,
            repeat_schemas=True,
            use_chunking=True,
            use_statistics=True,
            use_summary_offsets=True,
            enable_crcs=True,
        )
        self._mcap.start(profile="ros2", library=_library_string(recorder))
        self._closed = False
        # Per-topic state; the hot path touches only these dicts/lists.
        self._channel_ids: dict[str, int] = {}  # topic -> MCAP channel id
        self._counts: dict[int, int] = {}  # channel id -> messages written
        self._topics: dict[str, tuple[str, str]] = {}  # topic -> (type, qos YAML string)
        self._schema_ids: dict[tuple[str, bytes | None], int] = {}  # (type, given definition) -> schema id
        self._lengths: dict[int, Any] = {}  # channel id -> exact CDR length function or None
        self._t_min = _NO_TIME  # smallest log time written; _NO_TIME while empty
        self._t_max = 0

    # ----------------------------------------------------------------------------- setup
    @staticmethod
    def _check_custom_data(custom_data: Mapping[str, str] | None) -> dict[str, str]:
        if custom_data is None:
            return {}
        if not isinstance(custom_data, Mapping) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in custom_data.items()
        ):
            raise BagError("bag custom_data: expected a mapping of str to str")
        return dict(custom_data)

    def _prepare_directory(self, overwrite: bool) -> None:
        path = self.path
        if path.is_symlink():  # never write, nor with overwrite delete, where a link points
            raise BagError(f"bag {path}: is a symbolic link; name the bag directory itself")
        if path.exists() and not path.is_dir():
            raise BagError(f"bag {path}: exists and is not a directory")
        if path.is_dir() and any(path.iterdir()):
            if not overwrite:
                raise BagError(f"bag {path}: directory exists and is not empty (overwrite=False)")
            foreign = sorted(
                p.name for p in path.iterdir()
                if p.is_dir() or not p.name.endswith(_BAG_FILE_SUFFIXES)
            )
            if foreign:
                raise BagError(
                    f"bag {path}: refusing to overwrite, it holds non-bag entries: "
                    f"{', '.join(foreign[:5])}"
                )
            shutil.rmtree(path)
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BagError(f"bag {path}: cannot create directory: {exc}") from None

    def add_topic(
        self, topic: str, type_name: str, qos: str = QOS_RELIABLE, *,
        definition: str | bytes | None = None,
    ) -> None:
        """Declare ``topic`` before its first message.

        Re-adding a topic with the same type and QoS is a no-op.

        Parameters
        ----------
        topic : str
            Absolute topic name (``/heli/x``).
        type_name : str
            Message type ``pkg/msg/Type``.
        qos : str
            Offered QoS profiles as a YAML string (:mod:`heli_bag.qos`).
        definition : str or bytes, optional
            The schema data to store (the full ``ros2msg`` text, e.g. copied from another
            bag).  With it the type need not be installed, and the topic's messages are
            written by :meth:`write_serialized` exactly as given (no CDR trimming).

        Raises
        ------
        BagError
            The writer is closed; ``topic`` is not absolute or was added with another type
            or QoS; ``type_name`` is malformed or (without ``definition``) not installed;
            ``definition`` is not str or bytes; ``qos`` is not a valid profile list.
        """
        self._check_open()
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise BagError(f"bag topic: expected an absolute topic name like '/heli/x', got {topic!r}")
        if topic in self._topics:
            if self._topics[topic] == (type_name, qos):
                return
            raise BagError(
                f"bag topic {topic}: already added as {self._topics[topic][0]}, cannot re-add "
                f"as {type_name} (or with other QoS)"
            )
        split_type_name(type_name)
        if definition is None:
            message_class(type_name)  # unknown type -> BagError now, not at the first write
        elif not isinstance(definition, (str, bytes)):
            raise BagError(f"bag topic {topic}: definition must be str or bytes, got "
                           f"{type(definition).__name__}")
        parse_qos_profiles(qos)
        data = definition.encode("utf-8") if isinstance(definition, str) else definition
        key = (type_name, data)
        schema_id = self._schema_ids.get(key)
        if schema_id is None:
            schema_id = self._mcap.register_schema(  # type: ignore[union-attr]
                name=type_name,
                encoding="ros2msg",
                data=message_definition(type_name).encode("utf-8") if data is None else data,
            )
            self._schema_ids[key] = schema_id
        channel_id = self._mcap.register_channel(  # type: ignore[union-attr]
            topic=topic,
            message_encoding="cdr",
            schema_id=schema_id,
            metadata={"offered_qos_profiles": qos},
        )
        self._topics[topic] = (type_name, qos)
        self._channel_ids[topic] = channel_id
        self._counts[channel_id] = 0
        self._lengths[channel_id] = cdr_length_function(type_name) if definition is None else None

    # ------------------------------------------------------------------------- hot path
    def write(self, topic: str, msg: Any, log_time_ns: int) -> None:
        """Serialise ``msg`` to CDR and write it on ``topic``.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        msg : ROS message
            An instance of the topic's type.
        log_time_ns : int
            Log time, ns on the run's clock, in [0, 2**64).

        Raises
        ------
        BagError
            As :meth:`write_serialized`.
        """
        self.write_serialized(topic, _serialize(msg), log_time_ns)

    def write_serialized(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Write CDR bytes on ``topic``.

        Bytes after the end of the CDR message (rclpy's over-allocation, see
        :mod:`heli_bag.cdr`) are dropped.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        data : bytes
            The serialised message.
        log_time_ns : int
            Log time, ns on the run's clock, in [0, 2**64).

        Raises
        ------
        BagError
            The writer is closed; ``topic`` was not added; ``log_time_ns`` is not an
            integer in range; ``data`` is shorter than its own length prefixes.
        """
        try:
            channel_id = self._channel_ids[topic]
        except KeyError:
            self._check_open()
            raise BagError(f"bag topic {topic!r}: not added; call add_topic() first") from None
        if log_time_ns.__class__ is not int or not 0 <= log_time_ns < _NO_TIME:
            log_time_ns = self._check_time(log_time_ns)
        mcap = self._mcap
        if mcap is None:
            self._check_open()
        length = self._lengths[channel_id]
        if length is not None:  # drop the junk rclpy may append (see heli_bag.cdr)
            try:
                end = length(data)
            except (struct.error, IndexError):
                raise BagError(
                    f"bag topic {topic}: {len(data)} bytes are not a complete CDR "
                    f"{self._topics[topic][0]}"
                ) from None
            if end < len(data):
                data = data[:end]
            elif end > len(data):
                raise BagError(
                    f"bag topic {topic}: {len(data)} bytes are not a complete CDR "
                    f"{self._topics[topic][0]} ({end} expected)"
                )
        count = self._counts[channel_id]
        mcap.add_message(  # type: ignore[union-attr]
            channel_id=channel_id,
            log_time=log_time_ns,
            data=data,
            publish_time=log_time_ns,
            sequence=count & 0xFFFFFFFF,
        )
        self._counts[channel_id] = count + 1
        if log_time_ns < self._t_min:
            self._t_min = log_time_ns
        if log_time_ns > self._t_max:
            self._t_max = log_time_ns

    def template(self, topic: str, make, n_values: int):
        """A CDR template of ``topic``'s messages, for :meth:`write_rows`.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic` (without ``definition``).
        make : callable
            ``make(ns, values)`` builds one message from a log time and ``n_values`` floats.
        n_values : int
            Number of float64 fields the template fills per message.

        Returns
        -------
        heli_bag.template.CdrTemplate
        """
        from heli_bag.cdr import cdr_padding_function
        from heli_bag.template import CdrTemplate

        type_name = self._topics[topic][0]
        return CdrTemplate(make, n_values, _serialize, cdr_length_function(type_name),
                           cdr_padding_function(type_name))

    def write_rows(self, topics, templates, ns: np.ndarray, values) -> None:
        """Write, for every row ``i``, one message per topic at ``ns[i]`` (in ``topics`` order).

        The bag is the same, byte for byte, as writing each message with :meth:`write`.

        Parameters
        ----------
        topics, templates : sequence of str, sequence of CdrTemplate
            Topics declared with :meth:`add_topic`; ``templates[j]`` (:meth:`template`) gives
            topic j's CDR.
        ns, values : numpy.ndarray (n,), sequence of numpy.ndarray (n, n_values) or None
            Log times, integer ns on the run's clock; topic j's float64 fields.

        Raises
        ------
        BagError
            The writer is closed, or a log time is negative.
        """
        self._check_open()
        ns = np.asarray(ns, dtype=np.int64)
        n = int(ns.size)
        if n == 0:
            return
        if int(ns.min()) < 0:
            self._check_time(int(ns.min()))
        ids = [self._channel_ids[t] for t in topics]
        sizes = [31 + tpl.size for tpl in templates]
        row = sum(sizes)
        buf = np.empty((n, row), dtype=np.uint8)
        ns_b = ns.astype("<u8").view(np.uint8).reshape(n, 8)
        at = 0
        starts = []
        for cid, tpl, size, vals in zip(ids, templates, sizes, values):
            starts.append(at)
            seg = buf[:, at:at + size]
            seg[:, 0] = 0x05  # Message record: opcode, length, channel, sequence, times, data
            seg[:, 1:9] = np.frombuffer(struct.pack("<Q", size - 9), dtype=np.uint8)
            seg[:, 9:11] = np.frombuffer(struct.pack("<H", cid), dtype=np.uint8)
            seq = (self._counts[cid] + np.arange(n, dtype=np.int64)) & 0xFFFFFFFF
            seg[:, 11:15] = seq.astype("<u4").view(np.uint8).reshape(n, 4)
            seg[:, 15:23] = ns_b
            seg[:, 23:31] = ns_b
            tpl.fill(seg[:, 31:], ns, vals)
            at += size
        mcap = self._mcap
        cb = mcap._Writer__chunk_builder  # noqa: SLF001 - mcap 1.6 (pinned); test_bag reads the result back
        stats = mcap._Writer__statistics  # noqa: SLF001
        per_chunk = max(1, self._chunk_size // row)
        for a in range(0, n, per_chunk):
            b = min(n, a + per_chunk)
            base = cb.count
            t_lo, t_hi = int(ns[a:b].min()), int(ns[a:b].max())
            if cb.num_messages == 0:
                cb.message_start_time = t_lo
            else:
                cb.message_start_time = min(cb.message_start_time, t_lo)
            cb.message_end_time = max(cb.message_end_time, t_hi)
            times = ns[a:b]
            for j, cid in enumerate(ids):
                index = cb.message_indices.get(cid)
                if index.__class__ is not _BulkMessageIndex:
                    index = cb.message_indices[cid] = _BulkMessageIndex(
                        channel_id=cid, records=index.records if index else [])
                offsets = base + starts[j] + row * np.arange(b - a, dtype=np.int64)
                index.records.append(np.stack([times, offsets], axis=1).astype("<u8"))
            cb.num_messages += (b - a) * len(ids)
            cb.record_writer.write(buf[a:b].tobytes())
            if stats.message_count == 0:
                stats.message_start_time = t_lo
            else:
                stats.message_start_time = min(stats.message_start_time, t_lo)
            stats.message_end_time = max(stats.message_end_time, t_hi)
            for cid in ids:
                stats.channel_message_counts[cid] += b - a
            stats.message_count += (b - a) * len(ids)
            mcap._Writer__maybe_finalize_chunk()  # noqa: SLF001
        for cid in ids:
            self._counts[cid] += n
        self._t_min = min(self._t_min, int(ns.min()))
        self._t_max = max(self._t_max, int(ns.max()))

    @staticmethod
    def _check_time(log_time_ns: Any) -> int:
        if isinstance(log_time_ns, bool) or not hasattr(log_time_ns, "__index__"):
            raise BagError(
                f"bag log time: expected integer nanoseconds, got {type(log_time_ns).__name__} "
                f"{log_time_ns!r}"
            )
        value = int(log_time_ns.__index__())
        if not 0 <= value < 1 << 64:
            raise BagError(f"bag log time: expected 0 <= t < 2**64 ns, got {value}")
        return value

    # --------------------------------------------------------------------------- ending
    def flush(self) -> None:
        """End the current chunk and push everything written so far to disk (fsync).

        Raises
        ------
        BagError
            The writer is closed.
        """
        self._check_open()
        self._mcap.flush()  # type: ignore[union-attr]
        os.fsync(self._stream.fileno())

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run (or the file could not be opened)."""
        return self._closed

    def set_custom_data(self, custom_data: Mapping[str, str]) -> None:
        """Add or replace ``custom_data`` entries (written into the metadata at close).

        Raises
        ------
        BagError
            The writer is closed, or ``custom_data`` is not a mapping of str to str.
        """
        self._check_open()
        self._custom_data.update(self._check_custom_data(custom_data))

    @property
    def message_count(self) -> int:
        """Messages written so far, all topics."""
        return sum(self._counts.values()) if hasattr(self, "_counts") else 0

    def metadata(self) -> dict[str, Any]:
        """The ``rosbag2_bagfile_information`` mapping (metadata version 9) of what has been
        written so far."""
        total = sum(self._counts.values())
        start = self._t_min if total else 0
        duration = self._t_max - start if total else 0
        name = self.mcap_path.name
        return {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": topic,
                        "type": type_name,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": parse_qos_profiles(qos),
                        "type_description_hash": "",
                    },
                    "message_count": self._counts[self._channel_ids[topic]],
                }
                for topic, (type_name, qos) in self._topics.items()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [name],
            "files": [
                {
                    "path": name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": total,
                }
            ],
            "custom_data": dict(self._custom_data),
            "ros_distro": ROS_DISTRO,
        }

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes) and write ``metadata.yaml``. Idempotent."""
        if self._closed:
            return
        self._closed = True
        mcap, self._mcap = self._mcap, None
        stream, self._stream = self._stream, None
        try:
            info = self.metadata()
            text = dump_metadata_yaml(info)
            assert mcap is not None
            mcap.add_metadata("rosbag2", {"serialized_metadata": text})
            mcap.finish()
            stream.flush()
            os.fsync(stream.fileno())
        finally:
            stream.close()
        tmp = self.path / "metadata.yaml.tmp"
        tmp.write_text(dump_metadata_yaml({"rosbag2_bagfile_information": info}), encoding="utf-8")
        os.replace(tmp, self.path / "metadata.yaml")

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"bag {self.path}: writer is closed")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"BagWriter({str(self.path)!r}, {state}, {self.message_count} messages)"
