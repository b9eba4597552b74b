"""Imports point down only (docs/DESIGN.md, Layout), inside functions too: model -> planning ->
training / serving -> diagnostics -> benchmarking, and testing (the harness) above serving. The
simulator (hydra_sim) is driven by the model, so only diagnostics and benchmarking may import it,
and it imports no torch. The modules at hydra_server's top (timing, the gRPC health probe) import
no layer. And no two modules of hydra_server, hydra_client and hydra_sim import each other,
directly or around a circle."""

import ast
from itertools import pairwise
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "hydra_server"
PACKAGES = ("hydra_server", "hydra_client", "hydra_sim")
LAYERS = ("model", "planning", "training", "serving", "diagnostics", "benchmarking", "testing")
# What each layer may import besides itself.
ALLOWED = {"model": set(), "planning": {"model"}, "training": {"model", "planning"},
           "serving": {"model", "planning"}, "diagnostics": {"model", "planning", "training", "hydra_sim"},
           "benchmarking": {"model", "planning", "training", "serving", "diagnostics", "hydra_sim"},
           "testing": {"model", "planning", "serving"}}


def module_parts(path: Path, top: Path) -> list[str]:
    """The dotted name of the module at ``path`` (a package's ``__init__.py`` is the package), as
    parts; ``top`` is the folder holding the top-level packages."""
    parts = list(path.relative_to(top).with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def imports(path: Path, parts: list[str]):
    """(line, module, names) for every import in ``path``, nested ones included, relative ones made
    absolute: ``import m`` gives (line, "m", []), ``from m import a, b`` (line, "m", ["a", "b"]);
    ``parts`` is the module's dotted name (:func:`module_parts`)."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, []
        elif isinstance(node, ast.ImportFrom):
            module = node.module
            if node.level:
                base = ".".join(parts[:len(parts) - node.level + (path.name == "__init__.py")])
                module = f"{base}.{module}" if module else base
            yield node.lineno, module, [alias.name for alias in node.names]


def imported_layers(path: Path, package: str, root: Path = ROOT) -> dict[str, int]:
    """Layer (or hydra_sim) -> first line importing it, over every import in ``path``, nested ones
    included; ``path`` a module of hydra_server.<package> under ``root``."""
    parts = ["hydra_server", *module_parts(path, root)]
    out: dict[str, int] = {}
    for line, module, names in imports(path, parts):
        for bits in (n.split(".") for n in [module, *(f"{module}.{a}" for a in names)]):
            if bits[0] == "hydra_sim":
                out.setdefault("hydra_sim", line)
            elif bits[0] == "hydra_server" and len(bits) > 1 and bits[1] in LAYERS:
                out.setdefault(bits[1], line)
    return out


@pytest.mark.parametrize("package", LAYERS)
def test_imports_point_down_only(package):
    bad = [f"{path.relative_to(ROOT.parent)}:{line} imports {layer}"
           for path in sorted((ROOT / package).rglob("*.py"))
           for layer, line in imported_layers(path, package).items()
           if layer != package and layer not in ALLOWED[package]]
    assert not bad, "\n".join(bad)


def test_top_level_modules_import_no_layer():
    tops = sorted(p for p in ROOT.glob("*.py") if p.name != "__init__.py")
    assert {p.stem for p in tops} >= {"timing", "grpc_health_probe"}
    bad = [f"{path.relative_to(ROOT.parent)}:{line} imports {layer}"
           for path in tops for layer, line in imported_layers(path, path.stem).items()]
    assert not bad, "\n".join(bad)


def test_simulator_imports_no_torch():
    bad = [f"{path.relative_to(ROOT.parent)}:{line} imports {module}"
           for path in sorted((ROOT.parent / "hydra_sim").rglob("*.py"))
           for line, module, _ in imports(path, module_parts(path, ROOT.parent))
           if module.split(".")[0] == "torch"]
    assert not bad, "\n".join(bad)


def test_the_check_sees_lazy_and_relative_imports(tmp_path):
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "x.py").write_text(
        "from .config import C\n\ndef f():\n    from ..training.gnm import GNMDataset\n"
        "    from hydra_server import serving\n    import hydra_sim.world\n")
    (tmp_path / "model" / "__init__.py").write_text("from ..planning import History\n")
    assert imported_layers(tmp_path / "model" / "x.py", "model", tmp_path) == {
        "model": 1, "training": 4, "serving": 5, "hydra_sim": 6}
    assert imported_layers(tmp_path / "model" / "__init__.py", "model", tmp_path) == {"planning": 1}


# --- no import circles ---------------------------------------------------------------------------

def import_graph(top: Path, packages=PACKAGES) -> dict[str, dict[str, tuple[str, int]]]:
    """Module -> {module it imports: (file, line)} over the modules of ``packages`` under ``top``.

    ``from a.b import c`` counts as importing the module ``a.b.c`` where there is one, else
    ``a.b`` (a package's ``__init__``): a name a package merely re-exports would otherwise tie
    every module importing it to every module the ``__init__`` imports."""
    files = {".".join(module_parts(p, top)): p for pkg in packages for p in sorted((top / pkg).rglob("*.py"))}
    graph: dict[str, dict[str, tuple[str, int]]] = {}
    for name, path in files.items():
        edges = graph.setdefault(name, {})
        for line, module, names in imports(path, name.split(".")):
            for target in ([f"{module}.{a}" if f"{module}.{a}" in files else module for a in names] or [module]):
                if target in files and target != name:
                    edges.setdefault(target, (str(path.relative_to(top)), line))
    return graph


def import_cycles(graph: dict[str, dict]) -> list[list[str]]:
    """One circle per group of modules that import each other (a strongly connected component of
    more than one module), as [m0, m1, ..., m0]."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[set[str]] = []
    for root, edges in graph.items():  # Tarjan's algorithm, iteratively: no recursion limit to mind
        if root in index:
            continue
        work = [(root, iter(edges))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            nxt = next((t for t in it if t not in index or t in on_stack), None)
            if nxt is not None:
                if nxt in index:
                    low[node] = min(low[node], index[nxt])
                else:
                    index[nxt] = low[nxt] = len(index)
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(graph[nxt])))
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    group.add(member)
                    if member == node:
                        break
                if len(group) > 1:
                    groups.append(group)
    return [_circle(graph, group) for group in groups]


def _circle(graph: dict[str, dict], group: set[str]) -> list[str]:
    """The shortest way round ``group`` from its first module back to it (breadth first)."""
    start = min(group)
    paths = {start: [start]}
    frontier = [start]
    while True:
        reached = []
        for node in frontier:
            for t in graph[node]:
                if t == start:
                    return paths[node] + [start]
                if t in group and t not in paths:
                    paths[t] = paths[node] + [t]
                    reached.append(t)
        frontier = reached


def _describe(graph: dict, cycle: list[str]) -> str:
    """``a (file:line) -> b (file:line) -> a``: each import where it stands."""
    steps = [f"{a} ({graph[a][b][0]}:{graph[a][b][1]})" for a, b in pairwise(cycle)]
    return " -> ".join([*steps, cycle[-1]])


def test_no_import_cycles():
    graph = import_graph(ROOT.parent)
    assert "hydra_client.session" in graph and "hydra_sim.world" in graph  # all three packages walked
    cycles = import_cycles(graph)
    assert not cycles, "modules importing each other:\n" + "\n".join(_describe(graph, c) for c in cycles)


def test_the_cycle_check_sees_lazy_relative_and_package_imports(tmp_path):
    pkg = tmp_path / "hydra_server" / "benchmarking"
    pkg.mkdir(parents=True)
    (tmp_path / "hydra_server" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("from .a import f\n")
    # a -> b inside a function, b -> c absolutely, c -> a relatively; d imports a re-exported name.
    (pkg / "a.py").write_text("def f():\n    from .b import g\n")
    (pkg / "b.py").write_text("from hydra_server.benchmarking import c\n")
    (pkg / "c.py").write_text("import os\nfrom . import a\n")
    (pkg / "d.py").write_text("from hydra_server.benchmarking import f\n")
    graph = import_graph(tmp_path, ("hydra_server",))
    a, b, c, d = (f"hydra_server.benchmarking.{m}" for m in "abcd")
    assert graph["hydra_server.benchmarking"] == {a: ("hydra_server/benchmarking/__init__.py", 1)}
    assert graph[c] == {a: ("hydra_server/benchmarking/c.py", 2)}
    assert graph[d] == {"hydra_server.benchmarking": ("hydra_server/benchmarking/d.py", 1)}
    assert import_cycles(graph) == [[a, b, c, a]]
    # A module the package's __init__ imports may import a sibling through the package: no circle.
    (pkg / "a.py").write_text("from hydra_server.benchmarking import c\n")
    (pkg / "c.py").write_text("")
    assert import_cycles(import_graph(tmp_path, ("hydra_server",))) == []
