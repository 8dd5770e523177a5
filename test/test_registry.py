"""heli_2dof.registry is the one list of controllers and executables: everything reads it."""

from __future__ import annotations

import ast
import importlib
import runpy
from importlib.metadata import distribution
from pathlib import Path

import pytest

from test.launch_fake import LaunchArg, evaluate
from heli_2dof.registry import CONSOLE_SCRIPTS, CONTROLLER_NAMES, CONTROLLER_NODES, CONTROLLERS, EXECUTABLES
from heli_2dof.ros.launcher import CONTROLLER_NODE, node_command, node_params
from heli_2dof.sim.config import load_config
from heli_2dof.sim.scenario import CONTROLLERS as SCENARIO_CONTROLLERS
from heli_2dof.sim.scenario import build_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"


def test_controller_names_and_nodes():
    assert CONTROLLER_NAMES == ("adaptive", "conventional", "lqr", "lqr_i") == SCENARIO_CONTROLLERS
    assert CONTROLLER_NODES == ("adaptive_controller", "lqr_controller")
    assert set(CONTROLLER_NODES) <= set(EXECUTABLES)
    assert CONTROLLER_NODE == {name: c.node for name, c in CONTROLLERS.items()}


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_each_name_builds_its_controller_in_process_and_in_the_graph(tmp_path, name):
    cfg = load_config(PAPER)
    choice = CONTROLLERS[name]
    assert build_scenario(cfg, name, mode="sampled", duration_s=0.01).controller.name == name
    params = node_params(cfg, name, mode="lockstep", rate_hz=1000.0, duration_s=1.0, bag=tmp_path / "b",
                         overwrite=False)
    assert choice.node in params and not (set(CONTROLLER_NODES) - {choice.node}) & set(params)
    assert params[choice.node]["ros__parameters"][choice.option] == choice.value


def test_every_executable_has_its_entry_point():
    for exe, entry in EXECUTABLES.items():
        module, func = entry.split(":")
        assert callable(getattr(importlib.import_module(module), func)), exe
        cmd = node_command(exe)
        assert cmd[0].endswith(exe) or f"from {module} import {func}" in cmd[-1], cmd


def test_setup_py_installs_the_registry_console_scripts():
    # setup.py reads heli_2dof/registry.py by path; the installed distribution has exactly its scripts.
    installed = {ep.name: ep.value for ep in distribution("heli_2dof").entry_points if ep.group == "console_scripts"}
    assert installed == dict(s.replace(" ", "").split("=") for s in CONSOLE_SCRIPTS)
    tree = ast.parse((ROOT / "setup.py").read_text(encoding="utf-8"))
    assert "registry.py" in ast.unparse(tree) and "plant_sim" not in ast.unparse(tree)


def test_ament_index_check_lists_the_registry_executables(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "test"))
    ns = runpy.run_path(str(ROOT / "test" / "check_ament_index.py"), run_name="check_ament_index")
    assert ns["EXECUTABLES"] is EXECUTABLES


def test_launch_file_offers_the_registry_controller_nodes(launch_description, tmp_path):
    args = {a.name: a for a in launch_description if isinstance(a, LaunchArg)}
    assert args["controller"].choices == list(CONTROLLER_NODES)
    assert args["controller"].default_value == CONTROLLER_NODES[0]
    for ctrl in CONTROLLER_NODES:
        nodes = evaluate(launch_description, bag=str(tmp_path / ctrl), compose="none", controller=ctrl)
        started = {n.executable for n in nodes}
        others = set(CONTROLLER_NODES) - {ctrl}
        # The live view is started by heli run --live, or next to a launch with ros2 run; the
        # rig driver takes plant_sim's place only with plant:=rig.
        assert started == set(EXECUTABLES) - others - {"replay", "heli_container", "live_view", "rig_driver"} \
            | {"heli_start"}
