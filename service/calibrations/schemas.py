from __future__ import annotations

from datetime import datetime
from typing import TYPE_CHECKING, Annotated, Literal

from fastapi import Path
from pydantic import BaseModel, ConfigDict, Field, StringConstraints

if TYPE_CHECKING:
    from ..pagination import Page
    from .models import CalibrationVersion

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

    @classmethod
    def from_domain(cls, row: CalibrationVersion, *, status: Status, active: bool) -> CalibrationItem:
        return cls(
            version=row.version, session=row.session_id, job=row.job_id, status=status, active=active,
            passed=row.passed, reasons=row.reasons, created_at=row.created_at,
        )


class CalibrationPage(BaseModel):
    items: list[CalibrationItem]
    next: str | None = Field(description="Pass as ?cursor= for the next, older page; null on the last page.")

    @classmethod
    def from_domain(cls, page: Page) -> CalibrationPage:
        """From a page of the service's version summaries (row, status, active)."""
        items = [CalibrationItem.from_domain(v.row, status=v.status, active=v.active) for v in page.items]
        return cls(items=items, next=page.next)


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
