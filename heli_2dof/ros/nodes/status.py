"""What a loop node reports: its ``/diagnostics`` status, ``~/matched``, and its clock from the samples."""

from __future__ import annotations

from collections.abc import Callable, Mapping

from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.time import Time

from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_2dof.ros.nodes.inputs import GuardedInputs
from heli_2dof.ros.nodes.parameters import SchemaNode
from heli_2dof.ros.nodes.qos import QOS_STATUS
from heli_2dof.ros.nodes.timers import wall_timer
from heli_2dof.ros.rt import DEFERRED

#: Status period on /diagnostics, wall time (docs/nodes.md, "Diagnostics").
STATUS_PERIOD_S = 1.0


def serve_matched(node: Node, *publishers) -> None:
    """``~/matched`` (std_srvs/Trigger): how many subscriptions each of the node's per-sample
    ``publishers`` has matched, as JSON ``{topic: count}`` in the message.

    Matching is not symmetric: a reader may have matched a writer (the recorder's
    ``~/ready``) before the writer has matched the reader, and a volatile writer sends nothing
    to a reader it has not matched.  So the start-up handshake (``heli run``,
    ``heli_start``) asks every writer of the loop, and starts the plant only once each has
    matched every subscription of the graph on its topic: no sample 0 is lost to the
    matching order (a bag once lacked ``/heli/controller_state`` at t = 0 this way)."""
    import json

    from std_srvs.srv import Trigger

    pubs = [p for p in publishers if p is not None]

    def on_matched(_request, response):
        response.success = True
        response.message = json.dumps({p.topic_name: p.get_subscription_count() for p in pubs})
        return response

    node._matched_srv = node.create_service(Trigger, "~/matched", on_matched)


class StampClock:
    """A node's ROS clock set from the stamps of the samples it accepts, not from ``/clock``.

    With ``use_sim_time`` on, rclpy's TimeSource gives every node its own ``/clock``
    subscription.  A loop node does not need one: each sample it receives carries the stamp
    that plant_sim publishes on ``/clock`` for that sample (docs/design.md section 6,
    "Clocks").  Every extra reader of ``/clock`` costs the plant one more DDS write per
    sample, on the loop's critical path, and wakes one more process.  So the node's
    TimeSource is detached (its subscription destroyed) and ``stamp(ns)`` sets the clock from
    each accepted sample: the node's clock reads the newest sample time it has received.
    In a container the setting waits until the loop has closed for the sample
    (:data:`heli_2dof.ros.rt.DEFERRED`), so it never sits between a state and its command.
    The ``use_sim_time`` parameter still switches that clock between sim and wall time."""

    def __init__(self, node: Node):
        self._clock = node.get_clock()
        self._ns = -1
        # rclpy has no public accessor for a node's TimeSource; detach_node destroys its /clock
        # subscription only.
        node._time_source.detach_node()  # noqa: SLF001

    def stamp(self, ns: int) -> None:
        if ns != self._ns and ns >= 0:
            self._ns = ns
            DEFERRED.defer(self._set, ns)

    def _set(self, ns: int) -> None:
        self._clock.set_ros_time_override(Time(nanoseconds=ns, clock_type=ClockType.ROS_TIME))


class StatusReporter:
    """Publishes ``heli/<node name>`` on ``/diagnostics`` every second (wall) and at close.

    ``values()`` returns the node-specific counters; the rejection counters of ``inputs`` are
    added in front.  Level WARN when any ``warn_keys`` counter (or rejected_total) is nonzero.
    """

    def __init__(self, node: Node, inputs: GuardedInputs, values: Callable[[], Mapping[str, object]],
                 warn_keys: tuple[str, ...] = ()):
        self.node, self.inputs, self.values, self.warn_keys = node, inputs, values, warn_keys
        self.pub = (node.diagnostics_publisher() if isinstance(node, SchemaNode)
                    else node.create_publisher(m.DiagnosticArray, tp.relative(tp.DIAGNOSTICS), QOS_STATUS))
        self.timer = wall_timer(node, STATUS_PERIOD_S, self.publish)

    def message(self):
        values: dict[str, object] = dict(self.inputs.counters())
        values.update(self.values())
        if isinstance(self.node, SchemaNode):
            values.update(self.node.parameter_counters())
        limit = getattr(self.node, "parameter_limit", None)
        if limit is not None:
            values.update(limit.counters())
        bad = [k for k in ("rejected_total", *self.warn_keys) if str(values.get(k, 0)) not in ("0", "")]
        level = m.WARN if bad else m.OK
        text = "ok" if not bad else ", ".join(f"{k}={values[k]}" for k in bad)
        st = m.diagnostic_status(f"heli/{self.node.get_name()}", level, text, values)
        return m.diagnostic_array(self.node.get_clock().now().nanoseconds, [st])

    def publish(self) -> None:
        """The status, from the 1 s timer; nothing once the context is shut down (the recorder
        shuts it down from a callback when its bag cannot be written, and a status due in the
        same spin would raise instead of letting the node exit with its one error line)."""
        if self.node.context.ok():
            self.pub.publish(self.message())

    def close(self) -> None:
        """Final status at the end of the run; silently skipped once the context is gone."""
        try:
            if self.node.context.ok():
                self.publish()
        except Exception:  # noqa: BLE001 - shutting down: nothing left to report to
            pass
