"""``replay``: republish a bag's topics with their recorded timing, as ``ros2 bag play`` does.

``ros2 run heli_2dof replay --ros-args -p bag:=PATH [-p rate:=2.0] [-r /from:=/to]`` (and
``heli replay BAG``, which runs this node in its own process).  The schedule -- which
messages, in log-time order, at which wall time, and the ``/clock`` ticks -- is computed by
:mod:`heli_2dof.playback`; this node only opens the bag, creates the publishers and
publishes what is due.

* Each topic is published with its recorded type (``pkg/msg/Type``) and the QoS its
  publishers offered when it was recorded (:func:`heli_2dof.playback.playback_qos`).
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
  and SIGTERM end it between two publications (:func:`heli_2dof.nodes.common.run_node`).
  Invalid parameters or an unreadable bag exit 2 with one line (also a damaged chunk found
  while replaying: the replay stops there).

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
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from heli_2dof import messages as m
from heli_2dof import playback as pb
from heli_2dof.errors import BagError, ConfigError
from heli_2dof.nodes.common import QOS_LOOP, ParamSpec, declare, node_main, wall_timer
from heli_2dof.validate import as_bool, as_float

NAME = "replay"
#: Period of the publishing timer (steady wall clock).
TICK_S = 0.001
#: Extra wait once every publisher has a subscriber (``wait_for_subscribers_s > 0``).
SETTLE_S = 0.5
_NS = 1_000_000_000

SPECS = (
    ParamSpec("bag", "", "bag to replay: a rosbag2 bag directory or its .mcap file; required", read_only=True,
              constraints="an existing, closed bag"),
    ParamSpec("rate", 1.0, "replay speed factor: 2.0 replays twice as fast as recorded", read_only=True, low=0.0,
              constraints="> 0"),
    ParamSpec("start_offset_s", 0.0, "start this much bag time after the bag's start, s", read_only=True, low=0.0,
              constraints=">= 0 and at most the bag's duration"),
    ParamSpec("topics", [], "bag topics to replay (empty: all of them)", read_only=True,
              constraints="a list of the bag's topic names"),
    ParamSpec("loop", False, "at the end of the bag start again from start_offset_s (until Ctrl-C)", read_only=True),
    ParamSpec("clock", False, "publish /clock (rosgraph_msgs/Clock) with the bag time; the bag's own /clock is "
              "then not replayed", read_only=True),
    ParamSpec("clock_rate_hz", 0.0, "/clock ticks per second of wall time; 0: one tick at each log time, just "
              "before the messages logged at that time", read_only=True, low=0.0, constraints=">= 0"),
    ParamSpec("wait_for_subscribers_s", 0.0, "wait up to this long (wall s) for a subscriber on every published topic "
              "before starting, and for their acknowledgements at the end; 0: do not wait (as ros2 bag play)",
              read_only=True, low=0.0, constraints=">= 0"),
)

_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE, "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}


def rclpy_qos(spec: dict[str, Any]) -> QoSProfile:
    """An rclpy ``QoSProfile`` from a :func:`heli_2dof.playback.playback_qos` mapping."""
    history = HistoryPolicy.KEEP_ALL if spec["history"] == "keep_all" else HistoryPolicy.KEEP_LAST
    return QoSProfile(history=history, depth=int(spec["depth"]), reliability=_RELIABILITY[spec["reliability"]],
                      durability=_DURABILITY[spec["durability"]])


def _check_topics(value: Any) -> list[str] | None:
    if value is None or (isinstance(value, (list, bytes)) and len(value) == 0):
        return None  # `topics:=[]` arrives as NOT_SET, the default [] as an empty byte array
    if isinstance(value, str) or not isinstance(value, list) or not all(isinstance(t, str) for t in value):
        raise ConfigError(f"{NAME}.topics: expected a list of topic names, got {value!r}")
    return value


class Replay(Node):
    """Publish the bag's messages at their scheduled wall times (module docstring)."""

    def __init__(self, *, progress: Callable[[float], None] | None = None, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        from heli_bag import BagReader
        from heli_bag.schema import message_class

        self.exit_code = 0
        self.finished = False
        self.published: Counter[str] = Counter()
        self._reader = None
        self._progress = progress
        p = declare(self, SPECS)
        bag = p["bag"]
        if not isinstance(bag, str) or not bag.strip():
            raise ConfigError(f"{NAME}.bag: expected the path of a bag (a rosbag2 directory or .mcap file)")
        rate = pb.check_rate(p["rate"], f"{NAME}.rate")
        offset = pb.check_start_offset(p["start_offset_s"], f"{NAME}.start_offset_s")
        wanted = _check_topics(p["topics"])
        self.loop = as_bool(f"{NAME}.loop", p["loop"])
        clock = as_bool(f"{NAME}.clock", p["clock"])
        clock_rate_hz = as_float(f"{NAME}.clock_rate_hz", p["clock_rate_hz"], nonnegative=True)
        self.wait_s = as_float(f"{NAME}.wait_for_subscribers_s", p["wait_for_subscribers_s"], nonnegative=True)

        self._reader = reader = BagReader(bag)
        try:
            selected = pb.select_topics(list(reader.topics), wanted, f"{NAME}.topics")
            outputs, dropped = pb.plan_outputs(selected, self.resolve_topic_name, clock=clock,
                                               clock_rate_hz=clock_rate_hz)
            self.timeline = pb.Timeline.for_bag(reader.start_time_ns, reader.end_time_ns, rate=rate,
                                                start_offset_s=offset, rate_key=f"{NAME}.rate",
                                                offset_key=f"{NAME}.start_offset_s")
            qos = pb.bag_qos_profiles(reader.metadata["rosbag2_bagfile_information"])
            self._pubs = {}
            for topic in outputs:
                spec = pb.playback_qos(qos.get(topic, []))
                self._pubs[topic] = self.create_publisher(message_class(reader.topics[topic]), topic, rclpy_qos(spec))
            self._clock_pub = self.create_publisher(Clock, pb.CLOCK, QOS_LOOP) if clock else None
            read = (lambda: reader.raw_messages(list(outputs))) if outputs else (lambda: iter(()))
            self._events = pb.schedule(read, self.timeline, loop=self.loop, clock=clock, clock_rate_hz=clock_rate_hz)
            self._next: pb.Event | None = next(self._events, None)
        except BaseException:
            self.close()
            raise
        self.total = sum(reader.message_counts[t] for t in outputs)
        self._t0: int | None = None  # time.monotonic_ns() of wall offset 0
        self._wait_until = time.monotonic() + self.wait_s
        self._settle_until: float | None = None
        self.bag_time_ns = self.timeline.begin_ns
        self._timer = wall_timer(self, TICK_S, self._tick)
        extras = [f"rate {rate:g}"]
        if offset:
            extras.append(f"from +{offset:g} s")
        if self.loop:
            extras.append("loop")
        if clock:
            extras.append(f"/clock {pb.clock_period_text(clock_rate_hz)}")
        named = ", ".join(t if outputs[t] == t else f"{t} -> {outputs[t]}" for t in outputs)
        self.get_logger().info(
            f"replaying {len(outputs)} topics from {reader.path} ({self.total} messages in the bag, "
            f"{self.timeline.span_ns / _NS:g} s of bag time; {', '.join(extras)}): {named}"
            + (f"; not replayed (the replay publishes /clock itself): {', '.join(dropped)}" if dropped else ""))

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
                print(f"error: {exc}", file=sys.stderr, flush=True)
                self.exit_code, self._next = 2, None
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
        """Close the bag (idempotent); a replay stopped early says how far it got."""
        reader, self._reader = self._reader, None
        if reader is None:
            return
        reader.close()
        if not self.finished and hasattr(self, "timeline"):
            text = (f"stopped at bag time {self.bag_time_ns / _NS:.3f} s: "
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
