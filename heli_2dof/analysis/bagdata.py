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

from heli_2dof.ros import topics as T

#: diagnostic_msgs/DiagnosticStatus levels: a fault entry is active at WARN .. below STALE.
LEVEL_WARN, LEVEL_STALE = 1, 3


@dataclass
class Stream:
    """The messages of one topic: stamps (ns), value rows and whether each was exact."""

    stamps: list[int] = field(default_factory=list)
    rows: list[tuple[float, ...]] = field(default_factory=list)
    exact: list[bool] = field(default_factory=list)

    def add(self, ns: int, row: tuple[float, ...], exact: bool) -> None:
        self.stamps.append(ns)
        self.rows.append(row)
        self.exact.append(exact)

    def exact_only(self) -> tuple[list[int], list[tuple[float, ...]]]:
        """Stamps and rows of the exact messages only."""
        keep = [i for i, e in enumerate(self.exact) if e]
        return [self.stamps[i] for i in keep], [self.rows[i] for i in keep]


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


def read_signals(path: str | os.PathLike[str], topics: Collection[str],
                 check: Callable[[dict[str, str]], None] | None = None) -> BagSignals:
    """Read the ``topics`` (those of them the bag has) of the bag at ``path``.

    ``check`` is called with the bag's topics before any message is read (to refuse a bag
    without what the caller needs).  Errors of the bag itself are :class:`heli_bag.BagError`.
    """
    from heli_bag import BagReader  # deferred: decoding uses rclpy.serialization

    path = Path(path)
    states, refs, cmds, applied = Stream(), Stream(), Stream(), Stream()
    volt = {T.VOLTAGE_CMD: cmds, T.VOLTAGE_APPLIED: applied}
    cs: dict[str, tuple[list[int], list[float]]] = {}
    fault_events: list[tuple[int, bool, list[str]]] = []
    run_status: Any = None
    prefix = T.FAULT_STATUS_PREFIX
    with BagReader(path) as bag:
        bag_topics = dict(bag.topics)
        if check is not None:
            check(bag_topics)
        wanted = [tp for tp in topics if tp in bag_topics]
        for topic, _log_ns, msg in bag.messages(wanted):
            if topic == T.JOINT_STATES:
                states.add(stamp_ns(msg.header), pair(msg.position) + pair(msg.velocity),
                           len(msg.position) == 2 and len(msg.velocity) == 2)
            elif topic == T.REFERENCE:
                if not msg.points:
                    continue
                p = msg.points[0]
                refs.add(stamp_ns(msg.header), pair(p.positions) + pair(p.velocities) + pair(p.accelerations),
                         len(msg.points) == 1 and len(p.positions) == len(p.velocities) == len(p.accelerations) == 2)
            elif topic in volt:
                volt[topic].add(stamp_ns(msg.header), pair(msg.effort), len(msg.effort) == 2)
            elif topic == T.CONTROLLER_STATE:
                ns = stamp_ns(msg.header)
                for key, value in zip(msg.name, msg.position):
                    s_list, v_list = cs.setdefault(key, ([], []))
                    s_list.append(ns)
                    v_list.append(float(value))
            elif topic == T.FAULT_STATE:
                active = [st.name[len(prefix):] for st in msg.status
                          if st.name.startswith(prefix) and LEVEL_WARN <= _level(st) < LEVEL_STALE]
                fault_events.append((stamp_ns(msg.header), bool(active), active))
            elif topic == T.DIAGNOSTICS:
                for st in msg.status:
                    if st.name == T.RUN_STATUS:
                        run_status = st  # the last one is authoritative
    return BagSignals(path, bag_topics, states, refs, cmds, applied, cs, fault_events, run_status)
