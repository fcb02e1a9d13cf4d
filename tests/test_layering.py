"""The package's layers: every import under src/imr points down (or within its layer) and no two
modules import each other, directly or through others. Function-level imports count too, so a
lazy import cannot hide an edge."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# Lowest first. A module may import its own layer and the layers before it, never one after.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("imr", "imr.constants", "imr.geometry", "imr.config", "imr.paths", "imr.io", "imr.batch"),
    ("imr.data",),
    ("imr.model",),
    ("imr.inference",),
    ("imr.evaluation",),
    ("imr.training",),
    ("imr.viz",),
    ("imr.pipeline",),
    ("imr.demo", "imr.experiments", "imr.bench"),
    ("imr.commands",),
    ("imr.cli",),
)


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted((SRC / "imr").rglob("*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The imr modules ``name`` imports anywhere in its body (top level or inside functions)."""
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - node.level + 1]
                base = ".".join(pkg + ([base] if base else []))
            for a in node.names:  # `from imr.x import y` imports the module imr.x.y if there is one
                found.add(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base)
    return {m for m in found if m in modules and m != name}


def _layer(name: str) -> int:
    best, depth = None, -1
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and len(p) > depth and (p != "imr" or name == "imr"):
                best, depth = i, len(p)
    assert best is not None, f"{name}: not in any layer of tests/test_layering.py; add it to LAYERS"
    return best


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def test_every_module_has_a_layer():
    for name in _graph():
        _layer(name)


def test_no_import_points_up():
    up = [f"{a} (layer {_layer(a)}) imports {b} (layer {_layer(b)})"
          for a, deps in _graph().items() for b in sorted(deps) if _layer(b) > _layer(a)]
    assert not up, "upward imports:\n" + "\n".join(up)


def test_no_import_cycles():
    graph = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_walk_sees_function_level_imports():
    # commands import their stage inside run() (start-up time); the walk must still see the edge
    assert "imr.training.train" in _graph()["imr.commands.train"]
