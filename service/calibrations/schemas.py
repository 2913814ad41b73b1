from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from fastapi import Path
from pydantic import BaseModel, ConfigDict, Field, StringConstraints

Status = Literal["active", "candidate", "needs_review"]

# A version number in a path: bounded, so that a 30-digit number is a 422
# naming the range rather than an integer the database cannot hold.
VersionNumber = Annotated[int, Path(ge=1, le=2**31 - 1, description="The calibration version, counted from 1.")]


class CalibrationItem(BaseModel):
    version: int
    session: str
    job: str
    status: Status
    active: bool
    passed: bool = Field(description="Whether every quality gate passed.")
    reasons: list[str] = Field(description="Why the version was not activated automatically; empty if it was.")
    created_at: datetime


class CalibrationPage(BaseModel):
    items: list[CalibrationItem]
    next: str | None = Field(description="Pass as ?cursor= for the next, older page; null on the last page.")


class ActivateBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

    reason: Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=2000)] = Field(
        description="Why this version becomes active; kept in the audit trail."
    )


class Activation(BaseModel):
    device: str
    version: int
    previous: int | None = Field(description="The version that was active before, if any.")
    status: Status


class ActivationItem(BaseModel):
    version: int
    activated_at: datetime = Field(description="When the version became active (UTC).")
    activated_by: str
    reason: str | None
    replaced: int | None = Field(description="The version that was active until then, if any.")


class ActivationHistory(BaseModel):
    device: str
    items: list[ActivationItem] = Field(description="Every activation, oldest first; each lasts until the next.")
