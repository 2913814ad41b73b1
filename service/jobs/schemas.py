from __future__ import annotations

from datetime import datetime
from typing import TYPE_CHECKING

from pydantic import BaseModel, Field

if TYPE_CHECKING:
    from .service import Job


class CalibrationRef(BaseModel):
    device: str
    version: int


class JobOut(BaseModel):
    id: str
    session: str
    status: str = Field(description="queued | running | succeeded | failed | cancelled")
    progress: float = Field(ge=0, le=1)
    stage: str | None = Field(description="lock-in | init | solve | gates, while running")
    error: str | None
    attempts: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    calibration: CalibrationRef | None

    @classmethod
    def from_domain(cls, job: Job) -> JobOut:
        row = job.row
        return cls(
            id=row.id,
            session=row.session_id,
            status=row.status,
            progress=row.progress,
            stage=row.stage,
            error=row.error,
            attempts=row.attempts,
            created_at=row.created_at,
            started_at=row.started_at,
            finished_at=row.finished_at,
            calibration=None if job.made is None else CalibrationRef(device=job.made[0], version=job.made[1]),
        )


class JobAccepted(BaseModel):
    job: str
