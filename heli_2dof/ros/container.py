"""``heli_container``: several heli_2dof nodes in one process, on one executor.

Like ``rclcpp_components``' component container: the nodes keep their names, parameters
(each reads its own ``<node>: ros__parameters`` section of the same ``--params-file``),
topics and services, but share one process, one DDS participant and one
``EventsExecutor`` thread.  A message from one composed node to another is handed over
in-process (:mod:`heli_2dof.ros.intra`; every message is still written to DDS for the
recorder and other processes); ``--no-intra-process`` sends it through DDS instead, which
still saves the process switch of a hop between processes (benchmarks/loop.py measures the
loop both ways; docs/nodes.md quotes its figures).

    heli_container --nodes plant_sim,reference,fault_injector,adaptive_controller \\
        --ros-args --params-file config/realtime.yaml

Every node still runs alone with ``ros2 run heli_2dof <node>``; ``heli run`` composes the
critical path (plant_sim, reference, fault_injector, the controller) by default and keeps
the recorder in its own process, off the loop's thread (``heli run --compose``).

The real-time settings of :mod:`heli_2dof.ros.rt` are process-wide here: the strictest of
the composed nodes' settings applies to the whole container (docs/nodes.md, "Real time").
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # rclpy is imported by the nodes (docs/design.md)
    from rclpy.node import Node

#: The executables that can be composed, and how each is built.
COMPONENTS: dict[str, str] = {
    "plant_sim": "heli_2dof.ros.nodes.plant_sim:PlantSim",
    "rig_driver": "heli_2dof.ros.nodes.rig_driver:RigDriver",
    "reference": "heli_2dof.ros.nodes.reference:ReferenceNode",
    "fault_injector": "heli_2dof.ros.nodes.fault_injector:FaultInjectorNode",
    "adaptive_controller": "heli_2dof.ros.nodes.controllers:adaptive_node",
    "lqr_controller": "heli_2dof.ros.nodes.controllers:lqr_node",
    "recorder": "heli_2dof.ros.nodes.recorder:Recorder",
}
#: The critical path plant -> controller -> fault_injector -> plant, plus the reference.
LOOP_NODES = ("plant_sim", "reference", "fault_injector")
EXECUTABLE = "heli_container"
#: Without --nodes: the loop with the adaptive controller (the recorder stays separate).
DEFAULT_NODES = (*LOOP_NODES, "adaptive_controller")


def factory(name: str) -> Callable[[], Node]:
    """The constructor of component ``name``; ``ValueError`` naming the accepted ones."""
    import importlib

    if name not in COMPONENTS:
        raise ValueError(f"--nodes: unknown node {name!r}; accepted: {', '.join(COMPONENTS)}")
    module, attr = COMPONENTS[name].split(":")
    return getattr(importlib.import_module(module), attr)


def parse_nodes(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ValueError("--nodes: expected a comma-separated list of node names, got an empty list")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"--nodes: {dup[0]!r} is listed twice")
    for pair in (("adaptive_controller", "lqr_controller"), ("plant_sim", "rig_driver")):
        if pair[0] in names and pair[1] in names:
            role = "answer" if pair[0] == "adaptive_controller" else "publish"
            raise ValueError(f"--nodes: {pair[0]} and {pair[1]} both {role} heli/joint_states; compose one of them")
    for n in names:
        factory(n)  # unknown names fail here, before rclpy starts
    return names


def main(argv: list[str] | None = None, bound_exit: bool = False) -> int:
    """Console script ``heli_container``; exit status as a single node's (0, 1, 2).
    ``bound_exit``: as :func:`heli_2dof.ros.nodes.spin.run_nodes`' (the console script, which
    exits when this returns)."""
    from heli_2dof.ros import rt
    from heli_2dof.ros.nodes.spin import EXIT_BAD_INPUT, run_nodes

    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args: list[str] = []
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], argv[i:]
    ap = argparse.ArgumentParser(prog=EXECUTABLE, description=__doc__.split("\n\n")[0])
    ap.add_argument("--nodes", default=",".join(DEFAULT_NODES),
                    help=f"comma-separated node names to compose: {', '.join(COMPONENTS)} "
                         f"(default: {','.join(DEFAULT_NODES)})")
    ap.add_argument("--no-intra-process", action="store_true",
                    help="messages between the composed nodes go through DDS (as between processes) "
                         "instead of being handed over in-process (heli_2dof.ros.intra)")
    args = ap.parse_args(argv)
    try:
        names = parse_nodes(args.nodes)
        intra = not args.no_intra_process and intra_process_enabled()
    except ValueError as exc:
        print(f"{EXECUTABLE}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    def on_built(nodes: list[Node]):
        share_clock(nodes)
        rt.apply_to_process(nodes)
        return intra_process(nodes) if intra else None

    return run_nodes([factory(n) for n in names], [EXECUTABLE, *ros_args], on_built=on_built,
                     restore_signals=False, bound_exit=bound_exit)


#: Benchmark hook (benchmarks/realtime.py, loop.py): ``HELI_INTRA_PROCESS=off`` is ``--no-intra-process``.
INTRA_PROCESS_ENV = "HELI_INTRA_PROCESS"


def intra_process_enabled() -> bool:
    """False when ``HELI_INTRA_PROCESS`` is off/0/false/no; ValueError for another value."""
    import os

    value = os.environ.get(INTRA_PROCESS_ENV, "").strip().lower()
    if value in ("", "on", "1", "true", "yes"):
        return True
    if value in ("off", "0", "false", "no"):
        return False
    raise ValueError(f"{INTRA_PROCESS_ENV}={value!r}: expected on or off")


def intra_process(nodes: list[Node]):
    """Route the messages between ``nodes`` in-process (:class:`heli_2dof.ros.intra.IntraProcess`);
    returns its ``close``, or None where the executor may run callbacks in parallel."""
    from heli_2dof.ros.intra import IntraProcess
    from heli_2dof.ros.nodes.spin import EXECUTOR_ENV, executor_kind

    log = nodes[0].get_logger()
    if executor_kind() == "multi":
        log.warning(f"{EXECUTOR_ENV}=multi runs callbacks in parallel: messages between the composed "
                    "nodes go through DDS")
        return None
    routes = IntraProcess(nodes)
    if routes.routes:
        log.info(f"intra-process: {', '.join(routes.routes)}")
    return routes.close


def share_clock(nodes: list[Node]) -> int:
    """One ``/clock`` subscription for the composed nodes that use sim time.

    rclpy gives every node its own TimeSource, so each sample's ``/clock`` was taken,
    converted and handled once per node (three times in heli run's container).  The first such node's TimeSource now sets the clocks of the others (rclpy's
    ``TimeSource.attach_clock``); each node still runs on sim time and keeps its
    ``use_sim_time`` parameter.  Setting ``use_sim_time`` of that first node at run time
    switches the clocks of all of them.  heli run's nodes have no such subscription: the loop
    nodes and the recorder take sim time from the stamps of their samples
    (:class:`heli_2dof.ros.nodes.status.StampClock`).  Returns the number of subscriptions
    removed."""
    # The nodes with a /clock subscription (a loop node's StampClock has none); rclpy has no
    # public accessor for a node's TimeSource.
    on_clock = [n for n in nodes if n._time_source._clock_sub is not None]  # noqa: SLF001
    first, *others = on_clock or [None]
    for node in others:
        node._time_source.detach_node()  # noqa: SLF001 - rclpy 7.1 (pinned): destroys its /clock subscription only
        first._time_source.attach_clock(node.get_clock())  # noqa: SLF001
    return len(others)


def console_main() -> None:
    from heli_2dof.ros.nodes.spin import exit_now

    exit_now(main(bound_exit=True))


if __name__ == "__main__":
    console_main()
