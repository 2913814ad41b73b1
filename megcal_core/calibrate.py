"""calibrate(): from coil-by-coil recordings to a calibrated geometry document.

Stages, reported through ``progress(stage, fraction)``:

1. ``lock-in``: each coil's recording is demodulated (:mod:`.lockin`);
   channels that are flat, jump or are far noisier than their neighbours are
   flagged and left out.
2. ``init``: each coil's dipole is fitted on a grid, the calibrator pose
   follows by Kabsch, dead coils are flagged and left out, the sign of an
   estimated drive phase is resolved (:mod:`.initial`).
3. ``solve``: ``method="lm"`` (default) fits every sensor and the coil
   intensities jointly by weighted least squares (:mod:`.solvers.lm`);
   ``method="simplex"`` runs the seed paper's algorithm
   (:mod:`.solvers.simplex`).
4. ``gates``: result flags and quality gates (:mod:`.quality`).

The output frame is the helmet frame realised by the nominal geometry: the
rigid motion that best maps the calibrated positions of the unflagged sensors
onto their nominal positions is the identity. Gains are relative to the
calibrator's nominal coil moments: the geometric mean of the fitted coil
intensities is 1. Both choices are needed because no data can see a rigid
motion of everything, or a trade of every gain against every coil moment.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from datetime import datetime, timezone

import numpy as np

from .contract import (
    CalibratorPose,
    ChannelGeometry,
    CoilGeometry,
    Calibrator,
    Device,
    FitSummary,
    GeometryDocument,
    Session,
)
from .frames import kabsch
from .initial import calibrator_pose, coil_signs, fit_dipoles, fit_sphere, refine_dipoles, sensor_starts
from .errors import SessionError
from .lockin import lock_in_session
from .model import CalibratorModel, Geometry, Pose, predict
from .quality import QualityLimits, channel_flags, coil_flags, gates, misfit_channels, misfit_coils
from .sensors import SensorArray
from .solvers.lm import solve_lm, standard_deviations

FRAME = (
    "Helmet frame of the device, in metres: the rigid motion that best maps the calibrated "
    "positions of the unflagged sensors onto their nominal positions is the identity. Gains are "
    "relative to the calibrator's nominal coil moments: the geometric mean of the fitted coil "
    "intensities is 1. Normals point out of the helmet and gains are positive."
)

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class CalibrationResult:
    """Everything :func:`calibrate` found.

    Attributes
    ----------
    document : GeometryDocument
        The contract output.
    geometry : Geometry
        The calibrated geometry in the output frame; flagged channels keep
        their nominal values.
    fitted : Geometry
        The solver's geometry in its own gauge (calibrator pose held fixed).
    amplitudes, sigma : ndarray, shape (n_channels, n_coils)
        Lock-in amplitudes and their standard errors (T), signs resolved.
    channel_mask, coil_mask : ndarray of bool
        What took part in the fit.
    lockins : list of LockIn
        Empty when the calibration started from amplitudes.
    solver : object
        The solver's own result (LMResult or SimplexResult).
    """

    document: GeometryDocument
    geometry: Geometry
    fitted: Geometry
    amplitudes: np.ndarray
    sigma: np.ndarray
    channel_mask: np.ndarray
    coil_mask: np.ndarray
    lockins: list
    solver: object


def _ignore(stage: str, fraction: float) -> None:
    pass


def calibrate(
    device: Device,
    calibrator: Calibrator,
    session: Session,
    recordings: Sequence,
    *,
    method: str = "lm",
    session_id: str = "",
    loss: str = "huber",
    accuracy: str = "accurate",
    limits: QualityLimits | None = None,
    progress: Progress | None = None,
) -> CalibrationResult:
    """Calibrate a device from one session's coil-by-coil recordings.

    Parameters
    ----------
    device, calibrator, session : contract models
    recordings : sequence of array-like, shape (n_channels, n_times)
        One per calibrator coil, in tesla, float32 or float64 (memory maps
        are read in chunks).
    method : {"lm", "simplex"}
    session_id : str
        Recorded in the document.
    loss : {"huber", "linear", "cauchy"}
        Robust loss of the ``lm`` fit on whitened residuals.
    accuracy : {"accurate", "normal", "point"}
        Which of MNE's integration points model channels with a ``coil_type``.
    limits : QualityLimits | None
        Flag and gate thresholds.
    progress : callable(stage, fraction) | None

    Returns
    -------
    result : CalibrationResult
    """
    report = progress or _ignore
    n_coils = len(calibrator.coils)
    limits = limits or QualityLimits()
    if len(recordings) != n_coils:
        raise SessionError(f"{len(recordings)} recordings for a calibrator of {n_coils} coils")
    report("lock-in", 0.0)
    measured = lock_in_session(
        session, recordings, n_channels=len(device.channels), progress=lambda f: report("lock-in", f)
    )
    flags = channel_flags(measured.lockins, [c.position for c in device.channels], limits)
    result = calibrate_amplitudes(
        device, calibrator, measured.amplitudes, measured.sigma,
        phase_known=session.drive_phase is not None, channel_flags=flags, method=method,
        session_id=session_id, loss=loss, accuracy=accuracy, limits=limits, progress=report,
        lockins=measured.lockins,
    )
    document = result.document.model_copy(update={"lockin": measured.summary})
    return replace(result, document=document)


def calibrate_amplitudes(
    device: Device,
    calibrator: Calibrator,
    amplitudes,
    sigma,
    *,
    phase_known: bool = True,
    channel_flags: list[list[str]] | None = None,
    method: str = "lm",
    session_id: str = "",
    loss: str = "huber",
    accuracy: str = "accurate",
    limits: QualityLimits | None = None,
    progress: Progress | None = None,
    lockins: list | None = None,
) -> CalibrationResult:
    """Calibrate from lock-in amplitudes: the stages after the lock-in.

    Parameters
    ----------
    device, calibrator : contract models
    amplitudes, sigma : ndarray, shape (n_channels, n_coils)
        Lock-in amplitudes and their standard errors (T).
    phase_known : bool
        False when the amplitudes come from an estimated drive phase, whose
        sign is then resolved per coil.
    channel_flags : list of list of str | None
        Flags found in the recordings; flagged channels are left out.
    method, session_id, loss, accuracy, limits, progress
        As in :func:`calibrate`.
    lockins : list of LockIn | None
        Kept in the result.

    Returns
    -------
    result : CalibrationResult
    """
    if method not in ("lm", "simplex"):
        raise ValueError(f"method must be 'lm' or 'simplex'; got {method!r}")
    start = time.perf_counter()
    report = progress or _ignore
    limits = limits or QualityLimits()
    M = np.array(amplitudes, float)
    S = np.asarray(sigma, float)
    n_ch, n_coils = len(device.channels), len(calibrator.coils)
    if M.shape != (n_ch, n_coils) or S.shape != M.shape:
        raise ValueError(f"amplitudes and sigma must be ({n_ch}, {n_coils}); got {M.shape} and {S.shape}")
    ch_flags = [list(f) for f in channel_flags] if channel_flags is not None else [[] for _ in range(n_ch)]
    channel_mask = np.array([not f for f in ch_flags])
    S = np.where(channel_mask[:, None], S, np.inf)  # a flagged channel carries no weight anywhere
    if not (np.all(np.isfinite(M[channel_mask])) and np.all(np.isfinite(S[channel_mask]) & (S[channel_mask] > 0))):
        raise SessionError("amplitudes must be finite and their standard errors finite and positive on usable channels")
    if channel_mask.sum() < 10:
        raise SessionError(f"only {int(channel_mask.sum())} usable channels; at least 10 are needed")

    report("init", 0.0)
    nominal = SensorArray.from_device(device, accuracy)
    scan = nominal.with_accuracy("point")
    cal = CalibratorModel.from_contract(calibrator)
    dipoles = fit_dipoles(scan, M, channel_mask)
    c_flags = coil_flags(M, S, dipoles.relative_residual, channel_mask, limits)
    coil_mask = np.array([not f for f in c_flags])
    if coil_mask.sum() < 3:
        raise SessionError(f"only {int(coil_mask.sum())} usable coils; at least 3 are needed to fix the calibrator pose")
    pose = calibrator_pose(cal, dipoles, coil_mask)
    start_geometry = Geometry(nominal, pose, np.ones(n_coils))
    if not phase_known:
        signs = coil_signs(
            scan.subset(channel_mask), M[channel_mask], start_geometry.coil_centers(cal), start_geometry.coil_moments(cal)
        )
        M = M * signs[None, :]
        lockins = [li.flipped() if sign < 0 else li for li, sign in zip(lockins or [], signs)]
    report("init", 1.0)

    report("solve", 0.0)
    if method == "lm":
        starts = sensor_starts(
            scan, M, S, start_geometry.coil_centers(cal), start_geometry.coil_moments(cal), coil_mask=coil_mask
        )
        starts = _where(channel_mask, nominal.replace(positions=starts.positions, rotations=starts.rotations, gains=starts.gains), nominal)
        first_guess = replace(start_geometry, sensors=starts)
        solver = solve_lm(M, S, cal, first_guess, sensor_mask=channel_mask, coil_mask=coil_mask, loss=loss)
        bad_coils = misfit_coils(solver.residual, channel_mask, coil_mask, limits)
        if bad_coils:  # leave them out and fit again, once
            for k, reason in bad_coils.items():
                c_flags[k].append(reason)
                coil_mask[k] = False
            solver = solve_lm(M, S, cal, first_guess, sensor_mask=channel_mask, coil_mask=coil_mask, loss=loss)
        solver = _restart_misfits(M, S, cal, solver, scan, channel_mask, coil_mask, loss, limits)
        misfit = misfit_channels(solver.residual, channel_mask, coil_mask, 6 + nominal.twist, limits)
        # what the model cannot explain must not weigh on the rest: leave it out and fit again;
        # misfits at most channels accuse the model instead, and the chi2 gate says so
        in_fit = channel_mask.copy()
        if misfit and len(misfit) <= channel_mask.sum() / 3:
            in_fit[list(misfit)] = False
            solver = solve_lm(M, S, cal, solver.geometry, sensor_mask=in_fit, coil_mask=coil_mask, loss=loss)
        fitted = solver.geometry
        pos_sd, nrm_sd, gain_sd = standard_deviations(solver.sensor_covariance, fitted.sensors.gains)
        fitted_centers = fitted.coil_centers(cal)
        fitted_normals = fitted.pose.rotate(cal.normals)
        iterations = solver.nit
    else:
        from .solvers.simplex import solve_simplex

        solver = solve_simplex(M, S, cal, start_geometry, sensor_mask=channel_mask, coil_mask=coil_mask)
        fitted = solver.geometry
        pos_sd = nrm_sd = gain_sd = np.full(n_ch, np.nan)
        misfit = {}
        in_fit = channel_mask
        fitted_centers, fitted_normals = solver.coil_centers, solver.coil_normals
        iterations = solver.nit
    report("solve", 1.0)

    report("gates", 0.0)
    # the gain-intensity gauge: geometric mean of fitted intensities is 1
    scale = float(np.exp(np.mean(np.log(np.abs(fitted.intensities[coil_mask])))))
    fitted = replace(
        fitted,
        sensors=fitted.sensors.replace(gains=fitted.sensors.gains * scale),
        intensities=fitted.intensities / scale,
    )
    gain_sd = gain_sd * scale

    # inward normal, or (the simplex's closed-form gains are unconstrained) a negative gain
    reversed_ = channel_mask & ((np.sum(fitted.sensors.normals * nominal.normals, axis=1) < 0) | (fitted.sensors.gains <= 0))
    poor = np.zeros(n_ch, bool)
    poor[list(misfit)] = True
    uncertain = channel_mask & ~(pos_sd <= limits.position_sd) & (method == "lm")
    for i in np.flatnonzero(reversed_):
        ch_flags[i].append("reversed: the fitted normal points into the helmet, or the gain is not positive")
    for i, reason in misfit.items():
        ch_flags[i].append(reason)
    for i in np.flatnonzero(uncertain & ~reversed_ & ~poor):
        ch_flags[i].append(f"uncertain: position sd {pos_sd[i] * 1e3:.2f} mm above {limits.position_sd * 1e3:.2f} mm")
    # reversed and poorly fitted channels keep their nominal geometry, like bad data;
    # uncertain ones keep their estimate, which their sd qualifies
    calibrated = channel_mask & ~reversed_ & ~poor
    trusted = calibrated & ~uncertain
    if trusted.sum() < 3:
        trusted = calibrated if calibrated.sum() >= 3 else channel_mask
    R, t = kabsch(fitted.sensors.positions[trusted], nominal.positions[trusted])
    motion = Pose(R, t)
    out = fitted.transformed(motion)
    out = replace(out, sensors=_where(calibrated, out.sensors, nominal))
    centers = motion.apply(fitted_centers)
    coil_normals = motion.rotate(fitted_normals)

    n_params = int(np.sum(6 + nominal.twist[in_fit])) + int(coil_mask.sum()) - 1
    fit_mask = in_fit[:, None] & coil_mask[None, :]
    residual = (M - predict(fitted, cal).value)[fit_mask]
    chi2_per_dof = float(np.sum((residual / S[fit_mask]) ** 2) / max(residual.size - n_params, 1))
    displacement = np.linalg.norm(out.sensors.positions - nominal.positions, axis=1)
    helmet_center, _ = fit_sphere(nominal.positions)
    cal_center = out.pose.apply(cal.positions.mean(axis=0))
    # does the calibrator behave as the rigid body it is said to be? each coil's free dipole,
    # refitted with the calibrated sensors, against the coils of the posed calibrator
    used = calibrated if calibrated.sum() >= 10 else channel_mask
    free_centers, _, _ = refine_dipoles(
        out.sensors.subset(used), M[used], out.coil_centers(cal), out.coil_moments(cal), max_iterations=6
    )
    dipole_gap = np.linalg.norm(free_centers - out.coil_centers(cal), axis=1)[coil_mask]
    flagged = np.array([bool(f) for f in ch_flags])
    doc_gates = gates(
        flagged_fraction=float(flagged.mean()),
        chi2_per_dof=chi2_per_dof,
        max_displacement=float(np.max(displacement[calibrated], initial=0.0)),
        pose_offset=float(np.linalg.norm(cal_center - helmet_center)),
        pose_residual=float(np.sqrt(np.mean(dipole_gap**2))),
        limits=limits,
    )
    report("gates", 1.0)

    document = GeometryDocument(
        device=device.id,
        session=session_id,
        method=method,
        created_at=datetime.now(timezone.utc),
        frame=FRAME,
        channels=[
            ChannelGeometry(
                name=name,
                position=tuple(out.sensors.positions[i]),
                normal=tuple(out.sensors.normals[i]),
                ex=tuple(out.sensors.rotations[i, :, 0]),
                ey=tuple(out.sensors.rotations[i, :, 1]),
                coil_type=nominal.coil_types[i],
                gain=float(out.sensors.gains[i]),
                position_sd=_finite_or_none(pos_sd[i]) if calibrated[i] else None,
                normal_sd=_finite_or_none(nrm_sd[i]) if calibrated[i] else None,
                gain_sd=_finite_or_none(gain_sd[i]) if calibrated[i] else None,
                flags=ch_flags[i],
            )
            for i, name in enumerate(nominal.names)
        ],
        coils=[
            CoilGeometry(
                index=k,
                position=tuple(centers[k]),
                normal=tuple(coil_normals[k]),
                intensity=float(out.intensities[k]),
                flags=c_flags[k],
            )
            for k in range(n_coils)
        ],
        calibrator_pose=CalibratorPose(
            rotation=tuple(tuple(row) for row in out.pose.rotation),
            translation=tuple(out.pose.translation),
        ),
        fit=FitSummary(
            residual_rms=float(np.sqrt(np.mean(residual**2))),
            chi2_per_dof=chi2_per_dof,
            seconds=time.perf_counter() - start,
            iterations=iterations,
        ),
        gates=doc_gates,
    )
    return CalibrationResult(document, out, fitted, M, S, channel_mask, coil_mask, list(lockins or []), solver)


def _where(mask, sensors: SensorArray, other: SensorArray) -> SensorArray:
    """Geometry and gain of ``sensors`` where ``mask`` is true, of ``other`` elsewhere."""
    m = np.asarray(mask, bool)
    return sensors.replace(
        positions=np.where(m[:, None], sensors.positions, other.positions),
        rotations=np.where(m[:, None, None], sensors.rotations, other.rotations),
        gains=np.where(m, sensors.gains, other.gains),
    )


def _restart_misfits(M, S, cal, result, scan, channel_mask, coil_mask, loss, limits):
    """Give the channels the joint fit cannot explain a second start, and keep it if it fits better.

    A channel whose first start fell in another basin ends with a chi2 far
    above the noise. It is scanned again, finer and against every coil,
    refitted alone, and the joint fit is redone if any channel improved.
    """
    sensors = result.geometry.sensors
    misfit = misfit_channels(result.residual, channel_mask, coil_mask, 6 + sensors.twist, limits)
    if not misfit:
        return result
    suspects = np.zeros(len(sensors), bool)
    suspects[list(misfit)] = True
    g = result.geometry
    rescan = sensor_starts(
        scan.subset(suspects), M[suspects], S[suspects], g.coil_centers(cal), g.coil_moments(cal),
        coil_mask=coil_mask, n_per_axis=7, n_coils=M.shape[1],
    )
    positions, rotations, gains = sensors.positions.copy(), sensors.rotations.copy(), sensors.gains.copy()
    positions[suspects], rotations[suspects], gains[suspects] = rescan.positions, rescan.rotations, rescan.gains
    restarted = replace(g, sensors=sensors.replace(positions=positions, rotations=rotations, gains=gains))
    alone = solve_lm(M, S, cal, restarted, sensor_mask=suspects, coil_mask=coil_mask, fit_intensities=False, loss=loss)
    better = suspects & (np.sum(alone.residual**2, axis=1) < np.sum(result.residual**2, axis=1))
    if not better.any():
        return result
    merged = replace(g, sensors=_where(better, alone.geometry.sensors, sensors))
    return solve_lm(M, S, cal, merged, sensor_mask=channel_mask, coil_mask=coil_mask, loss=loss)


def _finite_or_none(x) -> float | None:
    return float(x) if np.isfinite(x) else None
