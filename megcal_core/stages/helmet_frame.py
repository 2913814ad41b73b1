"""Stage 4, to_helmet_frame: fix the gauges, flag what the result says, move into the nominal helmet's frame.

Room of the house: the engine's frame keeper.

The output frame is the helmet frame realised by the nominal geometry: the
rigid motion that best maps the calibrated positions of the trusted sensors
(never reference channels) onto their nominal positions is the identity. Gains are relative to the
calibrator's nominal coil moments: the geometric mean of the fitted coil
intensities, but those that stand out (flagged ``intensity``), is 1. Both choices are needed because no data can see a rigid
motion of everything, or a trade of every gain against every coil moment.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..frames import kabsch
from ..model import Geometry, Pose
from ..quality import UNCERTAIN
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
    coil_flags : dict of int to str
        Coils kept in the fit whose intensity stands out of the gain gauge.
    """

    fitted: Geometry
    geometry: Geometry
    coil_centers: np.ndarray
    coil_normals: np.ndarray
    gain_sd: np.ndarray
    calibrated: np.ndarray
    channel_flags: tuple
    coil_flags: dict


def to_helmet_frame(prepared: Prepared, fit: Fit) -> InHelmetFrame:
    """Gauge-fix the gains, turn symmetric sensors' frames back by whole turns of their symmetry,
    flag reversed, misfit, uncertain, displaced and turned channels, and align to the nominal helmet."""
    nominal, mask, limits = prepared.nominal, prepared.channel_mask, prepared.options.limits
    # the gain-intensity gauge: geometric mean of the typical coils' fitted intensities is 1
    g = fit.geometry
    scale, coil_flags = _gain_gauge(g.intensities, fit.coil_mask, limits)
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
        flags[i].append(f"{UNCERTAIN} position sd {fit.position_sd[i] * 1e3:.2f} mm above {limits.position_sd * 1e3:.2f} mm")
    # reversed and poorly fitted channels keep their nominal geometry, like bad data;
    # uncertain ones keep their estimate, which their sd qualifies; a reference the data
    # do not determine keeps its nominal geometry unflagged: far from the calibrator, that is no fault
    calibrated = mask & ~reversed_ & ~poor
    calibrated &= ~prepared.reference | (fit.position_sd <= limits.reference_position_sd)
    motion = _helmet_motion(prepared, fitted, calibrated & ~uncertain, calibrated)
    # a square magnetometer's twist is fitted up to quarter turns, an OPM box's up to half turns: the one
    # nearest its nominal frame is the cooldown's
    fitted = replace(fitted, sensors=fitted.sensors.twists_nearest(motion.rotation.T @ nominal.rotations))
    astray = _astray(prepared, fitted.transformed(motion), calibrated, fit.twist)
    for i, reason in astray.items():
        flags[i].append(reason)
    if astray:  # the frame is fitted again without them
        calibrated[list(astray)] = False
        motion = _helmet_motion(prepared, fitted, calibrated & ~uncertain, calibrated)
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
        coil_flags=coil_flags,
    )


def _gain_gauge(intensities, coil_mask, limits) -> tuple[float, dict[int, str]]:
    """The gains' scale, the geometric mean of the intensities of the coils within
    ``limits.max_intensity_deviation`` of the median's, and a flag on each other coil of the fit.

    A coil whose moment is not the calibrator's (a damaged winding, a driver's
    current) still fits, its intensity free; in the geometric mean it moved
    every gain: a coil at half its moment by 2.2%, 218 sd, unflagged.
    """
    log_i = np.log(np.abs(intensities))
    median = float(np.median(log_i[coil_mask]))
    typical = coil_mask & (np.abs(log_i - median) <= np.log1p(limits.max_intensity_deviation))
    flags = {
        int(k): f"intensity: {np.exp(log_i[k] - median):.3g} of the median coil's, beyond {limits.max_intensity_deviation:.0%}: "
                "its moment is not the calibrator's (a damaged winding, its driver's current, or the acquisition filter "
                "at its drive frequency?); its field is kept in the fit, its intensity out of the gains' scale"
        for k in np.flatnonzero(coil_mask & ~typical)
    }
    return float(np.exp(np.mean(log_i[typical]))), flags


def _helmet_motion(prepared: Prepared, fitted: Geometry, trusted, calibrated) -> Pose:
    """The rigid motion of the fitted positions onto the nominal ones, from the ``trusted`` helmet
    channels (never references: the frame is the helmet's), else every calibrated one."""
    helmet = calibrated & ~prepared.reference
    trusted = trusted & helmet
    if trusted.sum() < 3:
        trusted = helmet if helmet.sum() >= 3 else prepared.helmet_mask
    return Pose(*kabsch(fitted.sensors.positions[trusted], prepared.nominal.positions[trusted]))


def _astray(prepared: Prepared, framed: Geometry, calibrated, twist) -> dict[int, str]:
    """Helmet channels the fit puts farther from their nominal place than a cooldown moves a
    sensor (``max_displacement``), or turned by more than ``max_turn``: their data are not the
    sensor's that the device names there (two cables swapped, a wrong device file).

    A swapped pair of neighbouring magnetometers fits 39 mm from home, the two gradiometers of one
    Vectorview site 90 degrees turned; each fits its data well, so no other check sees it. The turn
    of an axisymmetric rule is its normal's alone: its twist is the rule's; so is that of a sensor
    whose twist was not fitted (``twist`` false), whose frame about the normal is the solver's (the
    simplex builds its frames from the normals).
    """
    limits, nominal, sensors = prepared.options.limits, prepared.nominal, framed.sensors
    moved = np.linalg.norm(sensors.positions - nominal.positions, axis=1)
    turned = sensors.turns_from(nominal.rotations, twist)
    out = {}
    for i in np.flatnonzero(calibrated & ~prepared.reference):
        if moved[i] > limits.max_displacement:
            out[int(i)] = (f"displaced: fitted {moved[i] * 1e3:.1f} mm from its nominal position, beyond "
                           f"{limits.max_displacement * 1e3:.0f} mm; its data may be another sensor's (a swapped cable?)")
        elif turned[i] > limits.max_turn:
            out[int(i)] = (f"turned: fitted {np.degrees(turned[i]):.0f} degrees from its nominal orientation, beyond "
                           f"{np.degrees(limits.max_turn):.0f}; its data may be another sensor's (a swapped cable?)")
    return out
