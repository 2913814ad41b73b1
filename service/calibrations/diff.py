"""What changed between two calibration versions, and whether each change stands out of the noise.

Room of the house: the calibrations room's comparison of two versions, a pure
function of two geometry documents. The API's diff, the reports, the
device's timeline and trends, the PDF and the notifications all read these
numbers, so that a sensor is "moved" in one place only.

For each channel that both versions calibrated, the change of its position
(m), of its normal (rad) and of its gain (relative to the older gain) is set
against the sd of that change, from both versions' sds (they are independent
fits): ``sd = sqrt(sd_newer**2 + sd_older**2)``. A document's ``position_sd``
is the RMS length of the position error (the root of the covariance's trace)
and ``normal_sd`` the RMS angle of the normal's error, so ``z = change / sd``
has ``E[z**2] = 1`` when nothing moved. A channel has moved when, for one of
the three, ``z`` exceeds the threshold and the change exceeds its practical
floor (a significant change too small to matter is not a move).

A channel flagged in either version, or missing from either, is excluded:
listed with its reasons and never counted as moved (a flagged channel may
have kept its nominal geometry, whose "change" says nothing about the sensor).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from megcal_core import angle_between
from megcal_core.contract import GeometryDocument

Z_THRESHOLD = 5.0


@dataclass(frozen=True)
class Floors:
    """The smallest change that counts as a move: position (m), normal (rad), gain (relative)."""

    position: float = 1e-4
    normal: float = 3e-3
    gain: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("position", "normal", "gain"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"the {name} floor must be a finite number >= 0; got {value!r}")


@dataclass(frozen=True)
class ChannelChange:
    """One channel's change from the older version to the newer one.

    ``shift`` (m) is the position change as a vector, in the helmet frame;
    ``displacement`` (m) its length, ``rotation`` (rad) the angle between the
    normals, ``gain_change`` the newer gain over the older one, minus 1. Each
    ``*_sd`` is that change's sd and each ``*_z`` the change over its sd;
    None where a version gave no sd (the quantity was not fitted).
    """

    name: str
    shift: tuple[float, float, float]
    displacement: float
    displacement_sd: float | None
    displacement_z: float | None
    rotation: float
    rotation_sd: float | None
    rotation_z: float | None
    gain_change: float
    gain_sd: float | None
    gain_z: float | None
    moved: bool


@dataclass(frozen=True)
class Excluded:
    """A channel left out of the comparison, and why (its flags, by version, or its absence)."""

    name: str
    reasons: tuple[str, ...]


@dataclass(frozen=True)
class DiffSummary:
    """The comparison in a few figures: counts, the moved channels' names, medians and maxima (SI)."""

    n_compared: int
    n_moved: int
    n_excluded: int
    moved: tuple[str, ...]
    displacement_median: float | None
    displacement_max: float | None
    rotation_max: float | None
    z_max: float | None


@dataclass(frozen=True)
class Diff:
    """The changes of every channel both versions calibrated, the channels excluded, and a summary."""

    channels: tuple[ChannelChange, ...]
    excluded: tuple[Excluded, ...]
    summary: DiffSummary
    z_threshold: float
    floors: Floors = field(default_factory=Floors)

    @property
    def moved(self) -> tuple[ChannelChange, ...]:
        """The channels that moved, largest z first."""
        return tuple(sorted((c for c in self.channels if c.moved), key=lambda c: -_largest_z(c)))


def _largest_z(c: ChannelChange) -> float:
    return max((z for z in (c.displacement_z, c.rotation_z, c.gain_z) if z is not None), default=0.0)


def _sd(a: list[float | None], b: list[float | None]) -> np.ndarray:
    """sqrt(a**2 + b**2) per channel; nan where either is unknown."""
    x = np.array([np.nan if v is None else v for v in a], float)
    y = np.array([np.nan if v is None else v for v in b], float)
    return np.hypot(x, y)


def _z(change: np.ndarray, sd: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sd > 0, change / sd, np.nan)


def _optional(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _excluded(newer: GeometryDocument, older: GeometryDocument, labels: tuple[str, str]) -> dict[str, tuple[str, ...]]:
    """Per excluded channel name, why: flagged in a version, or absent from one."""
    docs = dict(zip(labels, (newer, older)))
    channels = {label: {c.name: c for c in doc.channels} for label, doc in docs.items()}
    out: dict[str, list[str]] = {}
    for name in dict.fromkeys([*channels[labels[0]], *channels[labels[1]]]):
        for label in labels:
            c = channels[label].get(name)
            if c is None:
                out.setdefault(name, []).append(f"absent from {label}")
            elif c.flags:
                out.setdefault(name, []).extend(f"{label}: {flag}" for flag in c.flags)
    return {name: tuple(reasons) for name, reasons in out.items()}


def _validated(z_threshold: float, floors: Floors | None) -> Floors:
    if not np.isfinite(z_threshold) or z_threshold <= 0:
        raise ValueError(f"z_threshold must be a finite number > 0; got {z_threshold!r}")
    if floors is not None and not isinstance(floors, Floors):
        raise TypeError(f"floors must be a Floors; got {type(floors).__name__}")
    return floors or Floors()


def diff_documents(
    newer: GeometryDocument,
    older: GeometryDocument,
    *,
    z_threshold: float = Z_THRESHOLD,
    floors: Floors | None = None,
    labels: tuple[str, str] = ("the newer version", "the older version"),
) -> Diff:
    """Compare two calibrations of one device channel by channel.

    Parameters
    ----------
    newer, older : GeometryDocument
        The two versions; changes are ``newer - older``. Channels are matched by name.
    z_threshold : float
        A change counts when it exceeds this many of its sd (default 5).
    floors : Floors | None
        The practical floors (default :class:`Floors`): a change must also exceed its floor.
    labels : tuple of str
        How the excluded channels' reasons name the two versions (e.g. ``("v3", "v2")``).

    Returns
    -------
    diff : Diff
        In ``newer``'s channel order; the excluded channels in the order first seen.
    """
    floors = _validated(z_threshold, floors)
    excluded = _excluded(newer, older, labels)
    before = {c.name: c for c in older.channels}
    pairs = [(c, before[c.name]) for c in newer.channels if c.name not in excluded]
    a, b = [p[0] for p in pairs], [p[1] for p in pairs]
    shift = np.array([c.position for c in a], float).reshape(-1, 3) - np.array([c.position for c in b], float).reshape(-1, 3)
    displacement = np.linalg.norm(shift, axis=1)
    rotation = angle_between(np.array([c.normal for c in a], float).reshape(-1, 3), np.array([c.normal for c in b], float).reshape(-1, 3))
    old_gain = np.array([c.gain for c in b], float)
    gain = np.array([c.gain for c in a], float) / old_gain - 1
    sds = (_sd([c.position_sd for c in a], [c.position_sd for c in b]),
           _sd([c.normal_sd for c in a], [c.normal_sd for c in b]),
           _sd([c.gain_sd for c in a], [c.gain_sd for c in b]) / old_gain)
    changes = (displacement, rotation, np.abs(gain))
    zs = [_z(x, sd) for x, sd in zip(changes, sds)]
    moved = np.zeros(len(pairs), bool)
    for x, z, floor in zip(changes, zs, (floors.position, floors.normal, floors.gain)):
        moved |= (np.nan_to_num(z) > z_threshold) & (x > floor)
    rows = tuple(
        ChannelChange(
            name=c.name, shift=tuple(float(v) for v in shift[i]), displacement=float(displacement[i]),
            displacement_sd=_optional(sds[0][i]), displacement_z=_optional(zs[0][i]),
            rotation=float(rotation[i]), rotation_sd=_optional(sds[1][i]), rotation_z=_optional(zs[1][i]),
            gain_change=float(gain[i]), gain_sd=_optional(sds[2][i]), gain_z=_optional(zs[2][i]), moved=bool(moved[i]),
        )
        for i, c in enumerate(a)
    )
    return Diff(rows, tuple(Excluded(n, r) for n, r in excluded.items()), _summary(rows, len(excluded)), z_threshold, floors)


def _summary(rows: tuple[ChannelChange, ...], n_excluded: int) -> DiffSummary:
    d = np.array([r.displacement for r in rows], float)
    r = np.array([r.rotation for r in rows], float)
    z = [_largest_z(c) for c in rows]
    moved = tuple(c.name for c in sorted((c for c in rows if c.moved), key=lambda c: -_largest_z(c)))
    return DiffSummary(
        n_compared=len(rows), n_moved=len(moved), n_excluded=n_excluded, moved=moved,
        displacement_median=float(np.median(d)) if d.size else None, displacement_max=float(d.max()) if d.size else None,
        rotation_max=float(r.max()) if r.size else None, z_max=max(z) if z else None,
    )
