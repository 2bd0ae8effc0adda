"""The layering of the packages, read from their source: app → backend → policy → robot.

A module may import from its own layer or any layer below it, never above; and no two
modules import each other, directly or round a longer circle, at import time. The
frontend holds no Python. Both checks read the files with ``ast`` only.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("robot", "policy", "backend", "app")  # lowest first
PACKAGE = "tactilab"


def module_files() -> dict[str, Path]:
    """``{"tactilab.backend.trials.store": path}`` for every module of the four layers."""
    modules = {}
    for layer in LAYERS:
        for path in sorted((ROOT / layer).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([PACKAGE, *parts])] = path
    return modules


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, int, bool]]:
    """``(imported module, line, at_import_time)`` for each tactilab import of ``module``.

    ``at_import_time`` is false for imports inside functions (and under ``TYPE_CHECKING``),
    which cannot make an import circle.
    """
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    found: list[tuple[str, int, bool]] = []

    def visit(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            child_top = top
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                child_top = False
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                child_top = False
            if isinstance(child, ast.Import):
                for alias in child.names:
                    if alias.name.startswith(PACKAGE + "."):
                        found.append((_owner(alias.name, modules), child.lineno, top))
            elif isinstance(child, ast.ImportFrom):
                target = _resolve(module, is_package, child)
                if not target.startswith(PACKAGE + "."):
                    continue
                for alias in child.names:
                    full = f"{target}.{alias.name}"
                    found.append((full if full in modules else _owner(target, modules), child.lineno, top))
            visit(child, child_top)

    visit(tree, True)
    return found


def _owner(name: str, modules: dict[str, Path]) -> str:
    while name and name not in modules:
        name = name.rsplit(".", 1)[0] if "." in name else ""
    return name


def layer_of(module: str) -> int:
    return LAYERS.index(module.split(".")[1])


def upward_imports() -> list[str]:
    modules = module_files()
    bad = []
    for module, path in modules.items():
        for target, line, _ in imports_of(module, path, modules):
            if target and layer_of(target) > layer_of(module):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    return bad


def import_cycles() -> list[list[str]]:
    """Strongly connected groups (more than one module) of the import graph (lazy imports too).

    A package's ``__init__`` importing its own submodules is not counted as an edge back
    from the submodule: Python imports the package first in any case.
    """
    modules = module_files()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        for target, _, _at_import_time in imports_of(module, path, modules):
            if target and target != module and not module.startswith(target + "."):
                graph[module].add(target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []
    counter = [0]

    def strongconnect(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in graph:
        if v not in index:
            strongconnect(v)
    return groups


def long_functions(limit_lines: int = 80) -> list[str]:
    """Functions longer than ``limit_lines`` lines in the packages (tests excluded)."""
    long = []
    for path in module_files().values():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > limit_lines:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    return long


def test_no_module_imports_from_a_layer_above() -> None:
    assert upward_imports() == []


def test_no_import_circles() -> None:
    assert import_cycles() == []


def test_no_function_over_80_lines() -> None:
    assert long_functions() == []


def test_the_checker_sees_an_upward_import(tmp_path) -> None:
    # The checks must be able to fail: a robot module reaching into the app is reported.
    modules = {"tactilab.robot.x": tmp_path / "x.py", "tactilab.app.cli": tmp_path / "cli.py"}
    modules["tactilab.robot.x"].write_text("from ..app.cli import main\nimport tactilab.app.cli\n")
    found = imports_of("tactilab.robot.x", modules["tactilab.robot.x"], modules)
    assert [t for t, _, _ in found] == ["tactilab.app.cli", "tactilab.app.cli"]
    assert layer_of(found[0][0]) > layer_of("tactilab.robot.x")
