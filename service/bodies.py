"""What a JSON request body must be: labelled as JSON, and small.

FastAPI parses a body as JSON only when its Content-Type says so; anything
else would reach validation as raw bytes and come back as a puzzling
"input should be an object". A route that takes JSON depends on
:func:`require_json` instead, which names the header and what it must be,
and :class:`JsonBodyLimit` caps every JSON body before any of it is read
into memory (a 413 on the Content-Length alone, or as soon as the count
passes the cap).
"""

from __future__ import annotations

import email.message

from fastapi import Depends, Request
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import UnsupportedMediaType, problem_response

# The largest JSON body any route takes: a device document of 4096 channels
# is a few MB; sessions, calibrators and activations are far smaller.
MAX_JSON_BYTES = 16 * 2**20


def _is_json(content_type: str) -> bool:
    message = email.message.Message()
    message["content-type"] = content_type
    subtype = message.get_content_subtype()
    return message.get_content_maintype() == "application" and (subtype == "json" or subtype.endswith("+json"))


async def require_json(request: Request) -> None:
    """Refuse a body that is not labelled ``application/json`` with a 415 that says so."""
    has_body = request.headers.get("content-length", "0") != "0" or "transfer-encoding" in request.headers
    content_type = request.headers.get("content-type")
    if has_body and not (content_type and _is_json(content_type)):
        got = f"Content-Type is {content_type!r}" if content_type else "there is no Content-Type"
        raise UnsupportedMediaType(f"this route takes a JSON body: send 'Content-Type: application/json' ({got})")


JSON_BODY = {"dependencies": [Depends(require_json)]}


def _too_large(max_bytes: int) -> str:
    return f"a JSON body may be at most {max_bytes} bytes; this one is larger"


class JsonBodyLimit:
    """ASGI middleware: refuse a JSON-labelled body over ``max_bytes`` without reading it all."""

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_JSON_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = Headers(scope=scope)
        if not _is_json(headers.get("content-type", "")):
            return await self.app(scope, receive, send)
        length = headers.get("content-length", "")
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
