"""The sessions room's queries: every read of the sessions and recordings tables.

Plain functions of a session returning rows, or None when there is none;
no HTTP, no audit, no commits: the service decides what they mean.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from .models import RecordingRow, SessionRow


def get(db: Session, session_id: str, *, for_update: bool = False) -> SessionRow | None:
    """The session's row or None; ``for_update`` locks it until the transaction ends (PostgreSQL) and re-reads it."""
    return db.get(SessionRow, session_id, with_for_update=for_update, populate_existing=for_update)


def recordings(db: Session, session_id: str) -> list[RecordingRow]:
    """Every recording received for the session."""
    return list(db.scalars(select(RecordingRow).where(RecordingRow.session_id == session_id)))


def recording(db: Session, session_id: str, coil: int) -> RecordingRow | None:
    return db.scalar(select(RecordingRow).where(RecordingRow.session_id == session_id, RecordingRow.coil == coil))
