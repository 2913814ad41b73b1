"""The file contract: what goes into a calibration and what comes out.

Room of the house: the file contract, shared by the command line, the service and the tests.

One definition serves the command line, the service's request and response
bodies and the tests. Every length is in metres, every field in tesla, every
coil moment in A m^2 per unit of the drive reference, every angle in radians.

Unknown keys are rejected rather than ignored (``extra="forbid"``): a typo in
a field name must not silently fall back to a default.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Literal

import numpy as np

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    FiniteFloat,
    StringConstraints,
    field_validator,
    model_validator,
)

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"

Identifier = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
ChannelName = Annotated[
    str, StringConstraints(min_length=1, max_length=64, pattern=r"^[\x20-\x7e]+$")
]
Vector3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]


def _unit(v: Vector3) -> Vector3:
    norm = math.sqrt(sum(c * c for c in v))
    if norm < 1e-12:
        raise ValueError("a normal must be a non-zero vector; got (0, 0, 0)")
    return (v[0] / norm, v[1] / norm, v[2] / norm)


UnitVector3 = Annotated[Vector3, AfterValidator(_unit)]
PositiveFloat = Annotated[FiniteFloat, Field(gt=0)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------
# Inputs


# Every MEG coil type MNE-Python's coil_def.dat defines, and what each one is
# (its coil class: 1 magnetometer, 2 axial or off-diagonal gradiometer, 3 planar).
COIL_TYPES = {
    2: "planar_gradiometer",  # Neuromag-122 planar gradiometer
    2000: "magnetometer",  # point magnetometer
    3012: "planar_gradiometer",  # Vectorview planar gradiometer T1
    3013: "planar_gradiometer",  # Vectorview planar gradiometer T2
    3014: "planar_gradiometer",  # Vectorview planar gradiometer T3
    3015: "planar_gradiometer",  # Vectorview planar gradiometer T4 (MEG-MRI)
    3022: "magnetometer",  # Vectorview magnetometer T1
    3023: "magnetometer",  # Vectorview magnetometer T2
    3024: "magnetometer",  # Vectorview magnetometer T3
    3025: "magnetometer",  # Vectorview magnetometer T4 (MEG-MRI)
    4001: "magnetometer",  # Magnes WH2500 magnetometer
    4002: "axial_gradiometer",  # Magnes WH3600 gradiometer
    4003: "magnetometer",  # Magnes reference magnetometer
    4004: "axial_gradiometer",  # Magnes reference gradiometer (diagonal)
    4005: "offdiagonal_gradiometer",  # Magnes reference gradiometer (off-diagonal)
    5001: "axial_gradiometer",  # CTF axial gradiometer
    5002: "magnetometer",  # CTF reference magnetometer
    5003: "axial_gradiometer",  # CTF reference gradiometer (diagonal)
    5004: "offdiagonal_gradiometer",  # CTF reference gradiometer (off-diagonal)
    6001: "axial_gradiometer",  # MIT KIT gradiometer
    6002: "magnetometer",  # MIT KIT reference magnetometer
    7001: "axial_gradiometer",  # BabySQUID gradiometer
    7002: "magnetometer",  # BabyMEG magnetometer
    7003: "magnetometer",  # BabyMEG compensation magnetometer
    7004: "magnetometer",  # BabyMEG reference magnetometer
    7501: "axial_gradiometer",  # Artemis gradiometer
    7502: "magnetometer",  # Artemis reference magnetometer
    7503: "axial_gradiometer",  # Artemis reference gradiometer
    8001: "magnetometer",  # QuSpin OPM Gen1
    8002: "magnetometer",  # QuSpin OPM Gen2
    8101: "magnetometer",  # FieldLine OPM Gen1
    8201: "magnetometer",  # Kernel OPM Gen1
    9001: "axial_gradiometer",  # KRISS gradiometer
    9101: "axial_gradiometer",  # Compumedics adult gradiometer
    9102: "axial_gradiometer",  # Compumedics pediatric gradiometer
}
# The coil types of reference channels: sensors far from the head, for synthetic
# gradiometry and noise compensation (MNE's FIFFV_REF_MEG_CH kind).
REFERENCE_COIL_TYPES = frozenset({4003, 4004, 4005, 5002, 5003, 5004, 6002, 7003, 7004, 7502, 7503})
# Shapes that are not symmetric about their normal: their full frame is needed.
FRAMED_KINDS = ("planar_gradiometer", "offdiagonal_gradiometer")
SensorKind = Literal["magnetometer", "planar_gradiometer", "axial_gradiometer", "offdiagonal_gradiometer"]


class Channel(_Model):
    """One sensor channel at its nominal room-temperature geometry.

    ``position`` (m) and the orientation are in the helmet frame. The
    orientation is the sensor's local frame ``ex, ey, ez`` (as in MNE's
    ``loc``), or ``normal`` alone, the short form for a sensor symmetric about
    its normal; ``ez`` is the normal, pointing out of the helmet. Vectors are
    normalised on input. ``coil_type`` is MNE's code and fixes the integration
    points; without it a channel is a point magnetometer. ``gain`` is the
    nominal sensitivity, dimensionless. A magnetometer reads tesla, a planar
    gradiometer T/m, an axial or off-diagonal gradiometer tesla.
    ``reference`` marks a reference channel (far from the head, for noise
    compensation); by default a channel is one when its coil type is a
    reference type (:data:`REFERENCE_COIL_TYPES`).
    """

    name: ChannelName
    position: Vector3
    normal: UnitVector3 | None = None
    ex: UnitVector3 | None = None
    ey: UnitVector3 | None = None
    ez: UnitVector3 | None = None
    coil_type: int | None = None
    kind: SensorKind | None = None
    gain: PositiveFloat = 1.0
    reference: bool | None = None

    @model_validator(mode="after")
    def _orientation(self) -> Channel:
        frame = (self.ex, self.ey, self.ez)
        if any(v is not None for v in frame):
            if any(v is None for v in frame):
                raise ValueError("give all of ex, ey and ez, or the normal alone")
            F = np.array(frame)
            if np.max(np.abs(F @ F.T - np.eye(3))) > 1e-4 or np.linalg.det(F) < 0:
                raise ValueError("ex, ey, ez must be orthonormal and right-handed")
            if self.normal is not None and float(np.dot(self.normal, self.ez)) < 1 - 1e-8:
                raise ValueError("normal and ez disagree; give one of them")
        elif self.normal is None:
            raise ValueError("give the orientation: a normal, or the frame ex, ey, ez")
        if self.coil_type is not None:
            if self.coil_type not in COIL_TYPES:
                raise ValueError(f"coil_type {self.coil_type} has no definition in MNE's coil_def.dat; known: {_known_types()}")
            if self.kind is not None and self.kind != COIL_TYPES[self.coil_type]:
                raise ValueError(f"kind {self.kind!r} contradicts coil_type {self.coil_type}, a {COIL_TYPES[self.coil_type]}")
        elif self.kind not in (None, "magnetometer"):
            raise ValueError(f"a {self.kind} needs its coil_type, which fixes its integration points")
        if self.resolved_kind in FRAMED_KINDS and self.ex is None:
            raise ValueError(f"a {self.resolved_kind} needs its full frame ex, ey, ez: it is not symmetric about its normal")
        return self

    @property
    def resolved_normal(self) -> Vector3:
        """The normal: ``ez`` when the frame is given, else ``normal``."""
        return self.ez if self.ez is not None else self.normal

    @property
    def resolved_kind(self) -> str:
        """The sensor kind, from ``coil_type`` when given."""
        if self.coil_type is not None:
            return COIL_TYPES[self.coil_type]
        return self.kind or "magnetometer"

    @property
    def is_reference(self) -> bool:
        """Whether this is a reference channel: as marked, else by its coil type."""
        if self.reference is not None:
            return self.reference
        return self.coil_type in REFERENCE_COIL_TYPES


def _known_types() -> str:
    return ", ".join(map(str, sorted(COIL_TYPES)))


class Device(_Model):
    """A MEG helmet: its id and its channels in recording order."""

    id: Identifier
    name: str = Field(default="", max_length=200)
    channels: list[Channel] = Field(min_length=1, max_length=4096)

    @field_validator("channels")
    @classmethod
    def _unique_names(cls, channels: list[Channel]) -> list[Channel]:
        seen: set[str] = set()
        dupes = sorted({c.name for c in channels if c.name in seen or seen.add(c.name)})
        if dupes:
            raise ValueError(f"channel names must be unique; repeated: {', '.join(dupes)}")
        return channels


class Coil(_Model):
    """One calibrator coil, as a magnetic dipole, in the calibrator's own frame.

    ``moment`` is in A m^2 per unit of the drive reference.
    """

    position: Vector3
    normal: UnitVector3
    moment: PositiveFloat


class Calibrator(_Model):
    """The calibration device: a rigid set of coils at known positions."""

    id: Identifier
    coils: list[Coil] = Field(min_length=3, max_length=1024)

    @model_validator(mode="after")
    def _not_collinear(self) -> Calibrator:
        pos = np.array([c.position for c in self.coils])
        centred = pos - pos.mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        if sv.size < 2 or sv[1] < 1e-6 * max(sv[0], 1e-12):
            raise ValueError(
                "calibrator coils must not all lie on one line; their pose "
                "could not be determined"
            )
        return self


# Two drive frequencies of one recording are told apart when they lie this many
# cycles of the recording apart: their regressors' correlation is then below
# 1 / (pi * RESOLVE_CYCLES), about 0.1, and neither sits in the other's noise band.
RESOLVE_CYCLES = 3.0


def resolving_duration(f1: float, f2: float) -> float:
    """The shortest recording (s) in which drive frequencies ``f1`` and ``f2`` (Hz) are resolved."""
    return RESOLVE_CYCLES / abs(f1 - f2) if f1 != f2 else math.inf


def unresolved_pair(frequencies, duration: float) -> tuple[float, float] | None:
    """The closest pair of ``frequencies`` (Hz) that a ``duration`` (s) recording cannot resolve, or None."""
    fs = sorted(float(f) for f in frequencies)
    pairs = sorted(zip(fs, fs[1:]), key=lambda p: p[1] - p[0])
    if pairs and resolving_duration(*pairs[0]) > duration:
        return pairs[0]
    return None


def check_clear_of_mains(frequencies, line_frequency: float, duration: float | None, *, what: str) -> None:
    """Raise ValueError naming the drive of ``frequencies`` (Hz) that a ``duration`` (s) recording
    cannot tell from a harmonic of the mains at ``line_frequency`` (Hz): the mains, far stronger
    than a far sensor's share of a coil, would be read as that coil's field. Without a duration,
    only a drive on a harmonic itself, which no recording resolves."""
    for f in map(float, frequencies):
        h = max(round(f / line_frequency), 1)
        harmonic = h * line_frequency
        needed = resolving_duration(f, harmonic) if abs(f - harmonic) > 1e-9 * harmonic else math.inf
        if needed == math.inf:
            where, why = "on", "which no recording can tell apart from the drive"
        elif duration is not None and needed > duration:
            where = f"{abs(f - harmonic):.3g} Hz from"
            why = (f"which a {duration:g} s recording cannot tell apart from the drive (they need {needed:.4g} s, "
                   f"{RESOLVE_CYCLES:g} cycles of their difference)")
        else:
            continue
        raise ValueError(
            f"drive frequency {f:g} Hz of {what} lies {where} the {line_frequency:g} Hz mains' harmonic {h} "
            f"({harmonic:g} Hz), {why}; drive the coils clear of the mains' harmonics "
            f"(megcal plan-drive --line-frequency {line_frequency:g} plans such drives)"
        )


class Block(_Model):
    """One recording that drives a group of coils at once, each at its own frequency.

    Coil ``coils[i]`` is driven by ``sin(2 pi frequencies[i] t + phases[i])``
    with ``t = 0`` at the block's first sample. The lock-in measures each phase
    (rad) from the data; a given one fixes its sign (of the two pi apart, the
    nearer), which the calibrator's model decides when ``phases`` is absent.
    ``duration`` (s) is the planned length
    of the recording, checked against the frequencies when given.
    """

    coils: list[Annotated[int, Field(ge=0)]] = Field(min_length=1, max_length=1024)
    frequencies: list[PositiveFloat] = Field(min_length=1, max_length=1024)
    phases: list[FiniteFloat] | None = None
    duration: PositiveFloat | None = None

    @model_validator(mode="after")
    def _consistent(self) -> Block:
        n = len(self.coils)
        if len(self.frequencies) != n or (self.phases is not None and len(self.phases) != n):
            given = f"{len(self.frequencies)} frequencies" + ("" if self.phases is None else f" and {len(self.phases)} phases")
            raise ValueError(f"a block of {n} coils needs one frequency (and phase, when given) per coil; got {given}")
        if len(set(self.coils)) != n:
            raise ValueError(f"a block names coil(s) {sorted({c for c in self.coils if self.coils.count(c) > 1})} more than once")
        if len(set(self.frequencies)) != n:
            raise ValueError(f"drive frequencies within a block must be distinct; got {self.frequencies}")
        if self.duration is not None:
            check_resolved(self.frequencies, self.duration, what="the block")
        return self


def check_resolved(frequencies, duration: float, *, what: str) -> None:
    """Raise ValueError naming the pair of ``frequencies`` that ``duration`` (s) cannot resolve."""
    pair = unresolved_pair(frequencies, duration)
    if pair is not None:
        f1, f2 = pair
        raise ValueError(
            f"drive frequencies {f1:g} Hz and {f2:g} Hz of {what} are {f2 - f1:.3g} Hz apart, "
            f"which a {duration:g} s recording cannot resolve; they need at least "
            f"{resolving_duration(f1, f2):.3g} s ({RESOLVE_CYCLES:g} cycles of their difference), "
            "or frequencies further apart"
        )


class Session(_Model):
    """One cooldown's recording session.

    Coil by coil (the default): recording k drives coil k alone with
    ``sin(2 pi drive_frequency t + drive_phase)``, ``t = 0`` at its first
    sample; the lock-in measures the phase, and ``drive_phase`` (rad), when
    given, fixes its sign.

    Multiplexed: ``blocks`` lists the recordings, each driving a group of
    coils at once at distinct frequencies (:class:`Block`); such a session has
    no ``drive_frequency`` or ``drive_phase``, and every coil of the
    calibrator appears in exactly one block (checked against the calibrator
    by :meth:`design`).
    """

    device: Identifier
    calibrator: Identifier
    sfreq: PositiveFloat
    drive_frequency: PositiveFloat | None = None
    drive_phase: FiniteFloat | None = None
    blocks: list[Block] | None = Field(default=None, min_length=1, max_length=1024)
    line_frequency: PositiveFloat | None = None
    label: str = Field(default="", max_length=200)

    @model_validator(mode="after")
    def _one_design(self) -> Session:
        if self.blocks is None:
            if self.drive_frequency is None:
                raise ValueError("a session needs drive_frequency (coil by coil) or blocks (multiplexed)")
            frequencies = [("drive_frequency", self.drive_frequency)]
        else:
            if self.drive_frequency is not None or self.drive_phase is not None:
                raise ValueError("a session with blocks has no drive_frequency or drive_phase; each block gives its own")
            coils = [c for b in self.blocks for c in b.coils]
            repeated = sorted({c for c in coils if coils.count(c) > 1})
            if repeated:
                raise ValueError(f"every coil must appear in exactly one block; coil(s) {repeated} appear in more than one")
            frequencies = [(f"blocks[{b}].frequencies[{i}]", f) for b, block in enumerate(self.blocks)
                           for i, f in enumerate(block.frequencies)]
        too_high = [(name, f) for name, f in frequencies if f >= self.sfreq / 2]
        if too_high:
            name, f = too_high[0]
            raise ValueError(f"{name} {f} Hz must be below the Nyquist frequency sfreq/2 ({self.sfreq / 2} Hz)")
        return self

    def check_mains(self) -> None:
        """Raise ValueError for a drive that a harmonic of the given ``line_frequency`` hides
        (:func:`check_clear_of_mains`), judged by each block's planned duration, or coil by coil
        only on a harmonic itself. Not a validator: a session stored before this check still loads."""
        if self.line_frequency is None:
            return
        for b, block in enumerate(self.blocks or []):
            check_clear_of_mains(block.frequencies, self.line_frequency, block.duration, what=f"blocks[{b}]")
        if self.blocks is None:
            check_clear_of_mains([self.drive_frequency], self.line_frequency, None, what="the session")

    def design(self, n_coils: int) -> list[Block]:
        """The session's blocks for a calibrator of ``n_coils`` coils.

        Coil by coil, block k drives coil k alone at ``drive_frequency``.
        Raises ValueError when the blocks do not cover coils ``0 .. n_coils-1``
        exactly.
        """
        if self.blocks is None:
            phases = None if self.drive_phase is None else [self.drive_phase]
            return [Block(coils=[k], frequencies=[self.drive_frequency], phases=phases) for k in range(n_coils)]
        covered = {c for b in self.blocks for c in b.coils}
        missing, extra = sorted(set(range(n_coils)) - covered), sorted(covered - set(range(n_coils)))
        if missing or extra:
            parts = ([f"coil(s) {missing} in no block"] if missing else []) + (
                [f"coil(s) {extra} beyond the calibrator's {n_coils}"] if extra else []
            )
            raise ValueError(f"the blocks must cover the calibrator's coils 0..{n_coils - 1} exactly; " + " and ".join(parts))
        return list(self.blocks)

    @property
    def multiplexed(self) -> bool:
        """True when the session drives coils in blocks rather than one by one."""
        return self.blocks is not None


# --------------------------------------------------------------------------
# Output


class ChannelGeometry(_Model):
    """A calibrated channel, in the output helmet frame.

    ``ex, ey, normal`` is its local frame (``normal`` is ``ez``).
    ``position_sd`` (m) is the root of the trace of the 3x3 position
    covariance, the RMS length of the position error; ``normal_sd`` (rad) is
    the RMS angle of the normal's error; ``gain_sd`` is dimensionless;
    ``twist_sd`` (rad) is the sd of the rotation about the normal, given when
    the twist was fitted. ``imbalance`` is a planar gradiometer's response
    to the field at its origin along its own ``ex``, ``ey``, ``ez`` (3 terms)
    or ``ex`` alone (1 term), in MaxFilter's units (the reading gains
    ``gain * 100 m^-1 * imbalance . B``, B in T; see
    ``docs/fine-calibration.md``); ``imbalance_sd`` gives each term's sd,
    None for a term the data did not determine (held at 0). ``fitted`` names
    what the data determined and the fit estimated (``position``,
    ``normal``, ``twist``, ``gain``, ``imbalance``); the rest kept its
    nominal value. A flagged channel that kept its nominal geometry has none.
    """

    name: str
    position: Vector3
    normal: Vector3
    ex: Vector3 | None = None
    ey: Vector3 | None = None
    coil_type: int | None = None
    reference: bool = False
    gain: FiniteFloat
    position_sd: FiniteFloat | None
    normal_sd: FiniteFloat | None
    gain_sd: FiniteFloat | None
    twist_sd: FiniteFloat | None = None
    imbalance: list[FiniteFloat] | None = Field(default=None, min_length=1, max_length=3)
    imbalance_sd: list[FiniteFloat | None] | None = None
    fitted: list[Literal["position", "normal", "twist", "gain", "imbalance"]] = Field(default_factory=list)
    flags: list[str] = Field(default_factory=list)

    @model_validator(mode="after")
    def _imbalance_terms(self):
        if self.imbalance is not None and len(self.imbalance) == 2:
            raise ValueError("imbalance holds 1 term (ex) or 3 (ex, ey, ez); got 2")
        if self.imbalance_sd is not None and len(self.imbalance_sd) != len(self.imbalance or ()):
            raise ValueError("imbalance_sd must give one sd per imbalance term")
        return self


class CoilGeometry(_Model):
    """A calibrator coil as fitted, in the output helmet frame.

    ``intensity`` multiplies the coil's nominal moment.
    """

    index: int
    position: Vector3
    normal: Vector3
    intensity: FiniteFloat
    flags: list[str] = Field(default_factory=list)


class CalibratorPose(_Model):
    """Maps calibrator-frame points into the helmet frame: ``x = R p + t``."""

    rotation: tuple[Vector3, Vector3, Vector3]
    translation: Vector3


class FitSummary(_Model):
    """How the fit went: residual RMS (T), chi2 per degree of freedom, wall time (s).

    ``status`` is the solver's stopping reason in its own words (for example
    ``cost_decrease_below_tolerance`` or ``iteration_limit``), ``message``
    says it for people, and ``success`` is false when the solver stopped
    without converging; the ``converged`` gate then fails.
    """

    residual_rms: FiniteFloat
    chi2_per_dof: FiniteFloat
    seconds: FiniteFloat
    iterations: int
    status: str = ""
    message: str = ""
    success: bool = True


class RemovedLine(_Model):
    """A line projected out of the recordings: ``frequency`` (Hz), ``amplitude`` (T).

    ``amplitude`` is the RMS over channels of each channel's fitted amplitude
    (T/m for planar gradiometers), the median over the recordings that show
    it. ``kind`` is ``line_harmonic`` for the mains and its harmonics,
    ``narrowband`` for a stationary line found near a drive frequency.
    """

    frequency: PositiveFloat
    amplitude: Annotated[FiniteFloat, Field(ge=0)]
    kind: Literal["line_harmonic", "narrowband"]


class DrivenBlock(_Model):
    """How one recording drove the calibrator, as the lock-in found it.

    ``coils`` were driven at once at the nominal ``frequencies`` (Hz) for
    ``duration`` (s, the recording's own length); ``phases_estimated`` is true
    when the session gave no phases and the lock-in estimated one per coil.
    """

    coils: list[int]
    frequencies: list[PositiveFloat]
    duration: PositiveFloat
    phases_estimated: bool


class LockInSummary(_Model):
    """What the lock-in stage measured about the lab, recorded in the document.

    ``line_frequency`` (Hz) is the mains frequency of the lab and
    ``line_frequency_source`` says where it came from: the session, the FIF
    file's ``info["line_freq"]``, detected in the data, or ``none`` when no
    line stood above the noise. The first harmonics of 50 Hz and of 60 Hz are
    projected out in every case; ``lines_removed`` lists those that stood out
    and every narrowband line found near the drive. ``drive_frequency`` (Hz)
    is the fitted frequency of the drive generator, ``drive_clock_offset``
    its relative offset from the session's nominal one, with its sd.
    ``noise_band`` (Hz) is the half-width of the band about the drive
    frequency whose residual spectrum gives every amplitude's sd.
    ``blocks`` says how the session was driven, one entry per recording
    (coil by coil: one coil each, all at ``drive_frequency``). A multiplexed
    session has no single drive frequency: ``drive_frequency`` is None and
    each block's frequencies are its own, every one off by the same
    ``drive_clock_offset``.
    """

    line_frequency: PositiveFloat | None
    line_frequency_source: Literal["given", "fif", "detected", "none"]
    lines_removed: list[RemovedLine] = Field(default_factory=list)
    drive_frequency: PositiveFloat | None = None
    drive_clock_offset: FiniteFloat | None = None
    drive_clock_offset_sd: FiniteFloat | None = None
    noise_band: PositiveFloat | None = None
    blocks: list[DrivenBlock] = Field(default_factory=list)


class Gate(_Model):
    """One quality gate: ``value`` compared against ``limit``."""

    name: str
    value: FiniteFloat
    limit: FiniteFloat
    passed: bool
    message: str


class GeometryDocument(_Model):
    """The result of one calibration: the calibrated geometry of a device."""

    device: Identifier
    session: str
    method: Literal["lm", "simplex"]
    created_at: datetime
    frame: str
    channels: list[ChannelGeometry]
    coils: list[CoilGeometry]
    calibrator_pose: CalibratorPose
    fit: FitSummary
    lockin: LockInSummary | None = None
    gates: list[Gate] = Field(default_factory=list)
    # channels a pipeline must treat as bad: flagged, and kept at their nominal geometry
    bads: list[str] = Field(default_factory=list)

    @property
    def passed(self) -> bool:
        """Whether every quality gate passed."""
        return all(g.passed for g in self.gates)
