"""Stage 5, judge: goodness of fit, the calibrator as a rigid body and as a physical pose, and the gates.

Room of the house: the engine's judge (the rules and limits live in :mod:`megcal_core.quality`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..contract import Gate
from ..frames import rotvec_to_matrix, skew
from ..initial import refine_dipoles
from ..model import CalibratorModel, Geometry, Pose, predict
from ..quality import UNCERTAIN, coil_clearance, coils_outside_helmet, gain_scale, gates
from ..solvers.fit import Fit
from .helmet_frame import InHelmetFrame
from .initialise import Initialised
from .prepare import Prepared

POSE_STEP = 1e-6  # m and rad: central differences of the readings in the pose stay linear far beyond


@dataclass(frozen=True)
class Judgement:
    """What the gates measured and decided."""

    residual_rms: float
    chi2_per_dof: float
    pose_sd: float
    gates: tuple[Gate, ...]


def judge(prepared: Prepared, initialised: Initialised, fit: Fit, framed: InHelmetFrame) -> Judgement:
    """Chi2 of the final fit, free dipoles against the posed calibrator, the pose's physics, every gate.

    Reference channels count in the chi2 and the dipole check like any
    channel, but not in the flagged and uncertain fractions, nor in the helmet surface
    that the calibrator must sit inside and keep clear of.
    """
    p, M, S = prepared, initialised.amplitudes, prepared.sigma
    cal, nominal, out = p.model, p.nominal, framed.geometry
    fit_mask = fit.in_fit[:, None] & fit.coil_mask[None, :]
    residual = (M - predict(framed.fitted, cal).value)[fit_mask]
    chi2_per_dof = float(np.sum((residual / S[fit_mask]) ** 2) / max(residual.size - fit.n_parameters, 1))
    displacement = np.linalg.norm(out.sensors.positions - nominal.positions, axis=1)
    # does the calibrator behave as the rigid body it is said to be? each coil's free dipole,
    # refitted with the calibrated sensors, against the coils of the posed calibrator
    used = framed.calibrated if framed.calibrated.sum() >= 10 else p.channel_mask
    free_centers, _, _ = refine_dipoles(
        out.sensors.subset(used), M[used], out.coil_centers(cal), out.coil_moments(cal), max_iterations=6
    )
    dipole_gap = np.linalg.norm(free_centers - out.coil_centers(cal), axis=1)[fit.coil_mask]
    centers = out.coil_centers(cal)
    pose_sd = pose_uncertainty(out, cal, S, fit_mask)
    # the gates on the helmet and the calibrator inside it leave the reference channels out
    helmet = ~p.reference
    # a fault flag, or only the design's word that a calibrated channel is known worse than position_sd
    faulty = np.array([any(not f.startswith(UNCERTAIN) for f in flags) for flags in framed.channel_flags])[helmet]
    uncertain = np.array([bool(flags) for flags in framed.channel_flags])[helmet] & ~faulty
    doc_gates = gates(
        flagged_fraction=float(faulty.mean()),
        uncertain_fraction=float(uncertain.mean()),
        chi2_per_dof=chi2_per_dof,
        max_displacement=float(np.max(displacement[framed.calibrated], initial=0.0)),
        coils_outside=int(coils_outside_helmet(centers, nominal.positions[helmet], nominal.normals[helmet]).sum()),
        coil_clearance=coil_clearance(centers, nominal.positions[helmet]),
        pose_sd=pose_sd,
        pose_residual=float(np.sqrt(np.mean(dipole_gap**2))),
        converged=fit.success,
        fit_message=fit.message,
        limits=p.options.limits,
        gain_factor=gain_scale(framed.fitted.sensors.gains, nominal.gains, nominal.kinds, framed.calibrated),
    )
    return Judgement(float(np.sqrt(np.mean(residual**2))), chi2_per_dof, pose_sd, tuple(doc_gates))


def pose_uncertainty(geometry: Geometry, calibrator: CalibratorModel, sigma, data_mask) -> float:
    """The largest position sd (m) of a coil of the posed calibrator, from the pose's Fisher information.

    The six pose parameters (a translation and a rotation about the
    calibrator's centre) are differentiated numerically with the sensors and
    intensities held at ``geometry``: the uncertainty the data leave in where
    the calibrator sits, given the calibrated helmet.
    """
    pose = geometry.pose
    center = pose.apply(calibrator.positions.mean(axis=0))

    def readings(v):
        turn = rotvec_to_matrix(v[3:])
        moved = Pose(turn @ pose.rotation, turn @ (pose.translation - center) + center + v[:3])
        return predict(Geometry(geometry.sensors, moved, geometry.intensities), calibrator).value[data_mask]

    whiten = 1.0 / np.asarray(sigma)[data_mask]
    steps = POSE_STEP * np.eye(6)
    J = np.stack([(readings(h) - readings(-h)) * whiten / (2 * POSE_STEP) for h in steps], axis=1)
    try:
        C = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return float("inf")
    lever = -skew(geometry.coil_centers(calibrator) - center)  # d coil / d rotation
    A = np.concatenate([np.broadcast_to(np.eye(3), lever.shape), lever], axis=2)
    coil_cov = A @ C @ A.transpose(0, 2, 1)
    return float(np.sqrt(np.max(np.trace(coil_cov, axis1=1, axis2=2))))
