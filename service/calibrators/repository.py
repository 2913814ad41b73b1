"""The calibrators room's queries: every read of the calibrators table.

Plain functions of a session returning rows, or None when there is none;
no HTTP, no audit, no commits: the service decides what they mean.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from .models import CalibratorRow


def get(db: Session, calibrator_id: str) -> CalibratorRow | None:
    return db.get(CalibratorRow, calibrator_id)
