"""The package's modules import each other without cycles.

Every ``import`` / ``from ... import`` of ``timelapse_velocity`` modules counts, including
imports inside functions (a cycle hidden in a function is still a cycle), except those under
``if TYPE_CHECKING:``. A package's ``__init__`` importing its own submodules is an ordinary
edge like any other.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = "timelapse_velocity"
ROOT = Path(__file__).resolve().parents[1] / "core" / PACKAGE


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """dotted module name -> file, for every module of the package."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        parts = list(p.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for child in node.body for n in ast.walk(child))
    return skip


def _targets(module: str, is_package: bool, node: ast.Import | ast.ImportFrom) -> list[str]:
    """The dotted names an import statement imports. ``from m import x`` imports ``m.x``
    when that is a module; otherwise ``m`` (x is an attribute of ``m``)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level:
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        origin = ".".join(base + ([node.module] if node.module else []))
    else:
        origin = node.module or ""
    return [f"{origin}.{a.name}" for a in node.names]


def _nearest_modules(names: set[str], files: dict[str, Path]) -> set[str]:
    """Each dotted name -> the longest prefix that is a module of the package."""
    out = set()
    for name in names:
        while name not in files and "." in name:
            name = name.rsplit(".", 1)[0]
        if name in files:
            out.add(name)
    return out


def import_graph(files: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the package's modules it imports (the nearest existing module of a name)."""
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        skip = _type_checking_nodes(tree)
        deps: set[str] = set()
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)) or id(node) in skip:
                continue
            for name in _targets(module, path.name == "__init__.py", node):
                if name.startswith(PACKAGE):
                    deps.add(name)
        graph[module] = _nearest_modules(deps, files) - {module}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def test_no_import_cycles():
    graph = import_graph(module_files())
    assert len(graph) > 40  # the whole package was read
    assert cycles(graph) == []


def test_the_cycle_finder_finds_cycles(tmp_path):
    pkg = tmp_path / PACKAGE
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from . import b\n")
    (pkg / "b.py").write_text("def f():\n    from .sub.c import g\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "c.py").write_text(
        "from ..a import x\nfrom typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from .. import d\n"
    )
    (pkg / "d.py").write_text("from timelapse_velocity.sub import c\n")
    graph = import_graph(module_files(pkg))
    assert graph[f"{PACKAGE}.sub.c"] == {f"{PACKAGE}.a"}
    assert cycles(graph) == [[f"{PACKAGE}.a", f"{PACKAGE}.b", f"{PACKAGE}.sub.c"]]
