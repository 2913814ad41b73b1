"""The measurement model: geometry state, calibrator, and predicted amplitudes.

Room of the house: the measurement model every solver fits.

The lock-in amplitude of sensor ``i`` while coil ``k`` is driven is modelled as

    M[i, k] = gain_i * sum_j w_j (R_i v_j) . B(r_i + R_i p_j; c_k, q_k)

with the coil centre ``c_k = R_cal p_k + t_cal`` and moment
``q_k = intensity_k * moment_k * R_cal n_k``, where ``p_k, n_k, moment_k`` are
the calibrator's own coil definitions and ``(R_cal, t_cal)`` its pose in the
helmet frame.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .contract import Calibrator
from .forward import CoilFields, coil_fields
from .sensors import SensorArray


@dataclass(frozen=True)
class CalibratorModel:
    """Coil centres (m), unit normals and moments (A m^2) in the calibrator frame."""

    positions: np.ndarray
    normals: np.ndarray
    moments: np.ndarray

    @classmethod
    def from_contract(cls, calibrator: Calibrator) -> CalibratorModel:
        return cls(
            positions=np.array([c.position for c in calibrator.coils]),
            normals=np.array([c.normal for c in calibrator.coils]),
            moments=np.array([c.moment for c in calibrator.coils]),
        )

    def __len__(self) -> int:
        return len(self.moments)


@dataclass(frozen=True)
class Pose:
    """A rigid motion ``x -> R x + t``."""

    rotation: np.ndarray
    translation: np.ndarray

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.eye(3), np.zeros(3))

    def apply(self, points):
        return np.asarray(points) @ self.rotation.T + self.translation

    def rotate(self, vectors):
        return np.asarray(vectors) @ self.rotation.T

    def compose(self, other: Pose) -> Pose:
        """``self`` after ``other``."""
        return Pose(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def inverse(self) -> Pose:
        return Pose(self.rotation.T, -self.rotation.T @ self.translation)


@dataclass(frozen=True)
class Geometry:
    """Everything the readings depend on: sensors, calibrator pose, coil intensities."""

    sensors: SensorArray
    pose: Pose
    intensities: np.ndarray

    def coil_centers(self, calibrator: CalibratorModel) -> np.ndarray:
        return self.pose.apply(calibrator.positions)

    def coil_moments(self, calibrator: CalibratorModel) -> np.ndarray:
        scale = (self.intensities * calibrator.moments)[:, None]
        return scale * self.pose.rotate(calibrator.normals)

    def transformed(self, motion: Pose) -> Geometry:
        """The same geometry seen after a rigid motion of everything."""
        sensors = self.sensors.replace(
            positions=motion.apply(self.sensors.positions),
            rotations=motion.rotation @ self.sensors.rotations,
        )
        return replace(self, sensors=sensors, pose=motion.compose(self.pose))


def predict(geometry: Geometry, calibrator: CalibratorModel, *, jacobian: bool = False) -> CoilFields:
    """Model amplitudes (T) of every sensor for every coil, shape (n_sensors, n_coils)."""
    return coil_fields(
        geometry.sensors,
        geometry.coil_centers(calibrator),
        geometry.coil_moments(calibrator),
        jacobian=jacobian,
    )
