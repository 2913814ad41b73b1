from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel


class AuditRecordOut(BaseModel):
    id: int
    at: datetime
    actor: str
    action: str
    device: str | None
    subject: str | None
    reason: str | None
    details: dict | None


class AuditPage(BaseModel):
    items: list[AuditRecordOut]
    next: str | None
