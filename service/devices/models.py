from __future__ import annotations

from datetime import datetime

from sqlalchemy import String, Text
from sqlalchemy.orm import Mapped, mapped_column

from ..db import Base, UTCDateTime, utcnow


class DeviceRow(Base):
    """A registered device; ``document`` is its contract JSON, as served.

    ``active_version`` is the active pointer: the calibration version that
    pipelines get. It moves only by activation (automatic or by an admin).
    """

    __tablename__ = "devices"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    n_channels: Mapped[int]
    document: Mapped[str] = mapped_column(Text)
    active_version: Mapped[int | None]
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    created_by: Mapped[str] = mapped_column(String(64))
