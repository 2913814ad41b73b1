"""Starting values: dipole fit of each coil, the calibrator pose, each sensor alone.

Room of the house: the first guess (used by the initialise stage and the lm solver's starts).

The paper's initialisation (Sec. 3): a grid scan of each coil's field for the
best-fitting dipole (its eq. 6), then the Kabsch rotation and translation that
brings the calibrator's own coil positions onto the fitted ones. Every grid
point is evaluated at once; each coil's best point is then refined by
Levenberg-Marquardt, again for all coils at once.

For the joint fit each sensor also needs a start inside the basin of its true
geometry. :func:`sensor_starts` scans a box of candidate positions around the
nominal one; at each candidate the reading is linear in the vector
``gain * normal``, so its best value is a 3x3 weighted least-squares solve
over every orientation at once: no start is a flipped normal with a negative
gain, the false minimum a (normal, gain) search falls into. (Data that want
an inward normal get one, and the result is flagged.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .forward import coil_fields, dipole_field, dipole_leadfield
from .frames import kabsch, rotation_between, rotvec_to_matrix
from .model import CalibratorModel, Pose
from .sensors import SensorArray

SIGN_VOTE_SD = 5.0  # a channel seeing a coil this clearly (model and reading, in sd) casts a whole vote on its sign

GRID_SPACING = 0.02  # m
CANDIDATES_PER_CHUNK = 256  # sensor-candidate pairs scanned at once


@dataclass(frozen=True)
class DipoleFit:
    """Each coil's best-fitting free dipole, in the helmet frame.

    ``relative_residual`` is ``|M - model| / |M|`` over the sensors used.
    """

    positions: np.ndarray  # (n_coils, 3)
    moments: np.ndarray  # (n_coils, 3)
    relative_residual: np.ndarray  # (n_coils,)


def fit_sphere(points) -> tuple[np.ndarray, float]:
    """Least-squares sphere through ``points``: centre (m) and radius (m)."""
    P = np.asarray(points, float)
    A = np.column_stack([2 * P, np.ones(len(P))])
    sol, *_ = np.linalg.lstsq(A, np.sum(P**2, axis=1), rcond=None)
    center = sol[:3]
    return center, float(np.sqrt(sol[3] + center @ center))


def helmet_grid(sensors: SensorArray, spacing: float = GRID_SPACING, fill: float = 0.8) -> np.ndarray:
    """Grid points (m) filling the inside of the helmet, where the calibrator sits."""
    center, radius = fit_sphere(sensors.positions)
    r = fill * radius
    axis = np.arange(-r, r + spacing / 2, spacing)
    g = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    return center + g[np.linalg.norm(g, axis=1) <= r]


def _dipole_residual(leadfield, data):
    """Best moment and residual norm^2 at each grid point, for each coil."""
    Lt = leadfield.transpose(0, 2, 1)  # (J, 3, N)
    GtM = Lt @ data  # (J, 3, K)
    Q = np.linalg.solve(Lt @ leadfield + 1e-30 * np.eye(3), GtM)
    return Q, np.sum(data**2, axis=0)[None, :] - np.sum(GtM * Q, axis=1)


def fit_dipoles(sensors: SensorArray, amplitudes, sensor_mask=None, grid=None) -> DipoleFit:
    """Grid scan, then continuous refinement, of a free dipole for every coil.

    Parameters
    ----------
    sensors : SensorArray
        The nominal sensors.
    amplitudes : ndarray, shape (n_sensors, n_coils)
        Lock-in amplitudes (T).
    sensor_mask : ndarray of bool | None
        Sensors to use.
    grid : ndarray, shape (n_points, 3) | None
        Candidate positions (m); by default :func:`helmet_grid`.

    Returns
    -------
    fit : DipoleFit
    """
    M = np.asarray(amplitudes, float)
    if sensor_mask is not None:
        keep = np.asarray(sensor_mask, bool)
        sensors = sensors.subset(keep)
        M = M[keep]
    grid = helmet_grid(sensors) if grid is None else grid
    Q, resid = _dipole_residual(dipole_leadfield(sensors, grid), M)
    best = np.argmin(resid, axis=0)
    positions = grid[best]
    moments = Q[best, :, np.arange(M.shape[1])]
    best_resid = resid[best, np.arange(M.shape[1])]
    positions, moments, best_resid = _refine_dipoles(sensors, M, positions, moments, best_resid, max_iterations=8)
    norm2 = np.maximum(np.sum(M**2, axis=0), 1e-300)
    return DipoleFit(positions, moments, np.sqrt(np.maximum(best_resid, 0) / norm2))


def refine_dipoles(sensors: SensorArray, amplitudes, centers, moments, *, max_iterations=20, max_step=5e-3):
    """Levenberg-Marquardt on every coil's free dipole (centre and moment) at once.

    Parameters
    ----------
    sensors : SensorArray
    amplitudes : ndarray, shape (n_sensors, n_coils)
    centers, moments : ndarray, shape (n_coils, 3)
        Starting dipoles (m, A m^2).

    Returns
    -------
    centers, moments : ndarray, shape (n_coils, 3)
    cost : ndarray, shape (n_coils,)
        Residual sum of squares (T^2).
    """
    M = np.asarray(amplitudes, float)
    cost = np.sum((M - coil_fields(sensors, centers, moments).value) ** 2, axis=0)
    return _refine_dipoles(sensors, M, centers, moments, cost, max_iterations=max_iterations, max_step=max_step)


def _refine_dipoles(sensors, M, centers, moments, cost, *, max_iterations=20, max_step=5e-3):
    lam = np.full(M.shape[1], 1e-3)
    for _ in range(max_iterations):
        fields = coil_fields(sensors, centers, moments, jacobian=True)
        r = (M - fields.value).T  # (K, N)
        J = np.concatenate([-fields.d_position, fields.d_moment], axis=-1).transpose(1, 0, 2)  # (K, N, 6)
        A = J.transpose(0, 2, 1) @ J
        g = (J.transpose(0, 2, 1) @ r[..., None])[..., 0]
        diag = np.einsum("kpp->kp", A)
        step = np.linalg.solve(A + (lam[:, None] * diag)[..., None] * np.eye(6), g[..., None])[..., 0]
        step *= np.minimum(1.0, max_step / np.maximum(np.linalg.norm(step[:, :3], axis=1), 1e-300))[:, None]
        trial_cost = np.sum((M - coil_fields(sensors, centers + step[:, :3], moments + step[:, 3:]).value) ** 2, axis=0)
        better = trial_cost < cost
        if not better.any():
            break
        centers = np.where(better[:, None], centers + step[:, :3], centers)
        moments = np.where(better[:, None], moments + step[:, 3:], moments)
        done = ~better | (cost - trial_cost <= 1e-7 * cost)
        cost = np.where(better, trial_cost, cost)
        lam = np.where(better, lam / 3, lam * 4)
        if done.all():
            break
    return centers, moments, cost


def calibrator_pose(calibrator: CalibratorModel, dipoles: DipoleFit, coil_mask=None) -> Pose:
    """Kabsch fit of the calibrator's coil positions onto the fitted dipoles."""
    mask = np.ones(len(calibrator), bool) if coil_mask is None else np.asarray(coil_mask, bool)
    R, t = kabsch(calibrator.positions[mask], dipoles.positions[mask])
    return Pose(R, t)


def coil_sign_votes(sensors: SensorArray, amplitudes, sigma, centers, moments) -> np.ndarray:
    """Per coil, its channels' vote on the sign of its amplitudes against the model, from -1
    (every channel reads the model's field reversed) to +1 (every channel agrees).

    An estimated drive phase is known only up to pi; the model at the nominal
    geometry fixes which of the two it is, and tells a given phase that is pi
    off, or a coil wired reversed. Each channel votes the sign of its reading
    against the model's, weighted by how clearly both see the coil, in sd of
    the reading, up to ``SIGN_VOTE_SD``: one vote a channel, whatever its unit.
    Summed as ``model * reading``, the few channels nearest a coil decided (the
    field falls as ``r**-3``, its gradient faster, and T/m reads ~50x T), and
    two reversed gradiometers beside coil 4 of a block flipped it and wrecked
    the fit of every channel.
    """
    model = coil_fields(sensors, centers, moments).value
    M, S = np.asarray(amplitudes, float), np.asarray(sigma, float)
    clarity = np.minimum(np.abs(model), np.abs(M)) / np.where(S > 0, S, np.inf)
    weight = np.minimum(clarity, SIGN_VOTE_SD)
    return np.sum(weight * np.sign(model * M), axis=0) / np.maximum(np.sum(weight, axis=0), 1e-300)


def sensor_starts(
    sensors: SensorArray,
    amplitudes,
    sigma,
    centers,
    moments,
    *,
    coil_mask=None,
    span: float = 0.012,
    n_per_axis: int = 4,
    n_coils: int = 12,
) -> SensorArray:
    """Start each sensor at the best candidate position in a box around its nominal one.

    A point magnetometer reads ``m . B(x)`` with ``m = gain * normal``: at
    each candidate ``x`` the best ``m`` is a 3x3 linear solve, whatever the
    normal. Any other sensor is linearised in a rotation ``delta`` of its
    nominal frame: its reading ``gain * (y0 + D delta)`` is linear in
    ``(gain, gain * delta)``.

    Parameters
    ----------
    sensors : SensorArray
        Nominal sensors; the box is centred on each nominal position.
    amplitudes, sigma : ndarray, shape (n_sensors, n_coils)
    centers, moments : ndarray, shape (n_coils, 3)
        Coil dipoles in the helmet frame (m, A m^2).
    coil_mask : ndarray of bool | None
    span : float
        Half-width of the box (m).
    n_per_axis : int
        Candidates along each axis.
    n_coils : int
        How many of each sensor's strongest coils judge its candidates.

    Returns
    -------
    starts : SensorArray
        Positions, orientations and gains of the best candidate of each
        sensor; a sensor whose best normal points into the helmet keeps it
        (and the quality checks flag it).
    """
    w = 1.0 / np.asarray(sigma, float) ** 2
    M = np.where(w > 0, np.asarray(amplitudes, float), 0.0)
    if coil_mask is not None:
        w = w * np.asarray(coil_mask, bool)[None, :]
    axis = np.linspace(-span, span, n_per_axis)
    offsets = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    point = np.all(sensors.points == 0, axis=(1, 2)) & (np.count_nonzero(sensors.weights, axis=1) == 1)
    positions = sensors.positions.copy()
    rotations = sensors.rotations.copy()
    gains = sensors.gains.copy()
    if point.any():
        sub = sensors.subset(point)
        x, R, g = _point_starts(sub, M[point], w[point], centers, moments, offsets, n_coils)
        positions[point], rotations[point], gains[point] = x, R, g
    # frame sensors in chunks: the candidates' fields and derivatives of all of them at once
    # outgrow the cache and cost several times more per candidate
    chunk = max(1, CANDIDATES_PER_CHUNK // len(offsets))
    frame = np.flatnonzero(~point)
    for rows in np.array_split(frame, -(-len(frame) // chunk)) if len(frame) else []:
        sub = sensors.subset(np.isin(np.arange(len(sensors)), rows))
        x, R, g = _frame_starts(sub, M[rows], w[rows], centers, moments, offsets)
        positions[rows], rotations[rows], gains[rows] = x, R, g
    return sensors.replace(positions=positions, rotations=rotations, gains=gains)


def _linear_moment_fit(x, centers, moments, M, w):
    """Best ``m = gain * normal`` at each candidate point, and the weighted misfit it leaves.

    ``x`` is (N, C, 3); ``centers``, ``moments`` broadcast to (N, 1, K, 3); ``M``, ``w`` are (N, K).
    """
    B = dipole_field(x, centers, moments)  # (N, C, K, 3)
    Bw_t = (B * w[:, None, :, None]).transpose(0, 1, 3, 2)
    b = (Bw_t @ M[:, None, :, None])[..., 0]
    m = np.linalg.solve(Bw_t @ B + 1e-300 * np.eye(3), b[..., None])[..., 0]
    return m, np.sum(w * M**2, axis=1)[:, None] - np.sum(b * m, axis=-1)


def _point_starts(sensors, M, w, centers, moments, offsets, n_coils, n_finalists=6):
    # each sensor's strongest coils rank its candidates cheaply; every coil judges the finalists
    n_use = min(n_coils, M.shape[1])
    strongest = np.argsort(-np.abs(M) * np.sqrt(w), axis=1)[:, :n_use]
    x = sensors.positions[:, None, :] + offsets[None, :, :]
    _, cost = _linear_moment_fit(
        x, centers[strongest][:, None], moments[strongest][:, None],
        np.take_along_axis(M, strongest, axis=1), np.take_along_axis(w, strongest, axis=1),
    )
    finalists = np.argsort(cost, axis=1)[:, :n_finalists]
    x = np.take_along_axis(x, finalists[..., None], axis=1)
    m, cost = _linear_moment_fit(x, centers[None, None], moments[None, None], M, w)
    best = np.argmin(cost, axis=1)
    idx = np.arange(len(sensors))
    m_best = m[idx, best]
    gain = np.linalg.norm(m_best, axis=1)
    seen = gain > 0  # a sensor with no usable data keeps its nominal geometry
    normal = np.where(seen[:, None], m_best / np.where(seen, gain, 1.0)[:, None], sensors.normals)
    # tilt the nominal frame onto the new normal, keeping the twist about it: finite
    # sensors are not quite symmetric about their normal, and the fit holds the twist
    return (
        np.where(seen[:, None], x[idx, best], sensors.positions),
        rotation_between(sensors.normals, normal) @ sensors.rotations,
        np.where(seen, gain, sensors.gains),
    )


def _frame_starts(sensors, M, w, centers, moments, offsets, max_angle=0.4):
    N, C = len(sensors), len(offsets)
    # every candidate of every sensor as one sensor array, nominal frame and unit gain
    expanded = sensors.repeat(C).replace(
        positions=(sensors.positions[:, None, :] + offsets[None]).reshape(-1, 3), gains=np.ones(N * C)
    )
    f = coil_fields(expanded, centers, moments, jacobian=True)
    twist = expanded.twist.astype(float)
    D = f.d_rotation * np.stack([np.ones_like(twist), np.ones_like(twist), twist], axis=-1)[:, None, :]
    X = np.concatenate([f.value[..., None], D], axis=-1).reshape(N, C, -1, 4)  # (N, C, K, 4)
    Xw_t = (X * w[:, None, :, None]).transpose(0, 1, 3, 2)
    A = Xw_t @ X + 1e-300 * np.eye(4)
    A[..., 3, 3] += (1 - twist.reshape(N, C)) * np.maximum(np.trace(A, axis1=2, axis2=3) / 4, 1e-300)
    b = (Xw_t @ M[:, None, :, None])[..., 0]
    c = np.linalg.solve(A, b[..., None])[..., 0]
    cost = np.sum(w * M**2, axis=1)[:, None] - np.sum(b * c, axis=-1)
    best = np.argmin(cost, axis=1)
    idx = np.arange(N)
    c_best = c[idx, best]
    gain = c_best[:, 0]
    seen = gain > 0
    delta = c_best[:, 1:] / np.where(seen, gain, 1.0)[:, None]
    angle = np.linalg.norm(delta, axis=1)
    delta *= np.minimum(1.0, max_angle / np.maximum(angle, 1e-300))[:, None]
    positions = expanded.positions.reshape(N, C, 3)[idx, best]
    return (
        np.where(seen[:, None], positions, sensors.positions),
        np.where(seen[:, None, None], sensors.rotations @ rotvec_to_matrix(np.where(seen[:, None], delta, 0.0)), sensors.rotations),
        np.where(seen, gain, sensors.gains),
    )
