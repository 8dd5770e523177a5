"""Stand-ins for the `launch` and `launch_ros` classes that launch/heli.launch.py uses (they are
not in the virtual environment): they record what the launch description declares, and
:func:`evaluate` runs its OpaqueFunction with given launch arguments."""

from __future__ import annotations

import sys
import types
from pathlib import Path

from test.helpers import ROOT

LAUNCH_FILE = ROOT / "launch" / "heli.launch.py"


class LaunchNode:
    def __init__(self, package, executable, arguments=(), parameters=(), namespace=None, name=None, ros_arguments=(),
                 **kwargs):
        self.package, self.executable, self.namespace, self.name = package, executable, namespace, name
        self.arguments, self.parameters, self.kwargs = list(arguments), list(parameters), kwargs
        self.ros_arguments = list(ros_arguments or ())

    def cmd(self) -> list[str]:
        exe = Path(sys.executable).parent / self.executable  # lib/heli_2dof with colcon; the venv's bin here
        ros = [*self.ros_arguments, *(a for p in self.parameters for a in ("--params-file", p))]
        if self.name:
            ros += ["-r", f"__node:={self.name}"]
        if self.namespace:  # launch_ros: a relative namespace is taken from the root
            ros += ["-r", f"__ns:=/{self.namespace.strip('/')}"]
        return [str(exe), *self.arguments, *(["--ros-args", *ros] if ros else [])]


class LaunchArg:
    def __init__(self, name, default_value=None, choices=None, description=""):
        self.name, self.default_value, self.choices = name, default_value, choices


class Opaque:
    def __init__(self, function):
        self.function = function


class Shutdown:
    def __init__(self, reason=""):
        self.reason = reason


class EmitEvent:
    def __init__(self, event):
        self.event = event


class OnProcessExit:
    def __init__(self, on_exit, target_action=None):
        self.on_exit, self.target_action = on_exit, target_action


class RegisterEventHandler:
    def __init__(self, event_handler):
        self.event_handler = event_handler


class Share:
    def __init__(self, package):
        self.package = package

    def perform(self, _context):
        return str(ROOT)  # the source tree has share/heli_2dof's layout: config/


def evaluate_all(description, **given) -> list:
    """Every action the OpaqueFunction returns for the launch arguments ``given``."""
    args = {a.name: a for a in description if isinstance(a, LaunchArg)}
    values = {name: (given.get(name, a.default_value) or "") for name, a in args.items()}
    for name, a in args.items():
        if a.choices and values[name] not in a.choices:
            raise ValueError(f"{name}: {values[name]!r} not in {a.choices}")
    opaque = [a for a in description if isinstance(a, Opaque)]
    assert len(opaque) == 1
    return opaque[0].function(types.SimpleNamespace(launch_configurations=values))


def evaluate(description, **given) -> list[LaunchNode]:
    return [a for a in evaluate_all(description, **given) if isinstance(a, LaunchNode)]

