"""The devices room's queries: every read of the devices table.

Plain functions of a session (or connection) returning rows, or None when
there is none; no HTTP, no audit, no commits: the service decides what they mean.
"""

from __future__ import annotations

from sqlalchemy import Connection, select
from sqlalchemy.orm import Session

from .models import DeviceRow


def get(db: Session, device_id: str, *, for_update: bool = False) -> DeviceRow | None:
    """The device's row or None; ``for_update`` locks it on PostgreSQL (SQLite's write lock is already held)."""
    query = select(DeviceRow).where(DeviceRow.id == device_id)
    return db.scalar(query.with_for_update() if for_update else query)


def exists(db: Session | Connection, device_id: str) -> bool:
    """Whether the device is registered: one indexed read, which works on a bare connection too."""
    return db.scalar(select(DeviceRow.id).where(DeviceRow.id == device_id)) is not None


def all_by_id(db: Session) -> list[DeviceRow]:
    """Every device, ordered by id."""
    return list(db.scalars(select(DeviceRow).order_by(DeviceRow.id)))
