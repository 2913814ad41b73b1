"""House rules of the engine, read from its source: short functions, no import circles, no reach into the service.

The rules are the project's standards (issue 14's acceptance); the test walks
the AST of every file of ``megcal_core`` so that a new file is covered too.
A function's length is its lines without its docstring: the rule is about
logic, and the same standards ask for full numpydoc docstrings.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "megcal_core"
MAX_LINES = 80
FILES = sorted(PACKAGE.rglob("*.py"))


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in FILES}


def _imported_modules(path: Path) -> set[str]:
    """Every megcal_core module a file imports, at the top or inside a function."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)  # "from . import x" names a module
    return {m for m in found if m in MODULES and m != name}


def test_the_walker_sees_imports_of_every_form():
    # the rule below could pass vacuously if relative imports were missed
    assert "megcal_core.model" in _imported_modules(PACKAGE / "solvers" / "lm.py")
    assert "megcal_core.solvers.fit" in _imported_modules(PACKAGE / "stages" / "fit.py")
    assert "megcal_core.stages.prepare" in _imported_modules(PACKAGE / "calibrate.py")


def _length(node) -> int:
    """Lines of a function without its docstring."""
    lines = node.end_lineno - node.lineno + 1
    first = node.body[0]
    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
        lines -= first.end_lineno - first.lineno + 1
    return lines


def test_the_length_rule_counts_code_and_not_docstrings():
    source = 'def f():\n    """One\n    two."""\n    return 1\n'
    assert _length(ast.parse(source).body[0]) == 2


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_function_is_longer_than_80_lines(path):
    long = [
        f"{node.name} ({_length(node)} lines, line {node.lineno})"
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and _length(node) > MAX_LINES
    ]
    assert not long, long


def test_no_import_circle_between_files():
    graph = {name: _imported_modules(path) for name, path in MODULES.items()}
    assert sum(map(len, graph.values())) > 30  # the graph is really there
    state: dict[str, int] = {}  # 1 on the current path, 2 finished

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                pytest.fail("import circle: " + " -> ".join(path[path.index(nxt):] + [nxt]))
            if nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_the_engine_imports_nothing_from_the_service(path):
    for node in ast.walk(ast.parse(path.read_text())):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
        if isinstance(node, ast.ImportFrom) and node.level == 0:
            names = [node.module or ""]
        assert not any(n == "service" or n.startswith("service.") for n in names), (path, names)
