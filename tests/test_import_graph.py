"""The import graph has no cycle, counting the imports inside functions (issue #30).

``.importlinter`` (run by ``lint-imports`` in .ci/run) states the layers; this test needs nothing but the standard
library, so the fast suite catches a cycle even where import-linter is not installed. A node is a subpackage
of ``fgcloud`` or a top-level module, except the runner, whose modules sit in different layers (the stages use
``runner.pipeline``; ``runner.stages`` and ``runner.catalog`` use the stages) and count one by one.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "fgcloud"
#: packages whose modules are nodes of their own
SPLIT = {"runner"}


def node(module: str) -> str | None:
    """The graph node of a dotted module name inside fgcloud (None for the root package itself)."""
    parts = module.split(".")
    if parts[0] != "fgcloud" or len(parts) == 1:
        return None
    if parts[1] in SPLIT and len(parts) > 2:
        return ".".join(parts[1:3])
    return parts[1]


def module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(tree: ast.AST, module: str, is_package: bool) -> set[str]:
    """Every fgcloud module an import statement anywhere in ``tree`` names (functions and classes included)."""
    out = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            out |= {a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom):
            if n.level:
                base = module.split(".")
                base = base[: len(base) - n.level + (1 if is_package else 0)]
                target = ".".join(base + ([n.module] if n.module else []))
            else:
                target = n.module or ""
            out.add(target)
            out |= {f"{target}.{a.name}" for a in n.names}  # `from fgcloud import signals` names a module
    return {m for m in out if m.startswith("fgcloud.")}


def graph() -> dict[str, set[str]]:
    modules = {module_name(p): p for p in SRC.rglob("*.py")}
    edges: dict[str, set[str]] = {}
    for name, path in modules.items():
        src = node(name)
        if src is None:
            continue
        tree = ast.parse(path.read_text(), str(path))
        for target in imported(tree, name, path.name == "__init__.py"):
            if target not in modules:  # `from fgcloud.io import open_cloud`: a name, not a module
                continue
            dst = node(target)
            if dst is not None and dst != src:
                edges.setdefault(src, set()).add(dst)
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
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

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_checker_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_imports_inside_functions():
    tree = ast.parse("def f():\n    from fgcloud.tiling.engine import map_tiles\n")
    assert "fgcloud.tiling.engine" in imported(tree, "fgcloud.io.crop", False)
    assert "runner.pipeline" in graph()["cli"]  # cli/run.py imports the pipeline inside its command


def test_no_import_cycle_between_packages():
    found = cycles(graph())
    assert not found, "import cycles (a package imports one that imports it back): " + "; ".join(
        " <-> ".join(c) for c in found)
