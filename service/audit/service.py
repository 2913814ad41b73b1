"""Writing and reading the audit trail."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..pagination import decode_cursor, encode_cursor
from .models import AuditRecord
from .schemas import AuditPage, AuditRecordOut


def record(
    db: Session,
    *,
    actor: str,
    action: str,
    device: str | None = None,
    subject: str | None = None,
    reason: str | None = None,
    details: dict | None = None,
) -> None:
    """Add a record to the caller's transaction; it lands when the caller commits."""
    db.add(AuditRecord(actor=actor, action=action, device=device, subject=subject, reason=reason, details=details))


def device_trail(db: Session, device: str, *, cursor: str | None, limit: int) -> AuditPage:
    before = decode_cursor(cursor)
    query = select(AuditRecord).where(AuditRecord.device == device)
    if before is not None:
        query = query.where(AuditRecord.id < before)
    rows = list(db.scalars(query.order_by(AuditRecord.id.desc()).limit(limit + 1)))
    page = rows[:limit]
    return AuditPage(
        items=[AuditRecordOut.model_validate(r, from_attributes=True) for r in page],
        next=encode_cursor(page[-1].id) if len(rows) > limit else None,
    )
