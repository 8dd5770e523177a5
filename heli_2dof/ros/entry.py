"""The console scripts of the node executables: ``--help``, and a signal while starting.

``ros2 run heli_2dof <exe>`` (and ``heli run``, the launch file) start these functions, one per
executable of :data:`heli_2dof.registry.EXECUTABLES`.  Each one, before the node's module is
imported:

* answers ``-h`` / ``--help`` (before any ``--ros-args``) with the node's usage and its
  parameters from the one schema (:mod:`heli_2dof.contract.params`), exit status 0, no DDS started;
* turns SIGINT, SIGTERM and SIGHUP that arrive while the node's module is still importing
  (rclpy, numpy and the compiled kernels take seconds on a loaded machine) into one line and
  exit status 128 + the signal, instead of a ``KeyboardInterrupt`` traceback.  Once the node
  runs, :func:`heli_2dof.ros.nodes.spin.run_nodes` has its own handlers.

This module imports neither rclpy nor the node modules at import time.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys

from heli_2dof.registry import EXECUTABLES

STARTING_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def own_args(argv: list[str]) -> list[str]:
    """The arguments before ``--ros-args`` (the ROS arguments are rcl's)."""
    return argv[: argv.index("--ros-args")] if "--ros-args" in argv else list(argv)


def usage(exe: str) -> str:
    """The ``--help`` text of a node executable: how to start it and its parameters."""
    from heli_2dof.contract.params import ROS_BUILTIN_PARAMS, SCHEMAS

    lines = [f"usage: ros2 run heli_2dof {exe} [--ros-args [-r __ns:=NS] [-p NAME:=VALUE ...] "
             "[--params-file FILE ...]]", ""]
    s = SCHEMAS.get(exe)
    if s is None:
        return "\n".join(lines + ["The node's topics and services: docs/nodes.md."]) + "\n"
    if s.description:
        lines += [s.description, ""]
    lines.append(f"Parameters (section {exe}: ros__parameters: of a --params-file; docs/parameters.md):")
    for p in s.flat():
        unit = f" [{p.unit}]" if p.unit else ""
        lines.append(f"  {p.name}{unit}: {p.accepts()}; default {p.default_doc()}")
    if s.groups:
        lines.append(f"  {s.groups}.<name>.<key>: one group per fault (docs/parameters.md)")
    lines.append(f"  {', '.join(ROS_BUILTIN_PARAMS)}: rclpy's own")
    lines += ["", "Topics, services and statuses: docs/nodes.md."]
    return "\n".join(lines) + "\n"


def _interrupted_while_starting(exe: str):
    def handler(signum, _frame):
        os.write(2, f"{exe}: {signal.Signals(signum).name} while starting; the node was not started\n".encode())
        os._exit(128 + signum)

    return handler


def run(exe: str, argv: list[str] | None = None) -> None:
    """Start executable ``exe``: its help, or its node's ``main`` once the module is imported."""
    args = own_args(sys.argv[1:] if argv is None else argv)
    if exe != "heli_container" and ("-h" in args or "--help" in args):
        sys.stdout.write(usage(exe))
        sys.stdout.flush()
        sys.exit(0)
    handler = _interrupted_while_starting(exe)
    for sig in STARTING_SIGNALS:
        signal.signal(sig, handler)
    module, function = EXECUTABLES[exe].split(":")
    main = getattr(importlib.import_module(module), function)
    # SIGINT and SIGTERM stay with the handler above until the node's own replace them, right
    # after rclpy.init (run_nodes); SIGHUP gets its default back unless the node takes it.
    signal.signal(signal.SIGHUP, signal.SIG_DFL)
    main()


def _entry(exe: str):
    def main() -> None:
        run(exe)

    main.__name__ = main.__qualname__ = exe
    main.__doc__ = f"``{exe}``: :func:`run` of {EXECUTABLES[exe]}."
    return main


for _exe in EXECUTABLES:
    globals()[_exe] = _entry(_exe)
