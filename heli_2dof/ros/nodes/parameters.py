"""Node parameters from the schema: descriptors, :class:`SchemaNode`, the request limit.

Parameters are declared from the node section's schema (:mod:`heli_2dof.contract.params`),
whose validators are those of the core functions that ``heli sim`` uses
(``plant_from_config``, ``adaptive_from_config``, ...), so a bad value gives the same
one-line message in both, at start-up and at run time.
"""

from __future__ import annotations

import array
import math
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter

from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_2dof.contract.params import ROS_BUILTIN_PARAMS, check_params_files, ros_args_params_files
from heli_2dof.ros.nodes.qos import QOS_STATUS
from heli_common.errors import ConfigError
from heli_common.schema import BOOL, CHOICE, FLOAT, FLOATS, INT, INTS, STR, STRS, Param

#: The command line :func:`heli_2dof.ros.nodes.spin.run_nodes` gave rclpy: a schema node given ``--params-file`` s that
#: finds no section for itself in them refuses to start (:func:`heli_2dof.contract.params.check_params_files`).
NODE_ARGS: list[str] = []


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


def overrides(node: Node) -> dict[str, Parameter]:
    """The node's parameter overrides (``--ros-args -p``, ``--params-file``, ``parameter_overrides``),
    by name; :meth:`SchemaNode.declare_schema` replaces a value by its checked, typed form.
    rclpy has no public accessor for them: this reads ``Node._parameter_overrides``."""
    return node._parameter_overrides  # noqa: SLF001 - no public accessor in rclpy


def given_values(node: Node) -> dict[str, Any]:
    """The values of :func:`overrides`, as plain Python values."""
    return {k: plain(v.value) for k, v in overrides(node).items()}


class SchemaNode(Node):
    """A node whose parameters come from a schema (:mod:`heli_2dof.contract.params`).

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
        overridden = overrides(self)
        given = given_values(self)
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
                overridden[k] = _typed(k, p, p.plain(p.parse(f"{section}.{k}", given[k])))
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
            values[k] = plain(self.declare_parameter(k, overridden[k].value, desc).value)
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
        :data:`heli_2dof.contract.topics.PARAMETER_CHANGE` status: heli run reports it in the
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
