"""The pipelines' poll ahead of FastAPI: ``GET /v1/devices/{device_id}/calibrations/active`` without a query.

What the pipelines poll is one route, and FastAPI's handling of a route
(its request wrapper, the resolution of the endpoint's parameters, the walk
through the included routers) cost more than the route's own work. So the
app's router tries :class:`ActiveNowRoute` first: for exactly that method
and path, with no query string, it runs what the route runs (the same
authorisation, then :func:`~.router.active_now`: the same cache, the same
headers) as a bare ASGI handler. Anything else, ``?at=`` included, is not
matched here and goes on to the FastAPI route, which stays in the OpenAPI
document. Errors raised here reach the app's exception handlers as the
route's do: this route sits where the FastAPI routes sit, inside them.
"""

from __future__ import annotations

from starlette.requests import Request
from starlette.routing import BaseRoute, Match, NoMatchFound, compile_path
from starlette.types import Receive, Scope, Send

from ..auth.dependencies import authorize_route
from ..auth.permissions import V1
from .router import active_now

PATH = f"{V1}/devices/{{device_id}}/calibrations/active"


class ActiveNowRoute(BaseRoute):
    """A Starlette route for the active geometry now: a GET of :data:`PATH` with an empty query string."""

    def __init__(self) -> None:
        self.path = self.path_format = PATH  # path_format: the template telemetry reports, as for any route
        self.path_regex = compile_path(PATH)[0]

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        # The route table's paths are matched on scope["path"] at this edge (see auth.permissions.route_of).
        if scope["type"] == "http" and scope["method"] == "GET" and not scope.get("query_string"):
            match = self.path_regex.match(scope["path"])
            if match is not None:
                return Match.FULL, {"path_params": match.groupdict()}
        return Match.NONE, {}  # anything else is the FastAPI route's, 405s included

    def url_path_for(self, name: str, /, **path_params: str):
        raise NoMatchFound(name, path_params)  # only the FastAPI route has a name

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        request = Request(scope, receive)
        await authorize_route(request, request.app.state.db, PATH)
        response = active_now(request, scope["path_params"]["device_id"])
        await response(scope, receive, send)
