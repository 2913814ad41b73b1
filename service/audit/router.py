"""The audit room's edge: the whole trail for admins (a device's trail is served by the devices router)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from ..auth.permissions import V1
from ..dependencies import AppSettings, PageCursor, PageLimit, ReadDB
from . import service
from .schemas import AuditPage

router = APIRouter(prefix=V1, tags=["audit"])


@router.get("/audit")
def audit_trail(
    db: ReadDB,
    settings: AppSettings,
    action: Annotated[
        str | None, Query(max_length=64, description="Only records of this action, e.g. auth.failed.")
    ] = None,
    cursor: PageCursor = None,
    limit: PageLimit = None,
) -> AuditPage:
    """The whole trail, newest first, for admins: failed authentication has no device and is read here."""
    page = service.trail(db, action=action, cursor=cursor, limit=limit or settings.page_size)
    return AuditPage.model_validate(page, from_attributes=True)
