"""The service's domain errors: what went wrong, in plain words, and nothing of HTTP.

Services and the worker raise these; only the edge (service/errors.py, the
app's exception handlers) knows which HTTP status and headers each kind
becomes. Every ``detail`` names what was wrong and what was expected, and
``extra`` carries machine-readable fields (e.g. ``missing``, ``sha256``).
"""

from __future__ import annotations

from typing import Any


class Problem(Exception):
    """An error the client can act on: a plain detail, and fields for programs."""

    def __init__(self, detail: str, **extra: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.extra = extra


class BadRequest(Problem):
    """The request itself is malformed (a header, a cursor, a byte count)."""


class Unauthorized(Problem):
    """No credentials, or credentials that are not a live key."""


class Forbidden(Problem):
    """A live key whose role may not do this."""


class NotFound(Problem):
    """The named thing (device, version, session, job, coil) does not exist."""


class Conflict(Problem):
    """The request clashes with the state of what it names (already active, uploads closed, a different recording)."""


class PreconditionFailed(Problem):
    """If-Match named a state that is no longer the current one."""


class ContentTooLarge(Problem):
    """The body is larger than the configured limit."""


class Unprocessable(Problem):
    """The body is well-formed but its content is wrong (a shape, a channel, a sample)."""


class UnsupportedMediaType(Problem):
    """The body is a kind of file that is not taken (an archive, compressed data)."""


class ServiceUnavailable(Problem):
    """A dependency (the database) is not answering; retry after ``retry_after`` seconds."""

    def __init__(self, detail: str, *, retry_after: int = 5) -> None:
        super().__init__(detail)
        self.retry_after = retry_after


class InsufficientStorage(Problem):
    """The data directory's file system is full."""


class RenderFailed(Problem):
    """A report's figure or PDF could not be drawn (the server's fault); cached, so asking again costs nothing."""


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


def unprocessable(errors: list[dict]) -> Unprocessable:
    """Pydantic's errors (locations as FastAPI gives them) as one Unprocessable naming every field."""
    plain = validation_errors(errors)
    return Unprocessable("; ".join(f"{e['field']}: {e['message']}" for e in plain), errors=plain)


def invalid_body(errors: list[dict]) -> Unprocessable:
    """Pydantic errors found after FastAPI's own validation (locations relative to the body)."""
    return unprocessable([{**e, "loc": ("body", *e.get("loc", ()))} for e in errors])
