"""The dependency every /v1 route runs: authenticate, then check the route table."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from ..audit import service as audit
from ..dependencies import ReadDB
from ..errors import Forbidden
from .permissions import ROUTE_ROLES
from .service import Principal, authenticate


def authorize(request: Request, db: ReadDB) -> Principal | None:
    route = request.scope["route"]
    permission = ROUTE_ROLES[(request.method, route.path)]
    if permission.role is None:
        return None
    principal = authenticate(db, request.headers.get("authorization"))
    if not principal.role.allows(permission.role):
        detail = (
            f"key {principal.name!r} has role {principal.role}; "
            f"{request.method} {route.path} needs role {permission.role}"
        )
        if permission.refusal_action:
            params = request.path_params
            with request.app.state.db.write() as write_db:
                audit.record(
                    write_db,
                    actor=principal.name,
                    action=permission.refusal_action,
                    device=params.get("device_id"),
                    subject=params.get("version"),
                    reason=detail,
                )
                write_db.commit()
        raise Forbidden(detail)
    return principal


def _caller(principal: Annotated[Principal | None, Depends(authorize)]) -> Principal:
    assert principal is not None, "routes that use Caller must require a role in ROUTE_ROLES"
    return principal


Caller = Annotated[Principal, Depends(_caller)]
