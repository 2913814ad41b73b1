"""Reports on calibration versions: the figures, the PDF, the tables and a device's history.

Room of the house: the reports room's service. A figure is keyed by
(device, version, compared version, what counts as a move, name) and drawn
once, in a render process (render.py), so that a report's four figures are
drawn at once; requests waiting for one hold no thread of the request pool
and no database connection that health and API reads need.

"The previous active version" of version v is the newest version older than
v that was ever activated (the calibrations room's activation history): what
the helmet was calibrated as before this cooldown.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import TYPE_CHECKING

import numpy as np
from sqlalchemy.orm import Session

from megcal_core.contract import CoilGeometry, Device, GeometryDocument

from ..calibrations import repository as versions
from ..calibrations.diff import Z_THRESHOLD, Floors
from ..calibrations.schemas import Status
from ..calibrations.service import ActivationRecord, activations, status_of, version_row
from ..calibrations.service import document as stored_document  # "document" is a field name throughout this room
from ..devices.service import get_row as get_device_row
from ..sessions.service import how_driven
from . import plots, repository, trend
from .render import renderer, warm
from .compare import Comparison, Movement, compare, movement_summary, worst_first

if TYPE_CHECKING:  # rows arrive from the calibrations and devices rooms; only their types are named here
    from ..calibrations.models import CalibrationVersion
    from ..devices.models import DeviceRow

# Each gate of megcal_core.quality for people: its label and what its value is in.
GATE_LABELS = {
    "converged": ("Solver converged", ""),
    "flagged_fraction": ("Channels flagged for a fault", "fraction"),
    "uncertain_fraction": ("Channels calibrated but uncertain", "fraction"),
    "chi2_per_dof": ("\u03c7\u00b2 per degree of freedom", ""),
    "max_displacement": ("Largest displacement from nominal", "m"),
    "calibrator_inside": ("Calibrator coils outside the helmet", ""),  # a count: a plain number, no SI prefix
    "calibrator_clearance": ("Smallest coil-to-sensor distance", "m"),
    "calibrator_pose_sd": ("Calibrator pose uncertainty (largest coil sd)", "m"),
    "calibrator_fit": ("Calibrator rigidity (RMS coil distance)", "m"),
    "gain_scale": ("Largest factor of a sensor kind's median gain from nominal", ""),
    "calibrator_offset": ("Calibrator offset from the helmet centre", "m"),  # versions made before 0.2
}
WORST_ROWS = 10



@dataclass(frozen=True)
class Subject:
    """A version with everything its report compares: loaded once, then pure data."""

    device: Device
    row: CalibrationVersion
    document: GeometryDocument
    status: str
    previous: int | None
    previous_document: GeometryDocument | None
    driven: str = ""  # how the session drove the calibrator (the sessions room's words)
    criteria: tuple[float, Floors] = (Z_THRESHOLD, Floors())  # what counts as a move against ``previous``

    @property
    def key(self) -> tuple:
        return (self.device.id, self.row.version, self.previous, self.criteria)

    @property
    def heading(self) -> str:
        against = f", compared with v{self.previous}" if self.previous else ""
        return f"{self.device.id} v{self.row.version}{against}"


cache = renderer.cache


def _activations(db: Session, device_id: str) -> dict[int, list[ActivationRecord]]:
    """Every activation of the device's versions, by version, oldest first (its row read already)."""
    out: dict[int, list[ActivationRecord]] = {}
    for a in activations(db, device_id):
        out.setdefault(a.version, []).append(a)
    return out


def load(db: Session, device_id: str, version: int, *, against: int | None = None,
         criteria: tuple[float, Floors] = (Z_THRESHOLD, Floors())) -> Subject:
    """Read a version, its device and the version it is compared with; raises NotFound for either missing.

    That is ``against`` when given, else the previous active version (if any).
    """
    device_row = get_device_row(db, device_id)
    row = version_row(db, device_id, version)
    previous = against
    if against is None:
        previous = max((v for v in _activations(db, device_id) if v < version), default=None)
    previous_document = None
    if previous is not None:
        previous_document = stored_document(db, device_id, previous)
    return Subject(
        device=Device.model_validate_json(device_row.document),
        row=row,
        document=GeometryDocument.model_validate_json(row.document),
        status=status_of(active=device_row.active_version == version, passed=row.passed),
        previous=previous,
        previous_document=previous_document,
        driven=how_driven(db, row.session_id),
        criteria=criteria,
    )


def comparison(subject: Subject) -> Comparison:
    z_threshold, floors = subject.criteria
    return compare(subject.document, subject.device, subject.previous_document, z_threshold=z_threshold, floors=floors)


def start_rendering(processes: int) -> None:
    """Start the render processes; each imports this module (what a PDF's drawing unpickles) as it warms."""
    renderer.start(processes, warm=_warm, wait=False)


def stop_rendering() -> None:
    renderer.stop()


def _warm() -> None:
    warm()


async def plot_svg(subject: Subject, name: str) -> bytes:
    """One figure of the report as SVG, drawn in a render process."""
    return await renderer.rendered((*subject.key, name), plots.svg, name, comparison(subject), subject.heading)


async def report_pdf(subject: Subject) -> bytes:
    """The whole report, tables and figures, as one PDF, drawn in a render process."""
    return await renderer.rendered((*subject.key, "pdf"), _render_pdf, subject)


async def diff_plot_svg(subject: Subject, name: str) -> bytes:
    """A figure of the compare page (``z`` or ``change``) of ``subject`` against ``subject.previous``."""
    return await renderer.rendered((*subject.key, "diff", name), plots.svg, name, comparison(subject), subject.heading)


def device_trend(db: Session, device_id: str, criteria: tuple[float, Floors]) -> trend.Trend:
    """Every version of the device, oldest first, as a trend of each step's changes; NotFound for an unknown device."""
    get_device_row(db, device_id)
    documents = [(r.version, GeometryDocument.model_validate_json(r.document)) for r in versions.all_oldest_first(db, device_id)]
    return trend.trend(documents, z_threshold=criteria[0], floors=criteria[1])


def _render_pdf(subject: Subject) -> bytes:
    c = comparison(subject)
    summary = report(subject, c)
    doc = subject.document
    fit = [["residual RMS", _quantity(doc.fit.residual_rms, "T")], ["\u03c7\u00b2 per degree of freedom", _number(doc.fit.chi2_per_dof)],
           ["iterations", str(doc.fit.iterations)], ["solve time", f"{doc.fit.seconds:.3g} s"]]
    if doc.fit.message:
        fit.append(["solver stopped", doc.fit.message])
    gates = [[g.label, _quantity(g.value, g.unit), _quantity(g.limit, g.unit), "pass" if g.passed else "FAIL", g.message]
             for g in summary.gates]
    columns = SENSOR_COLUMNS if subject.previous else [c for c in SENSOR_COLUMNS if c != PREVIOUS_COLUMN]
    worst = [[cell for label, cell in zip(SENSOR_COLUMNS, _sensor_cells(s)) if label in columns] for s in summary.worst]
    flagged = [[s.name, "; ".join(s.flags)] for s in summary.flagged_channels]
    coils = [[str(k.index), "; ".join(k.flags)] for k in summary.flagged_coils]
    overview = [
        ["device", subject.device.id], ["version", str(subject.row.version)], ["status", subject.status],
        ["session", subject.row.session_id], ["driven", subject.driven],
        ["created", f"{subject.row.created_at:%Y-%m-%d %H:%M:%S} UTC"],
        ["method", doc.method], ["frame", doc.frame], ["channels", str(len(doc.channels))],
        ["compared with", f"v{subject.previous}" if subject.previous else "no previous active version"],
    ]
    if subject.previous:  # the diff's verdict, as on the page and in the timeline
        overview += [["moved since the previous", ", ".join(summary.moved_from_previous) or "none"],
                     ["left out (flagged in either)", ", ".join(summary.excluded_from_previous) or "none"]]
    pages = [
        *plots.text_pages(
            f"Calibration report: {subject.heading}",
            [
                ("Version", overview, []),
                ("Fit", fit, ["figure", "value"]),
                ("Quality gates", gates, ["gate", "value", "limit", "result", "message"]),
                (f"Worst {len(worst)} sensors", worst, columns),
            ],
        ),
        *plots.text_pages(
            f"Flags: {subject.heading}",
            [(f"Flagged sensors ({len(flagged)})", flagged[:45], ["sensor", "reasons"]),
             (f"Flagged coils ({len(coils)})", coils, ["coil", "reasons"])],
        ),
    ]
    return plots.pdf(c, subject.heading, pages)


PREVIOUS_COLUMN = "from previous (mm)"
SENSOR_COLUMNS = ["sensor", "from nominal (mm)", PREVIOUS_COLUMN, "normal (deg)", "gain (%)",
                  "position sd (\u00b5m)", "normal sd (mrad)", "gain sd (%)", "flags"]
# Adaptive units: the prefix that puts a value between 1 and 1000.
_PREFIXES = ((1.0, ""), (1e-3, "m"), (1e-6, "\u00b5"), (1e-9, "n"), (1e-12, "p"), (1e-15, "f"))


def _number(value: float | int | None, scale: float = 1.0, digits: int = 4) -> str:
    if value is None:
        return "-"
    if isinstance(value, int) and scale == 1.0:
        return str(value)
    return f"{value * scale:.{digits}g}"


def _quantity(value: float, unit: str) -> str:
    """``value`` in SI ``unit`` with an adaptive prefix (``12.3 \u00b5m``, ``4.1 fT``); a fraction as a percentage."""
    if unit == "fraction":
        return f"{100 * value:.3g} %"
    if not unit:
        return _number(value)
    scale, prefix = next(((f, p) for f, p in _PREFIXES if abs(value) >= f), _PREFIXES[-1])
    return f"{value / scale:.3g} {prefix}{unit}"


def _sensor_cells(s: Sensor) -> list[str]:
    return [
        s.name, _number(s.displacement, 1e3, 3), _number(s.displacement_previous, 1e3, 3),
        _number(None if s.rotation is None else float(np.rad2deg(s.rotation)), 1, 3), _number(s.gain_change, 100, 3),
        _number(s.position_sd, 1e6, 3), _number(s.normal_sd, 1e3, 3), _number(s.gain_sd, 100, 3),
        "; ".join(f.split(":")[0] for f in s.flags),
    ]


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _sensor(c: Comparison, i: int) -> Sensor:
    return Sensor(
        name=c.names[i],
        displacement=float(c.displacement[i]),
        displacement_previous=None if c.displacement_previous is None else _finite(c.displacement_previous[i]),
        rotation=float(c.rotation[i]),
        rotation_previous=None if c.rotation_previous is None else _finite(c.rotation_previous[i]),
        gain_change=float(c.gain_change[i]),
        position_sd=_finite(c.position_sd[i]),
        normal_sd=_finite(c.normal_sd[i]),
        gain_sd=_finite(c.gain_sd[i]),
        flags=c.flags[i],
    )


@dataclass(frozen=True)
class Sensor:
    """One channel's line of the report's tables: SI units (m, rad), gains relative; None where unknown."""

    name: str
    displacement: float  # from nominal
    displacement_previous: float | None  # from the previous active version; None where the diff excluded it
    rotation: float  # between the calibrated and the nominal normal
    rotation_previous: float | None
    gain_change: float  # gain / nominal gain - 1
    position_sd: float | None
    normal_sd: float | None
    gain_sd: float | None
    flags: list[str]


@dataclass(frozen=True)
class LabelledGate:
    """A document's quality gate with its label for people and what its value and limit are in (GATE_LABELS)."""

    name: str
    label: str
    unit: str  # "m", "fraction" or "" (a plain number)
    value: float
    limit: float
    passed: bool
    message: str


@dataclass(frozen=True)
class ReportTables:
    """A version's report: its subject and the tables that the JSON, the page and the PDF all show."""

    subject: Subject
    gates: list[LabelledGate]
    from_nominal: Movement  # m
    from_previous: Movement | None  # m, over the channels the diff compared
    moved_from_previous: list[str]  # the diff's verdict, largest z first
    excluded_from_previous: list[str]  # flagged in either version
    rotation: Movement  # rad
    rotation_previous: Movement | None  # rad
    worst: list[Sensor]  # flagged first, then by position uncertainty
    flagged_channels: list[Sensor]
    flagged_coils: list[CoilGeometry]
    figures: list[plots.PlotSpec]  # the report's figures, each drawn on request


def report(subject: Subject, c: Comparison | None = None) -> ReportTables:
    """The report's tables, for the page, the JSON and the PDF."""
    c = c or comparison(subject)
    return ReportTables(
        subject=subject,
        gates=[_labelled(g) for g in subject.document.gates],
        from_nominal=movement_summary(c.displacement),
        from_previous=movement_summary(c.displacement_previous),
        moved_from_previous=[] if c.diff is None else list(c.diff.summary.moved),
        excluded_from_previous=[] if c.diff is None else [e.name for e in c.diff.excluded],
        rotation=movement_summary(c.rotation),
        rotation_previous=movement_summary(c.rotation_previous),
        worst=[_sensor(c, int(i)) for i in worst_first(c)[:WORST_ROWS]],
        flagged_channels=[_sensor(c, i) for i, f in enumerate(c.flags) if f],
        flagged_coils=[k for k in subject.document.coils if k.flags],
        figures=list(plots.PLOTS.values()),
    )


def _labelled(gate) -> LabelledGate:
    label, unit = GATE_LABELS.get(gate.name, (gate.name.replace("_", " ").capitalize(), ""))
    return LabelledGate(**gate.model_dump(), label=label, unit=unit)


@dataclass(frozen=True)
class HistoryStep:
    """One version in a device's history: its verdict, how far it moved, and every time it was activated."""

    row: CalibrationVersion
    status: Status
    active: bool
    n_flagged_channels: int
    n_flagged_coils: int
    from_nominal: Movement  # m
    before: int | None  # the version before this one, which from_before compares against
    from_before: Movement | None  # m, over the channels the diff compared
    moved: list[str]  # since the version before, by the diff's verdict
    activations: list[ActivationRecord]  # oldest first


@dataclass(frozen=True)
class DeviceHistory:
    """A device's versions, newest first, and its cooldowns' state."""

    device: DeviceRow
    last_cooldown: datetime | None  # when its newest calibrated session was registered
    uploading: bool  # whether a newer session is still open
    items: list[HistoryStep]


def history(db: Session, device_id: str, criteria: tuple[float, Floors] = (Z_THRESHOLD, Floors())) -> DeviceHistory:
    """Every version of a device, newest first, with how far it moved and who activated it."""
    device_row = get_device_row(db, device_id)
    device = Device.model_validate_json(device_row.document)
    rows = versions.all_oldest_first(db, device_id)
    by_version = _activations(db, device_id)
    items: list[HistoryStep] = []
    before: GeometryDocument | None = None
    before_version: int | None = None
    for row in rows:
        document = GeometryDocument.model_validate_json(row.document)
        c = compare(document, device, before, z_threshold=criteria[0], floors=criteria[1])
        items.append(HistoryStep(
            row=row,
            status=status_of(active=row.version == device_row.active_version, passed=row.passed),
            active=row.version == device_row.active_version,
            n_flagged_channels=sum(1 for f in c.flags if f),
            n_flagged_coils=sum(1 for f in c.coil_flags if f),
            from_nominal=movement_summary(c.displacement),
            before=before_version,
            from_before=movement_summary(c.displacement_previous),
            moved=[] if c.diff is None else list(c.diff.summary.moved),
            activations=by_version.get(row.version, []),
        ))
        before, before_version = document, row.version
    items.reverse()
    last, uploading = repository.last_cooldown(db, device_id)
    return DeviceHistory(device=device_row, last_cooldown=last, uploading=uploading, items=items)


@dataclass(frozen=True)
class DeviceGlance:
    """A device at a glance: its row, its newest version and that version's status, its last cooldown."""

    device: DeviceRow
    newest_version: int | None
    newest_status: Status | None
    last_cooldown: datetime | None  # when its newest calibrated session was registered


def overview(db: Session) -> list[DeviceGlance]:
    """Every device, by id, with its active version, its last cooldown and its newest version's status."""
    return [
        DeviceGlance(
            device=device, newest_version=version, last_cooldown=at,
            newest_status=None if version is None else status_of(active=device.active_version == version, passed=passed),
        )
        for device, version, passed, at in repository.overview_rows(db)
    ]
