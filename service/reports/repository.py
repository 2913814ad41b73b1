"""The reports room's read queries: the reads that join the devices, sessions and calibrations tables.

The reports room owns no table; what it reads of one table alone it asks
that table's room for. These joins are the overview's and the history's
one-query reads, kept here so that no service module builds a query.
No HTTP, no commits: plain rows and values.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ..calibrations.models import CalibrationVersion
from ..devices.models import DeviceRow
from ..sessions.models import SessionRow


def _calibrated_sessions():
    """Per device, when its newest session with a calibration version was registered."""
    return (
        select(SessionRow.device_id, func.max(SessionRow.created_at).label("at"))
        .join(CalibrationVersion, CalibrationVersion.session_id == SessionRow.id)
        .group_by(SessionRow.device_id).subquery()
    )


def last_cooldown(db: Session, device_id: str) -> tuple[datetime | None, bool]:
    """The newest calibrated cooldown, and whether a newer session is still uploading (not calibrated yet)."""
    done = _calibrated_sessions()
    at = db.scalar(select(done.c.at).where(done.c.device_id == device_id))
    newer = select(SessionRow.id).where(SessionRow.device_id == device_id).outerjoin(
        CalibrationVersion, CalibrationVersion.session_id == SessionRow.id).where(CalibrationVersion.version.is_(None))
    if at is not None:
        newer = newer.where(SessionRow.created_at > at)
    return at, db.scalar(newer.limit(1)) is not None


def overview_rows(db: Session):
    """Per device by id: its row, its newest version, that version's verdict and its last calibrated cooldown."""
    newest = (
        select(CalibrationVersion.device_id, func.max(CalibrationVersion.version).label("version"))
        .group_by(CalibrationVersion.device_id).subquery()
    )
    cooldowns = _calibrated_sessions()
    return db.execute(
        select(DeviceRow, newest.c.version, CalibrationVersion.passed, cooldowns.c.at)
        .outerjoin(newest, newest.c.device_id == DeviceRow.id)
        .outerjoin(CalibrationVersion, (CalibrationVersion.device_id == DeviceRow.id) & (CalibrationVersion.version == newest.c.version))
        .outerjoin(cooldowns, cooldowns.c.device_id == DeviceRow.id)
        .order_by(DeviceRow.id)
    ).all()
