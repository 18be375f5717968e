"""The packages' import graph, read from the source (ast, nothing imported): no import
circles, and the layers assets < dronesim (flight) < acoustics < attacks imported only
downwards, except by the command-line modules named below."""

import ast
import functools
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]

PACKAGES = ("assets", "dronesim", "acoustics", "attacks")
"""The layers, lowest first: a module may import its own layer and the ones before it."""

LAZY_SEAMS = {
    ("acoustics.rooms", "acoustics.naf"): "load_room('naf:F.pt') opens a field's room",
    ("acoustics.rooms", "acoustics.tail"): "load_room('tail:R') opens a room with a modelled tail",
}
"""Function-level imports that close a circle on purpose, each with its reason (the circle
exists only when the function runs, after both modules are loaded)."""

COMMAND_UPWARD = {
    ("dronesim.cli_fly", "acoustics.rooms"): "`fly --room NAME` loads the room",
    ("dronesim.cli_fly", "attacks.checkpoint"): "`fly --sensor acoustic` loads the localizer",
    ("dronesim.cli_fly", "attacks.closed_loop"): "`fly --sensor acoustic` closes the loop",
    ("dronesim.cli_fly", "attacks.closed_loop_race"): "`fly --defense flown` flies its race",
    ("dronesim.cli_fly", "attacks.train"): "`fly --sensor acoustic`: the model's mic array",
}
"""Upward imports of command modules (inside their run functions): `dronesim fly` is the
flight command that can fly on the acoustic localizer. Library code imports downwards."""


@functools.cache
def _graph() -> dict[tuple[str, str], bool]:
    """The packages' import edges (read once per session)."""
    return _edges(_modules())


def _modules() -> dict[str, object]:
    mods = {}
    for pkg in PACKAGES:
        for path in (REPO_ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(REPO_ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def _edges(mods) -> dict[tuple[str, str], bool]:
    """(importer, imported) -> True if imported at module level (else only in functions)."""

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    edges: dict[tuple[str, str], bool] = {}
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]

        def add(target, top, mod=mod):
            if target and target != mod:
                edges[(mod, target)] = edges.get((mod, target), False) or top

        def visit(node, top, package=package, add=add):
            for ch in ast.iter_child_nodes(node):
                inner = top and not isinstance(ch, ast.FunctionDef | ast.AsyncFunctionDef)
                if isinstance(ch, ast.Import):
                    for a in ch.names:
                        add(resolve(a.name), inner)
                elif isinstance(ch, ast.ImportFrom):
                    base = ch.module or ""
                    if ch.level:
                        up = package.split(".")[: len(package.split(".")) - ch.level + 1]
                        base = ".".join(up + ([ch.module] if ch.module else []))
                    for a in ch.names:
                        full = f"{base}.{a.name}"
                        add(full if full in mods else resolve(base), inner)
                visit(ch, inner)

        visit(ast.parse(path.read_text()), True)
    return edges


def _cycles(edges) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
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

    for v in list(graph):
        if v not in index:
            visit(v)
    return out


def test_the_scanner_sees_the_imports():
    edges = _graph()
    assert edges[("attacks.problem", "attacks.pgd")] is True  # module level
    assert edges[("dronesim.cli_fly", "attacks.closed_loop")] is False  # in a function
    assert _cycles({("a", "b"): True, ("b", "c"): True, ("c", "a"): True}) == [["a", "b", "c"]]


def test_no_import_circles():
    edges = _graph()
    assert _cycles([e for e, top in edges.items() if top]) == []  # none at import time
    lazy = [e for e in edges if e not in LAZY_SEAMS]
    assert _cycles(lazy) == [], "a function-level import closes a circle"


def test_imports_go_down_the_layers():
    layer = {p: i for i, p in enumerate(PACKAGES)}
    up = {(a, b) for a, b in _graph() if layer[b.split(".")[0]] > layer[a.split(".")[0]]}
    assert up == set(COMMAND_UPWARD)
