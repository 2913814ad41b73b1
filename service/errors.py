"""The edge of the house: every error as ``application/problem+json`` (RFC 9457).

Services raise a domain error (service/exceptions.py) with a ``detail`` that
names what was wrong and what was expected; :data:`STATUS` here is the one
mapping to HTTP, and the handlers render it, and render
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
from .exceptions import (  # re-exported: the edge and its callers name them from here too
    BadRequest,
    Conflict,
    ContentTooLarge,
    Forbidden,
    InsufficientStorage,
    NotFound,
    PreconditionFailed,
    Problem,
    RenderFailed,
    ServiceUnavailable,
    Unauthorized,
    Unprocessable,
    UnsupportedMediaType,
    invalid_body,
    unprocessable,
    validation_errors,
)

__all__ = [
    "BadRequest", "Conflict", "ContentTooLarge", "Forbidden", "InsufficientStorage", "NotFound", "PreconditionFailed",
    "Problem", "RenderFailed", "ServiceUnavailable", "Unauthorized", "Unprocessable", "UnsupportedMediaType", "invalid_body",
    "unprocessable", "validation_errors", "STATUS", "PROBLEM_JSON", "PROBLEM_RESPONSES", "install_error_handlers",
    "problem_response", "response_of", "status_of",
]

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


# The one place a domain error becomes HTTP: its status (and a header or two).
STATUS: dict[type[Problem], int] = {
    BadRequest: 400,
    Unauthorized: 401,
    Forbidden: 403,
    NotFound: 404,
    Conflict: 409,
    PreconditionFailed: 412,
    ContentTooLarge: 413,
    UnsupportedMediaType: 415,
    Unprocessable: 422,
    RenderFailed: 500,
    ServiceUnavailable: 503,
    InsufficientStorage: 507,
}


def status_of(problem: Problem) -> int:
    return next((STATUS[kind] for kind in type(problem).__mro__ if kind in STATUS), 400)


def _headers(problem: Problem) -> dict[str, str] | None:
    if isinstance(problem, Unauthorized):
        return {"WWW-Authenticate": "Bearer"}
    if isinstance(problem, ServiceUnavailable):
        return {"Retry-After": str(problem.retry_after)}
    return None


def problem_response(
    status: int, detail: str, *, instance: str | None = None, headers: dict[str, str] | None = None, **extra: Any
) -> JSONResponse:
    body = {"type": "about:blank", "title": HTTPStatus(status).phrase, "status": status, "detail": detail}
    if instance:
        body["instance"] = instance
    body.update(extra)
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_JSON)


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


def response_of(problem: Problem, instance: str) -> JSONResponse:
    """A domain error as the response it becomes (for middleware, which runs outside the handlers too)."""
    return problem_response(status_of(problem), problem.detail, instance=instance, headers=_headers(problem), **problem.extra)


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return response_of(exc, request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        problem = unprocessable(_name_missing_body_fields(request, list(exc.errors())))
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
        return problem_response(503, problem.detail, instance=request.url.path, headers=_headers(problem))

    for kind in DATABASE_UNAVAILABLE:  # a lost or refused connection, a pool timeout, SQLite's lock or full disk
        app.add_exception_handler(kind, _database_unavailable)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        reference = uuid.uuid4().hex[:12]
        log.error("unhandled error %s on %s %s", reference, request.method, request.url.path, exc_info=exc)
        return problem_response(
            500, f"the server failed unexpectedly; quote reference {reference} to the operator", instance=request.url.path
        )
