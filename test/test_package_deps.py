"""Every third-party module the package imports is a dependency that package.xml declares.

A rosdep or colcon user installs what package.xml names and nothing else, so an import that
maps to no declared key fails at run time on their machine.  The sources are read with
:mod:`ast` (nothing is imported), imports inside functions included.
"""

from __future__ import annotations

import ast
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: What `colcon build` installs: the packages of setup.py and the launch files.
SOURCES = ("heli_2dof", "heli_bag", "heli_common", "heli_controller", "heli_faults", "heli_reference", "heli_sim",
           "launch")
#: Top-level module -> the rosdep key that provides it.  ROS packages are their own key.
ROSDEP_KEY = {
    "ament_index_python": "ament_index_python",
    "builtin_interfaces": "builtin_interfaces",
    "diagnostic_msgs": "diagnostic_msgs",
    "launch": "launch",
    "launch_ros": "launch_ros",
    "rcl_interfaces": "rcl_interfaces",
    "rclpy": "rclpy",
    "rosgraph_msgs": "rosgraph_msgs",
    "sensor_msgs": "sensor_msgs",
    "std_msgs": "std_msgs",
    "std_srvs": "std_srvs",
    "trajectory_msgs": "trajectory_msgs",
    "dask": "python3-dask",
    "distributed": "python3-distributed",
    "foxglove": "python3-foxglove-sdk",
    "lz4": "python3-lz4",
    "matplotlib": "python3-matplotlib",
    "mcap": "python3-mcap",
    "mcap_ros2": "python3-mcap-ros2-support",
    "numba": "python3-numba",
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "yaml": "python3-yaml",
    "zstandard": "python3-zstandard",
}
RUN_TAGS = ("depend", "exec_depend", "build_export_depend")


def third_party_imports(root: Path, sources=SOURCES) -> dict[str, set[str]]:
    """Top-level third-party module -> the files (relative to ``root``) that import it."""
    found: dict[str, set[str]] = {}
    for src in sources:
        for path in sorted((root / src).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                for name in names:
                    top = name.split(".")[0]
                    if top not in sys.stdlib_module_names and not top.startswith("heli_"):
                        found.setdefault(top, set()).add(str(path.relative_to(root)))
    return found


def declared(package_xml: Path) -> set[str]:
    return {e.text.strip() for tag in RUN_TAGS for e in ET.parse(package_xml).getroot().iter(tag) if e.text}


def undeclared(root: Path, sources=SOURCES) -> list[str]:
    """One line per third-party import that package.xml does not cover."""
    keys = declared(root / "package.xml")
    problems = []
    for module, files in sorted(third_party_imports(root, sources).items()):
        key = ROSDEP_KEY.get(module)
        if key is None:
            problems.append(f"{module} (imported by {', '.join(sorted(files))}) has no rosdep key in ROSDEP_KEY")
        elif key not in keys:
            problems.append(f"{module} (imported by {', '.join(sorted(files))}): package.xml lacks <exec_depend>{key}")
    return problems


def test_every_third_party_import_is_declared_in_package_xml():
    assert undeclared(ROOT) == []


def test_the_check_names_an_undeclared_import(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "m.py").write_text("import os\nimport numpy\n\ndef f():\n    from numba import njit\n")
    (tmp_path / "package.xml").write_text("<package><exec_depend>python3-numpy</exec_depend></package>")
    assert undeclared(tmp_path, ("pkg",)) == [
        "numba (imported by pkg/m.py): package.xml lacks <exec_depend>python3-numba"]
    (tmp_path / "pkg" / "m.py").write_text("import not_a_known_module\n")
    (problem,) = undeclared(tmp_path, ("pkg",))
    assert problem.startswith("not_a_known_module (imported by pkg/m.py) has no rosdep key")

