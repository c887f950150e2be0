"""The import graph of lio/, network/ and filter/: no circle, and the layering of docs/architecture.md.

Every ``import`` / ``from ... import`` anywhere in a file counts (top level, under ``TYPE_CHECKING``,
inside functions); relative imports are resolved, and ``from pkg import name`` is an edge to the
submodule ``pkg.name`` when there is one, else to ``pkg`` (its ``__init__``).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("lio", "network", "filter")
#: The core floor (docs/architecture.md, section Layers), each with its submodules.
CORE = (
    "lio.geometry",
    "lio.data",
    "lio.metrics",
    "lio.trajectory",
    "lio.errors",
    "lio.config",
    "lio.outputs",
    "lio.resources",
    "lio.calibration",
    "lio.envelope",
    "lio.status",
)
#: Third-party packages the core must not import.
CORE_FORBIDDEN = ("torch", "lightning", "pytorch_lightning", "gtsam")


def _modules() -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package's ``__init__``)."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            out[".".join(parts)] = (path, is_pkg)
    return out


MODULES = _modules()


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _imports(module: str, source: str, is_pkg: bool) -> set[str]:
    """Every module name the code ``source`` of ``module`` imports (any package, submodules resolved where known)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source, filename=module)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in MODULES else target)
    return found


def _resolve(name: str) -> str | None:
    """The known module ``name`` stands for (its longest known prefix), None outside the three packages."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in MODULES:
            return candidate
        parts.pop()
    return None


RAW = {m: _imports(m, path.read_text(), is_pkg) for m, (path, is_pkg) in MODULES.items()}
GRAPH = {m: {t for t in map(_resolve, names) if t is not None and t != m} for m, names in RAW.items()}


def _is_core(module: str) -> bool:
    return any(_within(module, c) for c in CORE)


def _cycles(graph: dict[str, set[str]]) -> list[tuple[list[str], list[str]]]:
    """Per strongly connected component with more than one module (Tarjan): a circle through it, as a
    closed path, and all its modules."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def visit(v: str) -> None:  # iterative Tarjan (no recursion limit)
        work = [(v, iter(sorted(graph[v])))]
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = set()
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.add(w)
                    if w == node:
                        break
                if len(comp) > 1:
                    components.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [(_circle_in(comp, graph), sorted(comp)) for comp in components]


def _circle_in(comp: set[str], graph: dict[str, set[str]]) -> list[str]:
    """A shortest closed path through the component's first module (breadth-first)."""
    start = min(comp)
    parent: dict[str, str] = {}
    queue = [start]
    while queue:
        node = queue.pop(0)
        for child in sorted(graph[node] & comp):
            if child == start:
                path = [node]
                while path[-1] != start:
                    path.append(parent[path[-1]])
                return [start, *reversed(path[:-1]), start] if node != start else [start, start]
            if child not in parent:
                parent[child] = node
                queue.append(child)
    return sorted(comp)  # not reached: a component has a circle


def test_the_graph_sees_the_packages():
    assert {"lio.cli", "lio.cli.filtering", "lio.pipeline", "network.export", "filter.sources"} <= set(MODULES)
    assert "lio.pipeline" in GRAPH["lio.cli.filtering"]  # function-level imports count


def test_no_import_circle():
    circles = _cycles(GRAPH)
    assert not circles, "import circles: " + "; ".join(
        f"{' -> '.join(path)} (modules of the circle: {', '.join(comp)})" for path, comp in circles
    )


def test_the_checker_finds_circles_and_resolves_imports():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"d"}}
    assert _cycles(graph) == [(["a", "b", "c", "a"], ["a", "b", "c"])]
    assert _cycles({"a": {"b"}, "b": set()}) == []
    # a package's submodule importing a name from the package's __init__ is an edge back to the package
    pkg = "lio.data.converters"
    assert _imports(f"{pkg}.euroc", f"from {pkg} import FORMATS", False) == {pkg}
    assert _imports(f"{pkg}.euroc", f"from {pkg} import csv", False) == {f"{pkg}.csv"}
    assert _imports(f"{pkg}.euroc", "from . import common\nfrom ._phone import safe_name", False) == {
        f"{pkg}.common",
        f"{pkg}._phone",
    }
    assert _imports(pkg, "from .common import build_sequence", True) == {f"{pkg}.common"}
    assert _imports(f"{pkg}.euroc", "from ...errors import LioError", False) == {"lio.errors"}
    assert _imports("lio.cli", "def f():\n    from lio import pipeline\n    import lio.zoo as z", False) == {
        "lio.pipeline",
        "lio.zoo",
    }
    code = "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from lio.settings import FilterSettings"
    assert "lio.settings" in _imports("lio.estimators", code, False)


def test_network_and_filter_do_not_import_each_other():
    bad = [
        f"{m} -> {t}"
        for m, targets in GRAPH.items()
        for t in targets
        if (_within(m, "network") and _within(t, "filter")) or (_within(m, "filter") and _within(t, "network"))
    ]
    assert not bad, bad


def test_core_imports_neither_network_nor_filter_nor_heavy_packages():
    bad = [
        f"{m} -> {name}"
        for m, names in RAW.items()
        if _is_core(m)
        for name in sorted(names)
        if any(_within(name, p) for p in ("network", "filter", *CORE_FORBIDDEN))
    ]
    assert not bad, bad


def test_core_imports_no_top_floor_module():
    bad = [
        f"{m} -> {t}"
        for m, targets in GRAPH.items()
        if _is_core(m)
        for t in sorted(targets)
        if _within(t, "lio") and t != "lio" and not _is_core(t)
    ]
    assert not bad, bad


def test_filter_imports_no_top_floor_module():
    bad = [
        f"{m} -> {t}"
        for m, targets in GRAPH.items()
        if _within(m, "filter")
        for t in sorted(targets)
        if _within(t, "lio") and t != "lio" and not _is_core(t)
    ]
    assert not bad, bad
