"""Errors against a known truth, after the paper's roto-translation, and the Cramer-Rao bound.

Room of the house: the measuring tape for tests and benchmarks: errors against a known truth, the Cramer-Rao bound.

The data fix sensors only relative to the calibrator, so a fitted geometry is
compared with the truth after the rigid motion that takes the fitted
calibrator pose onto the true one (the paper's eq. 18). The same gauge, pose
held fixed and mean log-intensity held fixed, defines the Cramer-Rao bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .frames import angle_between
from .model import CalibratorModel, Geometry, Pose
from .solvers.lm import covariance, standard_deviations


@dataclass(frozen=True)
class SensorErrors:
    """Per-sensor errors: position (m, eq. 15/18), normal angle (rad, eq. 16), relative gain (eq. 17)."""

    position: np.ndarray
    normal: np.ndarray
    gain: np.ndarray

    def summary(self, mask=None) -> dict:
        """Median, 95th percentile, maximum and RMS of each error."""
        sel = slice(None) if mask is None else np.asarray(mask, bool)
        out = {}
        for name in ("position", "normal", "gain"):
            v = getattr(self, name)[sel]
            out[name] = {
                "median": float(np.median(v)),
                "p95": float(np.percentile(v, 95)),
                "max": float(np.max(v)),
                "rms": float(np.sqrt(np.mean(v**2))),
            }
        return out


def calibrator_alignment(fitted_pose: Pose, true_pose: Pose) -> Pose:
    """The rigid motion taking the fitted calibrator pose onto the true one."""
    return true_pose.compose(fitted_pose.inverse())


def sensor_errors(fitted: Geometry, truth: Geometry) -> SensorErrors:
    """Errors of every sensor after aligning the fitted calibrator pose to the true one."""
    aligned = fitted.transformed(calibrator_alignment(fitted.pose, truth.pose))
    s, t = aligned.sensors, truth.sensors
    return SensorErrors(
        position=np.linalg.norm(s.positions - t.positions, axis=1),
        normal=angle_between(s.normals, t.normals),
        gain=np.abs(s.gains - t.gains) / t.gains,
    )


@dataclass(frozen=True)
class CramerRaoBound:
    """Lower bounds on the sd of each sensor's position (m), normal (rad) and gain."""

    position: np.ndarray
    normal: np.ndarray
    gain: np.ndarray

    def rms_position(self, mask=None) -> float:
        """The RMS position error an efficient estimator reaches over the sensors (m)."""
        sel = slice(None) if mask is None else np.asarray(mask, bool)
        return float(np.sqrt(np.mean(self.position[sel] ** 2)))


def cramer_rao(
    truth: Geometry, calibrator: CalibratorModel, sigma, *, sensor_mask=None, coil_mask=None, imbalance_terms: int = 0
) -> CramerRaoBound:
    """The Cramer-Rao bound of the joint fit at the true geometry.

    Parameters
    ----------
    truth : Geometry
    calibrator : CalibratorModel
    sigma : ndarray, shape (n_sensors, n_coils)
        Standard errors of the amplitudes (T).
    sensor_mask, coil_mask : ndarray of bool | None
    imbalance_terms : {0, 1, 3}
        Imbalance terms of each planar gradiometer that the fit estimates too
        (``calibrate(..., imbalance_terms=...)``): the bound of that model.

    Returns
    -------
    bound : CramerRaoBound
    """
    imbalance = truth.sensors.imbalanced[:, None] & (np.arange(3) < imbalance_terms)
    blocks, _ = covariance(truth, calibrator, sigma, sensor_mask=sensor_mask, coil_mask=coil_mask, imbalance=imbalance)
    return CramerRaoBound(*standard_deviations(blocks, truth.sensors.gains))
