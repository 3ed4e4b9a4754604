"""The package's layers: no import cycles, and no layer imports one above it.

Imports are read from the source with ``ast``, function-level imports included (a cycle hidden
inside a function is still a cycle). Layers, bottom to top: the core (``crowdgp`` except its top
layer), ``crowdgp.models``, ``crowdgp.inference``, ``crowdgp.analysis``, and the top layer
(``crowdgp.cli``, ``crowdgp.commands``, ``crowdgp.api``) that may import anything.
"""

from __future__ import annotations

import ast

import pytest

from crowdgp.analysis.stage_cache import package_sources

TOP = {"crowdgp.cli", "crowdgp.commands", "crowdgp.api"}
ORDER = ["core", "crowdgp.models", "crowdgp.inference", "crowdgp.analysis", "top"]


def layer(module: str) -> str:
    if module in TOP:
        return "top"
    for name in ("crowdgp.models", "crowdgp.inference", "crowdgp.analysis"):
        if module == name or module.startswith(name + "."):
            return name
    return "core"


def import_graph() -> dict[str, set[str]]:
    """``{module: {imported crowdgp modules}}`` over every module, function-level imports too."""
    modules = {name.removesuffix(".__init__") if name.endswith(".__init__") else name: path
               for name, path in package_sources()}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                base = node.module
                if base in modules:
                    edges.add(base)
                edges |= {f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules}
            elif isinstance(node, ast.Import):
                edges |= {a.name for a in node.names if a.name in modules}
        graph[name] = edges - {name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_sees_function_level_imports():
    graph = import_graph()
    # analysis.method_jobs imports the evaluation inside run_method only
    assert "crowdgp.analysis.evaluate" in graph["crowdgp.analysis.method_jobs"]
    assert cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]


def test_no_import_cycles():
    assert cycles(import_graph()) == []


@pytest.mark.parametrize("lower", ORDER[:-1])
def test_no_layer_imports_a_layer_above_it(lower):
    graph = import_graph()
    bad = sorted((m, t) for m, targets in graph.items() if layer(m) == lower for t in targets
                 if ORDER.index(layer(t)) > ORDER.index(lower))
    assert bad == []
