"""The sessions room: registering sessions, and the rows of their recordings.

Receiving a recording (streaming, checking, landing its blob, the re-upload
rules) is the uploads room's unit of work (service/uploads.py); it records
into the rows here.
"""

from __future__ import annotations

from pydantic import ValidationError
from sqlalchemy.orm import Session

from megcal_core.contract import Session as ContractSession

from ..audit import service as audit
from ..calibrators.service import get_row as get_calibrator_row
from ..db import utcnow
from ..devices.service import get_row as get_device_row
from ..exceptions import NotFound, invalid_body
from ..ids import new_id
from ..storage import StoredBlob
from . import repository
from .models import RecordingRow, SessionRow
from .schemas import SessionCreate


def register(db: Session, device_id: str, body: SessionCreate, *, actor: str) -> SessionRow:
    """Register a session of a device with a calibrator; returns its row, committed."""
    get_device_row(db, device_id)
    fields = body.model_dump(exclude={"activate"})
    try:
        session = ContractSession(device=device_id, **fields)
    except ValidationError as exc:
        raise invalid_body(exc.errors()) from None
    get_calibrator_row(db, session.calibrator)
    row = SessionRow(
        id=new_id("ses"),
        device_id=device_id,
        calibrator_id=session.calibrator,
        document=session.model_dump_json(),
        activate=body.activate,
        created_by=actor,
    )
    db.add(row)
    audit.record(
        db, actor=actor, action="session.registered", device=device_id, subject=row.id,
        details={"calibrator": session.calibrator, "activate": body.activate, "label": session.label},
    )
    db.commit()
    return row


def get_row(db: Session, session_id: str) -> SessionRow:
    row = repository.get(db, session_id)
    if row is None:
        raise NotFound(f"no session {session_id!r}")
    return row


def lock(db: Session, session_id: str) -> SessionRow:
    """The session's row, locked until the transaction ends (PostgreSQL; SQLite's write lock is held already)."""
    row = repository.get(db, session_id, for_update=True)
    if row is None:
        raise NotFound(f"no session {session_id!r}")
    return row


def contract_session(row: SessionRow) -> ContractSession:
    return ContractSession.model_validate_json(row.document)


def recordings(db: Session, session_id: str) -> dict[int, RecordingRow]:
    return {r.coil: r for r in repository.recordings(db, session_id)}


def save_recording(db: Session, session_id: str, device_id: str, coil: int, blob: StoredBlob, *, actor: str) -> str | None:
    """Make a landed blob the coil's recording, with its audit record; returns the blob it replaces, if any.

    The audit keeps the replaced recording's sha256. The caller commits.
    """
    row = repository.recording(db, session_id, coil)
    replaced = None if row is None else (row.blob, row.sha256)
    if row is None:
        row = RecordingRow(session_id=session_id, coil=coil)
        db.add(row)
    row.bytes, row.sha256, row.blob = blob.size, blob.sha256, blob.key
    row.received_at, row.received_by = utcnow(), actor
    audit.record(
        db, actor=actor, action="recording.uploaded", device=device_id, subject=session_id,
        details={
            "coil": coil, "bytes": blob.size, "sha256": blob.sha256, "replaced": replaced is not None,
            "replaced_sha256": None if replaced is None else replaced[1],
        },
    )
    return None if replaced is None else replaced[0]
