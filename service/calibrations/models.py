"""The calibrations room's tables: immutable versions, and the activations that moved the active pointer."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, ForeignKey, Index, LargeBinary, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from ..db import Base, UTCDateTime, utcnow


class CalibrationVersion(Base):
    """An immutable calibration version of a device.

    ``document`` holds the geometry document's JSON bytes exactly as served,
    and ``document_sha256`` their hash, so that reads neither re-serialise
    nor re-hash. One session yields at most one version: a job that runs
    twice finds its version already there.
    """

    __tablename__ = "calibrations"
    __table_args__ = (
        UniqueConstraint("device_id", "version"),
        UniqueConstraint("device_id", "session_id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    device_id: Mapped[str] = mapped_column(ForeignKey("devices.id"))
    version: Mapped[int]
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"))
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"))
    passed: Mapped[bool]
    reasons: Mapped[list[str]] = mapped_column(JSON)
    document: Mapped[bytes] = mapped_column(LargeBinary)
    document_sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ActivationRow(Base):
    """One move of a device's active pointer: which version, when, by whom, why, replacing which.

    Rows are only ever inserted. The device's ``active_version`` is the hot
    path's copy of the newest row; this table is the history behind it, and
    answers "which version was active at time t".
    """

    __tablename__ = "activations"
    __table_args__ = (Index("ix_activations_device_activated_at", "device_id", "activated_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    device_id: Mapped[str] = mapped_column(ForeignKey("devices.id"))
    version: Mapped[int]
    activated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    activated_by: Mapped[str] = mapped_column(String(100))
    reason: Mapped[str | None] = mapped_column(Text)
    replaced_version: Mapped[int | None]
