"""Running nodes: executors, signals, the close sequence and each node process's ``main``."""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable, Sequence

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from heli_2dof.contract.params import ros_args_params_files
from heli_2dof.ros import rt
from heli_2dof.ros.nodes.parameters import NODE_ARGS
from heli_2dof.sim.config import check_params_file
from heli_common.errors import ConfigError, HeliInputError, HeliRunError
from heli_common.exiting import exit_after, exit_flushed
from heli_common.interrupts import STOP_SIGNALS

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
#: rclpy's error from its C layer; rclpy exports no public name for it.
RCLError = _rclpy.RCLError


SPIN_POLL_S = 0.05
#: How long a stopping process waits, at most, for its readers to acknowledge its messages [s].
ACK_WAIT_S = 3.0
#: How long a node process's DDS teardown may take, at most, once its nodes have closed and
#: its readers have acknowledged (:func:`heli_common.exiting.exit_after`) [s].
TEARDOWN_S = 5.0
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


def drain(node: Node, subscriptions: Sequence[tuple[object, str]]) -> None:
    """Hand each subscription's callback what DDS has delivered to it but the executor has not
    taken: a node's ``close()`` calls it, so that what its readers acknowledged is not lost
    when the node stops behind its publishers.  ``subscriptions`` are ``(subscription,
    name)`` pairs; a parked one (composed with its publishers, :mod:`heli_2dof.ros.intra`) is
    skipped: its DDS copies are of messages it has been handed already."""
    for sub, name in subscriptions:
        if getattr(sub, "heli_parked", False):
            continue
        try:
            with sub.handle:
                while True:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                    if taken is None:
                        break
                    sub.callback(taken[0])
        except Exception as exc:  # noqa: BLE001 - a destroyed handle or context: nothing to drain
            node.get_logger().debug(f"drain {name}: {exc}")


def run_node(factory: Callable[[], Node], args: list[str] | None = None, restore_signals: bool = True) -> int:
    """Jazzy ``main``: init, build, spin; Ctrl-C / SIGTERM end it cleanly; bad params exit 2.

    One node on its own executor: :func:`run_nodes` with one factory (the component
    container, :mod:`heli_2dof.ros.container`, passes several).
    """
    return run_nodes([factory], args, restore_signals=restore_signals)


def run_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
              on_built: Callable[[list[Node]], Callable[[], None] | None] | None = None,
              restore_signals: bool = True, bound_exit: bool = False) -> int:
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

    ``bound_exit=True`` (the console scripts, which exit once this returns): once the nodes
    have closed, the rest of the process's life is bounded by ``ACK_WAIT_S + TEARDOWN_S``
    (:func:`heli_common.exiting.exit_after`, with the exit status already known).  Fast DDS
    can livelock in a participant's teardown while a peer's endpoints are being removed (its
    listener reset waits, spinning, on a discovery callback that waits for the lock it
    spins on); the process then holds the GIL in that call and no Python code runs again.
    What the nodes wrote is closed by then: the bound ends the process with its status
    instead of hanging it.
    """
    args = list(args if args is not None else sys.argv)
    code = _init(args)
    if code != EXIT_OK:
        return code
    stop = _StopFlag()
    previous = {sig: signal.signal(sig, stop.on_signal) for sig in STOP_SIGNALS}
    nodes: list[Node] = []
    closed: set[int] = set()
    undo = None
    try:
        code, undo = _build(factories, on_built, nodes)
        if code != EXIT_OK:
            return code
        try:
            executor = make_executor()
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            code = EXIT_BAD_INPUT
            return code
        for node in nodes:
            executor.add_node(node)
        _spin(executor, stop)
        code = _stop(executor, nodes, closed, code)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        code = _shut_down(nodes, closed, undo, code, previous if restore_signals else {}, bound_exit)
    return _exit_status(code, nodes)


def _exit_status(code: int, nodes: Sequence[Node]) -> int:
    """The process's exit status: ``code`` if it is a failure, else the worst of the nodes'
    own ``exit_code`` (a recorder that could not write its bag)."""
    if code != EXIT_OK:
        return code
    return max((getattr(n, "exit_code", EXIT_OK) for n in nodes), default=EXIT_OK)


def _init(args: list[str]) -> int:
    """Check the ``--params-file`` s and init rclpy without its signal handlers; EXIT_BAD_INPUT
    (and one line) for a file that rcl or the project refuses."""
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
    return EXIT_OK


class _StopFlag:
    """What the stop signals set: the signals received, and the future that ends a spin slice.

    The spin runs in slices that end at a timeout, but rclpy's EventsExecutor honours that
    timeout only when it runs out of work: a busy loop (lockstep) spun on, and Ctrl-C was
    never acted on.  The signal completes the slice's future, which ends it at once."""

    def __init__(self) -> None:
        self.signals: list[int] = []
        self.slice_end = Future()

    def on_signal(self, signum, _frame) -> None:
        global STOPPED_BY
        STOPPED_BY = STOPPED_BY or signal.Signals(signum).name  # what a node's close() reports
        self.signals.append(signum)  # a repeat while closing is ignored: close() must finish
        if not self.slice_end.done():
            self.slice_end.set_result(signum)


def _build(factories: Sequence[Callable[[], Node]], on_built, nodes: list[Node]) -> tuple[int, object]:
    """Build every node into ``nodes``, then run ``on_built``; ``(exit status, what on_built
    returned)``, with one line for a node that refuses its input (2) or its run (1)."""
    try:
        for factory in factories:
            nodes.append(factory())
        undo = on_built(nodes) if on_built is not None else None
    except (HeliInputError, ParameterException, RCLError) as exc:
        text = str(exc).strip().splitlines()
        print(f"error: {text[0] if text else exc.__class__.__name__}", file=sys.stderr)
        return EXIT_BAD_INPUT, None
    except HeliRunError as exc:  # e.g. a real-time setting refused under rt_strict
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED, None
    return EXIT_OK, undo


def _spin(executor, stop: _StopFlag) -> None:
    """Spin until a stop signal or the context's shutdown.

    One slice runs every callback due within SPIN_POLL_S (or until a signal), then the flag
    is checked: a call per callback (spin_once and rclpy.ok()) cost a tenth of the loop's CPU
    at 1 kHz."""
    while not stop.signals and rclpy.ok():
        executor.spin_until_future_complete(stop.slice_end, timeout_sec=SPIN_POLL_S)


def _stop(executor, nodes: list[Node], closed: set[int], code: int) -> int:
    """Close the nodes in order; a node with ``close_last`` (the recorder) closes after the
    others and, while its ``linger()`` says so, keeps receiving first: the final statuses of
    the other nodes and processes (the plant's heli/run) reach the bag."""
    for node in nodes:
        if not getattr(node, "close_last", False):
            code = max(code, _close(node, closed))
    lingering = [n for n in nodes if hasattr(n, "linger")]
    while lingering and rclpy.ok() and any(n.linger() for n in lingering):
        executor.spin_once(timeout_sec=SPIN_POLL_S)
    return code


def _shut_down(nodes: list[Node], closed: set[int], undo, code: int, previous: dict, bound_exit: bool = False) -> int:
    """Close what is not closed yet (``close_last`` nodes last), undo ``on_built``'s work,
    destroy the nodes, shut rclpy down and restore the ``previous`` signal handlers;
    ``bound_exit``: see :func:`run_nodes`."""
    try:
        for node in sorted(nodes, key=lambda n: bool(getattr(n, "close_last", False))):
            code = max(code, _close(node, closed))
        if callable(undo):
            undo()
        if bound_exit:
            exit_after(_exit_status(code, nodes), ACK_WAIT_S + TEARDOWN_S)
        await_acks(nodes, ACK_WAIT_S)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return code


def await_acks(nodes: Sequence[Node], timeout_s: float) -> None:
    """Wait, at most ``timeout_s`` in all, until every reader has acknowledged what the nodes'
    publishers sent: a node destroyed earlier takes its unacknowledged messages with it, and a
    reader behind it (the recorder, the live view) would lose the run's last samples.  A reader
    that does not acknowledge (a stopped process) costs the bound, no more."""
    from rclpy.duration import Duration

    deadline = time.monotonic() + timeout_s
    for node in nodes:
        for pub in list(node.publishers):
            left = deadline - time.monotonic()
            if left <= 0:
                return
            try:
                pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
            except Exception:  # noqa: BLE001 - a context shut down already: nothing more will be sent
                return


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
    exit_now(run_nodes([factory], on_built=rt.apply_to_process, restore_signals=False, bound_exit=True))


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
