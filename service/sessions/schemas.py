"""Session bodies.

The request body is the contract's Session without ``device`` (it is in the
path) plus ``activate``. Its fields are taken from the contract model itself,
and the service builds a contract Session from it, so the contract's checks
(e.g. the drive frequency below Nyquist, a block's frequencies resolvable in
its planned duration) apply unchanged. Unknown fields are rejected, as
everywhere in the contract.

The response describes the session's design as blocks whatever it is: a
coil-by-coil session is one block per coil at ``drive_frequency``, and
recording ``k`` is block ``k``'s (coil ``k``'s). Frequencies in Hz, phases
in rad, durations in s.
"""

from __future__ import annotations

from datetime import datetime
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from megcal_core.contract import Session

if TYPE_CHECKING:
    from .models import BlockState, SessionState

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
    coil: int = Field(description="The block's index (coil by coil: the coil's), as in the request's path.")


class BlockOut(BaseModel):
    """One block of the design and whether its recording has arrived."""

    model_config = ConfigDict(extra="forbid")

    index: int = Field(description="The block's index: PUT its recording to /v1/sessions/{id}/recordings/{index}.")
    coils: list[int] = Field(description="The calibrator coils this recording drives at once.")
    frequencies: list[float] = Field(description="Each coil's drive frequency (Hz).")
    phases: list[float] | None = Field(description="Each coil's drive phase (rad); null when estimated from the data.")
    duration: float | None = Field(description="The planned length of the recording (s), when given.")
    state: Literal["received", "missing"]
    sha256: str | None = Field(description="The stored recording's sha256, when received.")
    bytes: int | None = Field(description="The stored recording's size, when received.")
    n_times: int | None = Field(description="The stored recording's samples per channel, when received.")

    @classmethod
    def from_domain(cls, state: BlockState) -> BlockOut:
        block, recording = state.block, state.recording
        return cls(
            index=state.index, coils=block.coils, frequencies=block.frequencies, phases=block.phases,
            duration=block.duration, state="missing" if recording is None else "received",
            sha256=None if recording is None else recording.sha256,
            bytes=None if recording is None else recording.bytes,
            n_times=state.n_times,
        )


class SessionOut(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str
    device: str
    calibrator: str
    sfreq: float
    drive_frequency: float | None = Field(description="Coil by coil: every coil's drive frequency (Hz); null with blocks.")
    drive_phase: float | None
    line_frequency: float | None
    multiplexed: bool = Field(description="Whether the session drives its coils in blocks rather than one by one.")
    label: str
    activate: bool
    created_at: datetime
    blocks: list[BlockOut] = Field(description="The design: one recording per block (coil by coil: one per coil).")
    recordings: dict[str, RecordingOut] = Field(
        description="Each recording received so far, by its block's index as a string (coil by coil: the coil's)."
    )

    @classmethod
    def from_domain(cls, state: SessionState) -> SessionOut:
        row, session = state.row, state.session
        return cls(
            id=row.id,
            device=row.device_id,
            calibrator=row.calibrator_id,
            sfreq=session.sfreq,
            drive_frequency=session.drive_frequency,
            drive_phase=session.drive_phase,
            line_frequency=session.line_frequency,
            multiplexed=session.multiplexed,
            label=session.label,
            activate=row.activate,
            created_at=row.created_at,
            blocks=[BlockOut.from_domain(b) for b in state.blocks],
            recordings={
                str(b.index): RecordingOut(bytes=b.recording.bytes, sha256=b.recording.sha256)
                for b in state.blocks if b.recording is not None
            },
        )
