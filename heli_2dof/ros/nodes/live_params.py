"""The graph nodes' parameters on the live view's Foxglove WebSocket server (docs/nodes.md, "Live view").

The Foxglove parameter panel names a parameter ``/NODE.PARAMETER`` (``/adaptive_controller.k1``;
under a namespace ``/ns/adaptive_controller.k1``).  Every get and set goes to that node's own
parameter services through rclpy's :class:`~rclpy.parameter_client.AsyncParameterClient`, as
``ros2 param get`` / ``ros2 param set`` do: a set passes the node's own validation (its schema,
``--frozen-params``), is a runtime parameter change the run reports, and a refusal's reason comes
back to the clients as a Foxglove status message (level error) and in the live view's log.
A change of a served node's parameter, from anywhere, reaches the clients subscribed to it
(``/parameter_events``).

Threads: the SDK calls :class:`ParameterBridge` on its own threads.  A request is sent from there
(``call_async``), the node's executor takes the answer and completes the future, and the SDK's
thread waits for that future (:data:`CALL_WAIT_S`, :data:`CALL_ATTEMPTS`): the executor, which
forwards the topics, never waits for a parameter service.
"""

from __future__ import annotations

import threading
from typing import Any

from foxglove.websocket import Parameter, ParameterType, ServerListener, StatusLevel
from rcl_interfaces.msg import ParameterType as RosType
from rclpy.parameter import Parameter as RosParameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient

#: How long the SDK's thread waits for a node's parameter services to be there, and for one answer
#: of one of them (a safety net: a node that has not started, has gone or is busy), and how often a request is sent before the node is reported
#: as not answering (a first request can be lost while the service's response path is matched).
CALL_WAIT_S = 10.0
CALL_ATTEMPTS = 3


def split_name(name: str) -> tuple[str, str] | None:
    """``(node's full name, parameter)`` of ``/NODE.PARAMETER``; None for another form."""
    node, dot, param = name.partition(".")
    if not dot or not param or not node.startswith("/") or node.endswith("/"):
        return None
    return node, param


def to_foxglove(name: str, value) -> Parameter | None:
    """A Foxglove parameter of an ``rcl_interfaces/ParameterValue``; None when it is not set."""
    if value.type == RosType.PARAMETER_NOT_SET:
        return None
    native = parameter_value_to_python(value)
    if value.type == RosType.PARAMETER_BYTE_ARRAY:
        return Parameter(name, value=bytes(b[0] if isinstance(b, bytes) else b for b in native),
                         type=ParameterType.ByteArray)
    if value.type == RosType.PARAMETER_DOUBLE:
        return Parameter(name, value=float(native), type=ParameterType.Float64)
    if value.type == RosType.PARAMETER_DOUBLE_ARRAY:
        return Parameter(name, value=[float(v) for v in native], type=ParameterType.Float64Array)
    return Parameter(name, value=native if isinstance(native, (bool, int, str)) else list(native))


def to_ros(param: str, value: Any, ros_type: int | None) -> RosParameter:
    """The rclpy parameter that sets ``param`` to a client's ``value``, in the node's type where
    the wire cannot tell it (a whole number for a double, a list of them for a double array);
    ``ValueError`` for a value no ROS 2 parameter has.  A missing value (the protocol's unset) is
    passed on as not set: the node refuses it, parameters cannot be undeclared."""
    if value is None:
        return RosParameter(param, RosParameter.Type.NOT_SET)
    if ros_type == RosType.PARAMETER_DOUBLE and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    elif ros_type == RosType.PARAMETER_DOUBLE_ARRAY and isinstance(value, list) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        value = [float(v) for v in value]
    try:
        return RosParameter(param, value=value)
    except (TypeError, ValueError):
        raise ValueError(f"expected a ROS 2 parameter value (a bool, integer, double or string, or a list of one "
                         f"of these), got {value!r}") from None


class ParameterBridge(ServerListener):
    """The ServerListener part of the live view that serves ``nodes``' parameters.

    ``node``: the live view (its executor completes the service calls); ``nodes``: the node names
    in its namespace whose parameters are served; the others are not (their names are unknown to
    a get, and a set of one is refused with a status).  :attr:`server` is set once the server runs
    (for the status messages of refusals)."""

    def __init__(self, node, nodes: list[str]) -> None:
        ns = node.get_namespace().rstrip("/")
        self.node = node
        self.clients = {f"{ns}/{n}": AsyncParameterClient(node, n) for n in nodes}
        self.server = None
        self.sets = 0
        self.refused = 0
        from rcl_interfaces.msg import ParameterEvent
        from rclpy.qos import qos_profile_parameter_events

        self._events = node.create_subscription(ParameterEvent, "/parameter_events", self._on_event,
                                                qos_profile_parameter_events)

    def _on_event(self, event) -> None:
        """A served node's parameter changed (from this panel, ``ros2 param set`` or any other
        client): its new value goes to the clients subscribed to it (the SDK queues it; the
        executor does not wait)."""
        if event.node not in self.clients or self.server is None:
            return
        changed = [to_foxglove(f"{event.node}.{p.name}", p.value) for p in (*event.new_parameters,
                                                                           *event.changed_parameters)]
        changed = [p for p in changed if p is not None]
        if changed:
            self.server.publish_parameter_values(changed)

    # -- the service calls ------------------------------------------------------------------
    def _answer(self, call):
        """The result of ``call()`` (a service future), waited for on the calling (the SDK's)
        thread; None when no answer came in :data:`CALL_ATTEMPTS` attempts."""
        for _ in range(CALL_ATTEMPTS):
            future = call()
            done = threading.Event()
            future.add_done_callback(lambda _f: done.set())
            if done.wait(CALL_WAIT_S) and future.result() is not None:
                return future.result()
            future.cancel()
        return None

    def _values(self, full: str, names: list[str] | None) -> dict[str, Any]:
        """``{parameter: rcl ParameterValue}`` of node ``full`` (every parameter when ``names`` is
        None); empty when the node is not there or does not answer."""
        client = self.clients[full]
        if not client.services_are_ready() and not client.wait_for_services(timeout_sec=CALL_WAIT_S):
            return {}
        if names is None:
            listed = self._answer(lambda: client.list_parameters())
            if listed is None:
                return {}
            names = sorted(listed.result.names)
        if not names:
            return {}
        got = self._answer(lambda: client.get_parameters(names))
        return {} if got is None else dict(zip(names, got.values))

    def _report(self, text: str) -> None:
        self.refused += 1
        self.node.get_logger().warning(f"parameter panel: {text}")
        if self.server is not None:
            self.server.publish_status(text, StatusLevel.Error)

    # -- the SDK's ServerListener methods -----------------------------------------------------
    def on_get_parameters(self, client, param_names: list[str], request_id: str | None = None) -> list:
        """The requested parameters (all of the served nodes' for an empty list) that exist."""
        wanted: dict[str, list[str] | None] = {}
        if not param_names:
            wanted = {full: None for full in self.clients}
        for name in param_names:
            parts = split_name(name)
            if parts is not None and parts[0] in self.clients:
                listed = wanted.setdefault(parts[0], [])
                if listed is not None:
                    listed.append(parts[1])
        out = []
        for full, names in wanted.items():
            for param, value in self._values(full, names).items():
                p = to_foxglove(f"{full}.{param}", value)
                if p is not None:
                    out.append(p)
        return out

    def on_set_parameters(self, client, parameters: list, request_id: str | None = None) -> list:
        """Each parameter set on its node (one request each, as ``ros2 param set``); the values
        the nodes then have are the answer, and each refusal is reported with the node's reason."""
        by_node: dict[str, list] = {}
        for p in parameters:
            parts = split_name(p.name)
            if parts is None or parts[0] not in self.clients:
                self._report(f"{p.name}: not a parameter of the graph's nodes (served: "
                             f"{', '.join(sorted(self.clients))}, as /NODE.PARAMETER)")
                continue
            by_node.setdefault(parts[0], []).append((parts[1], p.get_value()))
        out = []
        for full, items in by_node.items():
            names = [param for param, _ in items]
            current = self._values(full, names)
            if not current:
                self._report(f"{full}: the node does not answer its parameter services; {', '.join(names)} not set")
                continue
            for param, value in items:
                try:
                    ros = to_ros(param, value, current[param].type if param in current else None)
                except ValueError as exc:
                    self._report(f"{full}.{param}: {exc}")
                    continue
                answer = self._answer(lambda: self.clients[full].set_parameters([ros]))
                if answer is None:
                    self._report(f"{full}: no answer to setting {param}; its value is as the panel shows it")
                elif not answer.results[0].successful:
                    self._report(f"{full}.{param} not set: {answer.results[0].reason}")
                else:
                    self.sets += 1
            for param, value in self._values(full, names).items():
                p = to_foxglove(f"{full}.{param}", value)
                if p is not None:
                    out.append(p)
        return out
