"""The layering rule of docs/architecture.md, read from the source: every ``import`` statement
(top-level or inside a function) of ``src/facefactor`` names a package it may name."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent / "src" / "facefactor"

#: Top-level helper modules every package may use (they import only each other).
BASE = {"_atomic", "_jsonfile", "_lock", "_safetensors", "_batching", "progress", "config"}

#: What the lower packages may import besides themselves and BASE.
ALLOWED = {
    "io": set(),
    "geometry": {"io"},
    "data": {"io", "geometry"},
    "metrics": {"io", "geometry", "data"},
    "train": set(),
}


def _imports(path: Path, module: str) -> set[str]:
    """The ``facefactor.<top>`` names imported anywhere in ``path`` (relative imports resolved)."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                names = [".".join(base + ([node.module] if node.module else []))]
            else:
                names = [node.module or ""]
        else:
            continue
        out.update(n.split(".")[1] for n in names if n.startswith("facefactor.") and n.count(".") >= 1)
    return out


def _graph() -> dict[str, set[str]]:
    """``{top-level package or module: the other top-level names it imports}``."""
    graph: dict[str, set[str]] = {}
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        top = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        graph.setdefault(top, set()).update(_imports(path, ".".join(["facefactor", *parts])) - {top})
    return graph


def test_import_walker_resolves_relative_and_lazy_imports(tmp_path):
    f = tmp_path / "mod.py"
    f.write_text("from . import a\nfrom ..models import b\ndef g():\n    import facefactor.viz.render\n"
                 "import numpy\nfrom facefactor import cli\n")
    assert _imports(f, "facefactor.data.mod") == {"data", "models", "viz"}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_lower_layers_import_nothing_above_them(package):
    graph = _graph()
    assert package in graph
    above = graph[package] - BASE - ALLOWED[package]
    assert not above, f"facefactor.{package} imports {sorted(above)} (above it, docs/architecture.md)"


def test_base_modules_and_testing_harness():
    graph = _graph()
    for name in BASE:
        assert graph[name] <= BASE, (name, graph[name] - BASE)
    users = sorted(k for k, v in graph.items() if "_testing" in v)
    assert not users, f"library modules import the test harness facefactor._testing: {users}"


def test_no_cycle_between_packages():
    graph = _graph()
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        path = path + [node]
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(nxt):] + [nxt]))
            if nxt not in state:
                visit(nxt, path)
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
