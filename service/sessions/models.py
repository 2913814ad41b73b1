"""The sessions room's tables, and the domain objects its service hands out (a session with its design's state)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import BigInteger, ForeignKey, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from megcal_core.contract import Block
from megcal_core.contract import Session as ContractSession

from ..db import Base, UTCDateTime, utcnow


class SessionRow(Base):
    """One cooldown's session; ``document`` is its contract Session JSON (with the device)."""

    __tablename__ = "sessions"

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    device_id: Mapped[str] = mapped_column(ForeignKey("devices.id"), index=True)
    calibrator_id: Mapped[str] = mapped_column(ForeignKey("calibrators.id"))
    document: Mapped[str] = mapped_column(Text)
    activate: Mapped[bool]
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    created_by: Mapped[str] = mapped_column(String(64))


class RecordingRow(Base):
    """The recording received for one coil of a session; ``blob`` is its file in the blob store."""

    __tablename__ = "recordings"
    __table_args__ = (UniqueConstraint("session_id", "coil"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"))
    coil: Mapped[int]
    bytes: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    blob: Mapped[str] = mapped_column(String(40))
    received_at: Mapped[datetime] = mapped_column(UTCDateTime)
    received_by: Mapped[str] = mapped_column(String(64))


@dataclass(frozen=True)
class BlockState:
    """One block of a session's design, and the recording received for it (None while missing)."""

    index: int
    block: Block
    recording: RecordingRow | None
    n_times: int | None  # samples per channel of the stored recording, read from its header


@dataclass(frozen=True)
class SessionState:
    """A session with its design and what has arrived: every block, in design order."""

    row: SessionRow
    session: ContractSession
    blocks: list[BlockState]
