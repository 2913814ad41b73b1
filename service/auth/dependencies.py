"""The dependency every /v1 route runs: authenticate, then check the route table."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from starlette.concurrency import run_in_threadpool

from ..audit import service as audit
from ..dependencies import Db
from ..errors import Forbidden
from .permissions import ROUTE_ROLES
from .service import Principal, authenticate


async def authorize(request: Request, db: Db) -> Principal | None:
    """Authenticate the bearer token (one indexed read, on the loop) and check the route table."""
    route = request.scope["route"]
    permission = ROUTE_ROLES[(request.method, route.path)]
    if permission.role is None:
        return None
    with db.engine.connect() as connection:
        principal = authenticate(connection, request.headers.get("authorization"))
    if not principal.role.allows(permission.role):
        detail = (
            f"key {principal.name!r} has role {principal.role}; "
            f"{request.method} {route.path} needs role {permission.role}"
        )
        if permission.refusal_action:
            await run_in_threadpool(_record_refusal, request, principal, permission.refusal_action, detail)
        raise Forbidden(detail)
    return principal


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
