"""The house rules of service/, read from its source: function length, import circles, layering.

Walks the AST of every file, so the rules hold for code not yet written too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SERVICE = ROOT / "service"
MAX_FUNCTION_LINES = 80

# The domains from the bottom up: a domain's modules import only domains below
# it. Routers are the HTTP edge: they may import auth (the guard on every route)
# and the uploads room (which sits above the domains it records into).
DOMAINS = ["audit", "auth", "calibrators", "devices", "calibrations", "sessions", "notifications", "jobs", "reports", "web"]
EDGE_EXTRAS = {"auth", "uploads"}


def _modules() -> dict[str, Path]:
    return {".".join(p.relative_to(ROOT).with_suffix("").parts): p for p in SERVICE.rglob("*.py")}


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The service modules a module imports, anywhere in it (a lazy import inside a function counts)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")
            if node.level:
                base = base[: len(base) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            targets = [f"{prefix}.{a.name}" for a in node.names] + [prefix]
        else:
            continue
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name and target != "service":
                found.add(target)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    # A package's __init__ is imported on the way to each of its modules; it is no edge of its own.
    return {n: {t for t in ts if not (modules[t].name == "__init__.py" and n.startswith(t + "."))} for n, ts in graph.items()}


def test_no_function_is_longer_than_80_lines():
    long = []
    for name, path in _modules().items():
        for node in ast.walk(_tree(path)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                start = min([node.lineno] + [d.lineno for d in node.decorator_list])
                if node.end_lineno - start + 1 > MAX_FUNCTION_LINES:
                    long.append(f"{name}.{node.name}: {node.end_lineno - start + 1} lines")
    assert long == []


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_no_import_circle_between_files():
    assert _cycle(_graph()) is None


def _domain(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 and parts[1] in DOMAINS else None


def test_every_domain_package_is_ranked():
    packages = {p.parent.name for p in SERVICE.glob("*/__init__.py")}
    assert packages == set(DOMAINS)


def test_domains_import_only_lower_domains():
    wrong = []
    for module, targets in _graph().items():
        domain = _domain(module)
        if domain is None:
            continue
        allowed = set(DOMAINS[: DOMAINS.index(domain) + 1])
        edge = module.endswith(".router")
        for target in targets:
            other = _domain(target) or target.split(".")[1]
            if other in DOMAINS and other not in allowed and not (edge and other in EDGE_EXTRAS):
                wrong.append(f"{module} imports {target}")
            if other == "uploads" and not edge:
                wrong.append(f"{module} imports {target}: the uploads room is above the domains")
    assert wrong == []


def test_the_worker_imports_services_not_models():
    models = sorted(t for t in _graph()["service.worker"] if t.endswith(".models") or t == "service.models")
    assert models == []


@pytest.mark.parametrize("rule", ["worker", "layering"])
def test_the_rules_see_a_violation(rule, monkeypatch):
    """Each rule fails on a graph that breaks it: the checks are not vacuous."""
    graph = _graph()
    if rule == "worker":
        graph["service.worker"] = graph["service.worker"] | {"service.jobs.models"}
        monkeypatch.setattr(__import__(__name__), "_graph", lambda: graph, raising=False)
        with pytest.raises(AssertionError):
            test_the_worker_imports_services_not_models()
    else:
        graph["service.audit.service"] = graph["service.audit.service"] | {"service.jobs.service"}
        monkeypatch.setattr(__import__(__name__), "_graph", lambda: graph, raising=False)
        with pytest.raises(AssertionError):
            test_domains_import_only_lower_domains()


SPEAKS_NO_HTTP = ("service.py", "repository.py", "queue.py", "models.py")


def _http_imports(path: Path) -> list[str]:
    found = []
    for node in ast.walk(_tree(path)):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
            [("." * node.level) + (node.module or "")] if isinstance(node, ast.ImportFrom) else []
        )
        found += [n for n in names if n.split(".")[0] in ("fastapi", "starlette") or n.lstrip(".") == "errors"]
    return found


def test_domain_services_and_the_worker_speak_no_http():
    """They raise domain errors (service/exceptions.py); only the edge (errors.py, routers) knows HTTP."""
    paths = [p for p in SERVICE.glob("*/*.py") if p.name in SPEAKS_NO_HTTP] + [SERVICE / "worker.py"]
    assert len(paths) > 10
    assert {str(p.relative_to(ROOT)): _http_imports(p) for p in paths if _http_imports(p)} == {}


# The statement builders: a module that calls one is building a query.
STATEMENTS = {"select", "update", "delete", "insert", "text"}
# How service code names a session or connection: a query method called on one runs a query.
SESSIONS = {"db", "session", "conn", "connection"}
QUERY_METHODS = {"execute", "scalar", "scalars", "get"}
# db.py reads the database's clock with one raw statement; it is the engine, not a room.
QUERY_OUTSIDE_REPOSITORIES = {"service.db"}


def _type_checking_nodes(tree: ast.Module) -> set[int]:
    """The nodes inside ``if TYPE_CHECKING:`` blocks: imports there name a type and run nothing."""
    inside = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            inside |= {id(n) for child in node.body for n in ast.walk(child)}
    return inside


def _queries(tree: ast.Module) -> list[str]:
    """Where a module builds or runs a query: a sqlalchemy statement builder, or ``db.execute/scalar(s)/get``."""
    builders = {
        a.asname or a.name
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "sqlalchemy"
        for a in node.names
        if a.name in STATEMENTS
    }
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Name) and f.id in builders:
            found.append(f"{f.id}( at line {node.lineno}")
        elif isinstance(f, ast.Attribute) and f.attr in QUERY_METHODS and isinstance(f.value, ast.Name) and f.value.id in SESSIONS:
            found.append(f"{f.value.id}.{f.attr}( at line {node.lineno}")
    return found


def _foreign_models(name: str, tree: ast.Module, modules: dict[str, Path]) -> list[str]:
    """The other rooms' models modules a module imports at run time."""
    package = name.rpartition(".")[0]
    typing_only = _type_checking_nodes(tree)
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom) or id(node) in typing_only:
            continue
        base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
        target = ".".join(base + ([node.module] if node.module else []))
        if target.endswith(".models") and target in modules and _domain(target) != _domain(name):
            found.append(target)
    return found


def test_queries_live_in_repositories():
    """Polar's rule (issue 14): a room's queries are in its repository.py; services and the rest only call them."""
    found = {
        name: _queries(_tree(path))
        for name, path in _modules().items()
        if path.name != "repository.py" and name not in QUERY_OUTSIDE_REPOSITORIES
    }
    assert {name: q for name, q in found.items() if q} == {}


def test_only_repositories_read_another_rooms_models():
    """A room's rows reach other rooms through its service or repository; joins across tables live in repositories."""
    modules = _modules()
    found = {
        name: _foreign_models(name, _tree(path), modules)
        for name, path in modules.items()
        if _domain(name) is not None and path.name != "repository.py"
    }
    assert {name: m for name, m in found.items() if m} == {}


def test_the_query_rules_see_a_violation():
    """Both rules fail on code that breaks them: the checks are not vacuous."""
    service = ast.parse("from sqlalchemy import select\ndef f(db):\n    db.get(Row, 1)\n    return select(Row)\n")
    assert _queries(service) == ["db.get( at line 3", "select( at line 4"]
    modules = _modules()
    reader = ast.parse("from ..devices.models import DeviceRow\nfrom .models import JobRow\n")
    assert _foreign_models("service.jobs.service", reader, modules) == ["service.devices.models"]
    typed = ast.parse("if TYPE_CHECKING:\n    from ..devices.models import DeviceRow\n")
    assert _foreign_models("service.jobs.service", typed, modules) == []


def _response_classes() -> set[type]:
    """Every pydantic model a route answers with, and every model nested in one: the shapes of the HTTP edge."""
    import importlib
    import typing

    from pydantic import BaseModel

    found: set[type] = set()

    def visit(annotation) -> None:
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            if annotation not in found:
                found.add(annotation)
                for field in annotation.model_fields.values():
                    visit(field.annotation)
        for arg in typing.get_args(annotation):
            visit(arg)

    for path in SERVICE.glob("*/router.py"):
        module = importlib.import_module(f"service.{path.parent.name}.router")
        for route in module.router.routes:
            visit(getattr(route, "response_model", None))
    return found


def _schema_imports(name: str, tree: ast.Module) -> list[tuple[str, str]]:
    """(module, name) of each name a module imports from a ``schemas`` module, at run time or for typing."""
    package = name.rpartition(".")[0].split(".")
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").rpartition(".")[2] == "schemas":
            base = package[: len(package) - node.level + 1] if node.level else []
            found += [(".".join(base + [node.module]), a.name) for a in node.names]
    return found


def _responses_imported(name: str, tree: ast.Module, responses: set[type]) -> list[str]:
    import importlib

    return [f"{m}.{n}" for m, n in _schema_imports(name, tree) if getattr(importlib.import_module(m), n) in responses]


def test_domain_services_return_domain_objects_not_response_schemas():
    """A service hands rows or small frozen dataclasses to its router, which builds the response (issue 14).

    Read from the source: a service module imports no class any route answers with, from any room's
    schemas (request bodies and plain types such as ``Status`` it may use).
    """
    responses = _response_classes()
    assert len(responses) > 15  # the routes were read: JobOut, SessionOut, AuditPage, ... are among them
    found = {
        name: _responses_imported(name, _tree(path), responses)
        for name, path in _modules().items()
        if path.name == "service.py"
    }
    assert {name: r for name, r in found.items() if r} == {}


def test_the_response_rule_sees_a_violation():
    responses = _response_classes()
    building = ast.parse("from .schemas import CalibrationRef, JobOut\nfrom ..sessions.schemas import SessionCreate\n")
    assert _responses_imported("service.jobs.service", building, responses) == [
        "service.jobs.schemas.CalibrationRef", "service.jobs.schemas.JobOut",
    ]
