"""Helpers the reference, fault_injector and controller nodes share beyond :mod:`.common`.

Kept separate from ``common.py`` (owned by the node scaffolding) so they can be merged into it
later: guarded subscriptions with per-topic rejection counters, wall-clock timers that keep
running under ``use_sim_time``, and the once-per-second ``/diagnostics`` status of a node.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile

from heli_2dof import messages as m
from heli_2dof import topics as tp
from heli_2dof.nodes.common import QOS_STATUS, InputGuard, InputRejected

#: Status period on /diagnostics, wall time (docs/nodes.md, "Diagnostics").
STATUS_PERIOD_S = 1.0

_STEADY = ClockType.STEADY_TIME


def wall_timer(node: Node, period_s: float, callback: Callable[[], None]):
    """A timer on the steady (wall) clock: it fires even when ``use_sim_time`` is on."""
    return node.create_timer(period_s, callback, clock=Clock(clock_type=_STEADY))


def counter_key(topic: str) -> str:
    """``rejected_<topic>`` with ``/`` replaced by ``_`` (``rejected__heli_joint_states``)."""
    return "rejected_" + topic.replace("/", "_")


class GuardedInputs:
    """Subscriptions whose callbacks receive parsed values; rejected messages are counted.

    ``parse(msg)`` raises :class:`InputRejected` for a message that must not reach the core;
    the reason is logged (throttled) and counted under the subscription's resolved topic name
    (so a remapped topic is counted under its real name).
    """

    def __init__(self, node: Node):
        self.node = node
        self.guard = InputGuard(node)
        self.topics: list[str] = []

    def subscribe(self, msg_type, topic: str, parse: Callable[[Any], Any], callback: Callable[[Any], None],
                  qos: QoSProfile):
        holder: dict[str, str] = {}

        def on_message(msg) -> None:
            try:
                value = parse(msg)
            except InputRejected as exc:
                self.guard.reject(holder["topic"], str(exc))
                return
            callback(value)

        sub = self.node.create_subscription(msg_type, topic, on_message, qos)
        holder["topic"] = sub.topic_name
        self.topics.append(sub.topic_name)
        return sub

    def counters(self) -> dict[str, int]:
        out = {counter_key(t): self.guard.rejected[t] for t in self.topics}
        out["rejected_total"] = sum(self.guard.rejected.values())
        return out


class StatusReporter:
    """Publishes ``heli/<node name>`` on ``/diagnostics`` every second (wall) and at close.

    ``values()`` returns the node-specific counters; the rejection counters of ``inputs`` are
    added in front.  Level WARN when any ``warn_keys`` counter (or rejected_total) is nonzero.
    """

    def __init__(self, node: Node, inputs: GuardedInputs, values: Callable[[], Mapping[str, object]],
                 warn_keys: tuple[str, ...] = ()):
        self.node, self.inputs, self.values, self.warn_keys = node, inputs, values, warn_keys
        self.pub = node.create_publisher(m.DiagnosticArray, tp.DIAGNOSTICS, QOS_STATUS)
        self.timer = wall_timer(node, STATUS_PERIOD_S, self.publish)

    def message(self):
        values: dict[str, object] = dict(self.inputs.counters())
        values.update(self.values())
        bad = [k for k in ("rejected_total", *self.warn_keys) if str(values.get(k, 0)) not in ("0", "")]
        level = m.WARN if bad else m.OK
        text = "ok" if not bad else ", ".join(f"{k}={values[k]}" for k in bad)
        st = m.diagnostic_status(f"heli/{self.node.get_name()}", level, text, values)
        return m.diagnostic_array(self.node.get_clock().now().nanoseconds, [st])

    def publish(self) -> None:
        self.pub.publish(self.message())

    def close(self) -> None:
        """Final status at the end of the run; silently skipped once the context is gone."""
        try:
            if self.node.context.ok():
                self.publish()
        except Exception:  # noqa: BLE001 - shutting down: nothing left to report to
            pass


def explicit_overrides(node: Node) -> set[str]:
    """Names of the parameters given in the params file or on the command line."""
    return set(getattr(node, "_parameter_overrides", {}))
