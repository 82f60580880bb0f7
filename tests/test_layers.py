"""The architecture's layers go one way, and no module imports itself in a circle.

Every ``scanfit`` import counts: module level, inside functions and under ``TYPE_CHECKING``,
since a function-local import is how a circle or an upward import hides. The layers, lowest
first, are in :data:`LAYERS` (``docs/design.md`` explains them); a module may import its own
layer and the layers below it, never one above.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

import scanfit
from scanfit import stages

# Lowest first. A package prefix names every module below it.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("scanfit", "scanfit.errors"),
    ("scanfit.geometry",),
    ("scanfit.body",),
    ("scanfit.learning",),
    ("scanfit.io",),
    ("scanfit.pipeline",),
    ("scanfit.world",),
    ("scanfit.bench",),
    ("scanfit.stages",),
)


def package_modules(package_dir: Path, package: str) -> dict[str, Path]:
    """Every module of ``package`` (dotted name -> file) under ``package_dir``."""
    modules = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = (package, *path.relative_to(package_dir).with_suffix("").parts)
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        modules[name] = path
    return modules


def imported_modules(name: str, path: Path, known: set[str]) -> set[str]:
    """The modules of ``known`` that module ``name`` (file ``path``) imports, anywhere in it."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            # `from scanfit.body import skeleton` imports scanfit.body.skeleton.
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base
                       for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def layer_of(module: str) -> int:
    """Index in :data:`LAYERS` of the most specific prefix naming ``module``."""
    best, depth = -1, -1
    for index, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and prefix.count(".") > depth:
                best, depth = index, prefix.count(".")
    if best < 0:
        raise AssertionError(f"{module} is in no layer; add it to LAYERS and docs/design.md")
    return best


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    known = set(modules)
    return {name: imported_modules(name, path, known) for name, path in modules.items()}


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """``importer -> imported`` for every import of a higher layer."""
    return sorted(f"{a} -> {b}" for a, targets in graph.items() for b in targets
                  if layer_of(b) > layer_of(a))


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            # A package's __init__ importing its own submodules is how a package exposes them.
            if w.startswith(v + "."):
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = package_modules(Path(scanfit.__file__).parent, "scanfit")
    modules.update(package_modules(Path(stages.__file__).parent, "scanfit.stages"))
    return import_graph(modules)


def test_every_module_is_in_a_layer(graph):
    for module in graph:
        layer_of(module)


def test_no_layer_imports_a_layer_above_it(graph):
    assert upward_imports(graph) == []


def test_no_modules_import_each_other_in_a_circle(graph):
    assert import_cycles(graph) == []


def test_the_checks_catch_an_upward_import_and_a_circle(tmp_path):
    package = tmp_path / "scanfit"
    for sub in ("body", "learning"):
        (package / sub).mkdir(parents=True)
        (package / sub / "__init__.py").write_text("")
    (package / "__init__.py").write_text("")
    (package / "body" / "skeleton.py").write_text("def f():\n    from scanfit.learning import fit\n")
    (package / "learning" / "fit.py").write_text("from ..body import skeleton\n")
    graph = import_graph(package_modules(package, "scanfit"))
    assert upward_imports(graph) == ["scanfit.body.skeleton -> scanfit.learning.fit"]
    assert import_cycles(graph) == [["scanfit.body.skeleton", "scanfit.learning.fit"]]
