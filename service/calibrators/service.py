"""The calibrators room's service: registering and reading calibrators."""

from __future__ import annotations

from sqlalchemy.orm import Session

from megcal_core.contract import Calibrator

from ..audit import service as audit
from ..exceptions import Conflict, NotFound
from . import repository
from .models import CalibratorRow


def register(db: Session, calibrator: Calibrator, *, actor: str) -> bool:
    """Register a calibrator; True if new, False if the same one was registered before."""
    document = calibrator.model_dump_json()
    existing = repository.get(db, calibrator.id)
    if existing is not None:
        if existing.document != document:
            raise Conflict(
                f"calibrator {calibrator.id!r} is registered already with different coils; "
                "a calibrator is immutable: register the changed one under a new id"
            )
        return False
    db.add(CalibratorRow(id=calibrator.id, n_coils=len(calibrator.coils), document=document, created_by=actor))
    audit.record(db, actor=actor, action="calibrator.registered", subject=calibrator.id)
    db.commit()
    return True


def get_row(db: Session, calibrator_id: str) -> CalibratorRow:
    row = repository.get(db, calibrator_id)
    if row is None:
        raise NotFound(f"no calibrator {calibrator_id!r} is registered")
    return row
