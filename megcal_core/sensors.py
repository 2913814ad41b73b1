"""Sensors as weighted integration points in their own local frame.

A sensor is a position ``r`` and a rotation ``R`` (its local frame ``ex, ey,
ez`` in the helmet frame, ``ez`` along the normal) plus a set of integration
points, each with a local position ``p_j`` (m), a local direction ``v_j`` and
a weight ``w_j``, as MNE-Python's ``coil_def.dat`` defines them. Its reading is

    y = gain * (sum_j w_j (R v_j) . B(r + R p_j) + 100 b . (R^T B(r)))

where ``b`` is a planar gradiometer's imbalance (zero for other sensors, see
:data:`IMBALANCE_SCALE`).
A point magnetometer is one point at the origin along ``ez``. A planar
gradiometer's weights are +-1/baseline, so it reads T/m. Sensors of different
shapes share one array: shorter point lists are padded with zero weights.

Room of the house: the sensors' shapes. Which of a sensor's angles a session
determines is not decided here but from the data
(:func:`megcal_core.solvers.lm.observable_twist`). Typically:

- a point magnetometer does not see its twist about the normal at all; a
  circular coil (CTF, KIT, Magnes: ``SensorArray.axisymmetric``) has none
  either, but MNE's six-point rule for it sees one near a coil;
- an extended magnetometer (MNE's accurate square of Vectorview coil 3024)
  sees it when the calibrator's coils come within a few centimetres;
- a planar gradiometer sees it to first order, like its position and normal.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields, replace

import numpy as np

from ._validate import _check_option
from .contract import COIL_TYPES, FRAMED_KINDS, Device
from .frames import angle_between, frame_from_normal

ACCURACIES = {"point": 0, "normal": 1, "accurate": 2}

# m^-1. A planar gradiometer with imbalance ``b`` (3 values) reads, besides its
# gradient, ``IMBALANCE_SCALE * b . (R^T B(r))``: three point magnetometers at
# its origin along its own ex, ey, ez, weighted by 100, as MNE's maxwell_filter
# builds them (``_get_grad_point_coilsets``, ``_sss_basis_point`` with
# ``mag_scale=100``). A 1-term file carries the ex term alone.
IMBALANCE_SCALE = 100.0


@dataclass(frozen=True)
class SensorShape:
    """The integration points of one kind of sensor, in its local frame.

    ``twist`` says whether the shape is built to see a rotation about its own
    normal to first order (a planar or off-diagonal gradiometer); whether a session's data
    determine it is decided from the data.
    """

    name: str
    kind: str
    points: np.ndarray  # (P, 3) m
    directions: np.ndarray  # (P, 3) unit
    weights: np.ndarray  # (P,)
    twist: bool


POINT_MAGNETOMETER = SensorShape(
    name="point magnetometer",
    kind="magnetometer",
    points=np.zeros((1, 3)),
    directions=np.array([[0.0, 0.0, 1.0]]),
    weights=np.ones(1),
    twist=False,
)


@functools.lru_cache(maxsize=None)
def mne_shape(coil_type: int, accuracy: str = "accurate") -> SensorShape:
    """The integration points MNE-Python defines for a coil type.

    Parameters
    ----------
    coil_type : int
        MNE's coil code, e.g. 3012 (Vectorview planar gradiometer).
    accuracy : {"point", "normal", "accurate"}
        Which of MNE's definitions; the most accurate one available up to
        this level is used.

    Returns
    -------
    shape : SensorShape
    """
    if coil_type not in COIL_TYPES:
        raise ValueError(f"coil_type {coil_type} has no definition in MNE's coil_def.dat; known: {sorted(COIL_TYPES)}")
    _check_option("accuracy", accuracy, tuple(ACCURACIES))
    # MNE reads its coil_def.dat only through this private helper; there is no public one
    from mne.forward._make_forward import _read_coil_defs

    defs = [d for d in _read_coil_defs(verbose=False) if int(d["coil_type"]) == coil_type]
    usable = [d for d in defs if d["accuracy"] <= ACCURACIES[accuracy]]
    if not usable:
        raise ValueError(f"MNE defines no {accuracy} integration points for coil_type {coil_type}")
    d = max(usable, key=lambda d: d["accuracy"])
    kind = COIL_TYPES[coil_type]
    return SensorShape(
        name=d["desc"].strip('"').split(" size")[0].strip(),
        kind=kind,
        points=np.array(d["rmag"], float),
        directions=np.array(d["cosmag"], float),
        weights=np.array(d["w"], float),
        twist=kind in FRAMED_KINDS,
    )


def _symmetry_order(points: np.ndarray, directions: np.ndarray, weights: np.ndarray) -> int:
    """The largest ``m``, of 12 down to 2, for which a turn about the local z axis by 2 pi / m maps
    every point onto one of the same weight and direction (positions to a thousandth of the
    rule's radius), or 1 where none does; a rule of no point is 12's."""
    used = weights != 0
    points, directions, weights = points[used], directions[used], weights[used]
    tolerance = 1e-3 * max(float(np.max(np.linalg.norm(points[:, :2], axis=1), initial=0.0)), 1e-6)
    same_weight = np.abs(weights[:, None] - weights[None]) <= 1e-3 * np.max(np.abs(weights), initial=1.0)
    for m in range(12, 1, -1):
        c, s = np.cos(2 * np.pi / m), np.sin(2 * np.pi / m)
        turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        near = np.linalg.norm((points @ turn.T)[:, None] - points[None], axis=2) < tolerance
        aligned = np.linalg.norm((directions @ turn.T)[:, None] - directions[None], axis=2) < 1e-3
        if np.all(np.any(near & aligned & same_weight, axis=1)):
            return m
    return 1


def _axisymmetric(points: np.ndarray, directions: np.ndarray, weights: np.ndarray) -> bool:
    """Whether a turn about the local z axis by 2 pi / m, for some m from 5 to 12, maps the rule
    onto itself (:func:`_symmetry_order`); a square's rule (m = 4) is not, nor a planar
    gradiometer's. No point: True."""
    return _symmetry_order(points, directions, weights) >= 5


def _twist_between(references, frames) -> np.ndarray:
    """The turn (rad) about the normal of the pure twist nearest each of ``frames`` in its
    ``references``' frame (n, 3, 3 each), whatever the small tilt beside it."""
    relative = np.einsum("nji,njk->nik", np.asarray(references, float), frames)
    return np.arctan2(relative[:, 1, 0] - relative[:, 0, 1], relative[:, 0, 0] + relative[:, 1, 1])


@functools.lru_cache(maxsize=64)
def _rule_symmetry(points: bytes, directions: bytes, weights: bytes) -> int:
    """:func:`_symmetry_order` of one rule, given as the bytes of its float arrays: once per rule,
    not per sensor and per array (a fit makes dozens of arrays: 3.5 s of a block's 13)."""
    w = np.frombuffer(weights)
    return _symmetry_order(np.frombuffer(points).reshape(w.size, 3), np.frombuffer(directions).reshape(w.size, 3), w)


@functools.lru_cache(maxsize=None)
def _coil_axisymmetric(coil_type: int) -> bool:
    """Whether MNE's accurate rule of a coil type is axisymmetric: a property of the coil, the
    same at every accuracy (the "normal" rule of a circle is a square of 4 points)."""
    shape = mne_shape(coil_type, "accurate")
    return _axisymmetric(shape.points, shape.directions, shape.weights)


def _shapes(coil_types, accuracy):
    return [POINT_MAGNETOMETER if t is None else mne_shape(t, accuracy) for t in coil_types]


@dataclass(frozen=True)
class SensorArray:
    """Geometry of every sensor of a device, in the helmet frame.

    Attributes
    ----------
    names : tuple of str
    positions : ndarray, shape (n_sensors, 3)
        Sensor origins (m).
    rotations : ndarray, shape (n_sensors, 3, 3)
        Local frames; the columns are ``ex, ey, ez`` and ``ez`` is the normal.
    gains : ndarray, shape (n_sensors,)
    points, directions : ndarray, shape (n_sensors, n_points, 3)
        Integration points (m) and their directions, in each local frame.
    weights : ndarray, shape (n_sensors, n_points)
        Zero for padding.
    twist : ndarray of bool, shape (n_sensors,)
        Whether the shape is built to see a rotation about its normal (see
        :class:`SensorShape`).
    kinds : tuple of str
    coil_types : tuple of (int | None)
    imbalance : ndarray, shape (n_sensors, 3)
        A planar gradiometer's response to the field at its own origin along
        its local ``ex, ey, ez``, in MaxFilter's convention (see
        :data:`IMBALANCE_SCALE`); zero for every other sensor and by default.
    """

    names: tuple[str, ...]
    positions: np.ndarray
    rotations: np.ndarray
    gains: np.ndarray
    points: np.ndarray
    directions: np.ndarray
    weights: np.ndarray
    twist: np.ndarray
    kinds: tuple[str, ...]
    coil_types: tuple
    imbalance: np.ndarray | None = None

    def __post_init__(self):
        if self.imbalance is None:  # balanced: the default of every constructor
            object.__setattr__(self, "imbalance", np.zeros((len(self.names), 3)))

    @property
    def imbalanced(self) -> np.ndarray:
        """Which sensors can carry an imbalance: the planar gradiometers (MNE's "grad")."""
        return np.array([k == "planar_gradiometer" for k in self.kinds], bool)

    @property
    def normals(self) -> np.ndarray:
        return self.rotations[..., 2]

    @functools.cached_property
    def axisymmetric(self) -> np.ndarray:
        """Whether each sensor's integration rule is unchanged by a turn about its normal of 2 pi / m,
        m = 5..12, (n_sensors,) bool: a point magnetometer, and MNE's accurate rule of a circular
        coil (its centre and six points 60 degrees apart: CTF, KIT, Magnes, BabyMEG, Artemis),
        judged by the coil type's accurate rule at any accuracy, by its own points without a type.
        What such a rule sees of a twist is the rule's, not the coil's, and repeats every 60
        degrees: the fit frees it only at its joint solution (:func:`~.solvers.lm.fit_lm`)."""
        return np.array([
            _coil_axisymmetric(t) if t is not None else _axisymmetric(p, d, w)
            for t, p, d, w in zip(self.coil_types, self.points, self.directions, self.weights)
        ], dtype=bool)

    @functools.cached_property
    def twist_symmetry(self) -> np.ndarray:
        """The most turns about its normal, of 12 down to 2, that map each sensor's own integration
        rule onto itself, 1 where none does, (n_sensors,) int: 4 for MNE's squares of Vectorview's
        magnetometers (coils 3022-3024), 2 for its boxes of QuSpin's and FieldLine's OPMs, 6 for
        its accurate circles, 1 for a planar gradiometer (a half turn reverses it). Such a sensor's
        readings repeat every ``2 pi / m`` of its twist, so a fitted twist is known only up to
        whole such turns (see :meth:`twists_nearest`)."""
        return np.array([_rule_symmetry(p.tobytes(), d.tobytes(), w.tobytes()) for p, d, w in zip(self.points, self.directions, self.weights)])

    def twists_from(self, rotations) -> np.ndarray:
        """Each frame's twist (rad) about its normal from ``rotations`` (n_sensors, 3, 3, the same
        frame): the turn of the nearest pure twist, whatever the small tilt beside it, brought
        within half a turn of its rule's symmetry (:attr:`twist_symmetry`) of none."""
        return self._folded(_twist_between(rotations, self.rotations))

    def _folded(self, twist) -> np.ndarray:
        step = 2 * np.pi / self.twist_symmetry
        return twist - np.round(twist / step) * step

    def twists_nearest(self, rotations) -> SensorArray:
        """The array with each frame turned about its own normal by the whole turns of its rule's
        symmetry (:attr:`twist_symmetry`) that bring it nearest ``rotations`` (n_sensors, 3, 3,
        the same frame): the same readings, and the twist a cooldown gives instead of the same
        one a symmetry's turn away (a fit that wandered there once flagged two sound Vectorview
        magnetometers ``turned`` by 90 degrees)."""
        twist = _twist_between(rotations, self.rotations)
        back = self._folded(twist) - twist  # whole turns of the symmetry (none where it has none)
        c, s = np.cos(back), np.sin(back)
        turn = np.zeros((len(self), 3, 3))
        turn[:, 0, 0], turn[:, 0, 1], turn[:, 1, 0], turn[:, 1, 1], turn[:, 2, 2] = c, -s, s, c, 1.0
        return self.replace(rotations=self.rotations @ turn)

    def turns_from(self, rotations, twist) -> np.ndarray:
        """Each frame's turn (rad) from ``rotations`` (n_sensors, 3, 3, the same frame): the whole
        rotation's angle where ``twist`` (its twist was fitted) and the rule is not axisymmetric,
        else its normal's tilt alone (the twist is then the rule's, or the solver's)."""
        rotations = np.asarray(rotations, float)
        tilt = angle_between(self.normals, rotations[..., 2])
        relative = np.einsum("nji,njk->nik", rotations, self.rotations)
        whole = np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0))
        return np.where(self.axisymmetric | ~np.asarray(twist, bool), tilt, whole)

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def from_shapes(cls, names, positions, rotations, gains, shapes, coil_types=None) -> SensorArray:
        """Build an array from one :class:`SensorShape` per sensor."""
        n_points = max(len(s.weights) for s in shapes)
        points = np.zeros((len(shapes), n_points, 3))
        directions = np.zeros((len(shapes), n_points, 3))
        weights = np.zeros((len(shapes), n_points))
        for i, s in enumerate(shapes):
            p = len(s.weights)
            points[i, :p], directions[i, :p], weights[i, :p] = s.points, s.directions, s.weights
            directions[i, p:] = (0.0, 0.0, 1.0)
        return cls(
            names=tuple(names),
            positions=np.asarray(positions, float),
            rotations=np.asarray(rotations, float),
            gains=np.asarray(gains, float),
            points=points,
            directions=directions,
            weights=weights,
            twist=np.array([s.twist for s in shapes]),
            kinds=tuple(s.kind for s in shapes),
            coil_types=tuple(coil_types) if coil_types is not None else (None,) * len(shapes),
        )

    @classmethod
    def from_device(cls, device: Device, accuracy: str = "accurate") -> SensorArray:
        """The nominal sensor array of a device.

        Channels with a ``coil_type`` take MNE's integration points at
        ``accuracy``; channels without one are point magnetometers.
        """
        chs = device.channels
        rotations = frame_from_normal(np.array([c.resolved_normal for c in chs]))
        for i, c in enumerate(chs):
            if c.ex is not None:
                rotations[i] = np.column_stack([c.ex, c.ey, c.ez])
        return cls.from_shapes(
            [c.name for c in chs],
            [c.position for c in chs],
            rotations,
            [c.gain for c in chs],
            _shapes([c.coil_type for c in chs], accuracy),
            [c.coil_type for c in chs],
        )

    def with_accuracy(self, accuracy: str) -> SensorArray:
        """The same sensors with MNE's integration points of another accuracy.

        The initial scans use ``"point"``: cheap, and close enough to start from.
        """
        shaped = SensorArray.from_shapes(
            self.names, self.positions, self.rotations, self.gains, _shapes(self.coil_types, accuracy), self.coil_types
        )
        return shaped.replace(imbalance=self.imbalance)

    def replace(self, **changes) -> SensorArray:
        return replace(self, **changes)

    def where(self, mask, other: SensorArray) -> SensorArray:
        """Geometry, gain and imbalance of ``self`` where ``mask`` is true, of ``other`` elsewhere."""
        m = np.asarray(mask, bool)
        return self.replace(
            positions=np.where(m[:, None], self.positions, other.positions),
            rotations=np.where(m[:, None, None], self.rotations, other.rotations),
            gains=np.where(m, self.gains, other.gains),
            imbalance=np.where(m[:, None], self.imbalance, other.imbalance),
        )

    def subset(self, mask) -> SensorArray:
        """The sensors where ``mask`` is true."""
        m = np.asarray(mask, bool)
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = tuple(x for x, k in zip(v, m) if k) if isinstance(v, tuple) else v[m]
        return SensorArray(**out)

    def repeat(self, count: int) -> SensorArray:
        """Each sensor ``count`` times in a row."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = tuple(x for x in v for _ in range(count)) if isinstance(v, tuple) else np.repeat(v, count, axis=0)
        return SensorArray(**out)

    def integration_points(self):
        """Global positions (N, P, 3) and directions (N, P, 3) of every point."""
        R = self.rotations
        x = self.positions[:, None, :] + np.einsum("nab,npb->npa", R, self.points)
        u = np.einsum("nab,npb->npa", R, self.directions)
        return x, u
