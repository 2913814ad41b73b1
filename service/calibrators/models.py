from __future__ import annotations

from datetime import datetime

from sqlalchemy import String, Text
from sqlalchemy.orm import Mapped, mapped_column

from ..db import Base, UTCDateTime, utcnow


class CalibratorRow(Base):
    """A registered calibrator; ``document`` is its contract JSON, as served."""

    __tablename__ = "calibrators"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    n_coils: Mapped[int]
    document: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    created_by: Mapped[str] = mapped_column(String(64))
