"""The dependency every /v1 route runs: authenticate, then check the route table."""

from __future__ import annotations

import ipaddress
from typing import Annotated

from fastapi import Depends, Request
from starlette.concurrency import run_in_threadpool

from ..audit import service as audit
from ..db import Database
from ..errors import Forbidden, Unauthorized
from .permissions import ROUTE_ROLES
from .service import Principal


async def authorize(request: Request) -> Principal | None:
    """Authenticate the bearer token (auth/cache.py: a read on the loop at most every 0.5 s), check the route table.

    Its one parameter is the request: each dependency FastAPI resolves costs every request of every route.
    """
    return await authorize_route(request, request.app.state.db, request.scope["route"].path)


async def authorize_route(request: Request, db: Database, route_path: str) -> Principal | None:
    """:func:`authorize` for the route whose path template is ``route_path`` (before FastAPI has routed)."""
    permission = ROUTE_ROLES[(request.method, route_path)]
    if permission.role is None:
        return None
    try:
        principal = request.app.state.keys.authenticate(db.engine, request.headers.get("authorization"))
    except Unauthorized as exc:
        if request.app.state.failed_auth.admit(_client(request)):
            await run_in_threadpool(_record_failed_auth, request, route_path, exc.detail)
        raise
    if not principal.role.allows(permission.role):
        detail = (
            f"key {principal.name!r} has role {principal.role}; "
            f"{request.method} {route_path} needs role {permission.role}"
        )
        if permission.refusal_action:
            await run_in_threadpool(_record_refusal, request, principal, permission.refusal_action, detail)
        raise Forbidden(detail)
    return principal


def _client(request: Request) -> str:
    """The client's address, as an IP address or "unknown": it keys the throttle and lands in the audit."""
    host = request.client.host if request.client else ""
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:  # a trusted proxy passing on whatever X-Forwarded-For held
        return "unknown"


def _record_failed_auth(request: Request, route_path: str, detail: str) -> None:
    """A refused token has no key and no device: recorded under the client's address, read at GET /v1/audit."""
    client = _client(request)
    details = {"path": request.url.path[:200], "suppressed": request.app.state.failed_auth.take_suppressed(client)}
    with request.app.state.db.write() as db:
        audit.record(
            db, actor=f"unauthenticated@{client}"[:100], action="auth.failed",
            subject=f"{request.method} {route_path}"[:100], reason=detail, details=details,
        )
        db.commit()


def _record_refusal(request: Request, principal: Principal, action: str, detail: str) -> None:
    params = request.path_params
    with request.app.state.db.write() as db:
        audit.record(
            db, actor=principal.name, action=action, device=params.get("device_id"), subject=params.get("version"),
            reason=detail,
        )
        db.commit()


async def _caller(principal: Annotated[Principal | None, Depends(authorize)]) -> Principal:
    assert principal is not None, "routes that use Caller must require a role in ROUTE_ROLES"
    return principal


Caller = Annotated[Principal, Depends(_caller)]
