"""The layering of the packages, checked on the import graph of every file (docs/design.md section 2).

* The numerical core (heli_sim, heli_controller, heli_faults, heli_reference, heli_rig) and the
  foundation heli_common import neither rclpy nor the shell (heli_2dof, heli_bag); heli_common
  imports no other package of the project at all.
* heli_bag does not import heli_2dof; it imports rclpy only where CDR is (de)serialised
  (reader.py, writer.py), and there only inside a function, so ``import heli_bag`` never
  loads rclpy.
* No module imports another module's private names (``from x import _y``, or ``m._y`` on an
  imported project module).

The checker reads the source with :mod:`ast` (nothing is imported), so it also sees imports
inside functions, and the tests below run it on a small tree with a banned import to show
that it fails.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ("heli_sim", "heli_controller", "heli_faults", "heli_reference", "heli_rig")
FOUNDATION = "heli_common"
BAG = "heli_bag"
SHELL = ("heli_2dof", "heli_bag")
PACKAGES = CORE + (FOUNDATION, BAG, "heli_2dof")
#: The heli_bag modules that (de)serialise CDR with rclpy, lazily.
BAG_CDR_MODULES = ("heli_bag.reader", "heli_bag.writer")


@dataclass(frozen=True)
class Import:
    module: str  # the importing module, dotted
    target: str  # the imported module, dotted (absolute)
    names: tuple[str, ...]  # names taken with `from target import ...` (empty for `import target`)
    line: int
    lazy: bool  # inside a function (not run at import time)


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(module: str, is_package: bool, level: int, target: str | None) -> str:
    """The absolute module of a (possibly relative) ``from`` import."""
    if level == 0:
        return target or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def imports(root: Path, path: Path) -> tuple[list[Import], list[tuple[int, str, str]]]:
    """The imports of one file, and its attribute reads ``alias._name`` on imported project modules
    as (line, module, name)."""
    module = _module_name(root, path)
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[Import] = []
    aliases: dict[str, str] = {}

    def visit(node: ast.AST, lazy: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                for a in child.names:
                    found.append(Import(module, a.name, (), child.lineno, lazy))
                    if a.asname:
                        aliases[a.asname] = a.name
            elif isinstance(child, ast.ImportFrom):
                target = _resolve(module, path.name == "__init__.py", child.level, child.module)
                found.append(Import(module, target, tuple(a.name for a in child.names), child.lineno, lazy))
                for a in child.names:
                    aliases[a.asname or a.name] = f"{target}.{a.name}"
            visit(child, inner)

    visit(tree, False)
    attrs = [(n.lineno, aliases[n.value.id], n.attr) for n in ast.walk(tree)
             if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id in aliases
             and _is_private(n.attr)]
    return found, attrs


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _top(name: str) -> str:
    return name.split(".")[0]


def _is_project_module(root: Path, dotted: str) -> bool:
    rel = Path(*dotted.split("."))
    return (root / rel).with_suffix(".py").is_file() or (root / rel / "__init__.py").is_file()


def violations(root: Path, packages=PACKAGES) -> list[str]:
    """Every breach of the layering rules under ``root`` (see the module docstring)."""
    out: list[str] = []
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            where = path.relative_to(root).as_posix()
            found, attrs = imports(root, path)
            for imp in found:
                top = _top(imp.target)
                if pkg in CORE + (FOUNDATION,):
                    if top == "rclpy":
                        out.append(f"{where}:{imp.line}: the core imports rclpy")
                    elif top in SHELL:
                        out.append(f"{where}:{imp.line}: the core imports the shell ({imp.target})")
                    elif pkg == FOUNDATION and top in PACKAGES and top != FOUNDATION:
                        out.append(f"{where}:{imp.line}: heli_common imports {imp.target}")
                elif pkg == BAG:
                    if top == "heli_2dof":
                        out.append(f"{where}:{imp.line}: heli_bag imports the shell ({imp.target})")
                    elif top == "rclpy" and (imp.module not in BAG_CDR_MODULES or not imp.lazy):
                        out.append(f"{where}:{imp.line}: heli_bag imports rclpy "
                                   + ("at module level" if imp.module in BAG_CDR_MODULES else "outside its CDR modules"))
                for name in imp.names:
                    if _is_private(name) and imp.target != imp.module and _top(imp.target) in PACKAGES:
                        out.append(f"{where}:{imp.line}: imports the private name {name} of {imp.target}")
            for line, target, name in attrs:
                if _top(target) in PACKAGES and _is_project_module(root, target) and target != _module_name(root, path):
                    out.append(f"{where}:{line}: uses the private name {name} of {target}")
    return out


def test_the_repository_keeps_its_layering():
    assert violations(ROOT) == []


def test_every_package_file_is_read():
    # The rules see every .py file of every package, also those imported only lazily.
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    assert len(files) > 60
    assert {p.relative_to(ROOT).parts[0] for p in files} == set(PACKAGES)


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return tmp_path


def test_a_clean_tree_passes(tmp_path):
    root = _tree(tmp_path, {
        "heli_sim/plant.py": "import numpy as np\nfrom heli_common.errors import ConfigError\n",
        "heli_bag/writer.py": "def f():\n    from rclpy.serialization import serialize_message\n",
        "heli_2dof/sim/loop.py": "import rclpy\nfrom heli_sim.plant import Plant\nfrom .batch import run_batch\n",
        "heli_2dof/sim/batch.py": "def run_batch():\n    pass\n",
    })
    assert violations(root) == []


@pytest.mark.parametrize(("rel", "text", "expected"), [
    ("heli_sim/plant.py", "import rclpy\n", "heli_sim/plant.py:1: the core imports rclpy"),
    ("heli_controller/adaptive.py", "def f():\n    from rclpy.node import Node\n",
     "heli_controller/adaptive.py:2: the core imports rclpy"),
    ("heli_faults/faults.py", "from heli_2dof.sim import loop\n",
     "heli_faults/faults.py:1: the core imports the shell (heli_2dof.sim)"),
    ("heli_reference/references.py", "import heli_bag.reader\n",
     "heli_reference/references.py:1: the core imports the shell (heli_bag.reader)"),
    ("heli_common/validate.py", "from heli_sim import params\n",
     "heli_common/validate.py:1: heli_common imports heli_sim"),
    ("heli_bag/reader.py", "from heli_2dof import RECORDER\n",
     "heli_bag/reader.py:1: heli_bag imports the shell (heli_2dof)"),
    ("heli_bag/writer.py", "from rclpy.serialization import serialize_message\n",
     "heli_bag/writer.py:1: heli_bag imports rclpy at module level"),
    ("heli_bag/info.py", "def f():\n    import rclpy\n", "heli_bag/info.py:2: heli_bag imports rclpy outside its CDR modules"),
    ("heli_2dof/analysis/report.py", "from heli_2dof.analysis.metrics import _rows\n",
     "heli_2dof/analysis/report.py:1: imports the private name _rows of heli_2dof.analysis.metrics"),
    ("heli_2dof/analysis/report.py", "from .metrics import format_table, _rows\n",
     "heli_2dof/analysis/report.py:1: imports the private name _rows of heli_2dof.analysis.metrics"),
    ("heli_2dof/campaign/summary.py", "from heli_2dof.analysis import plots as P\nP._figure(1, 2, 3)\n",
     "heli_2dof/campaign/summary.py:2: uses the private name _figure of heli_2dof.analysis.plots"),
])
def test_a_banned_import_fails_the_check(tmp_path, rel, text, expected):
    root = _tree(tmp_path, {"heli_2dof/analysis/metrics.py": "", "heli_2dof/analysis/plots.py": "", rel: text})
    assert violations(root) == [expected]
