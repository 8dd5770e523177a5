"""The one reader from a bag to arrays: the signals of the topic contract, by stamp.

:func:`read_signals` decodes a bag once (with :class:`heli_bag.BagReader`) and keeps, for
each topic asked for, the ``header.stamp`` of every message in integer ns and its values,
in recording order.  Both views of a recorded run are built from it:
:func:`heli_2dof.analysis.metrics.load_run` (the run aligned on its joint states, for the
metrics) and :func:`heli_2dof.analysis.regression.load_recording` (the answered states, for a
regression replay).

Every value field is read as ``[pitch, yaw]``, padded with NaN where the message has fewer
entries; ``exact`` says, per message, whether it had exactly the fields of the contract
(two entries each; one trajectory point), which a regression replay requires.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from heli_2dof.contract import topics as T

#: diagnostic_msgs/DiagnosticStatus levels: a fault entry is active at WARN .. below STALE.
LEVEL_WARN, LEVEL_STALE = 1, 3


@dataclass
class Stream:
    """The messages of one topic, in recording order: stamps (int64 ns, ``(n,)``), value rows
    (float64, ``(n, width)``) and whether each message was exact (bool, ``(n,)``)."""

    stamps: np.ndarray
    rows: np.ndarray
    exact: np.ndarray

    @classmethod
    def build(cls, width: int, stamps=(), rows=(), exact=()) -> Stream:
        return cls(np.asarray(stamps, dtype=np.int64).reshape(-1),
                   np.asarray(rows, dtype=float).reshape(-1, width), np.asarray(exact, dtype=bool).reshape(-1))

    def exact_only(self) -> tuple[np.ndarray, np.ndarray]:
        """Stamps and rows of the exact messages only."""
        return self.stamps[self.exact], self.rows[self.exact]


@dataclass
class BagSignals:
    """What :func:`read_signals` read; a stream is empty when its topic was not read."""

    path: Path
    topics: dict[str, str]  # every topic of the bag -> its type
    states: Stream  # /heli/joint_states: (theta, psi, theta', psi')
    references: Stream  # /heli/reference, messages with a point: (yd, yd', yd'') of the first point
    commands: Stream  # /heli/voltage_cmd: (Vp, Vy)
    applied: Stream  # /heli/voltage_applied: (Vp, Vy)
    #: /heli/controller_state: name -> (stamps, values)
    controller_state: dict[str, tuple[list[int], list[float]]]
    #: /heli/fault_state: (stamp, any fault active, names of the active faults) per message
    fault_events: list[tuple[int, bool, list[str]]]
    run_status: Any = None  # the last heli/run DiagnosticStatus on /diagnostics, or None
    #: The runtime parameter changes the nodes reported on /diagnostics (heli/parameter_change
    #: values, once each, in the bag's order), refused ones included.
    parameter_changes: list[dict[str, str]] = field(default_factory=list)

    def run_status_values(self) -> dict[str, str]:
        """The key/value pairs of the last ``heli/run`` status ({} without one)."""
        return {kv.key: kv.value for kv in self.run_status.values} if self.run_status is not None else {}


def stamp_ns(header: Any) -> int:
    """``header.stamp`` in integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def pair(values: Sequence[float]) -> tuple[float, float]:
    """The first two entries of a [pitch, yaw] field, NaN where absent."""
    v = list(values)
    return (float(v[0]) if len(v) > 0 else math.nan, float(v[1]) if len(v) > 1 else math.nan)


def _level(status: Any) -> int:
    lvl = status.level
    if isinstance(lvl, (bytes, bytearray)):
        return lvl[0] if lvl else 0
    return int(lvl)


#: Topics read as numpy columns where the bag allows it (heli_bag.columns): the per-sample ones.
COLUMN_TOPICS = (T.JOINT_STATES, T.REFERENCE, T.VOLTAGE_CMD, T.VOLTAGE_APPLIED, T.CONTROLLER_STATE)
#: The float64 fields of each column topic's value row, in order ([pitch, yaw] each), and
#: whether a message must have exactly one trajectory point.
_FIELDS = {
    T.JOINT_STATES: (("position", "velocity"), False),
    T.REFERENCE: (("points[0].positions", "points[0].velocities", "points[0].accelerations"), True),
    T.VOLTAGE_CMD: (("effort",), False),
    T.VOLTAGE_APPLIED: (("effort",), False),
}


def _row(topic: str, msg: Any) -> tuple[tuple[float, ...], bool] | None:
    """The value row of one message of a column topic and whether it was exact (None: a
    reference without a point, which is skipped)."""
    if topic == T.JOINT_STATES:
        return pair(msg.position) + pair(msg.velocity), len(msg.position) == 2 and len(msg.velocity) == 2
    if topic == T.REFERENCE:
        if not msg.points:
            return None
        p = msg.points[0]
        return (pair(p.positions) + pair(p.velocities) + pair(p.accelerations),
                len(msg.points) == 1 and len(p.positions) == len(p.velocities) == len(p.accelerations) == 2)
    return pair(msg.effort), len(msg.effort) == 2


def fault_event(msg: Any) -> tuple[int, bool, list[str]]:
    """``(stamp, any fault active, names of the active faults)`` of a /heli/fault_state message."""
    prefix = T.FAULT_STATUS_PREFIX
    active = [st.name[len(prefix):] for st in msg.status
              if st.name.startswith(prefix) and LEVEL_WARN <= _level(st) < LEVEL_STALE]
    return stamp_ns(msg.header), bool(active), active


def last_named_status(msg: Any, name: str, previous: Any = None) -> Any:
    """The last status named ``name`` of a /diagnostics message, else ``previous``."""
    for st in msg.status:
        if st.name == name:
            previous = st
    return previous


def last_run_status(msg: Any, previous: Any = None) -> Any:
    """The last ``heli/run`` status of a /diagnostics message, else ``previous``."""
    return last_named_status(msg, T.RUN_STATUS, previous)


def status_marker(name: str) -> bytes:
    """Bytes every CDR (little-endian) DiagnosticArray holding a status named ``name`` contains:
    the string's length (with its NUL) and the string."""
    raw = name.encode("utf-8") + b"\0"
    return len(raw).to_bytes(4, "little") + raw


def last_status(bag: Any, name: str) -> Any:
    """The last DiagnosticStatus named ``name`` on the /diagnostics of the open
    :class:`heli_bag.BagReader` ``bag`` (None: none, or no such topic), read from the end of the
    bag: only messages whose bytes hold the name (:func:`status_marker`) are decoded."""
    if T.DIAGNOSTICS not in bag.topics:
        return None
    return bag.last_matching(T.DIAGNOSTICS, status_marker(name), lambda msg: last_named_status(msg, name))


def parameter_changes(msg: Any, seen: list[dict[str, str]]) -> None:
    """Append to ``seen`` the :data:`heli_2dof.contract.topics.PARAMETER_CHANGE` statuses of a
    /diagnostics message not in it yet (a node's change is identified by node and ``seq``)."""
    for st in msg.status:
        if st.name == T.PARAMETER_CHANGE:
            values = {kv.key: kv.value for kv in st.values}
            key = (values.get("node"), values.get("seq"))
            if not any((c.get("node"), c.get("seq")) == key for c in seen):
                seen.append(values)


def last_statuses(path: str | os.PathLike[str], names: Collection[str]) -> dict[str, tuple[dict[str, str], str]]:
    """``name -> (key/value pairs, message)`` of the last DiagnosticStatus of each of ``names``
    on the bag's /diagnostics (a name never seen is absent), e.g. the plant's final
    ``heli/plant_sim`` status with its deadline and latency figures."""
    from heli_bag import BagReader  # deferred: decoding uses rclpy.serialization

    out = {}
    with BagReader(path) as bag:
        for name in dict.fromkeys(names):
            st = last_status(bag, name)
            if st is not None:
                out[name] = ({kv.key: kv.value for kv in st.values}, st.message)
    return out


def written_signals(path: str | os.PathLike[str], topics: dict[str, str], stamps: np.ndarray,
                    rows: dict[str, np.ndarray], controller_state: tuple[list[str], np.ndarray],
                    fault_messages: list[Any], diagnostics: list[Any]) -> BagSignals:
    """The :class:`BagSignals` that :func:`read_signals` reads back from a bag whose per-sample
    topics hold one exact message per stamp of ``stamps``, with the value rows ``rows``
    (topic -> ``(n, width)``) and ``controller_state`` (names, ``(n, len(names))``) in the
    order of the messages' fields, plus the /heli/fault_state and /diagnostics messages as
    written.  A writer keeps what it wrote this way (heli_2dof.sim.record), so a run's
    metrics need not read the file again; test_bag_columns checks it equals reading it."""
    stamps = np.asarray(stamps, dtype=np.int64)
    exact = np.ones(stamps.size, dtype=bool)
    streams = {tp: Stream(stamps, np.asarray(rows[tp], dtype=float).reshape(stamps.size, -1), exact)
               for tp in _FIELDS}
    names, values = controller_state
    column = {key: j for j, key in enumerate(names)}  # a repeated name keeps its last value, as a dict
    cs = {key: (stamps.tolist(), np.asarray(values, dtype=float)[:, j].tolist()) for key, j in column.items()}
    run_status = None
    for msg in diagnostics:
        run_status = last_run_status(msg, run_status)
    return BagSignals(Path(path), dict(topics), streams[T.JOINT_STATES], streams[T.REFERENCE],
                      streams[T.VOLTAGE_CMD], streams[T.VOLTAGE_APPLIED], cs,
                      [fault_event(msg) for msg in fault_messages], run_status)


def _stream_from_columns(topic: str, cols) -> Stream:
    """A :class:`Stream` of a column topic from its :class:`heli_bag.columns.TopicColumns`:
    the same stamps, rows and flags as decoding every message and applying :func:`_row`."""
    names, one_point = _FIELDS[topic]
    n = len(cols)
    stamps = np.zeros(n, dtype=np.int64)
    values = np.full((n, 2 * len(names)), np.nan)
    exact = np.zeros(n, dtype=bool)
    keep = np.ones(n, dtype=bool)
    for g in cols.groups:
        if one_point and not g.first.points:  # references without a point are skipped
            keep[g.rows] = False
            continue
        stamps[g.rows] = g.stamps
        ok = not one_point or len(g.first.points) == 1
        for j, name in enumerate(names):
            a = g.floats.get(name)
            count = 0 if a is None else a.shape[1]
            for k in range(min(count, 2)):
                values[g.rows, 2 * j + k] = a[:, k]
            ok = ok and count == 2
        exact[g.rows] = ok
    for i, msg in cols.others:
        got = _row(topic, msg)
        if got is None:
            keep[i] = False
            continue
        stamps[i], values[i], exact[i] = stamp_ns(msg.header), got[0], got[1]
    return Stream(stamps[keep], values[keep], exact[keep])


def _controller_state_from_columns(cols) -> dict[str, tuple[list[int], list[float]]]:
    """``name -> (stamps, values)`` of /heli/controller_state from its columns, in message order."""
    per_key: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for g in cols.groups:
        pos = g.floats.get("position")
        if g.stamps is None or pos is None:
            continue
        for j, key in enumerate(list(g.first.name)[:pos.shape[1]]):
            per_key.setdefault(key, []).append((g.rows, g.stamps, pos[:, j]))
    for i, msg in cols.others:
        ns = stamp_ns(msg.header)
        for key, value in zip(msg.name, msg.position):
            per_key.setdefault(key, []).append((np.array([i]), np.array([ns]), np.array([float(value)])))
    out: dict[str, tuple[list[int], list[float]]] = {}
    for key, parts in per_key.items():  # keys in order of first appearance, as the slow path
        rows = np.concatenate([p[0] for p in parts])
        order = np.argsort(rows, kind="stable")
        out[key] = (np.concatenate([p[1] for p in parts])[order].tolist(),
                    np.concatenate([p[2] for p in parts])[order].tolist())
    return out


def read_signals(path: str | os.PathLike[str], topics: Collection[str],
                 check: Callable[[dict[str, str]], None] | None = None, *, limit: Any = None,
                 progress: Callable[[float], None] | None = None) -> BagSignals:
    """Read the ``topics`` (those of them the bag has) of the bag at ``path``.

    ``check`` is called with the bag's topics before any message is read (to refuse a bag
    without what the caller needs).  Errors of the bag itself are :class:`heli_bag.BagError`;
    ``limit`` is the reader's :class:`heli_bag.reader.ChunkLimit` (default: its default).
    The per-sample topics are read as numpy columns where the bag allows it
    (:meth:`heli_bag.BagReader.columns`), with the same result as decoding every message.
    Of /diagnostics only the last ``heli/run`` status (:func:`last_status`) and the
    ``heli/parameter_change`` statuses are kept, and only the messages whose bytes hold those
    names are decoded (:func:`status_marker`); the others are neither kept nor decoded.  ``progress(bag seconds read)`` is called as the
    reading advances (e.g. a :class:`heli_common.progress.Progress`).
    """
    from heli_bag import BagReader  # deferred: decoding uses rclpy.serialization

    path = Path(path)
    built: dict[str, tuple[list, list, list]] = {tp: ([], [], []) for tp in _FIELDS}  # message by message
    streams: dict[str, Stream] = {}
    cs: dict[str, tuple[list[int], list[float]]] = {}
    fault_events: list[tuple[int, bool, list[str]]] = []
    run_status: Any = None
    changes: list[dict[str, str]] = []
    with BagReader(path, limit=limit) as bag:
        bag_topics = dict(bag.topics)
        if check is not None:
            check(bag_topics)
        diagnostics = T.DIAGNOSTICS in topics and T.DIAGNOSTICS in bag_topics
        wanted = [tp for tp in topics if tp in bag_topics and tp != T.DIAGNOSTICS]
        start_ns = bag.start_time_ns
        seen = (lambda log_ns: progress((log_ns - start_ns) * 1e-9)) if progress is not None else None
        cols = bag.columns(wanted, whole=[tp for tp in wanted if tp not in COLUMN_TOPICS],
                           progress=seen) if wanted else None
        if cols is not None:
            for tp, c in cols.items():
                if tp == T.CONTROLLER_STATE:
                    cs = _controller_state_from_columns(c)
                elif tp in _FIELDS:
                    streams[tp] = _stream_from_columns(tp, c)
            # the others, every message decoded, in order per topic
            decoded = [(tp, msg) for tp, c in cols.items() if tp not in COLUMN_TOPICS for _, msg in c.others]
        elif wanted:
            decoded = ((tp, msg) for tp, log_ns, msg in bag.messages(wanted, progress=seen))
        else:
            decoded = iter(())
        for topic, msg in decoded:
            if topic in built:
                got = _row(topic, msg)
                if got is not None:
                    for lst, v in zip(built[topic], (stamp_ns(msg.header), *got)):
                        lst.append(v)
            elif topic == T.CONTROLLER_STATE:
                ns = stamp_ns(msg.header)
                for key, value in zip(msg.name, msg.position):
                    s_list, v_list = cs.setdefault(key, ([], []))
                    s_list.append(ns)
                    v_list.append(float(value))
            elif topic == T.FAULT_STATE:
                fault_events.append(fault_event(msg))
        if diagnostics:
            run_status = last_status(bag, T.RUN_STATUS)  # the last one is authoritative
            for _topic, _log_ns, msg in bag.messages_containing(T.DIAGNOSTICS, status_marker(T.PARAMETER_CHANGE)):
                parameter_changes(msg, changes)
    for tp, (names, _) in _FIELDS.items():
        if tp not in streams:
            streams[tp] = Stream.build(2 * len(names), *built[tp])
    return BagSignals(path, bag_topics, streams[T.JOINT_STATES], streams[T.REFERENCE], streams[T.VOLTAGE_CMD],
                      streams[T.VOLTAGE_APPLIED], cs, fault_events, run_status, changes)
