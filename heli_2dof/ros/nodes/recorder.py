"""``recorder``: write the topics of the graph to a rosbag2 MCAP bag (docs/design.md section 7).

Subscriptions are ``raw=True``: rclpy hands over the CDR bytes as received, and they go to
:meth:`heli_bag.BagWriter.write_serialized` without a deserialise/serialise round trip.

The log time of a message is a sample time of the run, never the wall clock: the
``header.stamp`` of stamped messages (JointState, JointTrajectory, DiagnosticArray) and the
clock value of ``/clock``.  Both are the first field of the message, a
``builtin_interfaces/Time``, so :func:`cdr_stamp_ns` reads it from the raw bytes.

Message types come from :data:`heli_2dof.contract.topics.TYPES`, keyed by the contract's topic
names.  Remapping (``--ros-args -r /heli/joint_states:=/other``) changes what is
subscribed; the bag names the topic as it was actually subscribed (the resolved name), as
rosbag2 does.  Two contract topics remapped onto one name are recorded once.

The bag is closed (summary, ``metadata.yaml``) by :meth:`Recorder.close`, which
:func:`heli_2dof.ros.nodes.spin.run_node` calls between callbacks after SIGINT or SIGTERM, and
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
from heli_2dof.contract import topics as tp
from heli_2dof.ros.intra import routable
from heli_bag.errors import BagError
from heli_common.errors import ConfigError
from heli_2dof.contract.params import RECORDED_EVERY
from heli_2dof.ros.nodes.inputs import GuardedInputs
from heli_2dof.ros.nodes.parameters import SchemaNode
from heli_2dof.ros.nodes.qos import QOS_PROGRESS, QOS_RECORD
from heli_2dof.ros.nodes.spin import drain, executor_kind, node_main
from heli_2dof.ros.nodes.status import StampClock, StatusReporter
from heli_2dof.contract.params import schema
from heli_bag import BagWriter, qos_profile
from heli_2dof.contract.realtime import settings_from
from heli_2dof.ros.trust import (GRAPH_NODES, UNKNOWN_NAME, attribution, foreign, full_name, own, participants,
                                 single_writers)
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
#: How far a message's stamp may lead the newest /clock (the loop's lead it by one period at most:
#: the reference node's preview of the next sample).
FUTURE_STAMP_NS = 10 * _NS

SCHEMA = schema(NAME)
#: The trust reason of a run the supervisor found untrusted (``~/untrusted``), and its form while
#: this node's graph knows no publisher outside the graph yet (looked up again until the bag closes).
UNTRUSTED_BY_SUPERVISOR = "the supervisor found the run untrusted"
UNTRUSTED_UNNAMED = f"{UNTRUSTED_BY_SUPERVISOR} (heli run's error names the participant)"


def _by_supervisor(found: str) -> str:
    """The trust reason of a run the supervisor found untrusted, naming the publishers outside
    the graph ``found`` ('' if none is known)."""
    return f"{UNTRUSTED_BY_SUPERVISOR}: publishers outside the graph: {found}" if found else ""


#: /diagnostics messages held while their writers' node names are not known (docs/bags.md, "Trust").
MAX_HELD = 200
#: The contract's topics with one writer in a graph (either controller node: the count is what
#: is checked); /diagnostics has one in every node.
_SINGLE_WRITER = frozenset(single_writers("adaptive_controller"))


class _LossReports:
    """A subscription's ``message_lost`` event under the EventsExecutor: reports counted as
    they come, the event taken once, at close (docs/bags.md, "Losses").

    rmw_fastrtps 8.4 takes the event under its event mutex and, when no report is pending,
    reads the DataReader's status under the reader's mutex; a DDS thread reporting a loss
    holds the reader's mutex and waits for the event mutex.  The EventsExecutor takes the
    event once per report, so a burst of reports makes it take with none pending, and the two
    threads can deadlock (ros2/rmw_fastrtps#890, fixed after 8.4).  Taking only while a report
    is pending never reads the reader: so the event is taken once, at close, after at least
    one report and before any other take.  Until then each report (one or more lost messages)
    counts one, a lower bound."""

    def __init__(self, handler, on_report) -> None:
        self._handler = handler
        self._take = handler.take_data
        self._on_report = on_report
        self.reports = 0
        handler.take_data = self._note  # what the executor calls for each report

    def _note(self) -> None:
        if self._handler._ready_to_take_data:
            self._handler._ready_to_take_data = False
            self.reports += 1
            self._on_report()
        return None  # nothing for the handler's callback to do

    def take_total(self) -> int | None:
        """The exact total of lost messages, or ``None`` if nothing was reported."""
        if not self.reports:
            return None
        self.reports = 0
        self._handler._ready_to_take_data = True
        info = self._take()
        return None if info is None else int(info.total_count)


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

    #: In a component container the recorder closes after the other nodes (their final status).
    close_last = True

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        self._dedup: set[str] = set()
        self._bag: BagWriter | None = None
        self._subs: list[tuple[Any, str]] = []
        self._loop_subs: list[tuple[Any, str]] = []
        self.exit_code = 0
        p = self._declare()
        plan = self._plan(p["topics"])
        self._init_counters(plan)
        self._open(plan, p["bag"], p["overwrite"], p["compression"])
        self._create_services()
        self.get_logger().info(f"recording {len(plan)} topics to {self._bag.path} ({p['compression']}): "
                               f"{', '.join(n for _, n in plan)}")

    def _declare(self) -> dict[str, Any]:
        """Declare and check the parameters; the node's settings from them."""
        p = self.declare_schema(NAME, SCHEMA.flat())
        for param in SCHEMA.node:  # the defaults too (an empty bag is an error)
            p[param.name] = param.parse(f"{NAME}.{param.name}", p[param.name])
        self._flush_ns = int(round(p["flush_period_s"] * _NS))
        # The recorder's own real-time settings (heli run gives it a priority below the loop's,
        # so that a loaded machine does not starve it of the samples it must write).
        self.rt_settings = settings_from(NAME, p)
        rate = p["control_rate_hz"]
        self.period_ns = int(round(1e9 / rate)) if rate > 0 else 0
        self.stop_grace_s = p["stop_grace_s"]
        #: Only the graph's own publications are recorded (docs/bags.md, "Trust").
        self.check_sources = p["foreign_publishers"] == "stop"
        self.trust_reason = ""
        self.refused_untrusted = 0
        self.unattributed = 0
        #: /diagnostics messages taken while some writers' node names were not known yet:
        #: written once they are known to be the graph's, dropped otherwise.
        self._held: list[tuple[str, bytes]] = []
        self._intrusion: tuple[str, int, int] | None = None  # (topic, matched writers, the graph's)
        return p

    def _plan(self, topics: list[str]) -> list[tuple[str, str]]:
        """``(contract name, name in the bag)`` of each recorded topic.

        Remappings are resolved first, so that a clash is an error before anything is created.
        The endpoints are relative (a namespace moves the graph); the bag has each topic under
        its name relative to this node's namespace, the contract name unless remapped elsewhere."""
        resolved: dict[str, str] = {}  # name in the bag -> type
        plan: list[tuple[str, str]] = []  # (contract name, name in the bag)
        for topic in topics:
            name = tp.contract_name(self.resolve_topic_name(tp.relative(topic)), self.get_namespace())
            type_name = tp.TYPES[topic]
            if name in resolved:
                if resolved[name] != type_name:
                    raise ConfigError(f"{NAME}.topics: {topic} is remapped to {name}, which is already recorded "
                                      f"as {resolved[name]}, not {type_name}")
                continue
            resolved[name] = type_name
            plan.append((topic, name))
        return plan

    def _init_counters(self, plan: list[tuple[str, str]]) -> None:
        """What the recording counts, and the per-topic state of deduplication and losses."""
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
        self._diag_topic = next((name for topic, name in plan if topic == tp.DIAGNOSTICS), None)
        self._clock_topic = next((name for topic, name in plan if topic == tp.CLOCK), None)
        self._clock_ns: int | None = None  # the newest /clock recorded
        # Recording /clock, the recorder's sim time comes from it: no second /clock reader.
        self.stamp_clock = StampClock(self) if self._clock_topic is not None else None
        self._last_stamp: dict[str, int] = {}
        self.duplicates = 0
        # Losses per topic: samples missing between consecutive stamps of a per-sample topic
        # (gaps), and messages the middleware reports lost before they reached this reader
        # (the subscription's message_lost event: a writer's history overwritten, ...).
        self.gaps: Counter[str] = Counter()
        self.lost: Counter[str] = Counter()
        #: The stamp of the run's first sample, once known: a successful ``~/ready`` means the
        #: plant starts after it, at sample 0, so samples missing before a topic's first
        #: message count as gaps too (they were lost under load; without the handshake, as
        #: when the recorder joins a running graph, the first message is the origin).
        self._first_sample_ns: int | None = None
        self.lost_supported = True
        self._lost_reports: dict[str, _LossReports] = {}
        self.run_final_seen = False  # a heli/run status (the end of the run) has been recorded
        self._stop_at: float | None = None

    def _open(self, plan: list[tuple[str, str]], bag: str, overwrite: bool, compression: str) -> None:
        """Create the bag with every topic of ``plan``, then subscribe; the bag is closed again
        if a subscription fails."""
        self._bag = BagWriter(bag, overwrite=overwrite, compression=compression,
                              custom_data={"recorder": "heli_2dof", "namespace": self.get_namespace(),
                                           "trust": "graph" if self.check_sources else "unchecked"},
                              recorder=RECORDER)
        try:
            for topic, name in plan:
                self._bag.add_topic(name, tp.TYPES[topic],
                                    qos=_QOS_STATUS_YAML if topic in _STATUS_TOPICS else _QOS_LOOP_YAML)
            for topic, name in plan:
                sub = self._subscribe(topic, name)
                self._subs.append((sub, name))
            self._loop_subs = [(sub, name) for sub, name in self._subs if name in self._dedup]
            self._sub_of = {name: sub for sub, name in self._subs}
            # How many matched writers each topic may have: one on a single-writer topic; on
            # /diagnostics the graph nodes' endpoints, counted from the graph when it changes.
            self._writers_allowed = {name: 1 for topic, name in plan if topic in _SINGLE_WRITER}
            self._writers_seen: dict[str, int] = {}
            #: Participants seen holding only the graph's /diagnostics writers (trust.participants).
            self._graph_participants: set[bytes] = set()
        except BaseException:
            self.close()
            raise
        self.status = StatusReporter(self, self.inputs, lambda: {
            "messages": str(sum(self.counts.values())), "duplicates": str(self.duplicates),
            "trust": "untrusted" if self.trust_reason else "graph" if self.check_sources else "unchecked",
            "trust_reason": self._trust_reason(), "refused_untrusted": str(self.refused_untrusted),
            "unattributed": str(self.unattributed),
            **self.loss_counters(), "bag": str(self._bag.path if self._bag is not None else bag)},
            warn_keys=("gaps_total", "lost_total"))

    def _create_services(self) -> None:
        """``~/ready``, ``~/untrusted`` and, for a lockstep plant that paces itself by the
        recorder (recorder_window), the progress on ``~/recorded``."""
        from std_srvs.srv import Trigger

        self._ready_srv = self.create_service(Trigger, "~/ready", self._on_ready)
        self._untrusted_srv = self.create_service(Trigger, "~/untrusted", self._on_untrusted)
        from rosgraph_msgs.msg import Clock as ClockMsg

        self._progress_msg = ClockMsg()
        self._progress_ns = -1  # the newest progress published
        self._progress_every_ns = RECORDED_EVERY * self.period_ns
        self._progress_pub = self.create_publisher(ClockMsg, "~/recorded", QOS_PROGRESS) \
            if self.period_ns and self._dedup else None

    def _subscribe(self, topic: str, name: str):
        """A raw subscription to ``topic`` (resolved ``name``).  A loop topic's may be handed
        over in-process when the recorder is composed with its publishers (heli_2dof.ros.intra,
        ``after_chain``): it then receives every published message with the DDS writes."""
        sub = self._subscribe_dds(topic, name)
        if topic in _LOOP_TOPICS:  # composed with its publishers: handed over, after their chain
            routable(sub, after_chain=True)
        return sub

    def _subscribe_dds(self, topic: str, name: str):
        from rclpy.event_handler import QoSSubscriptionEventType, SubscriptionEventCallbacks

        def on_lost(info) -> None:  # a wait-set executor takes the event after each report
            self.lost[name] += int(info.total_count_change)

        kind = message_class(tp.TYPES[topic])
        try:
            sub = self.create_subscription(kind, tp.relative(topic), self._callback_for(name), QOS_RECORD, raw=True,
                                           event_callbacks=SubscriptionEventCallbacks(message_lost=on_lost))
        except Exception as exc:  # noqa: BLE001 - an RMW without the message_lost event
            if "message_lost" not in str(exc) and "UnsupportedEvent" not in exc.__class__.__name__:
                raise
            self.lost_supported = False
            return self.create_subscription(kind, tp.relative(topic), self._callback_for(name), QOS_RECORD, raw=True)
        if executor_kind() == "events":
            lost_type = QoSSubscriptionEventType.RCL_SUBSCRIPTION_MESSAGE_LOST
            handler = next((h for h in sub.event_handlers if h.event_type == lost_type), None)
            if handler is not None:
                self._lost_reports[name] = _LossReports(handler, lambda: self.lost.update((name,)))
        return sub

    def _take_lost(self) -> None:
        """The exact ``message_lost`` totals of the topics with reports, read once, at close."""
        for name, reports in self._lost_reports.items():
            try:
                total = reports.take_total()
            except Exception as exc:  # noqa: BLE001 - a destroyed handle: the reports' count stays
                self.get_logger().debug(f"message_lost {name}: {exc}")
                continue
            if total is not None:
                self.lost[name] = total

    def loss_counters(self) -> dict[str, str]:
        """``gaps_<topic>`` and ``lost_<topic>`` per recorded topic, and their totals."""
        out: dict[str, str] = {}
        for _sub, name in self._subs:
            key = name.replace("/", "_")
            out[f"gaps_{key}"] = str(self.gaps[name]) if self.period_ns and name in self._dedup else "n/a"
            out[f"lost_{key}"] = str(self.lost[name]) if self.lost_supported else "n/a"
        out["gaps_total"] = str(sum(self.gaps.values())) if self.period_ns else "n/a"
        out["lost_total"] = str(sum(self.lost.values())) if self.lost_supported else "n/a"
        return out

    def _loss_metadata(self) -> dict[str, str]:
        """The loss counters for the bag's ``custom_data`` (``loss.<topic>.gaps|lost``)."""
        out = {"loss.period_ns": str(self.period_ns) if self.period_ns else "n/a"}
        for _sub, name in self._subs:
            out[f"loss.{name}.gaps"] = str(self.gaps[name]) if self.period_ns and name in self._dedup else "n/a"
            out[f"loss.{name}.lost"] = str(self.lost[name]) if self.lost_supported else "n/a"
        return out

    def linger(self) -> bool:
        """After a stop request: keep spinning until the run's heli/run status is recorded
        (at most ``stop_grace_s``).  Called by ``run_nodes`` between callbacks."""
        import time

        if self.run_final_seen or self._bag is None or not self.counts or self.trust_reason:
            return False  # the run has ended, or nothing was recorded: nothing to wait for
        if self._stop_at is None:
            self._stop_at = time.monotonic()
        return time.monotonic() - self._stop_at < self.stop_grace_s

    def _callback_for(self, name: str):
        def callback(data: bytes) -> None:
            self._record(name, data)
        return callback

    def _foreign_writer(self, name: str) -> str | None:
        """'' while topic ``name`` has no more matched writers than the graph has there; None
        while that depends on node names not known yet (/diagnostics); else which publishers
        it has.  A message reaches this reader only from a writer it has matched, so a message
        taken while the count is within the graph's is the graph's (a writer that matched,
        published and left between two messages is not seen)."""
        n = self._sub_of[name].get_publisher_count()
        if name == self._diag_topic and (n != self._writers_seen.get(name) or n > self._writers_allowed.get(name, 0)):
            infos = self.get_publishers_info_by_topic(self._sub_of[name].topic_name)
            verdict = attribution(n, infos, GRAPH_NODES, self.get_namespace(), self._graph_participants)
            if verdict is None:
                return None
            if verdict:  # every matched writer is the graph's: so are these participants
                self._graph_participants |= participants(infos, GRAPH_NODES, self.get_namespace())
            self._writers_seen[name] = n
            self._writers_allowed[name] = n if verdict else sum(1 for i in infos if own(i, GRAPH_NODES,
                                                                                       self.get_namespace()))
        allowed = self._writers_allowed.get(name, 0)
        if n <= allowed:
            return ""
        self._intrusion = (name, n, allowed)
        return self._intrusion_text()

    def _intrusion_text(self) -> str:
        """The intrusion, with the topic's publishers as the graph names them now (a node's
        name may reach the graph after its endpoints: it is looked up again while unknown)."""
        name, n, allowed = self._intrusion
        infos = self.get_publishers_info_by_topic(self._sub_of[name].topic_name)
        who = ", ".join(full_name(i) for i in infos) or "none left"
        return f"{n} publishers matched on {name}, where the graph has {allowed} (publishers: {who})"

    def _trust_reason(self) -> str:
        """The reason the bag is untrusted, with the intruder's name looked up again while the
        graph did not know it (a participant's endpoints may reach this node after the
        supervisor found it)."""
        if not self.context.ok():
            return self.trust_reason
        again = ""
        if self._intrusion is not None and UNKNOWN_NAME in self.trust_reason:
            again = self._intrusion_text()
            again = "" if "none left" in again else again
        elif self.trust_reason == UNTRUSTED_UNNAMED:
            again = _by_supervisor(self._foreign_publishers())
        if again:
            self.trust_reason = again
            if self._bag is not None:
                self._bag.set_custom_data({"trust.reason": again})
        return self.trust_reason

    def _stop_untrusted(self, reason: str) -> None:
        """Record nothing more: a publisher outside the graph is matched on a recorded topic.
        The bag keeps what came before, and says so in its ``custom_data`` (docs/bags.md)."""
        self.trust_reason = reason
        self._bag.set_custom_data({"trust": "untrusted", "trust.reason": reason, "trust.stopped_ns": str(self._t_max)})
        self.get_logger().error(f"recording stopped after t={self._t_max * 1e-9:.3f} s, the bag is untrusted: {reason}")

    def _record(self, name: str, data: bytes) -> None:
        bag = self._bag
        if bag is None or bag.closed:
            return
        if self.check_sources:
            if not self.trust_reason:
                reason = self._foreign_writer(name)
                if reason is None and len(self._held) < MAX_HELD:
                    self._held.append((name, data))
                    return
                if reason is None:  # a writer that never names its node (not a ROS node)
                    reason = (f"{self._sub_of[name].get_publisher_count()} publishers matched on {name}, some of "
                              f"them of nodes the graph has not named after {MAX_HELD} messages")
                if reason:
                    self._stop_untrusted(reason)
            if self.trust_reason:
                self.refused_untrusted += 1 + len(self._held)
                self._held.clear()
                return
            held, self._held = self._held, []
            for args in held:
                self._write(*args)
        self._write(name, data)

    def _write(self, name: str, data: bytes) -> None:
        bag = self._bag
        if bag is None or bag.closed:
            return
        try:
            t = cdr_stamp_ns(data)
            self._check_time(name, t)
            if name in self._dedup:
                if self.period_ns and t % self.period_ns:
                    raise ValueError(f"stamp {t} ns is not on the sample grid (period {self.period_ns} ns)")
                last = self._last_stamp.get(name)
                if last == t:
                    self.duplicates += 1  # a sample published again (lockstep resend, arming ping)
                    return
                if last is None and self._first_sample_ns is not None:
                    last = self._first_sample_ns - self.period_ns  # as if the sample before 0 was seen
                if self.period_ns and last is not None and t > last + self.period_ns:
                    self.gaps[name] += (t - last) // self.period_ns - 1
            elif name == self._diag_topic and b"heli/run" in data:
                self.run_final_seen = True
            self._last_stamp[name] = t
            bag.write_serialized(name, data, t)
            if name in self._dedup and self._progress_pub is not None \
                    and t - self._progress_ns >= self._progress_every_ns:
                self._publish_progress()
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

    def _publish_progress(self) -> None:
        """``~/recorded``: the newest sample time written on every recorded per-sample topic."""
        if len(self._last_stamp.keys() & self._dedup) < len(self._dedup):
            return  # a topic has no sample yet
        t = min(self._last_stamp[name] for name in self._dedup)
        if t - self._progress_ns < self._progress_every_ns:
            return
        self._progress_ns = t
        self._progress_msg.clock.sec, self._progress_msg.clock.nanosec = divmod(t, _NS)
        self._progress_pub.publish(self._progress_msg)

    def unmatched(self) -> list[str]:
        """The recorded loop topics with no matched publisher yet (``~/ready``)."""
        return [name for sub, name in self._loop_subs if sub.get_publisher_count() < 1]

    def _on_ready(self, _request, response):
        """``~/ready`` (std_srvs/Trigger): success once every recorded loop topic has a matched
        publisher, so the plant is started only when the recorder will see sample 0 of every
        topic (discovery alone is not matching)."""
        missing = self.unmatched()
        response.success = not missing
        if response.success and not any(name in self._last_stamp for name in self._dedup):
            self._first_sample_ns = 0
        response.message = "every recorded loop topic is matched" if not missing else \
            "no matched publisher yet on " + ", ".join(missing)
        return response

    def _on_untrusted(self, _request, response):
        """``~/untrusted`` (std_srvs/Trigger): the supervisor found the run untrusted (a
        participant that did not write to the recorder: a server, a node under a graph node's
        name, ...).  Recording stops there and the bag says so; a caller can only make a bag
        untrusted, never trusted."""
        if not self.trust_reason and self._bag is not None:
            self._stop_untrusted(_by_supervisor(self._foreign_publishers()) or UNTRUSTED_UNNAMED)
        response.success, response.message = True, self.trust_reason
        return response

    def _foreign_publishers(self) -> str:
        """The publishers outside the graph on the recorded topics, ``'/peer on /heli/x'``, as
        this node's graph knows them now ('' if it knows of none)."""
        found = [f"{who} on {name}" for sub, name in self._subs
                 for who in foreign(self.get_publishers_info_by_topic(sub.topic_name), GRAPH_NODES,
                                    self.get_namespace(), self._graph_participants)]
        return "; ".join(found)

    def _check_time(self, name: str, t: int) -> None:
        """Stamps that would corrupt the bag's time line are refused (``ValueError``: rejected
        and counted per topic): a ``/clock`` that goes backwards, and any stamp more than
        ``FUTURE_STAMP_S`` ahead of the newest ``/clock`` (a foreign message stamped
        2147483647 s made a bag's duration read 68 years).  Without ``/clock`` in the
        recording there is no time line to check against."""
        if self._clock_topic is None:
            return
        if name == self._clock_topic:
            if self._clock_ns is not None and t < self._clock_ns:
                raise ValueError(f"/clock went backwards: {t * 1e-9:.9f} s after {self._clock_ns * 1e-9:.9f} s")
            self._clock_ns = t
            self.stamp_clock.stamp(t)  # there is one: /clock is recorded
        elif self._clock_ns is not None and t > self._clock_ns + FUTURE_STAMP_NS:
            raise ValueError(f"stamp {t * 1e-9:.9f} s is more than {FUTURE_STAMP_NS * 1e-9:g} s ahead of /clock "
                             f"({self._clock_ns * 1e-9:.9f} s)")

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

    def close(self) -> None:
        """Drain the subscriptions and finalise the bag. Idempotent."""
        if self._bag is not None and self.trust_reason:
            self._trust_reason()  # the intruder's name, if the graph knows it by now
        self.unattributed += len(self._held)  # their writers' names never became known
        self._held.clear()
        bag, self._bag = self._bag, None
        if bag is None:
            return
        self._take_lost()
        status = getattr(self, "status", None)
        if status is not None:
            status.close()  # the final counters; it is not recorded any more
        self._bag = bag  # _record() writes while draining
        try:
            drain(self, self._subs)
            bag.set_custom_data(self._loss_metadata())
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
        missing = sum(self.gaps.values()) + sum(self.lost.values())
        if missing:
            text += f"; {missing} lost or missing (gaps {dict(self.gaps)}, lost {dict(self.lost)})"
        if self.context.ok():
            self.get_logger().info(text)
        else:  # shut down already: the logger would complain that /rosout is gone
            print(f"[INFO] [{self.get_name()}]: {text}", file=sys.stderr, flush=True)


def main() -> None:
    """Console script ``recorder`` (``ros2 run heli_2dof recorder``)."""

    node_main(Recorder)


if __name__ == "__main__":
    main()
