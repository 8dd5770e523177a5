"""The package sources state contracts, not history, and stay readable (docs/design.md,
section 4): no issue numbers in the sources, the launch file or the configs (nor, see
test_sweep and test_rig, in generated summaries), and no function longer than
:data:`MAX_FUNCTION_LINES` lines."""

from __future__ import annotations

import ast
from pathlib import Path

from test.helpers import ISSUE_REF

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("heli_2dof", "heli_common", "heli_sim", "heli_controller", "heli_faults", "heli_reference", "heli_bag",
            "heli_rig")
MAX_FUNCTION_LINES = 80


def _sources():
    for pkg in PACKAGES:
        yield from sorted((ROOT / pkg).rglob("*.py"))


def test_no_issue_numbers_in_the_sources_launch_file_or_configs():
    files = [*_sources(), *sorted((ROOT / "launch").glob("*.py")), *sorted((ROOT / "config").rglob("*.yaml"))]
    assert len(files) > 50
    found = [f"{f.relative_to(ROOT)}:{i}: {line.strip()}" for f in files
             for i, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1) if ISSUE_REF.search(line)]
    assert not found, "\n".join(found)


def test_the_issue_pattern_finds_what_it_is_for():
    assert ISSUE_REF.search("as issue 12 asked") and ISSUE_REF.search("(Issue #3)")
    assert not ISSUE_REF.search("an issue with 3 nodes") and not ISSUE_REF.search("reissue 2")


def test_no_function_in_the_package_sources_is_longer_than_80_lines():
    long = []
    for f in _sources():
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{f.relative_to(ROOT)}:{node.lineno} {node.name}: {lines} lines")
    assert not long, "\n".join(long)


def test_no_test_module_imports_from_another():
    """What several test modules share lives in conftest.py, test/helpers.py, test/graphs.py or
    test/bags.py, not in a test module that another imports (and so runs its module code)."""
    found = []
    for f in sorted((ROOT / "test").glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            found += [f"{f.name}:{node.lineno} imports {n}" for n in names if n.startswith("test.test_")]
    assert not found, "\n".join(found)
