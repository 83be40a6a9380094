"""The layers of shared/DESIGN.md: dependencies point down only; the command line sits on top.

    enkmp_cli                   the command line: may import every layer below it
    paper_figures, benchmarks   draw / time what the harness runs
    enkmp                       the harness
    scenarios                   what to plan
    solvers                     how to plan

Two checks: no module imports from a layer above its own (`test_dependencies_point_down`),
and the module-level import graph of all our packages has no cycle (`test_no_import_cycles`).
Both count every import in a file, the ones inside functions too.
"""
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
    # the command line: its own room above the figures and the harness
    "enkmp_cli": {"solvers", "scenarios", "enkmp", "paper_figures"},
}
# `python -m enkmp`: a two-line entry point that hands over to the command line. `import enkmp`
# never loads it and no module imports it (test_no_import_cycles checks that), so it sits in the
# top room though its file lives in the enkmp folder.
ENTRY_POINTS = {ROOT / "enkmp" / "__main__.py": "enkmp_cli"}


def _modules() -> dict[str, Path]:
    """Every module of our packages: dotted name -> file (a package is its __init__.py)."""
    out = {}
    for package in ALLOWED:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(path: Path, module: str) -> list[tuple[str, tuple[str, ...]]]:
    """Every import in a file, anywhere in it (inside functions too), as (dotted name, names
    taken from it): ``import a.b`` is ("a.b", ()), ``from .x import y`` in package p is
    ("p.x", ("y",)), ``importlib.import_module("a.b")`` with a literal name is ("a.b", ())."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, ()) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module
            if node.level:
                parts = package.split(".")
                assert node.level - 1 < len(parts), f"{path.relative_to(ROOT)}: relative import above its package"
                base = ".".join(parts[:len(parts) - (node.level - 1)] + ([node.module] if node.module else []))
            out.append((base, tuple(a.name for a in node.names if a.name != "*")))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
              and not node.args[0].value.startswith(".")):
            out.append((node.args[0].value, ()))
    return out


def _resolve(name: str, modules) -> str | None:
    """The module a dotted name lands in: the longest prefix of it that is one of ours."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def _targets(path: Path, module: str, modules) -> set[str]:
    """The modules of ours a file imports: ``from a import b`` lands in a.b when that is a module, else in a."""
    out = set()
    for base, names in _imports(path, module):
        subs = {f"{base}.{n}" for n in names} & set(modules)
        out |= subs
        if len(subs) < len(names) or not names:
            out.add(_resolve(base, modules))
    return out - {None, module}


def import_graph() -> dict[str, set[str]]:
    """module -> the modules of ours it imports (self-imports dropped)."""
    modules = _modules()
    graph = {}
    for module, path in modules.items():
        graph[module] = _targets(path, module, modules)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle [a, b, ..., a], or None when the graph is acyclic."""
    state = {}  # module -> 1 while on the DFS stack, 2 when finished
    stack = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle in each strongly connected tangle of the graph (every module that is on some
    cycle is in one tangle), so that one failing run names every circle there is."""
    out, left = [], {m: set(t) for m, t in graph.items()}
    while (cycle := find_cycle(left)) is not None:
        out.append(cycle)
        tangle = _reaching(left, cycle[0]) & _reaching({m: set() for m in left} | _reverse(left), cycle[0])
        left = {m: t - tangle for m, t in left.items() if m not in tangle}
    return out


def _reverse(graph):
    back = {}
    for m, targets in graph.items():
        for t in targets:
            back.setdefault(t, set()).add(m)
    return back


def _reaching(graph, start) -> set[str]:
    seen, todo = {start}, [start]
    while todo:
        for nxt in graph.get(todo.pop(), ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def _top_packages(path: Path, module: str) -> set[str]:
    return {name.split(".")[0] for name, _ in _imports(path, module)}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_dependencies_point_down(package):
    ours = set(ALLOWED)
    for module, path in _modules().items():
        if module.split(".")[0] != package:
            continue
        room = ENTRY_POINTS.get(path, package)
        bad = (_top_packages(path, module) & ours) - ALLOWED[room] - {room}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)} from a layer above it"


def test_the_command_line_is_the_top_layer():
    """Nothing below imports the command line, and the command line is a package of its own."""
    assert (ROOT / "enkmp_cli" / "__init__.py").is_file()
    assert not any((ROOT / "enkmp").glob("cli*.py")), "the command line moved to enkmp_cli/"
    for package, allowed in ALLOWED.items():
        if package != "enkmp_cli":
            assert "enkmp_cli" not in allowed, package


def test_no_import_cycles():
    graph = import_graph()
    assert {"enkmp", "scenarios.scenario", "solvers.base"} <= set(graph)  # the walk found our packages
    cycles = find_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)
    imported = set().union(*graph.values())
    mains = sorted(m for m in imported if m.rpartition(".")[2] == "__main__")
    assert not mains, f"{mains}: a __main__ module is an entry point, never imported"


def test_find_cycle_reports_one():
    """The checker itself: a cycle is reported as a path that closes on its first module."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None
    two = {"a": {"b"}, "b": {"a", "c"}, "c": {"d"}, "d": {"c"}, "e": {"a"}}
    assert find_cycles(two) == [["a", "b", "a"], ["c", "d", "c"]]


def test_imports_are_resolved(tmp_path):
    """Relative imports land in their module; `from . import x` in the submodule x when x is one."""
    f = tmp_path / "m.py"
    f.write_text("from . import metrics, closed_loop\nfrom .store import ResultsStore\n"
                 "def g():\n    from scenarios.scenario import parse\n    import solvers.base\n")
    assert _targets(f, "enkmp.cli_like", _modules()) == {"enkmp.metrics", "enkmp.closed_loop", "enkmp.store",
                                                         "scenarios.scenario", "solvers.base"}
    f.write_text("from . import __version__\nimport enkmp.sweep as sw\n")  # a name, not a module: the package
    assert _targets(f, "enkmp.cli_like", _modules()) == {"enkmp", "enkmp.sweep"}


def test_importing_a_layer_loads_nothing_above_it():
    """At run time too: `import enkmp` (and below) never loads the figures or the command line."""
    import subprocess
    import sys

    code = ("import sys, enkmp, enkmp.sweep, enkmp.suite, scenarios, scenarios.loader, solvers; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'enkmp_cli', 'paper_figures', 'benchmarks'}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout
