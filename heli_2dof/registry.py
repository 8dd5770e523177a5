"""What the package runs, by name: the controllers and the executables (one list of each).

``heli sim``/``heli run``/``heli sweep``/``heli replay --through`` take a controller name
(:data:`CONTROLLER_NAMES`); the node graph runs it as one of two controller nodes
(:data:`CONTROLLER_NODES`, also their config sections), with one parameter of that node
choosing the variant.  setup.py installs :data:`EXECUTABLES` as console scripts, ``heli
run`` starts them, the launch file and the ament-index check find them.

Plain Python with no imports of the project, so that setup.py and the launch file can read it
before anything else is importable.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ControllerChoice:
    """One controller name: the node (and config section) that runs it, and the node
    parameter that selects it there."""

    name: str
    node: str
    option: str
    value: str


#: The controllers, by the name ``--controller`` takes.
CONTROLLERS: dict[str, ControllerChoice] = {c.name: c for c in (
    ControllerChoice("adaptive", "adaptive_controller", "law", "proposed"),
    ControllerChoice("conventional", "adaptive_controller", "law", "conventional"),
    ControllerChoice("lqr", "lqr_controller", "variant", "paper"),
    ControllerChoice("lqr_i", "lqr_controller", "variant", "ff_lqr_i"),
)}
CONTROLLER_NAMES = tuple(CONTROLLERS)
#: The controller nodes (executables, node names and config sections), the default first.
CONTROLLER_NODES = tuple(dict.fromkeys(c.node for c in CONTROLLERS.values()))

#: The node executables: name -> console-script entry point ("module:function").
EXECUTABLES = {
    "plant_sim": "heli_2dof.ros.nodes.plant_sim:main",
    "rig_driver": "heli_2dof.ros.nodes.rig_driver:main",
    "fault_injector": "heli_2dof.ros.nodes.fault_injector:main",
    "reference": "heli_2dof.ros.nodes.reference:main",
    "adaptive_controller": "heli_2dof.ros.nodes.controllers:adaptive_main",
    "lqr_controller": "heli_2dof.ros.nodes.controllers:lqr_main",
    "recorder": "heli_2dof.ros.nodes.recorder:main",
    "replay": "heli_2dof.ros.nodes.replay:main",
    "live_view": "heli_2dof.ros.nodes.live_view:main",
    "heli_container": "heli_2dof.ros.container:console_main",
}
#: Console scripts that are not nodes: the ``heli`` command, and ``heli_start`` (the launch
#: file's start-up handshake, :func:`heli_2dof.ros.launcher.start_console`).
TOOLS = {
    "heli": "heli_2dof.cli.main:console_main",
    "heli_start": "heli_2dof.ros.launcher:start_console",
}
#: Every console script of the package: the tools, and the executables through
#: :mod:`heli_2dof.ros.entry` (their ``--help`` and a signal while the node's module imports).
CONSOLE_SCRIPTS = [f"{name} = {entry}" for name, entry in TOOLS.items()] + [
    f"{name} = heli_2dof.ros.entry:{name}" for name in EXECUTABLES]
