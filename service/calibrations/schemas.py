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


class Floors(BaseModel):
    position: float = Field(description="The smallest displacement that counts as a move (m).")
    normal: float = Field(description="The smallest rotation of the normal that counts as a move (rad).")
    gain: float = Field(description="The smallest relative gain change that counts as a move.")


class ChannelChange(BaseModel):
    name: str
    shift: tuple[float, float, float] = Field(description="Position change as a vector, helmet frame (m).")
    displacement: float = Field(description="Length of the shift (m).")
    displacement_sd: float | None = Field(description="sd of the displacement, from both versions' position sds (m).")
    displacement_z: float | None = Field(description="displacement / displacement_sd.")
    rotation: float = Field(description="Angle between the two normals (rad).")
    rotation_sd: float | None = Field(description="sd of the rotation, from both versions' normal sds (rad).")
    rotation_z: float | None
    gain_change: float = Field(description="This version's gain over the other's, minus 1.")
    gain_sd: float | None = Field(description="sd of the gain change (relative).")
    gain_z: float | None
    moved: bool = Field(description="Some change exceeds z_threshold sd and its floor.")


class ExcludedChannel(BaseModel):
    name: str
    reasons: list[str] = Field(description="Flagged in a version (which, and why), or absent from one.")


class DiffSummary(BaseModel):
    n_compared: int
    n_moved: int
    n_excluded: int
    moved: list[str] = Field(description="The moved channels, largest z first.")
    displacement_median: float | None = Field(description="Over the compared channels (m).")
    displacement_max: float | None = Field(description="Over the compared channels (m).")
    rotation_max: float | None = Field(description="Over the compared channels (rad).")
    z_max: float | None = Field(description="The largest z of any change of any compared channel.")


class DiffOut(BaseModel):
    device: str
    version: int
    against: int = Field(description="The version compared with; every change is this version minus that one.")
    z_threshold: float
    floors: Floors
    summary: DiffSummary
    channels: list[ChannelChange] = Field(description="Every channel both versions calibrated, in this version's order.")
    excluded: list[ExcludedChannel] = Field(description="Channels flagged in either version or missing from one: never counted as moved.")
