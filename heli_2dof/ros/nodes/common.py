"""What every heli_2dof node shares: schema parameters, input guards, QoS, ``main``.

Nodes are thin: a callback converts a message (:mod:`heli_2dof.ros.messages`), calls the core
and publishes.  Parameters are declared from the node section's schema
(:mod:`heli_2dof.ros.params`, :class:`SchemaNode`), whose validators are those of the core
functions that ``heli sim`` uses (``plant_from_config``, ``adaptive_from_config``, ...), so a
bad value gives the same one-line message in both, at start-up and at run time.
"""

from __future__ import annotations

import array
import math
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from heli_2dof.ros import messages as m
from heli_2dof.ros import topics as tp
from heli_2dof.ros.rt import DEFERRED
from heli_common.errors import ConfigError, HeliInputError, HeliRunError
from heli_common.exiting import exit_flushed
from heli_common.interrupts import STOP_SIGNALS
from heli_2dof.ros.params import (  # noqa: F401 - RECORDED_EVERY re-exported
    RECORDED_EVERY, ROS_BUILTIN_PARAMS, check_params_files, ros_args_params_files)
from heli_2dof.ros.topics import JOINT_NAMES
from heli_common.schema import BOOL, CHOICE, FLOAT, FLOATS, INT, INTS, STR, STRS, Param

#: Closed-loop topics (states, references, commands).  Reliable, because lockstep must not
#: lose a sample; depth 10 (lockstep has one sample in flight, real time keeps the newest).
QOS_LOOP = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
#: What the loop's nodes publish per sample (states, references, commands, controller
#: state): reliable, with a history of 1000 samples on the writer's side, so that a reader
#: starved of CPU for up to a second (the recorder on a loaded machine) still receives every
#: sample by retransmission.  KEEP_LAST never blocks the writer; the loop's readers keep
#: their own depth of 10.
QOS_OUT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
#: The recorder: reliable with a deep queue so that bursts are not dropped.
QOS_RECORD = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
#: Status topics (/diagnostics, /heli/fault_state, /heli/controller_state).
QOS_STATUS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)

#: The recorder's progress (rosgraph_msgs/Clock): the newest sample time that it holds on
#: every recorded per-sample topic, published on its ``~/recorded`` every
#: ``RECORDED_EVERY`` samples; a lockstep plant with ``recorder_window`` paces itself by it.
#: Relative to the graph's namespace, as the recorder's ``~/recorded`` resolves.
RECORDED_TOPIC = "recorder/recorded"
QOS_PROGRESS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
#: The command line :func:`run_nodes` gave rclpy: a schema node given ``--params-file`` s that
#: finds no section for itself in them refuses to start (:func:`heli_2dof.ros.params.check_params_files`).
NODE_ARGS: list[str] = []
RCLError = _rclpy.RCLError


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


_ROS_TYPES = {FLOAT: ParameterType.PARAMETER_DOUBLE, INT: ParameterType.PARAMETER_INTEGER,
              BOOL: ParameterType.PARAMETER_BOOL, STR: ParameterType.PARAMETER_STRING,
              CHOICE: ParameterType.PARAMETER_STRING, FLOATS: ParameterType.PARAMETER_DOUBLE_ARRAY,
              INTS: ParameterType.PARAMETER_INTEGER_ARRAY, STRS: ParameterType.PARAMETER_STRING_ARRAY}
_INT64 = (-(2**63), 2**63 - 1)


def descriptor(p: Param, name: str | None = None) -> ParameterDescriptor:
    """The ``ParameterDescriptor`` of a schema parameter: its static type (dynamic only for
    kind ``any``), description and unit, ``read_only`` unless tunable, the accepted values
    as ``additional_constraints`` and, for a bounded scalar, its range."""
    ros_type = _ROS_TYPES.get(p.kind)
    d = ParameterDescriptor(name=name or p.name, description=p.description + (f" [{p.unit}]" if p.unit else ""),
                            read_only=not p.tunable, additional_constraints=p.accepts(),
                            dynamic_typing=ros_type is None)
    if ros_type is not None:
        d.type = ros_type
    low = 0.0 if (p.positive or p.nonnegative) and p.low is None else p.low
    if p.kind == FLOAT and (low is not None or p.high is not None):
        d.floating_point_range = [FloatingPointRange(
            from_value=-math.inf if low is None else float(low),
            to_value=math.inf if p.high is None else float(p.high), step=0.0)]
    elif p.kind == INT and (low is not None or p.high is not None):
        d.integer_range = [IntegerRange(from_value=_INT64[0] if low is None else int(low),
                                        to_value=_INT64[1] if p.high is None else int(p.high), step=0)]
    return d


def _typed(name: str, p: Param, value: Any) -> Parameter:
    """``value`` (already checked) as a Parameter of ``p``'s declared type (also for [])."""
    ros_type = _ROS_TYPES.get(p.kind)
    return Parameter(name, value=value) if ros_type is None else Parameter(name, Parameter.Type(ros_type), value)


def plain(value: Any) -> Any:
    """A parameter value as plain Python (``array.array`` -> list)."""
    if isinstance(value, (array.array, np.ndarray, tuple)):
        return list(value)
    return value


class SchemaNode(Node):
    """A node whose parameters come from a schema (:mod:`heli_2dof.ros.params`).

    :meth:`declare_schema` validates the given values with the schema *before* rclpy sees
    them (so a bad value gets the project's message, not rclpy's), converts them to the
    declared type (an integer where a double is declared) and declares every parameter with
    its generated :func:`descriptor`.  Every later change (``ros2 param set``, the parameter
    services, :meth:`set_parameters`) goes through :meth:`set_parameters_atomically`, which
    refuses a read-only or invalid value with the schema's message before rclpy's own checks
    run, so a refused change leaves value and descriptor (type) untouched.  Accepted values
    reach the node's on-set callbacks converted to the declared type.
    """

    _schema: dict[str, tuple[str, Param]]

    def declare_schema(self, section: str, params: Iterable[Param], *, defaults: Mapping[str, Any] | None = None,
                       nested: Callable[[str], Param | None] | None = None, nested_prefix: str = "",
                       unknown: Callable[[str], str] | None = None) -> dict[str, Any]:
        """Declare ``params`` (and the given ``nested_prefix`` names, typed by ``nested``);
        return ``{name: value}`` of everything declared, as plain Python values.

        A given name that is neither declared nor nested is a :class:`ConfigError`
        (``unknown(name)`` words it, default: the valid names).  ``defaults`` replaces
        schema defaults that depend on other values (plant_sim's ``centripetal``).
        """
        if not getattr(self, "_sections_checked", False):  # before the node acts on any value
            self._sections_checked = True
            check_params_files(ros_args_params_files(NODE_ARGS), self.get_fully_qualified_name())
        params = list(params)
        by_name = {p.name: p for p in params}
        self._schema = getattr(self, "_schema", {})
        overrides = getattr(self, "_parameter_overrides", {})
        given = {k: plain(v.value) for k, v in overrides.items()}
        for k in sorted(given):
            if k in by_name or k in ROS_BUILTIN_PARAMS or (nested_prefix and k.startswith(nested_prefix)):
                continue
            raise ConfigError(unknown(k) if unknown else
                              f"{self.get_name()}: unknown parameter {k!r}; valid parameters are: "
                              f"{', '.join(sorted(by_name))}")
        typed: dict[str, Param | None] = {k: by_name.get(k) or (nested(k) if nested else None)
                                          for k in given if k not in ROS_BUILTIN_PARAMS}
        for k, p in typed.items():  # validate and convert before rclpy sees the value
            if p is not None:
                overrides[k] = _typed(k, p, p.plain(p.parse(f"{section}.{k}", given[k])))
        values: dict[str, Any] = {}
        for p in params:
            default = (defaults or {}).get(p.name, p.plain(p.default))
            if p.name not in given and default is None:
                continue  # no value to declare (e.g. a fault's end_s): the core's default applies
            self._schema[p.name] = (f"{section}.{p.name}", p)
            if isinstance(default, list) and not default:
                # rclpy cannot infer an array type from []: declare the type (the given value, if any)
                param = self.declare_parameter(p.name, Parameter.Type(_ROS_TYPES[p.kind]), descriptor(p))
                values[p.name] = [] if param.value is None else plain(param.value)
                continue
            values[p.name] = plain(self.declare_parameter(p.name, default, descriptor(p)).value)
        self._frozen = bool(values.get(FROZEN_PARAMS, False))
        self.diagnostics_publisher()  # at start-up: a writer created later could lose its first status
        for k, p in typed.items():
            if k in by_name:
                continue
            desc = descriptor(p, k) if p is not None else ParameterDescriptor(
                name=k, description="nested parameter (docs/parameters.md)", read_only=True, dynamic_typing=True)
            if p is not None:
                self._schema[k] = (f"{section}.{k}", p)
            values[k] = plain(self.declare_parameter(k, overrides[k].value, desc).value)
        if "parameter_requests_per_s" in values and getattr(self, "parameter_limit", None) is None:
            self.parameter_limit = ParameterRequestLimit(self, values["parameter_requests_per_s"])
        return values

    def set_parameters_atomically(self, parameter_list: list[Parameter]) -> SetParametersResult:
        if getattr(self, "_frozen", False):
            names = ", ".join(prm.name for prm in parameter_list)
            reason = (f"{self.get_name()}: parameters are frozen for this run ({FROZEN_PARAMS}: heli run "
                      f"--frozen-params); {names} not changed")
            for prm in parameter_list:
                self._parameter_event(prm.name, self._current(prm.name), plain(prm.value), accepted=False,
                                      reason=reason)
            self.get_logger().warning(f"refused parameter change: {reason}", throttle_duration_sec=2.0)
            return SetParametersResult(successful=False, reason=reason)
        checked = []
        for prm in parameter_list:
            entry = getattr(self, "_schema", {}).get(prm.name)
            if prm.name == "use_sim_time" and self.has_parameter(prm.name) and plain(prm.value) != plain(
                    self.get_parameter(prm.name).value):
                # the stamps of every message, status and bag record follow the clock chosen at start
                reason = (f"use_sim_time: expected no change while the node runs (set it at start-up), got "
                          f"{plain(prm.value)!r}")
                self.get_logger().warning(f"refused parameter change: {reason}")
                return SetParametersResult(successful=False, reason=reason)
            if entry is None:  # rclpy's own (start_type_description_service) or undeclared: rclpy answers
                checked.append(prm)
                continue
            key, p = entry
            value = plain(prm.value)
            if not p.tunable:
                reason = f"{key}: expected no change while the node runs (read-only: set it at start-up), got {value!r}"
            elif prm.type_ == Parameter.Type.NOT_SET:
                reason = f"{key}: expected {p.accepts()}, got no value (parameters cannot be undeclared)"
            else:
                try:
                    checked.append(_typed(prm.name, p, p.plain(p.parse(key, value))))
                    continue
                except ConfigError as exc:
                    reason = str(exc)
            self.get_logger().warning(f"refused parameter change: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        before = {prm.name: self._current(prm.name) for prm in checked}
        result = super().set_parameters_atomically(checked)
        if result.successful:
            for prm in checked:
                new = self._current(prm.name)
                if new != before[prm.name]:
                    self._parameter_event(prm.name, before[prm.name], new, accepted=True)
        return result

    def set_parameters(self, parameter_list: list[Parameter]) -> list[SetParametersResult]:
        return [self.set_parameters_atomically([p]) for p in parameter_list]

    # -- runtime changes are part of the result (docs/nodes.md, "Runtime parameter changes") --
    def _current(self, name: str) -> Any:
        return plain(self.get_parameter(name).value) if self.has_parameter(name) else None

    def sim_time_s(self) -> float | None:
        """The node's sim time, for the record of a runtime change: its clock when that is
        sim time (the newest sample's stamp, :class:`StampClock`), else None."""
        clock = self.get_clock()
        if clock.clock_type != ClockType.ROS_TIME or not clock.ros_time_is_active:
            return None
        return clock.now().nanoseconds * 1e-9

    def diagnostics_publisher(self):
        """The node's one ``/diagnostics`` writer (its status and its parameter changes)."""
        pub = getattr(self, "_diagnostics_pub", None)
        if pub is None:
            pub = self._diagnostics_pub = self.create_publisher(m.DiagnosticArray, tp.relative(tp.DIAGNOSTICS), QOS_STATUS)
        return pub

    def parameter_counters(self) -> dict[str, str]:
        """The status values that count the runtime changes (accepted, and refused frozen)."""
        counts = getattr(self, "_parameter_counts", Counter())
        return {"parameter_changes": str(counts["true"]), "parameter_changes_frozen": str(counts["false"])}

    def _parameter_event(self, name: str, old: Any, new: Any, *, accepted: bool, reason: str = "") -> None:
        """Record a runtime change (or, frozen, its refusal) and publish it at once as a
        :data:`heli_2dof.ros.topics.PARAMETER_CHANGE` status: heli run reports it in the
        run's result, and the bag keeps it for ``heli analyze``."""
        counts = self.__dict__.setdefault("_parameter_counts", Counter())
        flag = "true" if accepted else "false"
        counts[flag] += 1
        t = self.sim_time_s()
        event = {"node": self.get_name(), "parameter": name, "old": repr(old), "new": repr(new),
                 "t_s": "n/a" if t is None else f"{t:.6f}", "accepted": flag,
                 "seq": str(counts["true"] + counts["false"]), "reason": reason}
        text = tp.describe_parameter_change(event)
        if not self.context.ok():
            return
        st = m.diagnostic_status(tp.PARAMETER_CHANGE, m.WARN if accepted else m.ERROR, text, event)
        self.diagnostics_publisher().publish(m.diagnostic_array(self.get_clock().now().nanoseconds, [st]))
        if accepted:
            self.get_logger().warning(f"runtime parameter change: {text}", throttle_duration_sec=2.0)


#: The parameter that makes a node refuse every runtime change (``heli run --frozen-params``).
FROZEN_PARAMS = "frozen_params"


#: The parameter services of every rclpy node (rclpy.parameter_service.ParameterService).
PARAMETER_SERVICES = ("describe_parameters", "get_parameters", "get_parameter_types", "list_parameters",
                      "set_parameters", "set_parameters_atomically")


class ParameterRequestLimit:
    """A token bucket on a node's parameter services: at most ``rate`` requests per second of
    wall time, in bursts of up to ``rate``; a request beyond it is answered at once without
    running rclpy's handler (a set with ``successful: false`` and the reason, a get, describe
    or list with nothing) and counted.

    rclpy serves parameter requests on the node's executor, the loop's one thread: a flood
    of describe/list/set calls took the thread from the plant's step timer.  Refusing costs
    the take and the answer only, not the handler (the schema check of a set, the
    descriptors of a describe).  ``served`` and ``refused`` are reported in the node's status
    (``parameter_requests_served``, ``parameter_requests_refused``)."""

    def __init__(self, node: Node, rate: float, clock: Callable[[], float] = time.monotonic):
        self.node, self.rate, self.clock = node, float(rate), clock
        self.tokens = self.rate
        self._last = clock()
        self.served = 0
        self.refused = 0
        self._logged = -math.inf
        if self.rate <= 0:
            return
        for srv in node.services:  # (srv_name is the name as given: "<node>/describe_parameters")
            kind = srv.srv_name.rsplit("/", 1)[-1]
            if kind in PARAMETER_SERVICES and \
                    node.resolve_service_name(srv.srv_name) == node.resolve_service_name(f"~/{kind}"):
                srv.callback = self._wrap(srv.callback, kind)

    def admit(self) -> bool:
        """True if a request may be served now (and count it), else count a refusal."""
        now = self.clock()
        self.tokens = min(self.rate, self.tokens + (now - self._last) * self.rate)
        self._last = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            self.served += 1
            return True
        self.refused += 1
        if now - self._logged >= 2.0:
            self._logged = now
            self.node.get_logger().warning(
                f"refused parameter requests beyond parameter_requests_per_s = {self.rate:g} "
                f"({self.refused} refused so far)")
        return False

    def _wrap(self, handler, kind: str):
        reason = f"refused: more than parameter_requests_per_s = {self.rate:g} parameter requests per second"

        def limited(request, response):
            if self.admit():
                return handler(request, response)
            if kind == "set_parameters":
                response.results = [SetParametersResult(successful=False, reason=reason) for _ in request.parameters]
            elif kind == "set_parameters_atomically":
                response.result = SetParametersResult(successful=False, reason=reason)
            return response

        return limited

    def counters(self) -> dict[str, str]:
        return {"parameter_requests_served": str(self.served), "parameter_requests_refused": str(self.refused)}


class InputGuard:
    """Counts rejected input messages per topic and logs them at a throttled rate.

    The throttle is checked here, before the logger is called: a call of rclpy's logger with
    ``throttle_duration_sec`` costs about 230 us even when it logs nothing (it inspects the
    caller's frame), so a flood of rejected messages would cost the loop's thread about a
    millisecond per 2 ms period and keep a real-time loop from arming."""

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
    contract's own layout in place (:class:`heli_2dof.ros.messages.RawReader`, then
    ``values(ns, values)``, which applies the checks of ``parse``), anything else deserialised
    and given to ``parse``.  Either way a message is accepted or refused as ``parse`` would."""

    def __init__(self, msg_type, parse: Callable[[Any], Any], topic: str, values: Callable[[int, list[float]], Any]):
        from rclpy.serialization import deserialize_message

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


# --- guarded subscriptions, wall timers and the per-node /diagnostics status ---------------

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
    relative to the node's namespace (:func:`heli_2dof.ros.topics.contract_name`: a remapped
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
            from heli_2dof.ros.intra import routable

            routable(sub)
        holder["topic"] = tp.contract_name(sub.topic_name, self.node.get_namespace())
        self.topics.append(holder["topic"])
        return sub

    def counters(self) -> dict[str, int]:
        out = {counter_key(t): self.guard.rejected[t] for t in self.topics}
        out["rejected_total"] = sum(self.guard.rejected.values())
        return out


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
        self._handle = node.get_clock().handle
        self._ns = -1
        node._time_source.detach_node()  # noqa: SLF001 - rclpy 7.1 (pinned): destroys its /clock subscription only

    def stamp(self, ns: int) -> None:
        if ns != self._ns and ns >= 0:
            self._ns = ns
            DEFERRED.defer(self._set, ns)

    def _set(self, ns: int) -> None:
        # ROSClock.set_ros_time_override without rclpy.time.Time's checks (1.8 against 3.1 us)
        with self._handle:
            self._handle.set_ros_time_override(_rclpy.rcl_time_point_t(ns, ClockType.ROS_TIME))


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


SPIN_POLL_S = 0.05
#: The name of the signal that stopped this process's nodes (``SIGINT``), once one has.
STOPPED_BY: str | None = None
#: Benchmark hook (benchmarks/loop.py): ``HELI_EXECUTOR`` = events (the default) | single | multi.
EXECUTOR_ENV = "HELI_EXECUTOR"
EXECUTORS = ("single", "multi", "events")


DEFAULT_EXECUTOR = "events"


def executor_kind(kind: str | None = None) -> str:
    """``kind``, or ``HELI_EXECUTOR``, or the default, as :func:`make_executor` reads it."""
    import os

    return (kind if kind is not None else os.environ.get(EXECUTOR_ENV, "")).strip().lower() or DEFAULT_EXECUTOR


def make_executor(kind: str | None = None):
    """The executor of :func:`run_node`, chosen by ``HELI_EXECUTOR`` (or ``kind``).

    ``events`` (the default): ``rclpy.experimental.EventsExecutor``, about twice the
    throughput of the others in lockstep and a tenth of their real-time latency on this
    machine (benchmarks/loop.py); ``single``: ``SingleThreadedExecutor``; ``multi``:
    ``MultiThreadedExecutor``.  An unknown value raises ``ValueError``."""
    kind = executor_kind(kind)
    if kind == "single":
        return SingleThreadedExecutor()
    if kind == "multi":
        from rclpy.executors import MultiThreadedExecutor

        return MultiThreadedExecutor()
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    raise ValueError(f"{EXECUTOR_ENV}={kind!r}: expected one of {'|'.join(EXECUTORS)}")


def run_node(factory: Callable[[], Node], args: list[str] | None = None, restore_signals: bool = True) -> int:
    """Jazzy ``main``: init, build, spin; Ctrl-C / SIGTERM end it cleanly; bad params exit 2.

    One node on its own executor: :func:`run_nodes` with one factory (the component
    container, :mod:`heli_2dof.ros.container`, passes several).
    """
    return run_nodes([factory], args, restore_signals=restore_signals)


def run_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
              on_built: Callable[[list[Node]], Callable[[], None] | None] | None = None,
              restore_signals: bool = True) -> int:
    """Init, build every node, spin them all on one executor; exit status as :func:`run_node`.

    A :class:`HeliInputError` raised while building a node (an invalid parameter) is
    printed as one line naming the parameter, and the process exits with status 2; so is a
    ``--params-file`` that gives a key twice (:func:`heli_2dof.sim.config.check_params_file`).
    ``on_built(nodes)`` runs once every node exists, before spinning (the real-time settings
    of :mod:`heli_2dof.ros.rt`); a :class:`HeliInputError` from it is bad input too.  What it
    returns, if callable, runs after the nodes have closed and before they are destroyed
    (the container's intra-process routes, :mod:`heli_2dof.ros.intra`).

    Signals: rclpy's own handlers shut the context down from another thread, which can lose
    a message the executor has taken but not yet handed to its callback, and can surface as
    ``RCLError: the given context is not valid`` (ros2/rclpy#398).  So rclpy installs none
    here: SIGINT, SIGTERM and SIGHUP (``heli_common.interrupts.STOP_SIGNALS``) only set a flag, the executor spins in ``SPIN_POLL_S`` slices
    and stops after the slice in which the flag was set; each ``node.close()`` (if any) then
    runs before the nodes are destroyed.  Further signals during the close are counted and
    ignored (``ros2 launch`` forwards a second SIGINT, and Ctrl-C at a terminal reaches the
    whole process group): the bag must still be closed, and the node exits 0.
    ``restore_signals=False`` (the console scripts) keeps ignoring them until the process
    exits: a signal after the restore would end Python with SIGINT's default action
    (status -2) instead of 0.
    """
    from rclpy.signals import SignalHandlerOptions

    from heli_2dof.sim.config import check_params_file

    args = list(args if args is not None else sys.argv)
    NODE_ARGS[:] = args
    try:
        for path in ros_args_params_files(args):  # rcl would take a repeated key silently
            check_params_file(path)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - e.g. an unparsable --params-file
        print(f"error: {str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__}", file=sys.stderr)
        return EXIT_BAD_INPUT
    stop: list[int] = []
    closed: set[int] = set()
    # The spin below runs in slices that end at a timeout, but rclpy's EventsExecutor honours
    # that timeout only when it runs out of work: a busy loop (lockstep) spun on, and Ctrl-C
    # was never acted on.  The signal completes the slice's future, which ends it at once.
    slice_end = Future()

    def on_signal(signum, _frame):
        global STOPPED_BY
        STOPPED_BY = STOPPED_BY or signal.Signals(signum).name  # what a node's close() reports
        stop.append(signum)  # a repeat while closing is ignored: close() must finish
        if not slice_end.done():
            slice_end.set_result(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in STOP_SIGNALS}
    nodes: list[Node] = []
    code = EXIT_OK
    undo = None
    try:
        try:
            for factory in factories:
                nodes.append(factory())
            if on_built is not None:
                undo = on_built(nodes)
        except (HeliInputError, ParameterException, RCLError) as exc:
            text = str(exc).strip().splitlines()
            print(f"error: {text[0] if text else exc.__class__.__name__}", file=sys.stderr)
            code = EXIT_BAD_INPUT
            return code
        except HeliRunError as exc:  # e.g. a real-time setting refused under rt_strict
            print(f"error: {exc}", file=sys.stderr)
            code = EXIT_FAILED
            return code
        try:
            executor = make_executor()
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            code = EXIT_BAD_INPUT
            return code
        for node in nodes:
            executor.add_node(node)
        # One slice runs every callback due within SPIN_POLL_S (or until a signal), then the
        # flag is checked: a call per callback (spin_once and rclpy.ok()) cost a tenth of the
        # loop's CPU at 1 kHz.
        while not stop and rclpy.ok():
            executor.spin_until_future_complete(slice_end, timeout_sec=SPIN_POLL_S)
        # Stopping.  The nodes close in order; a node with ``close_last`` (the recorder) closes
        # after the others and, while its ``linger()`` says so, keeps receiving first: the
        # final statuses of the other nodes and processes (the plant's heli/run) reach the bag.
        for node in nodes:
            if not getattr(node, "close_last", False):
                code = max(code, _close(node, closed))
        lingering = [n for n in nodes if hasattr(n, "linger")]
        while lingering and rclpy.ok() and any(n.linger() for n in lingering):
            executor.spin_once(timeout_sec=SPIN_POLL_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        try:
            for node in sorted(nodes, key=lambda n: bool(getattr(n, "close_last", False))):
                code = max(code, _close(node, closed))
            if callable(undo):
                undo()
            for node in nodes:
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            if restore_signals:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
    if code != EXIT_OK:
        return code
    return max((getattr(n, "exit_code", EXIT_OK) for n in nodes), default=EXIT_OK)


def _close(node: Node, closed: set[int]) -> int:
    """``node.close()`` once; EXIT_FAILED (and one line) if it raised, else EXIT_OK."""
    if id(node) in closed:
        return EXIT_OK
    closed.add(id(node))
    close = getattr(node, "close", None)
    if close is None:
        return EXIT_OK
    try:
        close()
    except Exception as exc:  # noqa: BLE001 - the other nodes must still close
        print(f"error: {node.get_name()}: close failed: {exc}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def node_main(factory: Callable[[], Node]) -> None:
    """Console-script entry point: one node, with its real-time settings (heli_2dof.ros.rt)."""
    from heli_2dof.ros import rt

    exit_now(run_nodes([factory], on_built=rt.apply_to_process, restore_signals=False))


def exit_now(code: int) -> None:
    """End a node process once :func:`run_nodes` has closed its nodes and shut rclpy down.

    The DDS participant is destroyed explicitly (its shared-memory segments are removed and
    its peers told), stdout and stderr are flushed, and the process ends with ``os._exit``.
    Interpreter finalisation is skipped on purpose: with the compiled kernels loaded it takes
    0.3 s on an idle 2-core machine and several seconds on a loaded one (LLVM's teardown and
    the module teardown), long enough for a supervisor's stop timeout to expire after a clean
    close.  Nothing of a node's work is left to finalisation: the bag is closed in
    ``close()``.  The stop signals are ignored from here on, so a repeated Ctrl-C cannot
    turn a clean exit into status -2."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    try:
        rclpy.get_default_context().destroy()
    except Exception:  # noqa: BLE001 - exiting: the status is what matters
        pass
    exit_flushed(code)
