"""The devices room's service: registering and reading devices."""

from __future__ import annotations

from sqlalchemy import Connection
from sqlalchemy.orm import Session

from megcal_core.contract import Device

from ..audit import service as audit
from ..exceptions import Conflict, NotFound
from . import repository
from .models import DeviceRow


def register(db: Session, device: Device, *, actor: str) -> bool:
    """Register a device; True if new, False if the same one was registered before."""
    document = device.model_dump_json()
    existing = repository.get(db, device.id)
    if existing is not None:
        if existing.document != document:
            raise Conflict(
                f"device {device.id!r} is registered already with different channels; "
                "a device is immutable: register the changed one under a new id"
            )
        return False
    db.add(
        DeviceRow(
            id=device.id, name=device.name, n_channels=len(device.channels), document=document, created_by=actor
        )
    )
    audit.record(db, actor=actor, action="device.registered", device=device.id, subject=device.id)
    db.commit()
    return True


def get_row(db: Session, device_id: str, *, for_update: bool = False) -> DeviceRow:
    """The device's row; ``for_update`` locks it on PostgreSQL (SQLite's write lock is already held)."""
    row = repository.get(db, device_id, for_update=for_update)
    if row is None:
        raise NotFound(f"no device {device_id!r} is registered")
    return row


def require(db: Session | Connection, device_id: str) -> None:
    """Raise NotFound unless the device is registered (one indexed read; works on a bare connection too)."""
    if not repository.exists(db, device_id):
        raise NotFound(f"no device {device_id!r} is registered")


def list_devices(db: Session) -> list[DeviceRow]:
    """Every registered device, by id."""
    return repository.all_by_id(db)
