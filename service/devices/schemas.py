"""A device's request body and its GET are the contract's Device; the list carries a summary."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel

from megcal_core.contract import Device

__all__ = ["Device", "DeviceList", "DeviceSummary"]


class DeviceSummary(BaseModel):
    id: str
    name: str
    n_channels: int
    active_version: int | None
    created_at: datetime


class DeviceList(BaseModel):
    items: list[DeviceSummary]
