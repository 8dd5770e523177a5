"""``replay``: republish a bag's topics with their recorded timing, as ``ros2 bag play`` does.

``ros2 run heli_2dof replay --ros-args -p bag:=PATH [-p rate:=2.0] [-r /from:=/to]`` (and
``heli replay BAG``, which runs this node in its own process).  The schedule -- which
messages, in log-time order, at which wall time, and the ``/clock`` ticks -- is computed by
:mod:`heli_2dof.ros.playback`; this node only opens the bag, creates the publishers and
publishes what is due.

* Each topic is published with its recorded type (``pkg/msg/Type``) and the QoS its
  publishers offered when it was recorded (:func:`heli_2dof.ros.playback.playback_qos`).
* The recorded CDR bytes are published unchanged (rclpy's serialized publish: no
  deserialise/serialise round trip), so a subscriber receives exactly what was recorded.
* Remapping is rcl's own ``--ros-args -r /from:=/to``: the publishers are created with the
  bag's topic names and published on the resolved names.
* ``clock``: ``/clock`` (rosgraph_msgs/Clock, reliable keep-last 10 like ``plant_sim``'s)
  carries the bag time.  The bag's own ``/clock`` topic is then not replayed.
* Timing: a steady wall timer of :data:`TICK_S` publishes every message that is due, so a
  message goes out within about a millisecond of its time; a replay that falls behind (a
  loaded machine, a high ``rate``) publishes what is overdue at once and does not skip.
* ``wait_for_subscribers_s > 0``: before starting, wait up to that long (wall time) until
  every topic it publishes has a subscriber, then :data:`SETTLE_S` more (the subscriber's
  side of the match may complete a little later than the publisher's); at the end, wait up
  to that long for the subscribers to acknowledge every message.  0 (the default): neither,
  as ``ros2 bag play``.
* The node ends by itself at the end of the bag (exit status 0), unless ``loop``.  Ctrl-C
  and SIGTERM end it between two publications (:func:`heli_2dof.ros.nodes.spin.run_node`);
  it then says where, relative to the bag's start, in the form that resumes it:
  ``stopped at 3.210 s into the bag (use -p start_offset_s:=3.210 to resume)``.
  Invalid parameters or an unreadable bag exit 2 with one line (also a damaged chunk found
  while replaying: the replay stops there).  Every parameter is checked by
  :func:`heli_2dof.ros.playback.plan`, as ``heli replay`` checks its options.

Unlike the other nodes it publishes no status on ``/diagnostics``: that topic is one it
replays.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from heli_2dof.contract import messages as m
from heli_2dof.ros import playback as pb
from heli_2dof.contract import topics as tp
from heli_bag.errors import BagError
from heli_common.errors import ConfigError
from heli_2dof.ros.nodes.parameters import SchemaNode
from heli_2dof.ros.nodes.qos import QOS_LOOP
from heli_2dof.ros.nodes.spin import node_main
from heli_2dof.ros.nodes.timers import wall_timer
from heli_2dof.contract.params import schema

NAME = "replay"
#: Period of the publishing timer (steady wall clock).
TICK_S = 0.001
#: Extra wait once every publisher has a subscriber (``wait_for_subscribers_s > 0``).
SETTLE_S = 0.5
_NS = 1_000_000_000

SCHEMA = schema(NAME)

_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE, "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}


def rclpy_qos(spec: dict[str, Any]) -> QoSProfile:
    """An rclpy ``QoSProfile`` from a :func:`heli_2dof.ros.playback.playback_qos` mapping."""
    history = HistoryPolicy.KEEP_ALL if spec["history"] == "keep_all" else HistoryPolicy.KEEP_LAST
    return QoSProfile(history=history, depth=int(spec["depth"]), reliability=_RELIABILITY[spec["reliability"]],
                      durability=_DURABILITY[spec["durability"]])


class Replay(SchemaNode):
    """Publish the bag's messages at their scheduled wall times (module docstring)."""

    def __init__(self, *, progress: Callable[[float], None] | None = None, standalone: bool = True,
                 **kwargs: Any) -> None:
        """``progress(bag seconds replayed)`` is called as the replay advances.

        ``standalone`` (the ``replay`` executable): the node prints its own error line and,
        when stopped early, where it stopped.  ``heli replay`` passes False and reports both
        itself, once, in its own words: the node keeps the error in :attr:`error` and the
        resume point in :attr:`resume_offset_s`.
        """
        super().__init__(NAME, **kwargs)
        from heli_bag import BagReader
        from heli_bag.reader import ChunkLimit
        from heli_bag.schema import message_class

        self.exit_code = 0
        self.finished = False
        self.standalone = standalone
        self.error: BagError | None = None  # a damaged chunk found while replaying
        self.published: Counter[str] = Counter()
        self._reader = None
        self._next: pb.Event | None = None
        self._progress = progress
        p = self.declare_schema(NAME, SCHEMA.flat())
        bag = p["bag"]
        if not isinstance(bag, str) or not bag.strip():
            raise ConfigError(f"{NAME}.bag: expected the path of a bag (a rosbag2 directory or .mcap file)")
        options = pb.Options(rate=p["rate"], start_offset_s=p["start_offset_s"], topics=p["topics"] or None,
                             loop=p["loop"], clock=p["clock"], clock_rate_hz=p["clock_rate_hz"],
                             wait_for_subscribers_s=p["wait_for_subscribers_s"],
                             names={key: f"{NAME}.{key}" for key in pb.PARAMETER_NAMES if key != "remap"})
        self._reader = reader = BagReader(bag, limit=ChunkLimit(p["max_chunk_mb"], f"{NAME}.max_chunk_mb"))
        try:
            # the remapping is rcl's (--ros-args -r): the publishers keep the bag's names, relative,
            # so that the node's namespace moves them (the bag has the contract names)
            ns = self.get_namespace()
            self.plan = plan = pb.plan(reader, options,
                                       resolve=lambda t: tp.contract_name(self.resolve_topic_name(tp.relative(t)), ns))
            self.timeline, self.loop, self.wait_s = plan.timeline, plan.loop, plan.wait_s
            outputs = plan.outputs
            qos = pb.bag_qos_profiles(reader.metadata["rosbag2_bagfile_information"])
            self._pubs = {}
            for topic in outputs:
                spec = pb.playback_qos(qos.get(topic, []))
                self._pubs[topic] = self.create_publisher(message_class(reader.topics[topic]), tp.relative(topic),
                                                         rclpy_qos(spec))
            self._clock_pub = self.create_publisher(Clock, tp.relative(pb.CLOCK), QOS_LOOP) if plan.clock else None
            read = (lambda: reader.raw_messages(list(outputs))) if outputs else (lambda: iter(()))
            self._events = pb.schedule(read, self.timeline, loop=self.loop, clock=plan.clock,
                                       clock_rate_hz=plan.clock_rate_hz)
            self._next = next(self._events, None)
        except BaseException:
            self.close()
            raise
        self.total = sum(reader.message_counts[t] for t in outputs)
        self._t0: int | None = None  # time.monotonic_ns() of wall offset 0
        self._wait_until = time.monotonic() + self.wait_s
        self._settle_until: float | None = None
        self.bag_time_ns = self.timeline.begin_ns
        self._timer = wall_timer(self, TICK_S, self._tick)
        extras = [f"rate {plan.rate:g}"]
        if plan.start_offset_s:
            extras.append(f"from +{plan.start_offset_s:g} s")
        if self.loop:
            extras.append("loop")
        if plan.clock:
            extras.append(f"/clock {pb.clock_period_text(plan.clock_rate_hz)}")
        named = ", ".join(t if outputs[t] == t else f"{t} -> {outputs[t]}" for t in outputs)
        self.get_logger().info(
            f"replaying {len(outputs)} topics from {reader.path} ({self.total} messages in the bag, "
            f"{self.timeline.span_ns / _NS:g} s of bag time; {', '.join(extras)}): {named}"
            + (f"; not replayed (the replay publishes /clock itself): {', '.join(plan.dropped)}"
               if plan.dropped else ""))

    @property
    def resume_offset_s(self) -> float:
        """The start offset that resumes this replay where it stopped (:func:`heli_2dof.ros.playback.resume_offset_s`):
        from the first event not yet published (the last one published, after an error)."""
        next_ns = self._next.log_ns if self._next is not None else self.bag_time_ns
        return self.plan.resume_offset_s(next_ns)

    # -- the timer ------------------------------------------------------------------------
    def _replay_publishers(self) -> list:
        return list(self._pubs.values()) + ([self._clock_pub] if self._clock_pub is not None else [])

    def _ready(self) -> bool:
        """Start now?  Waits for subscribers (and SETTLE_S) when ``wait_for_subscribers_s > 0``."""
        now = time.monotonic()
        if self._settle_until is None:
            unmatched = [p.topic_name for p in self._replay_publishers() if p.get_subscription_count() < 1]
            if unmatched and now < self._wait_until:
                return False
            if unmatched:
                self.get_logger().warning(f"no subscriber after {self.wait_s:g} s on: {', '.join(unmatched)}; "
                                          "replaying anyway")
            self._settle_until = now + (SETTLE_S if not unmatched else 0.0)
        return now >= self._settle_until

    def _tick(self) -> None:
        if self.finished:
            return
        if self._t0 is None:
            if self.wait_s > 0 and not self._ready():
                return
            self._t0 = time.monotonic_ns()
        due = time.monotonic_ns() - self._t0
        ev = self._next
        while ev is not None and ev.wall_ns <= due:
            if ev.is_clock:
                self._clock_pub.publish(m.clock(ev.log_ns))
            else:
                data = ev.data if isinstance(ev.data, bytes) else bytes(ev.data)
                self._pubs[ev.topic].publish(data)
                self.published[ev.topic] += 1
            self.bag_time_ns = ev.log_ns
            try:
                ev = self._next = next(self._events, None)
            except BagError as exc:  # a damaged chunk further on: stop, one line, exit status 2
                if self.standalone:
                    print(f"error: {exc}", file=sys.stderr, flush=True)
                self.error, self.exit_code, self._next = exc, 2, None
                self._timer.cancel()
                self.context.try_shutdown()
                return
        if self._progress is not None:
            self._progress((self.bag_time_ns - self.timeline.begin_ns) / _NS)
        if ev is None:
            self._finish()

    def _finish(self) -> None:
        """End of the bag: wait for acknowledgements (if asked), then end the spin loop."""
        self.finished = True
        self._timer.cancel()
        if self.wait_s > 0:
            deadline = time.monotonic() + self.wait_s
            for pub in self._replay_publishers():
                left = max(0.0, deadline - time.monotonic())
                if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * _NS))):
                    self.get_logger().warning(f"{pub.topic_name}: not every message was acknowledged within "
                                              f"{self.wait_s:g} s")
        self.get_logger().info(f"end of the bag: {sum(self.published.values())} messages replayed")
        self.context.try_shutdown()  # run_node's spin loop ends; close() and destroy_node() follow

    def close(self) -> None:
        """Close the bag (idempotent); a standalone replay stopped early says where it stopped."""
        reader, self._reader = self._reader, None
        if reader is None:
            return
        reader.close()
        if self.standalone and not self.finished and hasattr(self, "plan"):
            text = (f"{pb.stopped_text(self.resume_offset_s, '-p start_offset_s:={}')}: "
                    f"{sum(self.published.values())} messages replayed")
            if self.context.ok():
                self.get_logger().info(text)
            else:
                print(f"[INFO] [{self.get_name()}]: {text}", file=sys.stderr, flush=True)


def main() -> None:
    """Console script ``replay`` (``ros2 run heli_2dof replay --ros-args -p bag:=PATH``)."""
    node_main(Replay)


if __name__ == "__main__":
    main()
