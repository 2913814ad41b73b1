"""The audit room's queries: every read of the audit trail's table.

Plain functions of a session returning rows; no HTTP, no commits: the
service decides what they mean.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from .models import AuditRecord


def newest_first(
    db: Session, *, action: str | None = None, device: str | None = None, before: int | None, limit: int
) -> list[AuditRecord]:
    """Up to ``limit`` records, newest first, older than record ``before`` if given, of one action or device if given."""
    query = select(AuditRecord)
    if action is not None:
        query = query.where(AuditRecord.action == action)
    if device is not None:
        query = query.where(AuditRecord.device == device)
    if before is not None:
        query = query.where(AuditRecord.id < before)
    return list(db.scalars(query.order_by(AuditRecord.id.desc()).limit(limit)))
