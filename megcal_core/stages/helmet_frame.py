"""Stage 4, to_helmet_frame: fix the gauges, flag what the result says, move into the nominal helmet's frame.

Room of the house: the engine's frame keeper.

The output frame is the helmet frame realised by the nominal geometry: the
rigid motion that best maps the calibrated positions of the trusted sensors
(never reference channels) onto their nominal positions is the identity. Gains are relative to the
calibrator's nominal coil moments: the geometric mean of the fitted coil
intensities is 1. Both choices are needed because no data can see a rigid
motion of everything, or a trade of every gain against every coil moment.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..frames import kabsch
from ..model import Geometry, Pose
from ..solvers.fit import Fit
from .prepare import Prepared


@dataclass(frozen=True)
class InHelmetFrame:
    """The fit in the output frame.

    Attributes
    ----------
    fitted : Geometry
        The solver's geometry with the gain gauge fixed, in the solver's frame.
    geometry : Geometry
        In the output frame; channels not calibrated keep their nominal values.
    coil_centers, coil_normals : ndarray, shape (n_coils, 3)
        The fitted coils in the output frame.
    gain_sd : ndarray, shape (n_channels,)
        In the gain gauge of ``fitted``.
    calibrated : ndarray of bool
        Channels that carry their fitted geometry; a reference channel only
        where its position sd is within ``limits.reference_position_sd``.
    channel_flags : tuple of tuple of str
        The data checks' flags plus the result's.
    """

    fitted: Geometry
    geometry: Geometry
    coil_centers: np.ndarray
    coil_normals: np.ndarray
    gain_sd: np.ndarray
    calibrated: np.ndarray
    channel_flags: tuple


def to_helmet_frame(prepared: Prepared, fit: Fit) -> InHelmetFrame:
    """Gauge-fix the gains, flag reversed, misfit and uncertain channels, and align to the nominal helmet."""
    nominal, mask, limits = prepared.nominal, prepared.channel_mask, prepared.options.limits
    # the gain-intensity gauge: geometric mean of fitted intensities is 1
    g = fit.geometry
    scale = float(np.exp(np.mean(np.log(np.abs(g.intensities[fit.coil_mask])))))
    fitted = replace(g, sensors=g.sensors.replace(gains=g.sensors.gains * scale), intensities=g.intensities / scale)

    # inward normal, or (the simplex's closed-form gains are unconstrained) a negative gain
    reversed_ = mask & ((np.sum(fitted.sensors.normals * nominal.normals, axis=1) < 0) | (fitted.sensors.gains <= 0))
    poor = np.zeros(len(mask), bool)
    poor[list(fit.misfit_channels)] = True
    # a solver that estimates uncertainty and leaves a channel's undetermined (NaN) calls it uncertain
    determined = fit.position_sd <= limits.position_sd
    uncertain = mask & ~determined & fit.gives_sd & ~prepared.reference
    flags = [list(f) for f in prepared.channel_flags]
    for i in np.flatnonzero(reversed_):
        flags[i].append("reversed: the fitted normal points into the helmet, or the gain is not positive")
    for i, reason in fit.misfit_channels.items():
        flags[i].append(reason)
    for i in np.flatnonzero(uncertain & ~reversed_ & ~poor):
        flags[i].append(f"uncertain: position sd {fit.position_sd[i] * 1e3:.2f} mm above {limits.position_sd * 1e3:.2f} mm")
    # reversed and poorly fitted channels keep their nominal geometry, like bad data;
    # uncertain ones keep their estimate, which their sd qualifies; a reference the data
    # do not determine keeps its nominal geometry unflagged: far from the calibrator, that is no fault
    calibrated = mask & ~reversed_ & ~poor
    calibrated &= ~prepared.reference | (fit.position_sd <= limits.reference_position_sd)
    # the frame is the helmet's: references never enter it
    helmet = calibrated & ~prepared.reference
    trusted = helmet & ~uncertain
    if trusted.sum() < 3:
        trusted = helmet if helmet.sum() >= 3 else prepared.helmet_mask
    motion = Pose(*kabsch(fitted.sensors.positions[trusted], nominal.positions[trusted]))
    out = fitted.transformed(motion)
    out = replace(out, sensors=out.sensors.where(calibrated, nominal))
    return InHelmetFrame(
        fitted=fitted,
        geometry=out,
        coil_centers=motion.apply(fit.coil_centers),
        coil_normals=motion.rotate(fit.coil_normals),
        gain_sd=fit.gain_sd * scale,
        calibrated=calibrated,
        channel_flags=tuple(tuple(f) for f in flags),
    )
