"""What every heli_2dof node shares: parameter declaration, input guards, QoS, ``main``.

Nodes are thin: a callback converts a message (:mod:`heli_2dof.ros.messages`), calls the core
and publishes.  Validation of parameter values is done by the same core functions that
``heli sim`` uses (``plant_from_config``, ``adaptive_from_config``, ...), so a bad value
gives the same one-line message in both.
"""

from __future__ import annotations

import array
import math
import signal
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from heli_2dof.ros import messages as m
from heli_2dof.ros import topics as tp
from heli_common.errors import ConfigError, HeliInputError, HeliRunError
from heli_2dof.ros.topics import JOINT_NAMES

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

#: Parameters every node may carry that the core does not know.
ROS_BUILTIN_PARAMS = ("use_sim_time", "start_type_description_service")

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
RCLError = _rclpy.RCLError


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter: its default, what it means and its accepted range.

    ``low``/``high`` become a ``FloatingPointRange`` for scalar doubles; for arrays and
    other types ``constraints`` says in words what is accepted.  Values are always checked
    by the core validators too, which accept ints for doubles (``dynamic_typing``).
    """

    name: str
    default: Any
    description: str
    read_only: bool = False
    low: float | None = None
    high: float | None = None
    constraints: str = ""

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(name=self.name, description=self.description, read_only=self.read_only,
                                dynamic_typing=True, additional_constraints=self.constraints)
        if (self.low is not None or self.high is not None) and isinstance(self.default, float):
            d.floating_point_range = [FloatingPointRange(
                from_value=-math.inf if self.low is None else float(self.low),
                to_value=math.inf if self.high is None else float(self.high), step=0.0)]
        return d


def plain(value: Any) -> Any:
    """A parameter value as plain Python (``array.array`` -> list)."""
    if isinstance(value, (array.array, np.ndarray, tuple)):
        return list(value)
    return value


def declare(node: Node, specs: Sequence[ParamSpec], *, dynamic_prefixes: Iterable[str] = ()) -> dict[str, Any]:
    """Declare ``specs`` on ``node`` and return ``{name: value}`` of every declared parameter.

    Parameters given in the params file that are neither declared nor under one of
    ``dynamic_prefixes`` (e.g. ``faults.`` for nested fault parameters) are rejected with a
    :class:`ConfigError` naming the key and the valid keys.  Parameters under a dynamic
    prefix are declared from the file with a generic descriptor.
    """
    names = {s.name for s in specs}
    prefixes = tuple(dynamic_prefixes)
    overrides = dict(getattr(node, "_parameter_overrides", {}))
    unknown = sorted(k for k in overrides if k not in names and k not in ROS_BUILTIN_PARAMS and not k.startswith(prefixes))
    if unknown:
        raise ConfigError(
            f"{node.get_name()}: unknown parameter {unknown[0]!r}; valid parameters are: {', '.join(sorted(names))}")
    values = {}
    for s in specs:
        values[s.name] = plain(node.declare_parameter(s.name, s.default, s.descriptor()).value)
    for k in sorted(overrides):
        if k.startswith(prefixes) and k not in names:
            desc = ParameterDescriptor(name=k, description="nested parameter (see docs/nodes.md)", read_only=True, dynamic_typing=True)
            values[k] = plain(node.declare_parameter(k, overrides[k].value, desc).value)
    return values


class InputGuard:
    """Counts rejected input messages per topic and logs them at a throttled rate."""

    def __init__(self, node: Node, throttle_s: float = 2.0):
        self.node, self.throttle_s = node, throttle_s
        self.rejected: Counter[str] = Counter()

    def reject(self, topic: str, reason: str) -> None:
        self.rejected[topic] += 1
        self.node.get_logger().warning(
            f"rejected a message on {topic}: {reason} ({self.rejected[topic]} rejected so far)",
            throttle_duration_sec=self.throttle_s)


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


def all_finite(*arrays) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(a, dtype=float)))) for a in arrays)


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


SPIN_POLL_S = 0.05
#: Benchmark hook (benchmarks/loop.py): ``HELI_EXECUTOR`` = single (the default) | multi | events.
EXECUTOR_ENV = "HELI_EXECUTOR"
EXECUTORS = ("single", "multi", "events")


DEFAULT_EXECUTOR = "events"


def make_executor(kind: str | None = None):
    """The executor of :func:`run_node`, chosen by ``HELI_EXECUTOR`` (or ``kind``).

    ``events`` (the default): ``rclpy.experimental.EventsExecutor``, about twice the
    throughput of the others in lockstep and a tenth of their real-time latency on this
    machine (benchmarks/loop.py); ``single``: ``SingleThreadedExecutor``; ``multi``:
    ``MultiThreadedExecutor``.  An unknown value raises ``ValueError``."""
    import os

    kind = (kind if kind is not None else os.environ.get(EXECUTOR_ENV, "")).strip().lower() or DEFAULT_EXECUTOR
    if kind == "single":
        return SingleThreadedExecutor()
    if kind == "multi":
        from rclpy.executors import MultiThreadedExecutor

        return MultiThreadedExecutor()
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    raise ValueError(f"{EXECUTOR_ENV}={kind!r}: expected one of {'|'.join(EXECUTORS)}")


def run_node(factory: Callable[[], Node], args: list[str] | None = None) -> int:
    """Jazzy ``main``: init, build, spin; Ctrl-C / SIGTERM end it cleanly; bad params exit 2.

    One node on its own executor: :func:`run_nodes` with one factory (the component
    container, :mod:`heli_2dof.ros.container`, passes several).
    """
    return run_nodes([factory], args)


def run_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
              on_built: Callable[[list[Node]], None] | None = None, restore_signals: bool = True) -> int:
    """Init, build every node, spin them all on one executor; exit status as :func:`run_node`.

    A :class:`HeliInputError` raised while building a node (an invalid parameter) is
    printed as one line naming the parameter, and the process exits with status 2.
    ``on_built(nodes)`` runs once every node exists, before spinning (the real-time settings
    of :mod:`heli_2dof.ros.rt`); a :class:`HeliInputError` from it is bad input too.

    Signals: rclpy's own handlers shut the context down from another thread, which can lose
    a message the executor has taken but not yet handed to its callback, and can surface as
    ``RCLError: the given context is not valid`` (ros2/rclpy#398).  So rclpy installs none
    here: SIGINT and SIGTERM only set a flag, the executor spins in ``SPIN_POLL_S`` slices
    and stops between callbacks when the flag is set; each ``node.close()`` (if any) then
    runs before the nodes are destroyed.  Further signals during the close are counted and
    ignored (``ros2 launch`` forwards a second SIGINT, and Ctrl-C at a terminal reaches the
    whole process group): the bag must still be closed, and the node exits 0.
    ``restore_signals=False`` (the console scripts) keeps ignoring them until the process
    exits: a signal after the restore would end Python with SIGINT's default action
    (status -2) instead of 0.
    """
    from rclpy.signals import SignalHandlerOptions

    try:
        rclpy.init(args=args if args is not None else sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - e.g. an unparsable --params-file
        print(f"error: {str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__}", file=sys.stderr)
        return EXIT_BAD_INPUT
    stop: list[int] = []
    closed: set[int] = set()

    def on_signal(signum, _frame):
        stop.append(signum)  # a repeat while closing is ignored: close() must finish

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    nodes: list[Node] = []
    code = EXIT_OK
    try:
        try:
            for factory in factories:
                nodes.append(factory())
            if on_built is not None:
                on_built(nodes)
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
        while not stop and rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_POLL_S)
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

    exit_quietly(run_nodes([factory], on_built=rt.apply_to_process, restore_signals=False))


def exit_quietly(code: int) -> None:
    """``sys.exit(code)`` with SIGINT and SIGTERM ignored from here on.

    At interpreter finalisation Python resets the signals it handles to their default action,
    so a repeated Ctrl-C while the DDS participant is torn down would end the process with
    status -2 after a clean close; ignored signals stay ignored."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    sys.exit(code)
