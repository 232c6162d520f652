"""The package's import graph has no cycle, and its layers import only downwards.

Every ``import``/``from ... import`` statement counts, module level or inside a function (a lazy
import is still a dependency). An edge goes to the module named (``from meltcast.x import y``
where ``meltcast.x.y`` is a module counts as an edge to it); a package's ``__init__`` is not
implied by importing one of its submodules, so a package may re-export from below it.
"""

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"


def _modules() -> dict[str, Path]:
    out = {}
    for f in (SRC / "meltcast").rglob("*.py"):
        parts = f.relative_to(SRC).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def import_graph() -> dict[str, set[str]]:
    mods = _modules()
    graph = {m: set() for m in mods}
    for m, f in mods.items():
        pkg = m if f.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                while t and t not in mods:  # `import meltcast.dem.kernels as K` names a module
                    t = t.rpartition(".")[0]
                if t and t.startswith("meltcast") and t != m:
                    graph[m].add(t)
    return graph


def _cycle(graph):
    state, stack = {}, []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for d in sorted(graph[n]):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_no_import_cycle():
    cycle = _cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


# Lower layers never import higher ones (ARCHITECTURE.md). Each entry: a layer and what it must not import.
FORBIDDEN = {
    "meltcast.errors": ("meltcast.",),
    "meltcast.resources": ("meltcast.",),
    "meltcast.validation": ("meltcast.materials", "meltcast.simplex", "meltcast.rheology", "meltcast.dem",
                            "meltcast.geometry", "meltcast.models", "meltcast.campaign", "meltcast.study",
                            "meltcast.report", "meltcast.cli", "meltcast.progress", "meltcast.resources"),
    "meltcast.materials": ("meltcast.dem", "meltcast.geometry", "meltcast.models", "meltcast.campaign",
                           "meltcast.study", "meltcast.report", "meltcast.cli"),
    "meltcast.geometry": ("meltcast.dem", "meltcast.models", "meltcast.campaign", "meltcast.study",
                          "meltcast.report", "meltcast.cli"),
    "meltcast.dem": ("meltcast.models", "meltcast.campaign", "meltcast.study", "meltcast.report", "meltcast.cli"),
    "meltcast.models": ("meltcast.dem", "meltcast.campaign", "meltcast.study", "meltcast.report", "meltcast.cli"),
    "meltcast.campaign": ("meltcast.study", "meltcast.report", "meltcast.cli"),
    "meltcast.study": ("meltcast.report", "meltcast.cli"),
    "meltcast.report": ("meltcast.cli",),
}


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layers_import_only_downwards(layer):
    graph = import_graph()
    bad = [(m, d) for m, deps in graph.items() if m == layer or m.startswith(layer + ".")
           for d in deps if any(d.startswith(f) for f in FORBIDDEN[layer]) and not d.startswith(layer)]
    assert not bad, f"{layer} imports a higher layer: {bad}"
