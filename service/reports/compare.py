"""How far a calibration version moved: from the nominal device and from the previous active version.

Room of the house: the reports room's numbers. The change from the previous
active version is the calibrations room's diff (``diff_documents``): a
channel flagged in either version is excluded (nan here), never counted.

Pure functions of the contract models, so that the plots, the PDF, the
report's tables and the device's timeline all read the same numbers. Lengths
are kept in metres and angles in radians here; the presentation converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from megcal_core.contract import Device, GeometryDocument
from megcal_core import angle_between, fit_sphere

from ..calibrations.diff import Z_THRESHOLD, Diff, Floors, diff_documents


@dataclass(frozen=True)
class Comparison:
    """One version's channels against the nominal device and, if any, the previous active version.

    Arrays are per channel, in the document's channel order; ``nan`` where a
    value is unknown (no uncertainty, a channel missing from the other one).
    """

    names: list[str]
    positions: np.ndarray  # (N, 3) m, calibrated
    nominal_positions: np.ndarray  # (N, 3) m
    displacement: np.ndarray  # (N,) m, from nominal
    displacement_previous: np.ndarray | None  # (N,) m, from the previous active version; nan where excluded
    rotation: np.ndarray  # (N,) rad, angle between the calibrated and the nominal normal
    rotation_previous: np.ndarray | None  # (N,) rad; nan where excluded
    z_previous: np.ndarray | None  # (N,) the larger of the displacement's and the rotation's z; nan where excluded
    diff: Diff | None  # against the previous active version
    gain_change: np.ndarray  # (N,) relative: gain / nominal gain - 1
    position_sd: np.ndarray  # (N,) m
    normal_sd: np.ndarray  # (N,) rad
    gain_sd: np.ndarray  # (N,) dimensionless
    flags: list[list[str]]
    coil_positions: np.ndarray  # (K, 3) m
    coil_flags: list[list[str]]
    helmet_center: np.ndarray  # (3,) m, of the sphere through the nominal positions
    helmet_radius: float  # m


def _optional(values: list[float | None]) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], float)


def _aligned(document: GeometryDocument, other_names: list[str], other: np.ndarray) -> np.ndarray:
    """``other``'s rows reordered to the document's channels; nan rows for channels it lacks."""
    index = {name: i for i, name in enumerate(other_names)}
    out = np.full((len(document.channels), other.shape[1]), np.nan)
    for i, channel in enumerate(document.channels):
        j = index.get(channel.name)
        if j is not None:
            out[i] = other[j]
    return out


def compare(
    document: GeometryDocument, device: Device, previous: GeometryDocument | None = None, *,
    z_threshold: float = Z_THRESHOLD, floors: Floors | None = None,
) -> Comparison:
    """Compare a geometry document with its nominal device and, optionally, the previous active version.

    Parameters
    ----------
    document : GeometryDocument
        The version to describe.
    device : Device
        The nominal geometry it was calibrated from.
    previous : GeometryDocument | None
        The version that was active before this one, if any.
    z_threshold, floors
        What counts as a move against ``previous`` (see ``diff_documents``).

    Returns
    -------
    comparison : Comparison
    """
    names = [c.name for c in document.channels]
    positions = np.array([c.position for c in document.channels], float)
    normals = np.array([c.normal for c in document.channels], float)
    gains = np.array([c.gain for c in document.channels], float)
    nominal_names = [c.name for c in device.channels]
    nominal = np.array([[*c.position, *c.resolved_normal, c.gain] for c in device.channels], float)
    nominal = _aligned(document, nominal_names, nominal)
    nominal_positions, nominal_normals, nominal_gains = nominal[:, :3], nominal[:, 3:6], nominal[:, 6]
    d = displacement_previous = rotation_previous = z_previous = None
    if previous is not None:
        d = diff_documents(document, previous, z_threshold=z_threshold, floors=floors)
        rows = [[c.displacement, c.rotation, max(c.displacement_z or 0.0, c.rotation_z or 0.0)] for c in d.channels]
        per_channel = _aligned(document, [c.name for c in d.channels], np.array(rows, float).reshape(-1, 3))
        displacement_previous, rotation_previous, z_previous = per_channel.T
    center, radius = fit_sphere(np.array([c.position for c in device.channels], float))
    return Comparison(
        names=names,
        positions=positions,
        nominal_positions=nominal_positions,
        displacement=np.linalg.norm(positions - nominal_positions, axis=1),
        displacement_previous=displacement_previous,
        rotation=angle_between(normals, nominal_normals),
        rotation_previous=rotation_previous,
        z_previous=z_previous,
        diff=d,
        gain_change=gains / nominal_gains - 1,
        position_sd=_optional([c.position_sd for c in document.channels]),
        normal_sd=_optional([c.normal_sd for c in document.channels]),
        gain_sd=_optional([c.gain_sd for c in document.channels]),
        flags=[list(c.flags) for c in document.channels],
        coil_positions=np.array([c.position for c in document.coils], float).reshape(-1, 3),
        coil_flags=[list(c.flags) for c in document.coils],
        helmet_center=center,
        helmet_radius=radius,
    )


def flattened(points: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Azimuthal equidistant map of points seen from the helmet's centre (m on the sphere).

    The top of the helmet (+z) maps to the origin; the distance from the
    origin is the arc length from the top on a sphere of ``radius``, so every
    sensor of a helmet that reaches below its equator stays visible.
    """
    u = points - center
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    polar = np.arccos(np.clip(u[:, 2], -1, 1))
    azimuth = np.arctan2(u[:, 1], u[:, 0])
    return radius * polar[:, None] * np.column_stack([np.cos(azimuth), np.sin(azimuth)])


def worst_first(comparison: Comparison) -> np.ndarray:
    """Channel indices, flagged ones first, then by position uncertainty, largest first (unknown last)."""
    sd = np.nan_to_num(comparison.position_sd, nan=-1.0)
    flagged = np.array([bool(f) for f in comparison.flags])
    return np.lexsort((-comparison.displacement, -sd, ~flagged))


@dataclass(frozen=True)
class Movement:
    """Median and maximum of a per-channel movement, in its own unit (m or rad)."""

    median: float
    max: float


def movement_summary(values: np.ndarray | None) -> Movement | None:
    """Median and maximum of a per-channel movement, ignoring unknowns; None when there is none."""
    if values is None or not np.isfinite(values).any():
        return None
    finite = values[np.isfinite(values)]
    return Movement(median=float(np.median(finite)), max=float(np.max(finite)))
