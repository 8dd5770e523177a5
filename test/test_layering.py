"""The layering of the packages, checked on the import graph of every file (docs/design.md section 2).

* The numerical core (heli_sim, heli_controller, heli_faults, heli_reference, heli_rig) imports only the
  core packages its row of the table allows (CORE_MAY_IMPORT); the core and the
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
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ("heli_sim", "heli_controller", "heli_faults", "heli_reference", "heli_rig")
FOUNDATION = "heli_common"
BAG = "heli_bag"
SHELL = ("heli_2dof", "heli_bag")
PACKAGES = CORE + (FOUNDATION, BAG, "heli_2dof")


def layer_table() -> dict[str, tuple[str, set[str]]]:
    """docs/design.md section 4.2's package table: ``{package: (layer, the project packages
    its "may import" column names)}`` for each top-level package row."""
    text = (ROOT / "docs" / "design.md").read_text(encoding="utf-8")
    section = text[text.index("### 4.2 "):text.index("### 4.3 ")]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        m = re.fullmatch(r"`(heli_\w+)/`", cells[1]) if len(cells) == 4 else None
        if m:
            rows[m.group(1)] = (cells[0], set(re.findall(r"`(heli_\w+)`", cells[3])))
    return rows


#: The project packages each core package may import: the "may import" column of
#: docs/design.md section 4.2, read from the document, so that the table and this check
#: cannot drift apart.
CORE_MAY_IMPORT = {pkg: allowed for pkg, (layer, allowed) in layer_table().items() if layer == "core"}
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
                    elif pkg in CORE and top in PACKAGES and top != pkg and top not in CORE_MAY_IMPORT[pkg]:
                        out.append(f"{where}:{imp.line}: {pkg} imports {imp.target}")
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


def import_cycles(root: Path, package: str) -> list[list[str]]:
    """The import cycles among the modules of ``package`` (a dotted sub-package), lazy
    imports included: each as the list of modules along it, first repeated at the end."""
    base = root / Path(*package.split("."))
    graph: dict[str, set[str]] = {}
    for path in sorted(base.glob("*.py")):
        found, _ = imports(root, path)
        mod = _module_name(root, path)
        deps = graph.setdefault(mod, set())
        for imp in found:
            for target in (imp.target, *(f"{imp.target}.{n}" for n in imp.names)):
                if target != mod and target.startswith(package + ".") and (base / f"{target.rsplit('.', 1)[1]}.py").is_file():
                    deps.add(target)
    cycles, state = [], {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    return cycles


def test_the_sim_runners_import_no_cycle():
    """heli_2dof.sim's modules (lazy imports included) form no import cycle."""
    assert import_cycles(ROOT, "heli_2dof.sim") == []


def test_an_import_cycle_is_found(tmp_path):
    root = _tree(tmp_path, {"heli_2dof/sim/__init__.py": "",
                            "heli_2dof/sim/loop.py": "from heli_2dof.sim import compiled_loop\n",
                            "heli_2dof/sim/compiled_loop.py": "def f():\n    from heli_2dof.sim.loop import Trajectory\n"})
    assert import_cycles(root, "heli_2dof.sim") == [["heli_2dof.sim.compiled_loop", "heli_2dof.sim.loop",
                                                     "heli_2dof.sim.compiled_loop"]]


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
    ("heli_faults/kernels.py", "from heli_sim.jit import kernel\n",
     "heli_faults/kernels.py:1: heli_faults imports heli_sim.jit"),
    ("heli_sim/plant.py", "from heli_controller.base import Controller\n",
     "heli_sim/plant.py:1: heli_sim imports heli_controller.base"),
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


# --- heli_2dof's own layers: the contract below sim, analysis and ros; no import cycle in ros ---

#: The contract (topics, message layouts, parameter schema) and what reads it without ROS.
CONTRACT = "heli_2dof.contract"
BELOW_ROS = (CONTRACT, "heli_2dof.sim", "heli_2dof.analysis", "heli_2dof.campaign")
ROS = "heli_2dof.ros"
#: The packages whose import graph (lazy imports included) must have no cycle.
ACYCLIC = (CONTRACT, ROS)


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def shell_violations(root: Path) -> list[str]:
    """heli_2dof.contract imports no rclpy and no heli_2dof module but its own; sim, analysis,
    campaign and the contract import nothing of heli_2dof.ros (lazily neither)."""
    out: list[str] = []
    for path in sorted((root / "heli_2dof").rglob("*.py")):
        module = _module_name(root, path)
        where = path.relative_to(root).as_posix()
        for imp in imports(root, path)[0]:
            if _within(module, CONTRACT) and _top(imp.target) == "rclpy":
                out.append(f"{where}:{imp.line}: the contract imports rclpy")
            elif _within(module, CONTRACT) and _top(imp.target) == "heli_2dof" and not _within(imp.target, CONTRACT):
                out.append(f"{where}:{imp.line}: the contract imports {imp.target}")
            elif any(_within(module, p) for p in BELOW_ROS) and _within(imp.target, ROS):
                out.append(f"{where}:{imp.line}: {module} imports {imp.target}")
    return out


def import_graph(root: Path, packages=ACYCLIC) -> dict[str, set[str]]:
    """``{module: modules it imports}`` within ``packages``, lazy imports included; ``from p
    import m`` of a submodule ``m`` is an edge to ``p.m``."""
    graph: dict[str, set[str]] = {}
    for pkg in packages:
        for path in sorted((root / Path(*pkg.split("."))).rglob("*.py")):
            module = _module_name(root, path)
            edges = graph.setdefault(module, set())
            for imp in imports(root, path)[0]:
                subs = [f"{imp.target}.{n}" for n in imp.names if _is_project_module(root, f"{imp.target}.{n}")]
                for target in subs or [imp.target]:
                    if target != module and any(_within(target, p) for p in packages):
                        edges.add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (each sorted)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_contract_sits_below_sim_analysis_and_ros():
    assert shell_violations(ROOT) == []


def test_ros_and_the_contract_have_no_import_cycle():
    graph = import_graph(ROOT)
    assert "heli_2dof.ros.nodes.timers" in graph and graph["heli_2dof.ros.nodes.timers"] == set()
    assert cycles(graph) == []


@pytest.mark.parametrize(("rel", "text", "expected"), [
    ("heli_2dof/sim/record.py", "from heli_2dof.ros import topics\n",
     "heli_2dof/sim/record.py:1: heli_2dof.sim.record imports heli_2dof.ros"),
    ("heli_2dof/analysis/report.py", "def f():\n    from heli_2dof.ros.topics import CLOCK\n",
     "heli_2dof/analysis/report.py:2: heli_2dof.analysis.report imports heli_2dof.ros.topics"),
    ("heli_2dof/contract/topics.py", "import rclpy\n", "heli_2dof/contract/topics.py:1: the contract imports rclpy"),
    ("heli_2dof/contract/params.py", "from heli_2dof.sim import config\n",
     "heli_2dof/contract/params.py:1: the contract imports heli_2dof.sim"),
])
def test_a_contract_breach_fails_the_check(tmp_path, rel, text, expected):
    assert shell_violations(_tree(tmp_path, {rel: text})) == [expected]


def test_a_lazy_import_cycle_is_found(tmp_path):
    root = _tree(tmp_path, {
        "heli_2dof/ros/__init__.py": "",
        "heli_2dof/ros/intra.py": "def f():\n    from heli_2dof.ros.nodes.common import wall_timer\n",
        "heli_2dof/ros/nodes/__init__.py": "",
        "heli_2dof/ros/nodes/common.py": "from heli_2dof.ros import rt\n",
        "heli_2dof/ros/rt.py": "def g():\n    from heli_2dof.ros.intra import f\n",
        "heli_2dof/ros/leaf.py": "import rclpy\n",
        "heli_2dof/contract/__init__.py": "",
    })
    assert cycles(import_graph(root)) == [["heli_2dof.ros.intra", "heli_2dof.ros.nodes.common", "heli_2dof.ros.rt"]]


def test_heli_sim_loads_nothing_of_ros(tmp_path):
    # What a run of `heli sim` imports, not only what the source says: no heli_2dof.ros (its
    # real-time module loads ctypes and calls mlockall), no rclpy.
    import subprocess
    import sys

    code = ("import sys\nfrom heli_2dof.cli.main import main\n"
            f"rc = main(['sim', '--config', 'config/realtime.yaml', '--mode', 'sampled', '--set', "
            f"'plant_sim.duration_s=0.2', '--bag', {str(tmp_path / 'bag')!r}])\n"
            "print(rc, sorted(m for m in sys.modules if m.split('.')[0] == 'rclpy' or m.startswith('heli_2dof.ros')))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.splitlines()[-1] == "0 []"


def test_the_design_docs_table_names_every_package_in_its_layer():
    """Every top-level package of the tree has a row in its layer, and no row names a package
    that does not exist: the table is the layout."""
    table = layer_table()
    tree = {p.name for p in ROOT.iterdir() if p.is_dir() and p.name.startswith("heli_") and (p / "__init__.py").is_file()}
    assert set(table) == tree | {"heli_2dof"}, (sorted(table), sorted(tree))
    assert {pkg for pkg, (layer, _) in table.items() if layer == "core"} == set(CORE)
    assert table["heli_common"] == ("foundation", set()) and table["heli_bag"] == ("bags", {"heli_common"})
