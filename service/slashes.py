"""The trailing-slash redirect at the edge of the app: relative, so that no ``Host`` header ever builds a Location.

Starlette's own redirect (``redirect_slashes``) writes an absolute URL from
the request's ``Host``, which a client chooses. The app turns it off and
this middleware answers ``GET /v1/devices/`` with a 307 to ``/v1/devices``
(query kept) when the route table has that path, and leaves every other
request alone.
"""

from __future__ import annotations

from starlette.responses import RedirectResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from .auth.permissions import route_of


class RelativeSlashRedirect:
    """ASGI middleware: ``/path/`` -> 307 ``/path`` for a path of the route table."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] == "http" and len(path) > 1 and path.endswith("/"):
            bare = path.rstrip("/")
            # a single leading slash: "//host" would be a protocol-relative URL
            if bare.startswith("/") and not bare.startswith("//") and route_of(scope["method"], bare):
                query = scope.get("query_string", b"").decode("latin-1")
                response = RedirectResponse(bare + (f"?{query}" if query else ""), status_code=307)
                return await response(scope, receive, send)
        await self.app(scope, receive, send)
