"""The package's layering: the imports between gem's modules go one way only.

Layers, bottom to top (docs/engines.md and the README describe the same data flow):

    core → packings → solver → engines → compare → report → api → studies → cli

(``gem.api`` is the public facade over the layers below it; studies may use it; the CLI
only wires.)

A module may import modules of its own layer or below, never above (core knows nothing
of solver, engines, compare, report or studies; compare nothing of report; …). Every
``import`` statement counts, including those inside functions (a lazy import still makes
the lower layer depend on the upper one).

Import cycles: the graph of module-level imports (what runs when a module is imported)
must have none; that includes cycles through a package's ``__init__``.
"""

from __future__ import annotations

import ast
import pkgutil
from pathlib import Path

import gem

LAYERS = ["core", "packings", "solver", "engines", "compare", "report", "api", "studies", "cli"]


def modules() -> dict[str, Path]:
    root = Path(gem.__file__).parent
    out = {"gem": root / "__init__.py"}
    for info in pkgutil.walk_packages([str(root)], prefix="gem."):
        rel = info.name.split(".")[1:]
        path = root.joinpath(*rel)
        out[info.name] = path / "__init__.py" if info.ispkg else path.with_suffix(".py")
    return out


MODULES = modules()


def layer(module: str) -> int:
    parts = module.split(".")
    if module == "gem" or parts[1] == "core":
        return LAYERS.index("core")  # the package itself only carries __version__
    if parts[1] == "__main__":  # python -m gem: the CLI
        return LAYERS.index("cli")
    return LAYERS.index(parts[1])  # a new top-level module must be placed in LAYERS


def imports(module: str, top_level_only: bool) -> set[str]:
    """The gem modules ``module`` imports (resolved to modules, not attributes)."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for n in names:
            if n == "gem" or n.startswith("gem."):
                while n not in MODULES:
                    n = n.rsplit(".", 1)[0]
                if n != module:
                    found.add(n)
    return found


def test_the_walk_sees_every_module():
    assert {"gem.core.scene", "gem.compare.metrics", "gem.report.markdown", "gem.cli"} <= set(
        MODULES
    )
    assert len(MODULES) >= 30


def test_no_module_imports_a_higher_layer():
    bad = [
        f"{m} ({LAYERS[layer(m)]}) imports {n} ({LAYERS[layer(n)]})"
        for m in sorted(MODULES)
        for n in sorted(imports(m, top_level_only=False))
        if layer(n) > layer(m)
    ]
    assert not bad, "\n".join(bad)


def test_compare_does_not_import_report():
    for m in MODULES:
        if m.startswith("gem.compare"):
            assert not any(n.startswith("gem.report") for n in imports(m, False)), m


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state, stack = {}, []

    def visit(v):
        state[v] = 1
        stack.append(v)
        for w in sorted(graph.get(v, ())):
            if state.get(w) == 1:
                return stack[stack.index(w) :] + [w]
            if w not in state:
                found = visit(w)
                if found:
                    return found
        state[v] = 2
        stack.pop()
        return None

    for v in sorted(graph):
        if v not in state:
            found = visit(v)
            if found:
                return found
    return None


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle():
    graph = {m: imports(m, top_level_only=True) for m in MODULES}
    cycle = find_cycle(graph)
    assert cycle is None, " → ".join(cycle)
