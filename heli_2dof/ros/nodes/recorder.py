"""``recorder``: write the topics of the graph to a rosbag2 MCAP bag (docs/design.md section 7).

Subscriptions are ``raw=True``: rclpy hands over the CDR bytes as received, and they go to
:meth:`heli_bag.BagWriter.write_serialized` without a deserialise/serialise round trip.

The log time of a message is a sample time of the run, never the wall clock: the
``header.stamp`` of stamped messages (JointState, JointTrajectory, DiagnosticArray) and the
clock value of ``/clock``.  Both are the first field of the message, a
``builtin_interfaces/Time``, so :func:`cdr_stamp_ns` reads it from the raw bytes.

Message types come from :data:`heli_2dof.ros.topics.TYPES`, keyed by the contract's topic
names.  Remapping (``--ros-args -r /heli/joint_states:=/other``) changes what is
subscribed; the bag names the topic as it was actually subscribed (the resolved name), as
rosbag2 does.  Two contract topics remapped onto one name are recorded once.

The bag is closed (summary, ``metadata.yaml``) by :meth:`Recorder.close`, which
:func:`heli_2dof.ros.nodes.common.run_node` calls between callbacks after SIGINT or SIGTERM, and
in any case in its ``finally``; closing twice is a no-op.
Before closing, messages that DDS has delivered to a subscription but the executor has not
taken yet are drained into the bag, so nothing that DDS acknowledged is lost.
"""

from __future__ import annotations

import struct
import sys
from collections import Counter
from typing import Any

from heli_2dof import RECORDER
from heli_2dof.ros import topics as tp
from heli_bag.errors import BagError
from heli_common.errors import ConfigError
from heli_2dof.ros.nodes.common import QOS_RECORD, GuardedInputs, SchemaNode, StatusReporter, node_main
from heli_2dof.ros.params import schema
from heli_bag import BagWriter, qos_profile
from heli_bag.schema import message_class

NAME = "recorder"
#: Topics the publishers offer with QOS_STATUS (reliable, keep-last 100); the rest QOS_LOOP.
_STATUS_TOPICS = frozenset({tp.FAULT_STATE, tp.CONTROLLER_STATE, tp.DIAGNOSTICS})
_LOOP_TOPICS = frozenset({tp.JOINT_STATES, tp.CLOCK, tp.REFERENCE, tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED,
                          tp.CONTROLLER_STATE})
_QOS_LOOP_YAML = qos_profile(depth=10)
_QOS_STATUS_YAML = qos_profile(depth=100)

_TIME_LE = struct.Struct("<iI")
_TIME_BE = struct.Struct(">iI")
_NS = 1_000_000_000

SCHEMA = schema(NAME)


def cdr_stamp_ns(data: bytes | bytearray | memoryview) -> int:
    """The ``builtin_interfaces/Time`` at the start of a CDR message, in integer ns.

    ``data`` is a serialised message whose first field is a Time: ``std_msgs/Header``
    (JointState, JointTrajectory, DiagnosticArray, ...) or ``rosgraph_msgs/Clock``.  Layout:
    a 4-byte encapsulation header (``00 01`` little endian, ``00 00`` big endian, then two
    option bytes), then ``int32 sec`` and ``uint32 nanosec``.  Raises ``ValueError`` for data
    too short to hold them, an unknown encapsulation, ``nanosec >= 1e9`` or a negative time.
    """
    if len(data) < 12:
        raise ValueError(f"{len(data)} bytes: too short for a CDR message starting with a Time")
    if data[0] != 0 or data[1] not in (0, 1):
        raise ValueError(f"unknown CDR encapsulation {bytes(data[:2]).hex()}")
    sec, nanosec = (_TIME_LE if data[1] == 1 else _TIME_BE).unpack_from(data, 4)
    if nanosec >= _NS:
        raise ValueError(f"invalid stamp: nanosec {nanosec} >= 1e9")
    if sec < 0:
        raise ValueError(f"negative stamp sec {sec}: not a log time")
    return sec * _NS + nanosec


class Recorder(SchemaNode):
    """Subscribe (raw) to the configured topics and write them to one bag."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        self._dedup: set[str] = set()
        self._bag: BagWriter | None = None
        self._subs: list[tuple[Any, str]] = []
        self.exit_code = 0
        p = self.declare_schema(NAME, SCHEMA.flat())
        for param in SCHEMA.node:  # the defaults too (an empty bag is an error)
            p[param.name] = param.parse(f"{NAME}.{param.name}", p[param.name])
        bag, topics, overwrite, compression = p["bag"], p["topics"], p["overwrite"], p["compression"]
        self._flush_ns = int(round(p["flush_period_s"] * _NS))

        # Resolve remappings first, so that a clash is an error before anything is created.
        resolved: dict[str, str] = {}  # resolved name -> type
        plan: list[tuple[str, str]] = []  # (contract name, resolved name)
        for topic in topics:
            name = self.resolve_topic_name(topic)
            type_name = tp.TYPES[topic]
            if name in resolved:
                if resolved[name] != type_name:
                    raise ConfigError(f"{NAME}.topics: {topic} is remapped to {name}, which is already recorded "
                                      f"as {resolved[name]}, not {type_name}")
                continue
            resolved[name] = type_name
            plan.append((topic, name))

        # Raw subscriptions (no parse step): GuardedInputs only keeps the per-topic counters.
        self.inputs = GuardedInputs(self)
        self.inputs.topics.extend(name for _, name in plan)
        self.guard = self.inputs.guard
        self.counts: Counter[str] = Counter()
        self._last_flush_ns: int | None = None
        self._t_max = 0
        # Loop topics carry one message per sample: a repeat of the last stamp is a lockstep
        # resend (docs/nodes.md) and is recorded once.
        self._dedup = {name for topic, name in plan if topic in _LOOP_TOPICS}
        self._last_stamp: dict[str, int] = {}
        self.duplicates = 0
        self._bag = BagWriter(bag, overwrite=overwrite, compression=compression,
                              custom_data={"recorder": "heli_2dof"}, recorder=RECORDER)
        try:
            for topic, name in plan:
                self._bag.add_topic(name, tp.TYPES[topic],
                                    qos=_QOS_STATUS_YAML if topic in _STATUS_TOPICS else _QOS_LOOP_YAML)
            for topic, name in plan:
                sub = self.create_subscription(message_class(tp.TYPES[topic]), topic, self._callback_for(name),
                                               QOS_RECORD, raw=True)
                self._subs.append((sub, name))
        except BaseException:
            self.close()
            raise
        self.status = StatusReporter(self, self.inputs, lambda: {
            "messages": str(sum(self.counts.values())), "duplicates": str(self.duplicates),
            "bag": str(self._bag.path if self._bag is not None else bag)})
        self.get_logger().info(
            f"recording {len(plan)} topics to {self._bag.path} ({compression}): {', '.join(n for _, n in plan)}")

    def _callback_for(self, name: str):
        def callback(data: bytes) -> None:
            self._record(name, data)
        return callback

    def _record(self, name: str, data: bytes) -> None:
        bag = self._bag
        if bag is None or bag.closed:
            return
        try:
            t = cdr_stamp_ns(data)
            if name in self._dedup and self._last_stamp.get(name) == t:
                self.duplicates += 1  # a lockstep sample published again (plant_sim resend)
                return
            self._last_stamp[name] = t
            bag.write_serialized(name, data, t)
        except (ValueError, BagError) as exc:
            self.guard.reject(name, str(exc))
            return
        except OSError as exc:  # disk full, file size limit, I/O error
            self._write_failed(exc)
            return
        self.counts[name] += 1
        if t > self._t_max:
            self._t_max = t
        if self._last_flush_ns is None:
            self._last_flush_ns = t
        elif self._t_max - self._last_flush_ns >= self._flush_ns:
            try:
                bag.flush()
            except OSError as exc:
                self._write_failed(exc)
                return
            self._last_flush_ns = self._t_max

    def _write_failed(self, exc: OSError) -> None:
        """The bag cannot be written any more: one error line, stop recording, exit status 1
        (``heli run`` then fails, naming the recorder and this line).  What was flushed stays
        on disk for ``heli bag recover``."""
        bag, self._bag = self._bag, None
        self.exit_code = 1
        self.write_error = (f"cannot write the bag {bag.path if bag is not None else ''}: "
                            f"{exc.strerror or exc.__class__.__name__}; recording stopped, the bag is incomplete "
                            "(heli bag recover can rebuild its complete chunks)")
        print(f"[ERROR] [{self.get_name()}]: {self.write_error}", file=sys.stderr, flush=True)
        if bag is not None:
            try:
                bag.close()
            except OSError:
                pass  # the same error again: what is on disk is what recover will find
        try:
            self.context.try_shutdown()  # run_node's loop ends; close() finds no bag
        except Exception:  # noqa: BLE001 - shut down already
            pass

    def _drain(self) -> None:
        """Write what DDS has delivered to the subscriptions but the executor has not taken."""
        for sub, name in self._subs:
            try:
                with sub.handle:
                    while True:
                        taken = sub.handle.take_message(sub.msg_type, True)
                        if taken is None:
                            break
                        self._record(name, taken[0])
            except Exception as exc:  # noqa: BLE001 - a destroyed handle or context: nothing to drain
                self.get_logger().debug(f"drain {name}: {exc}")

    def close(self) -> None:
        """Drain the subscriptions and finalise the bag. Idempotent."""
        bag, self._bag = self._bag, None
        if bag is None:
            return
        status = getattr(self, "status", None)
        if status is not None:
            status.close()  # the final counters; it is not recorded any more
        self._bag = bag  # _record() writes while draining
        try:
            self._drain()
        finally:
            bag, self._bag = self._bag, None  # None if draining hit a write error
            if bag is not None:
                try:
                    bag.close()
                except OSError as exc:  # the summary or metadata.yaml could not be written
                    self._bag = bag
                    self._write_failed(exc)
        if bag is None:
            return
        total = sum(self.counts.values())
        rejected = sum(self.guard.rejected.values()) if hasattr(self, "guard") else 0
        text = f"closed {bag.path}: {total} messages" + (f", {rejected} rejected" if rejected else "")
        if self.context.ok():
            self.get_logger().info(text)
        else:  # shut down already: the logger would complain that /rosout is gone
            print(f"[INFO] [{self.get_name()}]: {text}", file=sys.stderr, flush=True)


def main() -> None:
    """Console script ``recorder`` (``ros2 run heli_2dof recorder``)."""

    node_main(Recorder)


if __name__ == "__main__":
    main()
