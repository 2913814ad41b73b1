"""The sessions room: registering sessions, their design, and the rows of their recordings.

A session's design is its list of blocks, checked against its calibrator
when it is registered (every coil in exactly one block): coil by coil it is
one block per coil, and a session has one recording per block, stored under
the block's index (the ``coil`` column of a coil-by-coil session's
recordings, which it is).

Receiving a recording (streaming, checking, landing its blob, the re-upload
rules) is the uploads room's unit of work (service/uploads.py); it records
into the rows here.
"""

from __future__ import annotations

from pydantic import ValidationError
from sqlalchemy.orm import Session

from megcal_core.contract import Block
from megcal_core.contract import Session as ContractSession
from megcal_core.errors import SessionError
from megcal_core.io import read_npy_header

from ..audit import service as audit
from ..calibrators.service import get_row as get_calibrator_row
from ..db import utcnow
from ..devices.service import get_row as get_device_row
from ..exceptions import NotFound, Unprocessable, invalid_body
from ..ids import new_id
from ..storage import BlobStore, StoredBlob
from . import repository
from .models import BlockState, RecordingRow, SessionRow, SessionState
from .schemas import SessionCreate


def register(db: Session, device_id: str, body: SessionCreate, *, actor: str) -> SessionRow:
    """Register a session of a device with a calibrator; returns its row, committed."""
    get_device_row(db, device_id)
    fields = body.model_dump(exclude={"activate"})
    try:
        session = ContractSession(device=device_id, **fields)
    except ValidationError as exc:
        raise invalid_body(exc.errors()) from None
    _check_design(session, get_calibrator_row(db, session.calibrator).n_coils)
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


def _check_design(session: ContractSession, n_coils: int) -> None:
    """Refuse blocks that do not drive each of the calibrator's coils exactly once, and drives that
    a harmonic of the given mains hides (checked here, not in the contract's validator, so that a
    session stored before that check still reads)."""
    for field, check in (("blocks", lambda: session.design(n_coils)), ("line_frequency", session.check_mains)):
        try:
            check()
        except ValueError as exc:
            raise Unprocessable(f"{field}: {exc}", errors=[{"field": field, "message": str(exc)}]) from None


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


def design(db: Session, row: SessionRow) -> list[Block]:
    """The session's blocks, one recording each (coil by coil: block k drives coil k alone)."""
    return contract_session(row).design(get_calibrator_row(db, row.calibrator_id).n_coils)


def recording_word(row: SessionRow) -> str:
    """What a recording of the session is called: the recording of a ``block``, or of a ``coil``."""
    return "block" if contract_session(row).multiplexed else "coil"


def how_driven(db: Session, session_id: str) -> str:
    """How the session drove the calibrator, for people: coil by coil at f Hz, or its blocks' coils and frequencies."""
    row = get_row(db, session_id)
    session, blocks = contract_session(row), design(db, row)
    if not session.multiplexed:
        phase = "its phase estimated" if session.drive_phase is None else f"at phase {session.drive_phase:g} rad"
        return f"coil by coil: {len(blocks)} recordings, each driving one coil at {session.drive_frequency:g} Hz, {phase}"
    parts = [
        f"block {b} drives coil(s) {', '.join(map(str, block.coils))} at {', '.join(f'{f:g}' for f in block.frequencies)} Hz"
        + ("" if block.phases is None else " (phases given)")
        for b, block in enumerate(blocks)
    ]
    n_coils = sum(len(block.coils) for block in blocks)
    return f"in {len(blocks)} block(s) of coils driven at once, {n_coils} coils each at its own frequency: " + "; ".join(parts)


def recordings(db: Session, session_id: str) -> dict[int, RecordingRow]:
    """The session's recordings by their block's index (coil by coil: the coil's)."""
    return {r.coil: r for r in repository.recordings(db, session_id)}


def missing(db: Session, row: SessionRow) -> tuple[list[int], int]:
    """The blocks whose recording has not arrived, and how many blocks there are."""
    n_blocks = len(design(db, row))
    return sorted(set(range(n_blocks)) - recordings(db, row.id).keys()), n_blocks


def describe(db: Session, store: BlobStore, row: SessionRow) -> SessionState:
    """The session, its design and each block's received state (n_times read from the stored header)."""
    received = recordings(db, row.id)
    return SessionState(row, contract_session(row), [
        BlockState(b, block, received.get(b), None if b not in received else _n_times(store, received[b]))
        for b, block in enumerate(design(db, row))
    ])


def _n_times(store: BlobStore, recording: RecordingRow) -> int | None:
    try:
        with store.path(recording.blob).open("rb") as f:
            return read_npy_header(f).shape[1]
    except (OSError, SessionError):  # a blob gone from the store reads as unknown, not as a 500
        return None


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
