"""The layers of DESIGN.md: dependencies point down only; the command line sits on top."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# package -> the packages it may import (besides itself and third-party libraries)
ALLOWED = {
    "solvers": set(),
    "scenarios": {"solvers"},
    "enkmp": {"solvers", "scenarios"},
    "paper_figures": {"solvers", "scenarios", "enkmp"},
    "benchmarks": {"solvers", "scenarios", "enkmp"},
}
# the command line: its own room above the figures and the harness
TOP = {ROOT / "enkmp" / name for name in ("cli.py", "cli_suite.py", "cli_commonroad.py")}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_dependencies_point_down(package):
    ours = set(ALLOWED)
    for path in sorted((ROOT / package).rglob("*.py")):
        if path in TOP:
            continue
        bad = (_imports(path) & ours) - ALLOWED[package] - {package}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)} from a layer above it"
