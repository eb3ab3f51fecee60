"""No import cycle among curvvae/, services/ and proto/curvvae_proto/, and the layers they keep.

The walk reads every module's source (never imports it) and records every import statement in
it: at module level, inside functions, under `if TYPE_CHECKING:`, relative ones resolved, and
`importlib.import_module("name")` with a literal name. An import of `a.b.c` runs `a`, `a.b` and
`a.b.c`, so it counts as an edge to each of them, except to the importing module's own enclosing
packages, whose import is already under way when the module runs (otherwise every package
`__init__` that re-exports its modules would read as a cycle). A package that resolves its names
lazily through a module-level `_EXPORTS = {"Name": "submodule"}` table (services.runtime) counts
`from package import Name` as an import of that submodule, so such a package hides no edge.

Layers (each name stands for a package and its modules):
  curvvae_proto       the wire contract: imports neither the library nor the services
  curvvae             the library: never imports the services (tests/test_layers.py holds it too)
  services.runtime    what every service shares: imports only the library, the contract and itself
  the processes       model_server, planner, router, rt_controller, sim_robot: each imports only
                      the library, the contract, services.runtime and itself
  the tools           console, recorder, system, trials: start, drive, watch or record the
                      processes, and may import any service package; no process and not
                      services.runtime imports them
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = {"curvvae": REPO / "curvvae", "services": REPO / "services", "curvvae_proto": REPO / "proto" / "curvvae_proto"}


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    line: int

    def __str__(self) -> str:
        return f"{self.source} -> {self.target} (line {self.line})"


def find_modules(roots: dict[str, Path]) -> dict[str, Path]:
    """Module name -> file, for every .py file under each root (root name -> its package folder)."""
    modules = {}
    for name, folder in roots.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join((name, *parts))] = path
    return modules


def _lazy_exports(tree: ast.Module) -> dict[str, str]:
    """A package `__init__`'s `_EXPORTS = {"Name": "submodule"}` table, or {}."""
    for node in tree.body:
        if (isinstance(node, ast.Assign) and [getattr(t, "id", None) for t in node.targets] == ["_EXPORTS"]
                and isinstance(node.value, ast.Dict)):
            return {k.value: v.value for k, v in zip(node.value.keys, node.value.values)
                    if isinstance(k, ast.Constant) and isinstance(v, ast.Constant)}
    return {}


def import_graph(roots: dict[str, Path]) -> tuple[dict[str, Path], list[Edge]]:
    """Every module under the roots and every import edge between two of them."""
    modules = find_modules(roots)
    trees = {name: ast.parse(path.read_text(), filename=str(path)) for name, path in modules.items()}
    lazy = {name: _lazy_exports(tree) for name, tree in trees.items() if modules[name].name == "__init__.py"}
    edges = {e for name, tree in trees.items() for e in _imports_of(name, tree, modules, lazy)}
    return modules, sorted(edges, key=lambda e: (e.source, e.target, e.line))


def _imports_of(name: str, tree: ast.Module, modules: dict[str, Path], lazy: dict[str, dict[str, str]]) -> list[Edge]:
    package = name if modules[name].name == "__init__.py" else name.rpartition(".")[0]
    enclosing = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}
    edges = []

    def add(target: str, line: int) -> None:
        # `import a.b.c` runs a, a.b and a.b.c; only modules of the roots are nodes
        parts = target.split(".")
        for i in range(1, len(parts) + 1):
            t = ".".join(parts[:i])
            if t in modules and t != name and t not in enclosing:
                edges.append(Edge(name, t, line))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                if node.level - 1 >= len(base):
                    raise ImportError(f"{modules[name]}:{node.lineno}: relative import beyond the top package")
                base = base[:len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            add(source, node.lineno)
            for alias in node.names:
                if f"{source}.{alias.name}" in modules:
                    add(f"{source}.{alias.name}", node.lineno)
                elif alias.name in lazy.get(source, {}):
                    add(f"{source}.{lazy[source][alias.name]}", node.lineno)
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and (getattr(node.func, "attr", None) or getattr(node.func, "id", None)) in ("import_module",
                                                                                            "__import__")):
            add(node.args[0].value, node.lineno)
    return edges


def find_cycles(edges: list[Edge]) -> list[list[Edge]]:
    """One closed path of edges through each strongly connected group of modules (Tarjan)."""
    succ: dict[str, dict[str, Edge]] = {}
    for e in edges:
        succ.setdefault(e.source, {}).setdefault(e.target, e)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[set[str]] = []

    def visit(v: str) -> None:  # recursion depth is bounded by the number of modules (~150)
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in succ.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.add(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(group)

    for v in sorted(succ):
        if v not in index:
            visit(v)
    return [_closed_path(min(group), group, succ) for group in groups]


def _closed_path(start: str, group: set[str], succ: dict[str, dict[str, Edge]]) -> list[Edge]:
    """The shortest path of edges from `start` back to itself, inside its group (breadth first)."""
    came: dict[str, Edge] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w, e in sorted(succ.get(v, {}).items()):
                if w not in group or w in came:
                    continue
                came[w] = e
                if w == start:
                    path = [e]
                    while path[0].source != start:
                        path.insert(0, came[path[0].source])
                    return path
                nxt.append(w)
        frontier = nxt
    raise AssertionError(f"{start} lies in a strongly connected group but on no cycle")


def describe(cycles: list[list[Edge]], modules: dict[str, Path], base: Path) -> str:
    """Each cycle as its modules, then the import that makes each step (file relative to `base`, line)."""
    lines = []
    for cycle in cycles:
        lines.append("import cycle: " + " -> ".join([e.source for e in cycle] + [cycle[0].source]))
        lines += [f"    {modules[e.source].relative_to(base)}:{e.line} imports {e.target}" for e in cycle]
    return "\n".join(lines)


# --- the layers --------------------------------------------------------------------------------------

SHARED = "services.runtime"  # what every service shares: settings, session, lifecycle, events, metrics
PROCESSES = ("services.model_server", "services.planner", "services.router", "services.rt_controller",
             "services.sim_robot")  # the robot side: each stands alone behind the wire contract
# they start, drive, watch or record the processes
TOOLS = ("services.console", "services.recorder", "services.system", "services.trials")


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _service(module: str) -> str | None:
    """The service package a module of services/ belongs to (services/__init__ itself: "services")."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "services" else None


def layer_violation(edge: Edge) -> str | None:
    """Why an edge breaks the layers, or None."""
    s, t = edge.source, edge.target
    if _within(s, "curvvae_proto"):
        return None if _within(t, "curvvae_proto") else "the wire contract imports neither the library nor the services"
    if _within(s, "curvvae"):
        return "the library never imports the services" if _within(t, "services") else None
    here, there = _service(s), _service(t)
    if there is None or there == here or there == SHARED or here in TOOLS:
        return None
    return f"{here} imports only the library, the contract, {SHARED} and itself (the tools compose the services)"


@pytest.fixture(scope="module")
def graph():
    return import_graph(ROOTS)


def test_the_walk_covers_every_package(graph):
    modules, edges = graph
    assert {"curvvae.sweep", "curvvae.plots", "services.runtime", "services.system.cli", "curvvae_proto.codec"} <= set(
        modules)
    assert len(modules) == sum(len(list(f.rglob("*.py"))) for f in ROOTS.values())
    sources = {e.source.split(".")[0] for e in edges}
    assert sources == {"curvvae", "services", "curvvae_proto"}


def test_no_import_cycle(graph):
    modules, edges = graph
    cycles = find_cycles(edges)
    assert not cycles, "\n" + describe(cycles, modules, REPO)


def test_every_import_keeps_the_layers(graph):
    _, edges = graph
    broken = [f"{e}: {why}" for e in edges if (why := layer_violation(e))]
    assert not broken, "\n".join(broken)


def test_every_service_package_has_a_layer(graph):
    modules, _ = graph
    packages = {_service(m) for m in modules if _within(m, "services")} - {"services"}
    assert packages == {SHARED, *PROCESSES, *TOOLS}, "a new service package: add it to PROCESSES or TOOLS"


def test_lazy_exports_name_real_submodules():
    """services.runtime's lazy table is what lets the walk see `from services.runtime import Service`."""
    tree = ast.parse((ROOTS["services"] / "runtime" / "__init__.py").read_text())
    table = _lazy_exports(tree)
    assert table, "services.runtime no longer has an _EXPORTS table: the walk would miss its imports"
    modules = find_modules(ROOTS)
    assert {f"services.runtime.{m}" for m in table.values()} <= set(modules)


# --- the walker on planted packages --------------------------------------------------------------------


def _package(root: Path, files: dict[str, str]) -> dict[str, Path]:
    for rel, text in files.items():
        path = root / "pkg" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return {"pkg": root / "pkg"}


def test_a_cycle_hidden_inside_functions_fails(tmp_path):
    """Scenario: two modules import each other only inside functions, one of them relatively."""
    roots = _package(tmp_path, {"__init__.py": "", "plots.py": "def fig():\n    from pkg.sweep import grid\n",
                                "sweep.py": "import os\n\ndef run():\n    from . import plots\n"})
    modules, edges = import_graph(roots)
    cycles = find_cycles(edges)
    assert len(cycles) == 1
    assert {e.source for e in cycles[0]} == {"pkg.plots", "pkg.sweep"}
    text = describe(cycles, modules, tmp_path)
    assert "import cycle: pkg.plots -> pkg.sweep -> pkg.plots" in text
    assert "pkg/plots.py:2 imports pkg.sweep" in text and "pkg/sweep.py:4 imports pkg.plots" in text
    with pytest.raises(AssertionError, match="pkg.plots -> pkg.sweep -> pkg.plots"):
        assert not cycles, describe(cycles, modules, tmp_path)


def test_a_cycle_through_a_package_init_fails(tmp_path):
    """Scenario: importing a module of a subpackage runs the subpackage's __init__, which imports back."""
    roots = _package(tmp_path, {"__init__.py": "", "plots.py": "from pkg.sweep.results import grid\n",
                                "sweep/__init__.py": "from .runner import run\n",
                                "sweep/runner.py": "from ..plots import fig\nfrom .results import grid\n",
                                "sweep/results.py": "import math\n"})
    _, edges = import_graph(roots)
    cycles = find_cycles(edges)
    assert [sorted({e.source for e in c}) for c in cycles] == [["pkg.plots", "pkg.sweep", "pkg.sweep.runner"]]


def test_a_longer_cycle_and_every_import_form_are_found(tmp_path):
    roots = _package(tmp_path, {
        "__init__.py": "",
        "a.py": "import pkg.b as b\n",
        "b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.c import C\n",
        "c.py": "import importlib\n\ndef load():\n    return importlib.import_module('pkg.a')\n",
        "lazy/__init__.py": "_EXPORTS = {'Thing': 'impl'}\n",
        "lazy/impl.py": "from .. import d\n",
        "d.py": "class D:\n    def m(self):\n        from pkg.lazy import Thing\n",
    })
    modules, edges = import_graph(roots)
    assert {(e.source, e.target) for e in edges} == {
        ("pkg.a", "pkg.b"), ("pkg.b", "pkg.c"), ("pkg.c", "pkg.a"), ("pkg.lazy.impl", "pkg.d"),
        ("pkg.d", "pkg.lazy"), ("pkg.d", "pkg.lazy.impl")}
    cycles = sorted(find_cycles(edges), key=len)
    assert [[e.source for e in c] for c in cycles] == [["pkg.d", "pkg.lazy.impl"], ["pkg.a", "pkg.b", "pkg.c"]]
    assert "import cycle: pkg.a -> pkg.b -> pkg.c -> pkg.a" in describe(cycles, modules, tmp_path)


def test_a_package_importing_its_own_modules_is_no_cycle(tmp_path):
    """A module's own enclosing packages are already being imported when it runs: no edge back to them."""
    roots = _package(tmp_path, {"__init__.py": "from .x import f\nfrom . import y\n", "x.py": "from pkg.y import g\n",
                                "y.py": "import pkg\nfrom pkg import VERSION\n"})
    _, edges = import_graph(roots)
    assert {(e.source, e.target) for e in edges} == {("pkg", "pkg.x"), ("pkg", "pkg.y"), ("pkg.x", "pkg.y")}
    assert find_cycles(edges) == []


@pytest.mark.parametrize("source, target, broken", [
    ("curvvae_proto.codec", "curvvae.model", True),
    ("curvvae_proto.codec", "services.runtime.config", True),
    ("curvvae_proto.codec", "curvvae_proto.messages", False),
    ("curvvae.cli", "services.system.cli", True),
    ("curvvae.cli", "curvvae_proto.messages", False),
    ("services.planner.core", "services.model_server.core", True),
    ("services.planner.core", "services.system.stack", True),
    ("services.planner.core", "services.runtime.config", False),
    ("services.planner.core", "services.planner.ik", False),
    ("services.planner.core", "curvvae.fork", False),
    ("services.runtime.session", "services.rt_controller.core", True),
    ("services.runtime.session", "services.trials.cli", True),
    ("services", "services.planner", True),
    ("services.console.config", "services.planner.config", False),
    ("services.system.stack", "services.console.main", False),
    ("services.trials.runner", "services.system.send", False),
])
def test_the_layer_rules(source, target, broken):
    assert (layer_violation(Edge(source, target, 1)) is not None) == broken
