"""The package's layers: every import (lazy ones inside functions too) points down, and the
import graph has no cycle. A layer may import any lower layer and its own modules; two
packages of one layer do not import each other."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "pemn_datagen"

# lowest first; each entry is a top-level module or subpackage of pemn_datagen
LAYERS: list[tuple[str, ...]] = [
    ("io", "jit", "layout", "stats"),
    ("config", "resumable"),
    ("scenario",),
    ("sim",),
    ("rl", "data"),
    ("envs", "ego", "export", "predict"),
    ("pipeline",),
    ("cli",),
]
RANK = {name: i for i, layer in enumerate(LAYERS) for name in layer}


def _modules() -> dict[str, Path]:
    out = {}
    for p in PACKAGE.rglob("*.py"):
        parts = list(p.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules that module ``name`` imports, anywhere in its body."""
    base = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        targets = []
        if isinstance(node, ast.ImportFrom):
            if node.level:
                mod = ".".join(base[: len(base) - node.level + 1] + [node.module or ""]).rstrip(".")
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" for a in node.names] + [mod]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        for t in targets:
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
                break
    return found


def _top(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_every_top_level_module_has_a_layer():
    tops = {_top(m) for m in _modules()} - {""}
    assert tops <= set(RANK), f"not in LAYERS: {sorted(tops - set(RANK))}"


def test_imports_point_down():
    modules = _modules()
    wrong = []
    for name, path in modules.items():
        me = _top(name)
        for dep in _imports(name, path, modules):
            other = _top(dep)
            if dep == "pemn_datagen" or other == me:
                continue  # the package root (its version) and one's own package
            if me and other and RANK[other] >= RANK[me]:
                wrong.append(f"{name} -> {dep}")
    assert not wrong, "imports that do not point down:\n" + "\n".join(sorted(wrong))


def test_the_import_graph_has_no_cycle():
    modules = _modules()
    graph = {m: _imports(m, p, modules) - {"pemn_datagen"} for m, p in modules.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if d.startswith(m + "."):
                continue  # a package importing its own modules (its __init__)
            if state.get(d) == 1:
                return stack[stack.index(d) :] + [d]
            if d not in state and (cycle := visit(d)):
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (cycle := visit(m)):
            raise AssertionError("import cycle: " + " -> ".join(cycle))
