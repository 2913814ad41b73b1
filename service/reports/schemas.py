"""Report bodies. Lengths in metres, angles in radians, gains as relative changes, as everywhere in the API."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field

from ..calibrations.schemas import Status


class Movement(BaseModel):
    median: float
    max: float


class SensorRow(BaseModel):
    name: str
    displacement: float = Field(description="From nominal (m).")
    displacement_previous: float | None = Field(description="From the previous active version (m).")
    rotation: float = Field(description="Angle between the calibrated and the nominal normal (rad).")
    rotation_previous: float | None = Field(description="Angle from the previous active version's normal (rad).")
    gain_change: float = Field(description="gain / nominal gain - 1.")
    position_sd: float | None
    normal_sd: float | None
    gain_sd: float | None
    flags: list[str]


class FlaggedCoil(BaseModel):
    index: int
    flags: list[str]


class GateOut(BaseModel):
    name: str
    label: str = Field(description="The gate's name for people, e.g. 'Largest displacement from nominal'.")
    unit: Literal["m", "fraction", ""] = Field(description="What value and limit are in: metres, a fraction (0..1), or a plain number.")
    value: float
    limit: float
    passed: bool
    message: str


class PlotRef(BaseModel):
    name: str
    title: str
    url: str


class Report(BaseModel):
    device: str
    version: int
    status: Status
    session: str
    driven: str = Field(description="How the session drove the calibrator: coil by coil at f Hz, or its blocks' coils and frequencies (Hz).")
    created_at: datetime
    method: str
    frame: str
    n_channels: int
    previous: int | None = Field(description="The newest older version that has been active, compared against.")
    fit: dict[str, float | int | bool | str] = Field(
        description="The fit's summary: residual RMS (T), chi2 per dof, iterations, seconds, and the solver's status and message."
    )
    gates: list[GateOut]
    from_nominal: Movement
    from_previous: Movement | None
    rotation: Movement
    rotation_previous: Movement | None
    worst: list[SensorRow] = Field(description="Flagged sensors first, then by position uncertainty, largest first.")
    flagged_channels: list[SensorRow]
    flagged_coils: list[FlaggedCoil]
    plots: list[PlotRef]
    pdf: str


class Activation(BaseModel):
    at: datetime
    actor: str
    reason: str | None


class HistoryItem(BaseModel):
    version: int
    session: str
    created_at: datetime
    status: Status
    active: bool
    passed: bool
    reasons: list[str]
    n_flagged_channels: int
    n_flagged_coils: int
    from_nominal: Movement
    before: int | None = Field(description="The version before this one, which from_before compares against.")
    from_before: Movement | None
    activations: list[Activation] = Field(description="Every time this version was made active, oldest first.")


class History(BaseModel):
    device: str
    name: str
    active_version: int | None
    last_cooldown: datetime | None = Field(description="When the device's newest calibrated session was registered.")
    uploading: bool = Field(description="Whether a newer session is still open: uploading, or not calibrated yet.")
    items: list[HistoryItem] = Field(description="Newest first.")


class DeviceOverview(BaseModel):
    id: str
    name: str
    n_channels: int
    active_version: int | None
    last_cooldown: datetime | None = Field(description="When the device's newest calibrated session was registered.")
    newest_version: int | None
    newest_status: Status | None


class Overview(BaseModel):
    items: list[DeviceOverview]
