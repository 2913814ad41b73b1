"""The calibrations room's queries: every read and insert of the versions and activations tables.

Plain functions of a session (or connection) returning rows or plain values;
no HTTP, no audit, no commits: the service decides what they mean.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import Connection, and_, bindparam, func, select
from sqlalchemy.orm import Session

from ..devices.models import DeviceRow
from .models import ActivationRow, CalibrationVersion

# Built once: the pipelines' hot path should not pay for building the statement.
_ACTIVE_VERSION = (
    select(CalibrationVersion.version, CalibrationVersion.document, CalibrationVersion.document_sha256)
    .join(DeviceRow, and_(DeviceRow.id == CalibrationVersion.device_id, DeviceRow.active_version == CalibrationVersion.version))
    .where(DeviceRow.id == bindparam("device_id"))
)


def active_version(db: Session | Connection, device_id: str):
    """The active version's number, document bytes and their hash, or None: one indexed query."""
    return db.execute(_ACTIVE_VERSION, {"device_id": device_id}).first()


def version_with_pointer(db: Session | Connection, device_id: str, version: int):
    """A version's document, hash and gate verdict, with the device's active version; or None."""
    return db.execute(
        select(
            CalibrationVersion.document,
            CalibrationVersion.document_sha256,
            CalibrationVersion.passed,
            DeviceRow.active_version,
        )
        .join(DeviceRow, DeviceRow.id == CalibrationVersion.device_id)
        .where(CalibrationVersion.device_id == device_id, CalibrationVersion.version == version)
    ).first()


def versions_before(db: Session, device_id: str, before: int | None, limit: int):
    """Up to ``limit`` versions' listing columns, newest first, older than ``before`` if given."""
    query = select(
        CalibrationVersion.version,
        CalibrationVersion.session_id,
        CalibrationVersion.job_id,
        CalibrationVersion.passed,
        CalibrationVersion.reasons,
        CalibrationVersion.created_at,
    ).where(CalibrationVersion.device_id == device_id)
    if before is not None:
        query = query.where(CalibrationVersion.version < before)
    return db.execute(query.order_by(CalibrationVersion.version.desc()).limit(limit)).all()


def version_row(db: Session, device_id: str, version: int) -> CalibrationVersion | None:
    return db.scalar(
        select(CalibrationVersion).where(CalibrationVersion.device_id == device_id, CalibrationVersion.version == version)
    )


def all_oldest_first(db: Session, device_id: str) -> list[CalibrationVersion]:
    """Every version of the device, oldest first."""
    return list(db.scalars(
        select(CalibrationVersion).where(CalibrationVersion.device_id == device_id).order_by(CalibrationVersion.version)
    ))


def newest_version(db: Session | Connection, device_id: str) -> int | None:
    return db.scalar(select(func.max(CalibrationVersion.version)).where(CalibrationVersion.device_id == device_id))


def version_of_session(db: Session, device_id: str, session_id: str) -> int | None:
    return db.scalar(
        select(CalibrationVersion.version).where(
            CalibrationVersion.device_id == device_id, CalibrationVersion.session_id == session_id
        )
    )


def made_from_session(db: Session, session_id: str):
    """The device and version made from the session (its device and version columns), or None."""
    return db.execute(
        select(CalibrationVersion.device_id, CalibrationVersion.version).where(CalibrationVersion.session_id == session_id)
    ).first()


def document_sha256(db: Session, device_id: str, version: int) -> str | None:
    return db.scalar(
        select(CalibrationVersion.document_sha256).where(
            CalibrationVersion.device_id == device_id, CalibrationVersion.version == version
        )
    )


def add_activation(
    db: Session, *, device_id: str, version: int, by: str, reason: str | None, replaced: int | None, at: datetime
) -> None:
    db.add(ActivationRow(
        device_id=device_id, version=version, activated_at=at, activated_by=by, reason=reason, replaced_version=replaced,
    ))


def activations(db: Session, device_id: str) -> list[ActivationRow]:
    """Every activation of the device, oldest first."""
    return list(db.scalars(
        select(ActivationRow).where(ActivationRow.device_id == device_id).order_by(ActivationRow.activated_at, ActivationRow.id)
    ))


def last_activation_until(db: Session | Connection, device_id: str, at: datetime):
    """The newest activation of the device made at or before ``at`` (its row's columns), or None."""
    return db.execute(
        select(ActivationRow.version, ActivationRow.activated_at)
        .where(ActivationRow.device_id == device_id, ActivationRow.activated_at <= at)
        .order_by(ActivationRow.activated_at.desc(), ActivationRow.id.desc())
        .limit(1)
    ).first()


_ACTIVE_POINTER = select(DeviceRow.active_version).where(DeviceRow.id == bindparam("device_id"))


def active_pointer(db: Session | Connection, device_id: str) -> int | None:
    """The device's active version number (None if none, or no such device): one primary-key read."""
    return db.execute(_ACTIVE_POINTER, {"device_id": device_id}).scalar()


def first_activation_at(db: Session | Connection, device_id: str) -> datetime | None:
    """When the device's first version was made active, or None if none ever was."""
    return db.scalar(select(func.min(ActivationRow.activated_at)).where(ActivationRow.device_id == device_id))
