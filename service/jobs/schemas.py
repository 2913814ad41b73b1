from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field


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


class JobAccepted(BaseModel):
    job: str
