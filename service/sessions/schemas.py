"""Session bodies.

The request body is the contract's Session without ``device`` (it is in the
path) plus ``activate``. Its fields are taken from the contract model itself,
and the service builds a contract Session from it, so the contract's checks
(e.g. the drive frequency below Nyquist) apply unchanged. Unknown fields are
rejected, as everywhere in the contract.
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import datetime
from typing import TYPE_CHECKING

from pydantic import BaseModel, ConfigDict, Field, create_model

from megcal_core.contract import Session

if TYPE_CHECKING:
    from .models import RecordingRow, SessionRow

SessionCreate = create_model(
    "SessionCreate",
    __config__=ConfigDict(extra="forbid"),
    __doc__="A new session: session.json without `device`, plus `activate`.",
    activate=(
        bool,
        Field(True, description="Make the calibration active automatically when it passes the quality gates."),
    ),
    **{name: (f.annotation, f) for name, f in Session.model_fields.items() if name != "device"},
)


class RecordingOut(BaseModel):
    bytes: int
    sha256: str


class RecordingReceipt(RecordingOut):
    coil: int


class SessionOut(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str
    device: str
    calibrator: str
    sfreq: float
    drive_frequency: float
    drive_phase: float | None
    label: str
    activate: bool
    created_at: datetime
    recordings: dict[str, RecordingOut] = Field(
        description="Each coil received so far, by its index as a string."
    )

    @classmethod
    def from_domain(cls, row: SessionRow, received: Mapping[int, RecordingRow]) -> SessionOut:
        session = Session.model_validate_json(row.document)
        return cls(
            id=row.id,
            device=row.device_id,
            calibrator=row.calibrator_id,
            sfreq=session.sfreq,
            drive_frequency=session.drive_frequency,
            drive_phase=session.drive_phase,
            label=session.label,
            activate=row.activate,
            created_at=row.created_at,
            recordings={str(k): RecordingOut(bytes=r.bytes, sha256=r.sha256) for k, r in sorted(received.items())},
        )
