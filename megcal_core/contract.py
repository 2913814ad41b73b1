"""The file contract: what goes into a calibration and what comes out.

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


class Channel(_Model):
    """One sensor channel at its nominal room-temperature geometry.

    ``position`` (m) and ``normal`` are in the helmet frame; the normal points
    out of the helmet and is normalised on input. ``gain`` is the nominal
    sensitivity, dimensionless.
    """

    name: ChannelName
    position: Vector3
    normal: UnitVector3
    kind: Literal["magnetometer"] = "magnetometer"
    gain: PositiveFloat = 1.0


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
        import numpy as np

        pos = np.array([c.position for c in self.coils])
        centred = pos - pos.mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        if sv.size < 2 or sv[1] < 1e-6 * max(sv[0], 1e-12):
            raise ValueError(
                "calibrator coils must not all lie on one line; their pose "
                "could not be determined"
            )
        return self


class Session(_Model):
    """One cooldown's recording session.

    The drive reference of every coil is ``sin(2 pi f t + drive_phase)`` with
    ``t = 0`` at the first sample; ``drive_phase`` (rad) is estimated from the
    data when absent.
    """

    device: Identifier
    calibrator: Identifier
    sfreq: PositiveFloat
    drive_frequency: PositiveFloat
    drive_phase: FiniteFloat | None = None
    label: str = Field(default="", max_length=200)

    @model_validator(mode="after")
    def _below_nyquist(self) -> Session:
        if self.drive_frequency >= self.sfreq / 2:
            raise ValueError(
                f"drive_frequency ({self.drive_frequency} Hz) must be below the "
                f"Nyquist frequency sfreq/2 ({self.sfreq / 2} Hz)"
            )
        return self


# --------------------------------------------------------------------------
# Output


class ChannelGeometry(_Model):
    """A calibrated channel, in the output helmet frame.

    ``position_sd`` (m) is the root of the trace of the 3x3 position
    covariance, the RMS length of the position error; ``normal_sd`` (rad) is
    the RMS angle of the normal's error; ``gain_sd`` is dimensionless.
    """

    name: str
    position: Vector3
    normal: Vector3
    gain: FiniteFloat
    position_sd: FiniteFloat | None
    normal_sd: FiniteFloat | None
    gain_sd: FiniteFloat | None
    flags: list[str] = Field(default_factory=list)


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
    residual_rms: FiniteFloat
    chi2_per_dof: FiniteFloat
    seconds: FiniteFloat
    iterations: int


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
    gates: list[Gate] = Field(default_factory=list)

    @property
    def passed(self) -> bool:
        """Whether every quality gate passed."""
        return all(g.passed for g in self.gates)
