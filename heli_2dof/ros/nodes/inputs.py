"""Input decoding of the loop's nodes: checked parsing of each message, guarded subscriptions.

A message that must not reach the core (wrong names or lengths, a non-finite value,
malformed CDR) raises :class:`InputRejected`; :class:`GuardedInputs` counts and logs it and
the callback never sees it.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message

from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_2dof.contract.topics import JOINT_NAMES
from heli_2dof.ros.intra import routable

class InputGuard:
    """Counts rejected input messages per topic and logs them at a throttled rate.

    The throttle is checked before the logger is called: a call of rclpy's logger with
    ``throttle_duration_sec`` inspects the caller's frame even when it logs nothing, so a
    flood of rejected messages would take the loop's thread a large share of each period and
    keep a real-time loop from arming."""

    def __init__(self, node: Node, throttle_s: float = 2.0):
        self.node, self.throttle_s = node, throttle_s
        self.rejected: Counter[str] = Counter()
        self._logged: dict[str, float] = {}

    def reject(self, topic: str, reason: str) -> None:
        self.rejected[topic] += 1
        now = time.monotonic()
        if now - self._logged.get(topic, -math.inf) < self.throttle_s:
            return
        self._logged[topic] = now
        self.node.get_logger().warning(
            f"rejected a message on {topic}: {reason} ({self.rejected[topic]} rejected so far)")


class InputRejected(ValueError):
    """An input message that must not reach the core; the text says why."""


def finite_pair(values: Sequence[float], what: str) -> np.ndarray:
    """``values`` as a finite float array of length 2, or raise :class:`InputRejected`."""
    if len(values) != 2:
        raise InputRejected(f"{what}: expected 2 values [pitch, yaw], got {len(values)}")
    a0, a1 = float(values[0]), float(values[1])
    if not (math.isfinite(a0) and math.isfinite(a1)):
        raise InputRejected(f"{what}: non-finite value in {[a0, a1]}")
    return np.array((a0, a1))


def check_names(names: Sequence[str], what: str) -> None:
    if list(names) and list(names) != list(JOINT_NAMES):
        raise InputRejected(f"{what}: expected names {list(JOINT_NAMES)}, got {list(names)}")


def parse_state(msg) -> tuple[int, np.ndarray]:
    """``/heli/joint_states`` -> (stamp ns, x = [theta, psi, theta', psi'])."""
    check_names(msg.name, "joint state")
    pos = finite_pair(msg.position, "joint state position")
    vel = finite_pair(msg.velocity, "joint state velocity")
    return m.stamp_ns(msg.header.stamp), np.concatenate([pos, vel])


def parse_voltage(msg) -> tuple[int, np.ndarray]:
    """``/heli/voltage_cmd`` or ``/heli/voltage_applied`` -> (stamp ns, [Vp, Vy])."""
    check_names(msg.name, "voltage")
    return m.stamp_ns(msg.header.stamp), finite_pair(msg.effort, "voltage effort")


def parse_reference(msg) -> tuple[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``/heli/reference`` -> (stamp ns, (yd, yd', yd''))."""
    if list(msg.joint_names) and list(msg.joint_names) != list(JOINT_NAMES):
        raise InputRejected(f"reference: expected joint_names {list(JOINT_NAMES)}, got {list(msg.joint_names)}")
    if len(msg.points) != 1:
        raise InputRejected(f"reference: expected 1 trajectory point, got {len(msg.points)}")
    p = msg.points[0]
    return m.stamp_ns(msg.header.stamp), (finite_pair(p.positions, "reference positions"),
                                          finite_pair(p.velocities, "reference velocities"),
                                          finite_pair(p.accelerations, "reference accelerations"))


class Wire:
    """How a guarded subscription reads the CDR bytes of its topic (a raw subscription): the
    contract's own layout in place (:class:`heli_2dof.contract.messages.RawReader`, then
    ``values(ns, values)``, which applies the checks of ``parse``), anything else deserialised
    and given to ``parse``.  Either way a message is accepted or refused as ``parse`` would."""

    def __init__(self, msg_type, parse: Callable[[Any], Any], topic: str, values: Callable[[int, list[float]], Any]):
        self.msg_type, self.parse, self.values = msg_type, parse, values
        self.reader = m.RawReader.of(topic)
        self._deserialize = deserialize_message

    def __call__(self, data: bytes) -> Any:
        got = self.reader.read(data)
        if got is not None:
            return self.values(*got)
        try:
            msg = self._deserialize(data, self.msg_type)
        except Exception as exc:  # noqa: BLE001 - malformed CDR from a foreign publisher
            raise InputRejected(f"malformed message: {exc}") from None
        return self.parse(msg)


def state_wire() -> Wire:
    """``/heli/joint_states`` bytes -> :func:`parse_state`'s value."""
    return Wire(m.JointState, parse_state, tp.JOINT_STATES,
                lambda ns, v: (ns, np.concatenate([finite_pair(v[:2], "joint state position"),
                                                   finite_pair(v[2:], "joint state velocity")])))


def voltage_wire(topic: str) -> Wire:
    """``/heli/voltage_cmd`` or ``/heli/voltage_applied`` bytes -> :func:`parse_voltage`'s value."""
    return Wire(m.JointState, parse_voltage, topic,
                lambda ns, v: (ns, finite_pair(v, "voltage effort")))


def reference_wire() -> Wire:
    """``/heli/reference`` bytes -> :func:`parse_reference`'s value."""
    return Wire(m.JointTrajectory, parse_reference, tp.REFERENCE,
                lambda ns, v: (ns, (finite_pair(v[:2], "reference positions"), finite_pair(v[2:4], "reference velocities"),
                                    finite_pair(v[4:], "reference accelerations"))))


def all_finite(*arrays) -> bool:
    """True if every value of ``arrays`` is finite.  Per sample in the loop's nodes, on a few
    values each: element by element as Python floats (0.8 us for three pairs against 6 us
    through ``np.isfinite(...).all()``)."""
    for a in arrays:
        for v in np.asarray(a, dtype=float).flat:
            if not math.isfinite(v):
                return False
    return True


def counter_key(topic: str) -> str:
    """``rejected_<topic>`` with ``/`` replaced by ``_`` (``rejected__heli_joint_states``)."""
    return "rejected_" + topic.replace("/", "_")


class GuardedInputs:
    """Subscriptions whose callbacks receive parsed values; rejected messages are counted.

    ``parse(msg)`` raises :class:`InputRejected` for a message that must not reach the core;
    the reason is logged (throttled) and counted under the subscription's resolved topic name
    relative to the node's namespace (:func:`heli_2dof.contract.topics.contract_name`: a remapped
    topic is counted under its real name, a namespaced one under its contract name).
    """

    def __init__(self, node: Node):
        self.node = node
        self.guard = InputGuard(node)
        self.topics: list[str] = []

    def subscribe(self, msg_type, topic: str, parse: Callable[[Any], Any], callback: Callable[[Any], None],
                  qos: QoSProfile, *, check: Callable[[Any], Any] | None = None):
        """``parse(msg)`` (or, for a :class:`Wire`, ``parse(cdr bytes)`` on a raw
        subscription), then ``check(value)`` if given (both may raise InputRejected), then
        ``callback(value)``."""
        holder: dict[str, str] = {}

        def on_message(msg) -> None:
            try:
                value = parse(msg)
                if check is not None:
                    value = check(value)
            except InputRejected as exc:
                self.guard.reject(holder["topic"], str(exc))
                return
            callback(value)

        raw = isinstance(parse, Wire)
        sub = self.node.create_subscription(msg_type, topic, on_message, qos, raw=raw)
        if raw:  # CDR bytes in: a composed publisher may hand them over in-process
            routable(sub)
        holder["topic"] = tp.contract_name(sub.topic_name, self.node.get_namespace())
        self.topics.append(holder["topic"])
        return sub

    def counters(self) -> dict[str, int]:
        out = {counter_key(t): self.guard.rejected[t] for t in self.topics}
        out["rejected_total"] = sum(self.guard.rejected.values())
        return out
