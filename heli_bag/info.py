"""What a bag holds, in the form of ``ros2 bag info`` (``heli bag info``).

:func:`bag_info` opens the bag with :class:`heli_bag.BagReader` (which checks the metadata,
the MCAP magic, footer, summary CRC and that metadata and file agree) and, unless
``verify=False``, walks the whole file with :class:`heli_bag.recover.McapScanner` so that a
damaged chunk is reported too (the first one, how many there are, and the ``heli bag
recover`` command that keeps the rest).  :func:`format_info` lays the result out like ``ros2 bag
info``.  Times are printed in UTC with their integer nanoseconds.

Every problem is a :class:`heli_bag.errors.BagError` with a one-line message; an
unfinished recording (no ``metadata.yaml``) says so and names ``heli bag recover``.
"""

from __future__ import annotations

import os
import shlex
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from heli_bag.errors import BagError
from heli_bag.reader import BagReader, ChunkLimit, recover_hint
from heli_bag.recover import McapScanner, in_bag_directory

__all__ = ["bag_info", "format_info", "format_size", "format_time", "loss_lines", "losses", "trust_line"]

_NS = 1_000_000_000
_LABEL_WIDTH = 19  # "Topic information: " as ros2 bag info aligns its values


def losses(custom_data: dict[str, str]) -> dict[str, dict[str, str]]:
    """The recorder's loss counters in ``custom_data`` (``loss.<topic>.gaps|lost``):
    ``{topic: {"gaps": n, "lost": n}}`` (values as stored: a count or ``n/a``)."""
    out: dict[str, dict[str, str]] = {}
    for key, value in custom_data.items():
        if key.startswith("loss.") and key.count(".") >= 2 and key.rsplit(".", 1)[1] in ("gaps", "lost"):
            topic, kind = key[5:].rsplit(".", 1)
            out.setdefault(topic, {})[kind] = value
    return out


def loss_lines(custom_data: dict[str, str]) -> list[str]:
    """One line per topic: ``Topic: /heli/joint_states | Missing (stamp gaps): 0 | Lost: 0``."""
    return [f"Topic: {topic} | Missing (stamp gaps): {c.get('gaps', 'n/a')} | Lost (middleware): {c.get('lost', 'n/a')}"
            for topic, c in losses(custom_data).items()]


def trust_line(custom_data: dict[str, str]) -> str:
    """What the recorder says of the bag's sources (``custom_data`` ``trust``, docs/bags.md,
    "Trust"), or '' for a bag that does not say (``heli sim`` writes its bag itself):
    ``graph``: every publisher matched with the recorder was one of the graph's;
    ``untrusted``: the recording stopped at the first publisher outside the graph, and why;
    ``unchecked``: the recorder wrote whatever arrived (``recorder.foreign_publishers: record``)."""
    trust = custom_data.get("trust", "")
    if trust == "graph":
        return "graph (every matched publisher was one of the graph's own)"
    if trust == "untrusted":
        at = custom_data.get("trust.stopped_ns", "")
        when = f" after t={int(at) * 1e-9:.3f} s" if at.isdigit() else ""
        return f"UNTRUSTED, recording stopped{when}: {custom_data.get('trust.reason', 'no reason given')}"
    return trust


def bag_info(path: str | os.PathLike[str], *, verify: bool = True, limit: ChunkLimit | None = None) -> dict[str, Any]:
    """A summary of the bag at ``path``.

    Parameters
    ----------
    path : str or os.PathLike
        A bag directory or its ``.mcap`` file.
    verify : bool
        Scan the whole file and check every record and chunk.
    limit : ChunkLimit, optional
        The largest chunk to decompress.

    Returns
    -------
    dict
        ``path``, ``files`` (list of ``{"path", "size_bytes"}``), ``bag_size_bytes``,
        ``storage_id``, ``ros_distro``, ``start_ns``, ``end_ns``, ``duration_ns``,
        ``message_count``, ``topics`` (list of ``{"name", "type", "count",
        "serialization_format"}`` in the metadata's order), ``custom_data``, ``verified``,
        and, when verified, ``chunks`` (complete chunks in the file).

    Raises
    ------
    BagError
        As :class:`~heli_bag.BagReader`; with ``verify``, a damaged record or chunk (the
        message names its byte offset and how to recover).
    ChunkTooLarge
        A chunk over ``limit``, refused before it is decompressed.
    """
    given = Path(path)
    with BagReader(given, limit=limit) as reader:
        info = reader.metadata["rosbag2_bagfile_information"]
        mcap = reader.mcap_path
        topics = [
            {
                "name": entry["topic_metadata"]["name"],
                "type": entry["topic_metadata"]["type"],
                "count": entry["message_count"],
                "serialization_format": entry["topic_metadata"].get("serialization_format", "cdr"),
            }
            for entry in info["topics_with_message_count"]
        ]
        result: dict[str, Any] = {
            "path": str(given),
            "files": [{"path": mcap.name, "size_bytes": mcap.stat().st_size}],
            "storage_id": info["storage_identifier"],
            "ros_distro": str(info.get("ros_distro", "")),
            "start_ns": reader.start_time_ns,
            "end_ns": reader.end_time_ns,
            "duration_ns": reader.duration_ns,
            "message_count": reader.message_count,
            "topics": topics,
            "custom_data": dict(info.get("custom_data") or {}),
            "verified": False,
        }
    result["bag_size_bytes"] = sum(f["size_bytes"] for f in result["files"])
    if verify:
        scanner = McapScanner(mcap, unpack=False, limit=limit)
        for _ in scanner:
            pass
        stop = scanner.stop
        assert stop is not None
        damage = [(s.offset, s.reason) for s in scanner.skipped]
        if not stop.complete:
            damage.append((stop.offset, stop.reason))
        if damage:
            offset, reason = damage[0]
            chunks = len(scanner.skipped)
            more = f"; {chunks} damaged chunks" if chunks > 1 else ""
            raise BagError(f"bag file {mcap}: damaged at byte {offset} of {scanner.size} "
                           f"({reason}){more}; {_recover_hint(given, mcap)}")
        result["verified"], result["chunks"] = True, scanner.chunks
    return result


def _recover_hint(given: Path, mcap: Path) -> str:
    """The ``heli bag recover`` command for ``given``: with ``--out`` for an ``.mcap`` file
    that recover does not repair in place."""
    if given.is_dir() or in_bag_directory(mcap):
        return recover_hint(given)
    return f"run `heli bag recover {shlex.quote(str(given))} --out DIR`"


def format_size(size_bytes: int) -> str:
    """``1.5 KiB`` style, as ``ros2 bag info`` prints the bag size."""
    value = float(size_bytes)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{size_bytes} B" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")  # pragma: no cover


def format_time(t_ns: int) -> str:
    """``Nov 14 2023 22:13:20.123456789 UTC (1700000000123456789 ns)``."""
    sec, nsec = divmod(t_ns, _NS)
    when = datetime.fromtimestamp(sec, tz=timezone.utc)
    return f"{when:%b} {when.day:2d} {when:%Y %H:%M:%S}.{nsec:09d} UTC ({t_ns} ns)"


def _seconds(t_ns: int) -> str:
    sec, nsec = divmod(t_ns, _NS)
    return f"{sec}.{nsec:09d}s"


def format_info(info: dict[str, Any]) -> str:
    """The text of ``heli bag info``: the fields of :func:`bag_info`, one per line."""
    def row(label: str, value: str) -> str:
        return f"{label + ':':<{_LABEL_WIDTH}}{value}"

    lines = [
        row("Files", info["files"][0]["path"]),
        *(" " * _LABEL_WIDTH + f["path"] for f in info["files"][1:]),
        row("Bag size", format_size(info["bag_size_bytes"])),
        row("Storage id", info["storage_id"]),
        row("ROS Distro", info["ros_distro"] or "unknown"),
        row("Duration", _seconds(info["duration_ns"])),
        row("Start", format_time(info["start_ns"])),
        row("End", format_time(info["end_ns"])),
        row("Messages", str(info["message_count"])),
    ]
    topics = [
        f"Topic: {t['name']} | Type: {t['type']} | Count: {t['count']} | "
        f"Serialization Format: {t['serialization_format']}"
        for t in info["topics"]
    ]
    lines.append(row("Topic information", topics[0] if topics else ""))
    lines += [" " * _LABEL_WIDTH + text for text in topics[1:]]
    custom = dict(info.get("custom_data") or {})
    losses = loss_lines(custom)
    if losses:
        lines.append(row("Losses", losses[0]))
        lines += [" " * _LABEL_WIDTH + text for text in losses[1:]]
    if trust_line(custom):
        lines.append(row("Trust", trust_line(custom)))
    other = {k: v for k, v in custom.items() if not k.startswith(("loss.", "trust"))}
    if other:
        lines.append(row("Custom data", ", ".join(f"{k}={v}" for k, v in other.items())))
    if info.get("verified"):
        chunks = info["chunks"]
        lines.append(row("Verified", f"{chunks} chunk{'s' * (chunks != 1)} read back intact"))
    return "\n".join(lines)
