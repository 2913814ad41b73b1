"""Every error as ``application/problem+json`` (RFC 9457).

Services raise a :class:`Problem` subclass with a ``detail`` that names what
was wrong and what was expected; the handlers here render it, and render
FastAPI's own errors (validation, unknown route, wrong method) the same way.
An unexpected exception becomes a 500 whose body says nothing of the code.
"""

from __future__ import annotations

import logging
import uuid
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from .auth.permissions import allowed_methods
from .db import DATABASE_UNAVAILABLE

log = logging.getLogger("megcal.errors")

PROBLEM_JSON = "application/problem+json"

# The shape of every error body, declared for every route in the OpenAPI
# schema (as the 4XX and 5XX responses), so that clients and the schema
# fuzzer know what an error looks like.
PROBLEM_SCHEMA = {
    "type": "object",
    "title": "Problem",
    "description": "An RFC 9457 problem: what was wrong, and what was expected.",
    "required": ["type", "title", "status", "detail"],
    "properties": {
        "type": {"type": "string"},
        "title": {"type": "string"},
        "status": {"type": "integer", "minimum": 400, "maximum": 599},
        "detail": {"type": "string"},
        "instance": {"type": "string"},
        "errors": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["field", "message"],
                "properties": {"field": {"type": "string"}, "message": {"type": "string"}},
            },
        },
    },
}
PROBLEM_RESPONSES: dict[int | str, dict[str, Any]] = {
    "4XX": {"description": "The request was refused; the detail says why", "content": {PROBLEM_JSON: {"schema": PROBLEM_SCHEMA}}},
    "5XX": {"description": "The server failed or is unavailable", "content": {PROBLEM_JSON: {"schema": PROBLEM_SCHEMA}}},
}


class Problem(Exception):
    """An error the client can act on: an HTTP status and a plain detail."""

    status: int = 400

    def __init__(self, detail: str, *, headers: dict[str, str] | None = None, **extra: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.headers = headers
        self.extra = extra


class BadRequest(Problem):
    status = 400


class Unauthorized(Problem):
    status = 401

    def __init__(self, detail: str) -> None:
        super().__init__(detail, headers={"WWW-Authenticate": "Bearer"})


class Forbidden(Problem):
    status = 403


class NotFound(Problem):
    status = 404


class Conflict(Problem):
    status = 409


class PreconditionFailed(Problem):
    status = 412


class ContentTooLarge(Problem):
    status = 413


class Unprocessable(Problem):
    status = 422


class UnsupportedMediaType(Problem):
    status = 415


class ServiceUnavailable(Problem):
    """A dependency (the database) is not answering; the client should retry after a pause."""

    status = 503

    def __init__(self, detail: str, *, retry_after: int = 5) -> None:
        super().__init__(detail, headers={"Retry-After": str(retry_after)})


class InsufficientStorage(Problem):
    """The data directory's file system is full (RFC 4918's 507)."""

    status = 507


def problem_response(
    status: int, detail: str, *, instance: str | None = None, headers: dict[str, str] | None = None, **extra: Any
) -> JSONResponse:
    body = {"type": "about:blank", "title": HTTPStatus(status).phrase, "status": status, "detail": detail}
    if instance:
        body["instance"] = instance
    body.update(extra)
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_JSON)


def _field(loc: tuple) -> str:
    # ("body", "channels", 3, "normal") -> "channels[3].normal"; the body prefix says nothing.
    parts = list(loc[1:] if loc and loc[0] == "body" and len(loc) > 1 else loc)
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "body"


def _plain(error: dict) -> str:
    kind, msg = error.get("type", ""), error.get("msg", "")
    if kind == "missing":
        return "is required but missing"
    if kind == "extra_forbidden":
        return "is not a field of this resource; unknown fields are rejected, check the spelling"
    if kind == "json_invalid":
        return f"the body is not valid JSON ({error.get('ctx', {}).get('error', msg)})"
    got = error.get("input")
    shown = repr(got) if isinstance(got, (int, float, str, bool)) and len(repr(got)) <= 60 else None
    msg = msg.removeprefix("Value error, ")
    return f"{msg[:1].lower()}{msg[1:]}" + (f" (got {shown})" if shown is not None else "")


def validation_errors(errors: list[dict]) -> list[dict[str, str]]:
    return [{"field": _field(tuple(e.get("loc", ()))), "message": _plain(e)} for e in errors]


def invalid_body(errors: list[dict]) -> Unprocessable:
    """A 422 for pydantic errors found after FastAPI's own validation (locations relative to the body)."""
    return _unprocessable([{**e, "loc": ("body", *e.get("loc", ()))} for e in errors])


def _unprocessable(errors: list[dict]) -> Unprocessable:
    plain = validation_errors(errors)
    return Unprocessable("; ".join(f"{e['field']}: {e['message']}" for e in plain), errors=plain)


def _name_missing_body_fields(request: Request, errors: list[dict]) -> list[dict]:
    """A body missing altogether becomes one error per field it needed (``reason: ...``), not ``body: ...``."""
    field = getattr(request.scope.get("route"), "body_field", None)
    model = getattr(getattr(field, "field_info", None), "annotation", None)
    if not (isinstance(model, type) and hasattr(model, "model_fields")):
        return errors
    required = [name for name, info in model.model_fields.items() if info.is_required()]
    out = []
    for e in errors:
        if tuple(e.get("loc", ())) == ("body",) and e.get("type") == "missing" and required:
            out += [{**e, "loc": ("body", name)} for name in required]
        else:
            out.append(e)
    return out


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(exc.status, exc.detail, instance=request.url.path, headers=exc.headers, **exc.extra)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        problem = _unprocessable(_name_missing_body_fields(request, list(exc.errors())))
        return problem_response(422, problem.detail, instance=request.url.path, **problem.extra)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 404:
            detail = f"no route {request.url.path}; the API lives under /v1 (see /docs)"
        elif exc.status_code == 405:
            allowed = ", ".join(allowed_methods(request.url.path))
            detail = f"{request.method} is not allowed on {request.url.path}; allowed: {allowed}"
            return problem_response(405, detail, instance=request.url.path, headers={"Allow": allowed})
        else:
            detail = str(exc.detail)
        return problem_response(exc.status_code, detail, instance=request.url.path, headers=exc.headers)

    async def _database_unavailable(request: Request, exc: Exception) -> JSONResponse:
        log.warning("database unavailable on %s %s: %s", request.method, request.url.path, str(exc).splitlines()[0])
        problem = ServiceUnavailable("the database is not answering; retry in a few seconds")
        return problem_response(problem.status, problem.detail, instance=request.url.path, headers=problem.headers)

    for kind in DATABASE_UNAVAILABLE:  # a lost or refused connection, a pool timeout, SQLite's lock or full disk
        app.add_exception_handler(kind, _database_unavailable)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        reference = uuid.uuid4().hex[:12]
        log.error("unhandled error %s on %s %s", reference, request.method, request.url.path, exc_info=exc)
        return problem_response(
            500, f"the server failed unexpectedly; quote reference {reference} to the operator", instance=request.url.path
        )
