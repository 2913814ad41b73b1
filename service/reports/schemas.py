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
    from_previous: Movement | None = Field(description="Over the channels the diff compared: flagged ones in either version are excluded.")
    moved_from_previous: list[str] = Field(description="Channels that moved since the previous active version (the diff's verdict), largest z first.")
    excluded_from_previous: list[str] = Field(description="Channels flagged in either version: not compared, never counted as moved.")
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
    from_before: Movement | None = Field(description="Over the channels the diff compared (flagged ones in either version excluded).")
    moved: list[str] = Field(description="Channels that moved since the version before, by the diff's verdict.")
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


class DriftOut(BaseModel):
    name: str
    start: int = Field(description="The version the drift starts from.")
    end: int = Field(description="The version it reaches.")
    steps: int
    displacement: float = Field(description="From start to end (m).")
    z: float = Field(description="displacement over its sd, from both end versions' position sds.")


class SensorTrend(BaseModel):
    name: str
    z_max: float = Field(description="The largest z of any step's displacement.")
    n_moved: int = Field(description="Steps in which the diff found it moved.")


class TrendOut(BaseModel):
    device: str
    versions: list[int] = Field(description="Oldest first; step k is versions[k + 1] against versions[k].")
    n_sensors: int
    z_threshold: float
    drifts: list[DriftOut] = Field(description="Sensors whose steps are significant and go the same way: a drift, not a jump.")
    most_changed: list[SensorTrend] = Field(description="The sensors with the largest step z, largest first.")
    svg: str = Field(description="The heatmap of every sensor's step z.")
