"""Sensors as weighted integration points in their own local frame.

A sensor is a position ``r`` and a rotation ``R`` (its local frame in the
helmet frame, third axis along the normal) plus a set of integration points,
each with a local position ``p_j`` (m), a local direction ``v_j`` and a weight
``w_j``, the way MNE-Python's ``coil_def.dat`` describes coils. Its reading is

    y = gain * sum_j w_j (R v_j) . B(r + R p_j)

A point magnetometer is one point at the origin along the local z axis.
Finite magnetometers and gradiometers only add points; the forward model and
the solvers do not change.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .contract import Device
from .frames import frame_from_normal


@dataclass(frozen=True)
class SensorShape:
    """The integration points of one kind of sensor, in its local frame.

    ``rotations`` lists which local rotation axes change its reading: a point
    magnetometer does not see a rotation about its own normal.
    """

    name: str
    points: np.ndarray  # (P, 3) m
    directions: np.ndarray  # (P, 3) unit
    weights: np.ndarray  # (P,)
    rotations: tuple[int, ...]


POINT_MAGNETOMETER = SensorShape(
    name="magnetometer",
    points=np.zeros((1, 3)),
    directions=np.array([[0.0, 0.0, 1.0]]),
    weights=np.ones(1),
    rotations=(0, 1),
)

SHAPES = {"magnetometer": POINT_MAGNETOMETER}


@dataclass(frozen=True)
class SensorArray:
    """Geometry of every sensor of a device, in the helmet frame.

    Attributes
    ----------
    names : tuple of str
    positions : ndarray, shape (n_sensors, 3)
        Sensor origins (m).
    rotations : ndarray, shape (n_sensors, 3, 3)
        Local frames; the third column is the normal.
    gains : ndarray, shape (n_sensors,)
    shape : SensorShape
        The integration points, shared by every sensor of the array.
    """

    names: tuple[str, ...]
    positions: np.ndarray
    rotations: np.ndarray
    gains: np.ndarray
    shape: SensorShape

    @property
    def normals(self) -> np.ndarray:
        return self.rotations[..., 2]

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def from_device(cls, device: Device) -> SensorArray:
        """The nominal sensor array of a device."""
        kinds = {c.kind for c in device.channels}
        if len(kinds) != 1:
            raise ValueError(f"one sensor kind per device is supported for now; got {sorted(kinds)}")
        normals = np.array([c.normal for c in device.channels])
        return cls(
            names=tuple(c.name for c in device.channels),
            positions=np.array([c.position for c in device.channels]),
            rotations=frame_from_normal(normals),
            gains=np.array([c.gain for c in device.channels]),
            shape=SHAPES[kinds.pop()],
        )

    def replace(self, **changes) -> SensorArray:
        fields = {k: getattr(self, k) for k in ("names", "positions", "rotations", "gains", "shape")}
        fields.update(changes)
        return SensorArray(**fields)

    def integration_points(self):
        """Global positions (N, P, 3) and directions (N, P, 3) of every point."""
        R = self.rotations
        x = self.positions[:, None, :] + np.einsum("nab,pb->npa", R, self.shape.points)
        u = np.einsum("nab,pb->npa", R, self.shape.directions)
        return x, u
