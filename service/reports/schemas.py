"""Report bodies. Lengths in metres, angles in radians, gains as relative changes, as everywhere in the API.

Room of the house: the reports room's HTTP edge. Each body is built by its
``from_domain`` from the service's domain objects (service.py).
"""

from __future__ import annotations

from datetime import datetime
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, Field

from ..calibrations.schemas import Status

if TYPE_CHECKING:
    from megcal_core.contract import CoilGeometry

    from ..calibrations.service import ActivationRecord
    from .compare import Movement as MovementSummary
    from .service import DeviceGlance, DeviceHistory, HistoryStep, LabelledGate, ReportTables, Sensor


class Movement(BaseModel):
    median: float
    max: float

    @classmethod
    def from_domain(cls, movement: MovementSummary | None) -> Movement | None:
        return None if movement is None else cls(median=movement.median, max=movement.max)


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

    @classmethod
    def from_domain(cls, s: Sensor) -> SensorRow:
        return cls(
            name=s.name, displacement=s.displacement, displacement_previous=s.displacement_previous, rotation=s.rotation,
            rotation_previous=s.rotation_previous, gain_change=s.gain_change, position_sd=s.position_sd,
            normal_sd=s.normal_sd, gain_sd=s.gain_sd, flags=s.flags,
        )


class FlaggedCoil(BaseModel):
    index: int
    flags: list[str]

    @classmethod
    def from_domain(cls, coil: CoilGeometry) -> FlaggedCoil:
        return cls(index=coil.index, flags=list(coil.flags))


class GateOut(BaseModel):
    name: str
    label: str = Field(description="The gate's name for people, e.g. 'Largest displacement from nominal'.")
    unit: Literal["m", "fraction", ""] = Field(description="What value and limit are in: metres, a fraction (0..1), or a plain number.")
    value: float
    limit: float
    passed: bool
    message: str

    @classmethod
    def from_domain(cls, g: LabelledGate) -> GateOut:
        return cls(name=g.name, label=g.label, unit=g.unit, value=g.value, limit=g.limit, passed=g.passed, message=g.message)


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

    @classmethod
    def from_domain(cls, tables: ReportTables) -> Report:
        """The tables as the API sends them, with the addresses of the figures and the PDF."""
        subject = tables.subject
        doc, row, device_id = subject.document, subject.row, subject.device.id
        base = f"/v1/devices/{device_id}/calibrations/{row.version}"
        return cls(
            device=device_id, version=row.version, status=subject.status, session=row.session_id, driven=subject.driven,
            created_at=row.created_at, method=doc.method, frame=doc.frame, n_channels=len(doc.channels),
            previous=subject.previous, fit=doc.fit.model_dump(),
            gates=[GateOut.from_domain(g) for g in tables.gates],
            from_nominal=Movement.from_domain(tables.from_nominal),
            from_previous=Movement.from_domain(tables.from_previous),
            moved_from_previous=tables.moved_from_previous,
            excluded_from_previous=tables.excluded_from_previous,
            rotation=Movement.from_domain(tables.rotation),
            rotation_previous=Movement.from_domain(tables.rotation_previous),
            worst=[SensorRow.from_domain(s) for s in tables.worst],
            flagged_channels=[SensorRow.from_domain(s) for s in tables.flagged_channels],
            flagged_coils=[FlaggedCoil.from_domain(k) for k in tables.flagged_coils],
            plots=[PlotRef(name=p.name, title=p.title, url=f"{base}/plots/{p.name}.svg") for p in tables.figures],
            pdf=f"{base}/report.pdf",
        )


class Activation(BaseModel):
    at: datetime
    actor: str
    reason: str | None

    @classmethod
    def from_domain(cls, a: ActivationRecord) -> Activation:
        return cls(at=a.at, actor=a.by, reason=a.reason)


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

    @classmethod
    def from_domain(cls, step: HistoryStep) -> HistoryItem:
        row = step.row
        return cls(
            version=row.version, session=row.session_id, created_at=row.created_at, status=step.status,
            active=step.active, passed=row.passed, reasons=row.reasons,
            n_flagged_channels=step.n_flagged_channels, n_flagged_coils=step.n_flagged_coils,
            from_nominal=Movement.from_domain(step.from_nominal), before=step.before,
            from_before=Movement.from_domain(step.from_before), moved=step.moved,
            activations=[Activation.from_domain(a) for a in step.activations],
        )


class History(BaseModel):
    device: str
    name: str
    active_version: int | None
    last_cooldown: datetime | None = Field(description="When the device's newest calibrated session was registered.")
    uploading: bool = Field(description="Whether a newer session is still open: uploading, or not calibrated yet.")
    items: list[HistoryItem] = Field(description="Newest first.")

    @classmethod
    def from_domain(cls, h: DeviceHistory) -> History:
        return cls(
            device=h.device.id, name=h.device.name, active_version=h.device.active_version,
            last_cooldown=h.last_cooldown, uploading=h.uploading, items=[HistoryItem.from_domain(i) for i in h.items],
        )


class DeviceOverview(BaseModel):
    id: str
    name: str
    n_channels: int
    active_version: int | None
    last_cooldown: datetime | None = Field(description="When the device's newest calibrated session was registered.")
    newest_version: int | None
    newest_status: Status | None

    @classmethod
    def from_domain(cls, g: DeviceGlance) -> DeviceOverview:
        device = g.device
        return cls(
            id=device.id, name=device.name, n_channels=device.n_channels, active_version=device.active_version,
            last_cooldown=g.last_cooldown, newest_version=g.newest_version, newest_status=g.newest_status,
        )


class Overview(BaseModel):
    items: list[DeviceOverview]

    @classmethod
    def from_domain(cls, devices: list[DeviceGlance]) -> Overview:
        return cls(items=[DeviceOverview.from_domain(g) for g in devices])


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
