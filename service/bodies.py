"""Request bodies at the edge: read only from a known sender, small unless an upload, JSON when JSON.

FastAPI parses a body as JSON only when its Content-Type says so; anything
else would reach validation as raw bytes and come back as a puzzling
"input should be an object". A route that takes JSON depends on
:func:`require_json` instead, which names the header and what it must be.
:class:`BodyGuard` authenticates a request before any of its body is read,
and caps every body but an upload's (``MEGCAL_MAX_BODY_BYTES``), whatever
its Content-Type.
"""

from __future__ import annotations

import email.message
import logging

from fastapi import Depends, Request
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .auth.dependencies import authorize_route
from .auth.permissions import route_of
from .errors import Problem, UnsupportedMediaType, problem_response, response_of

log = logging.getLogger("megcal.bodies")


def _is_json(content_type: str) -> bool:
    message = email.message.Message()
    message["content-type"] = content_type
    subtype = message.get_content_subtype()
    return message.get_content_maintype() == "application" and (subtype == "json" or subtype.endswith("+json"))


def _has_body(raw_headers: list[tuple[bytes, bytes]]) -> bool:
    """Whether a request's (lower-case, as ASGI gives them) headers announce a body; one pass, on every request."""
    return any((name == b"content-length" and value != b"0") or name == b"transfer-encoding" for name, value in raw_headers)


async def require_json(request: Request) -> None:
    """Refuse a body that is not labelled ``application/json`` with a 415 that says so."""
    content_type = request.headers.get("content-type")
    if _has_body(request.headers.raw) and not (content_type and _is_json(content_type)):
        got = f"Content-Type is {content_type!r}" if content_type else "there is no Content-Type"
        raise UnsupportedMediaType(f"this route takes a JSON body: send 'Content-Type: application/json' ({got})")


JSON_BODY = {"dependencies": [Depends(require_json)]}


# The routes that stream a body of their own (recordings, session files,
# devices from FIF), each under its own cap; every other body is capped here.
UPLOAD_ROUTES = frozenset(
    {
        ("PUT", "/v1/sessions/{session_id}/recordings/{coil}"),
        ("POST", "/v1/sessions/{session_id}/recordings"),
        ("POST", "/v1/devices"),
    }
)


def _too_large(max_bytes: int) -> str:
    return f"a request body may be at most {max_bytes} bytes here (MEGCAL_MAX_BODY_BYTES; uploads excepted); this one is larger"


class BodyGuard:
    """ASGI middleware: no body is read before its sender is known, and no body but an upload is large.

    FastAPI reads a route's body before it runs the route's dependencies, so
    authentication (:func:`~service.auth.dependencies.authorize`) runs here
    first for any request that carries a body: a 401 or 403 goes out before
    a byte of it is read. Then every body of a route that is not in
    :data:`UPLOAD_ROUTES` is capped at ``max_bytes``, whatever its
    Content-Type: a 413 on the Content-Length alone, or as soon as the
    running count of a chunked body passes the cap.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not _has_body(scope["headers"]):
            return await self.app(scope, receive, send)
        route = route_of(scope["method"], scope["path"])
        if route is not None:
            refused = await _authorize(scope, receive, *route)
            if refused is not None:
                return await refused(scope, receive, send)
            if (scope["method"], route[0]) in UPLOAD_ROUTES:
                return await self.app(scope, receive, send)
        length = Headers(scope=scope).get("content-length", "")
        if length.isdigit() and int(length) > self.max_bytes:
            response = problem_response(413, _too_large(self.max_bytes), instance=scope["path"])
            return await response(scope, receive, send)
        received = 0

        async def limited() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    # Rendered as problem+json by the app's handler for HTTP exceptions.
                    raise HTTPException(413, _too_large(self.max_bytes))
            return message

        await self.app(scope, limited, send)


async def _authorize(scope: Scope, receive: Receive, route_path: str, path_params: dict[str, str]) -> Response | None:
    """The route's own authorisation, run before its body is read; the refusal, or None."""
    request = Request({**scope, "path_params": path_params}, receive)
    try:
        await authorize_route(request, request.app.state.db, route_path)
    except Problem as exc:
        return response_of(exc, scope["path"])
    return None


async def client_gone(request: Request, exc: ClientDisconnect) -> Response:
    """A client that hung up mid-body: one info line, no traceback; the answer goes nowhere."""
    log.info("client disconnected during %s %s; nothing was kept", request.method, request.url.path)
    return problem_response(400, "the client disconnected before the body was complete", instance=request.url.path)
