"""The seed paper's calibration: Nelder-Mead on correlation coefficients, sensor by sensor.

Room of the house: the seed paper's solver, faithfully; one helper per step of its Sec. 3.

Vivaldi, Sommariva and Sorrentino (Sec. 3) fit the geometry in two stages:

1. the six sphere parameters of the calibrator (centre and z-y-z Euler
   angles) by Nelder-Mead maximisation of the correlation ``rho`` between
   measured and modelled amplitudes over all sensors and coils (eq. 8);
2. then, until no sensor moves more than ``tol_displacement`` between two
   consecutive sweeps,

   a. each sensor's position and spherical normal angles by Nelder-Mead
      maximisation of the correlation ``F`` over the coils (eq. 10),
   b. its sensitivity ``S(i)`` in closed form (eq. 12),
   c. each coil's position and spherical normal angles by Nelder-Mead
      maximisation of ``F`` over the sensors (eq. 13),
   d. its intensity ``I(k)`` in closed form (after eq. 14).

The model is ``S(i) I(k) H[i, k]`` with ``H`` the reading of a unit-gain
sensor in the field of the coil's nominal dipole ``moment_k * n_c(k)``
(eqs. 4-5). As in the paper, the data are not weighted by their standard
errors: every correlation and both closed forms are plain sums.

Behaviour worth knowing:

* A correlation coefficient is invariant to a positive scale and to an
  additive offset of the model, so ``F`` fixes a sensor's position and
  normal but not its gain, which eq. (12) then sets. It is not invariant to
  the sign: a flipped normal gives ``-F``, so maximising the signed ``F`` (as
  the paper does) repels flipped normals rather than admitting them. Eq. (12)
  is an uncentred least-squares scale while ``F`` is centred, so a sensor
  whose centred correlation is positive can still get a negative ``S(i)``
  when the offsets dominate; the gain is reported as eq. (12) gives it, and
  :attr:`SimplexResult.sensor_correlation` shows how well each sensor fits.
* After step 1 the coils are fitted one by one, so the calibrator is no
  longer held rigid and the whole configuration is determined only up to a
  rigid motion and a trade of scale between ``S`` and ``I`` (the paper's
  eq. 18 discussion). The returned pose is the Kabsch fit of the
  calibrator's own coil positions onto the fitted coil centres, which is
  what the paper's roto-translation needs.
* The objectives use absolute spherical angles of the normal
  (:func:`megcal_core.frames.spherical_to_unit`), as the paper does; near
  the pole ``theta = 0`` the azimuth is ill-conditioned, which Nelder-Mead
  tolerates (``theta`` may go negative) at the cost of a few iterations.

Nelder-Mead works in scaled coordinates: positions in units of
``LENGTH_SCALE`` (1 cm) and angles in radians, so that a unit step changes
the field pattern by a comparable amount either way and one ``xatol``
serves both. The default ``xatol = 1e-3`` stops a simplex below 10 um and
1 mrad and ``fatol = 1e-10`` below a correlation change that such steps
produce in noiseless data; together they keep the noiseless position error
after roto-translation well below the paper's 4 mm while the outer
tolerance, not the inner one, limits the accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial

import numpy as np
import scipy  # scipy.optimize loads on first use: at the top it costs 0.2 s of every start-up

from ..forward import dipole_field
from ..frames import euler_to_matrix, frame_from_normal, kabsch, spherical_to_unit, unit_to_spherical
from ..model import CalibratorModel, Geometry, Pose
from ..sensors import SensorArray
from .fit import Fit, FitStatus, Problem

LENGTH_SCALE = 0.01  # m per unit of a Nelder-Mead position coordinate
POSITION_STEP = 0.3  # initial simplex edge along a position axis (3 mm)
ANGLE_STEP = 0.1  # initial simplex edge along an angle axis (rad)
NM_DEFAULTS = {"xatol": 1e-3, "fatol": 1e-10, "maxiter": 2000}

# z-y-z Euler angles are singular at beta = 0, where alpha and gamma both turn
# about z. The sphere's rotation relative to the initial pose is therefore
# written as E(alpha, beta + pi/2, gamma) E(0, pi/2, 0)^T, which is the
# identity at (0, 0, 0) and turns about three independent axes there.
_EULER_CHART = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # E(0, pi/2, 0), a quarter turn about y


@dataclass(frozen=True)
class SimplexResult:
    """Outcome of :func:`solve_simplex`.

    Attributes
    ----------
    geometry : Geometry
        Sensors as fitted (gains as eq. 12 gives them, possibly negative),
        the calibrator pose as the Kabsch fit of the calibrator's coil
        positions onto the fitted centres of the coils in the fit, and the
        intensities as fitted. ``predict(geometry, calibrator)`` reproduces
        :attr:`predicted` only as far as the fitted coils stay rigid.
    coil_centers : ndarray, shape (n_coils, 3)
        Fitted coil positions, helmet frame (m).
    coil_normals : ndarray, shape (n_coils, 3)
        Fitted unit coil normals.
    predicted : ndarray, shape (n_sensors, n_coils)
        The model ``S(i) I(k) H[i, k]`` at the solution (T).
    rho : float
        Correlation of eq. (8) over the fitted data at the solution.
    sensor_correlation : ndarray, shape (n_sensors,)
        ``F`` of eq. (10) of each sensor at the solution; NaN outside the mask.
    coil_correlation : ndarray, shape (n_coils,)
        ``F`` of eq. (13) of each coil at the solution; NaN outside the mask.
    rho_history : ndarray, shape (nit + 1,)
        ``rho`` after step 1 and after each sweep.
    displacement_history : ndarray, shape (nit,)
        Largest sensor position change (m) of each sweep.
    nm_failures : int
        Nelder-Mead runs that stopped on their iteration limit.
    nit : int
        Outer sweeps (step 2 of the paper).
    nfev : int
        Objective evaluations in total.
    status : FitStatus
        ``SETTLED``: the largest sensor displacement of a sweep fell below
        ``tol_displacement``; ``ITERATION_LIMIT``: ``max_sweeps`` reached first.
    message : str
    """

    geometry: Geometry
    coil_centers: np.ndarray
    coil_normals: np.ndarray
    predicted: np.ndarray
    rho: float
    sensor_correlation: np.ndarray
    coil_correlation: np.ndarray
    rho_history: np.ndarray
    displacement_history: np.ndarray
    nm_failures: int
    nit: int
    nfev: int
    status: FitStatus
    message: str


def _correlation(a, b):
    """Pearson correlation of ``a`` and ``b`` over their last axis (0 when either is constant)."""
    n = a.shape[-1]
    a = a - a.sum(axis=-1, keepdims=True) / n
    b = b - b.sum(axis=-1, keepdims=True) / n
    den = np.sqrt(np.sum(a * a, axis=-1) * np.sum(b * b, axis=-1))
    return np.sum(a * b, axis=-1) / np.where(den > 0, den, np.inf)


def _closed_form_scale(data, model):
    """``sum data * model / sum model^2`` over the last axis: eqs. (12) and (14)."""
    return np.sum(data * model, axis=-1) / np.sum(model * model, axis=-1)


def _spherical_frame(theta, phi):
    """Local frames (..., 3, 3) with columns ``e_theta``, ``e_phi`` and the normal of angles ``theta``, ``phi``.

    Cheaper than :func:`megcal_core.frames.frame_from_normal`; the twist about
    the normal does not matter for the rotation-invariant shapes this solver
    accepts.
    """
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    zero = np.zeros_like(st)
    cols = [(ct * cp, ct * sp, -st), (-sp, cp, zero), (st * cp, st * sp, ct)]
    return np.stack([np.stack(c, axis=-1) for c in cols], axis=-1)


def _sensor_points(points, directions, positions, theta, phi):
    """Integration points (..., P, 3) and directions (..., P, 3) of sensors with normal angles ``theta``, ``phi``."""
    R = _spherical_frame(theta, phi)
    x = positions[..., None, :] + np.einsum("...ab,...pb->...pa", R, points)
    u = np.einsum("...ab,...pb->...pa", R, directions)
    return x, u


def _unit_readings(x, u, weights, centers, moments):
    """Unit-gain readings (..., K) of sensors with points ``x``, directions ``u`` (..., P, 3)."""
    B = dipole_field(x, centers, moments)  # (..., P, K, 3)
    return np.einsum("...pkc,...pc,...p->...k", B, u, weights)


def _nelder_mead(objective, n_position, n_angle, options):
    """Minimise ``objective`` from the origin of scaled coordinates; returns (x, nfev, success)."""
    steps = np.r_[np.full(n_position, POSITION_STEP), np.full(n_angle, ANGLE_STEP)]
    simplex = np.vstack([np.zeros(len(steps)), np.diag(steps)])
    sol = scipy.optimize.minimize(
        objective, np.zeros(len(steps)), method="Nelder-Mead", options={**options, "initial_simplex": simplex}
    )
    return sol.x, sol.nfev, bool(sol.success)


def _sphere_rotation(angles):
    """The chart's rotation for angles ``(alpha, beta, gamma)``: the identity at zero (see ``_EULER_CHART``)."""
    return euler_to_matrix(angles[0], angles[1] + np.pi / 2, angles[2]) @ _EULER_CHART.T


def _validate(M, sigma, calibrator, init, sensor_mask, coil_mask, tol_displacement, max_sweeps, nm_options):
    N, K = len(init.sensors), len(calibrator)
    if M.shape != (N, K):
        raise ValueError(
            f"amplitudes must have shape (n_sensors, n_coils) = ({len(init.sensors)}, {len(calibrator)}); got {M.shape}"
        )
    if len(init.intensities) != K:
        raise ValueError(f"init.intensities must have {K} entries, one per coil; got {len(init.intensities)}")
    if init.sensors.twist.any():
        raise ValueError(
            f"{int(init.sensors.twist.sum())} sensors (planar gradiometers) depend on the rotation about their "
            "normal; the paper's five parameters per sensor (position, two angles) cannot describe them"
        )
    masks = []
    for name, mask, n, least in (("sensor_mask", sensor_mask, N, 3), ("coil_mask", coil_mask, K, 3)):
        mask = np.ones(n, bool) if mask is None else np.asarray(mask)
        if mask.shape != (n,) or mask.dtype != bool:
            raise ValueError(f"{name} must be a boolean array of shape ({n},); got {mask.dtype} {mask.shape}")
        if mask.sum() < least:
            raise ValueError(f"{name} must select at least {least} entries; got {int(mask.sum())}")
        masks.append(mask)
    if not np.all(np.isfinite(M[np.ix_(*masks)])):
        raise ValueError("amplitudes must be finite wherever the masks select data")
    sigma = np.asarray(sigma, float)
    try:
        sigma = np.broadcast_to(sigma, M.shape)
    except ValueError:
        raise ValueError(f"sigma must broadcast to the amplitudes' shape {M.shape}; got {sigma.shape}") from None
    used = sigma[np.ix_(*masks)]
    if not np.all(np.isfinite(used) & (used > 0)):
        raise ValueError(
            "sigma must be finite and positive wherever the masks select data (it is not used as a weight, "
            "but must be valid)"
        )
    if not tol_displacement > 0:
        raise ValueError(f"tol_displacement must be a positive length (m); got {tol_displacement!r}")
    if not (isinstance(max_sweeps, (int, np.integer)) and max_sweeps >= 0):
        raise ValueError(f"max_sweeps must be a non-negative integer; got {max_sweeps!r}")
    unknown = set(nm_options or {}) - {"xatol", "fatol", "maxiter", "maxfev", "adaptive"}
    if unknown:
        raise ValueError(
            f"nm_options accepts xatol, fatol, maxiter, maxfev and adaptive; got unknown {sorted(unknown)}"
        )
    return masks


def solve_simplex(
    amplitudes,
    sigma,
    calibrator: CalibratorModel,
    init: Geometry,
    *,
    sensor_mask=None,
    coil_mask=None,
    tol_displacement: float = 1e-3,
    max_sweeps: int = 20,
    fit_coils: bool = True,
    nm_options=None,
) -> SimplexResult:
    """Calibrate by the seed paper's alternating Nelder-Mead correlation fits.

    Parameters
    ----------
    amplitudes : ndarray, shape (n_sensors, n_coils)
        Lock-in amplitudes (T).
    sigma : ndarray, shape (n_sensors, n_coils)
        Their standard errors (T). Validated but not used: the paper's
        correlations and closed forms are unweighted.
    calibrator : CalibratorModel
    init : Geometry
        Starting point as the paper initialises it: nominal sensors, the
        calibrator pose from the dipole fit and Kabsch
        (:func:`megcal_core.initial.calibrator_pose`), nominal gains and
        intensities.
    sensor_mask, coil_mask : ndarray of bool | None
        Which sensors and coils take part. The others keep their initial
        values (coils: their centres and normals under ``init.pose`` and their
        intensities) and are left out of every sum.
    tol_displacement : float
        Stop when no sensor moves more than this (m) in a sweep; 1 mm in the
        paper.
    max_sweeps : int
        Largest number of sweeps of step 2; 0 fits the sphere only.
    fit_coils : bool
        Run steps 2c and 2d; when False the coils stay where step 1 put them,
        with their initial intensities.
    nm_options : dict | None
        Overrides of the Nelder-Mead options ``xatol``, ``fatol`` (in the
        scaled coordinates described in the module docstring), ``maxiter``,
        ``maxfev``, ``adaptive``; defaults ``NM_DEFAULTS``.

    Returns
    -------
    result : SimplexResult
    """
    M = np.asarray(amplitudes, float)
    sensor_mask, coil_mask = _validate(
        M, sigma, calibrator, init, sensor_mask, coil_mask, tol_displacement, max_sweeps, nm_options
    )
    state = _State.start(M, calibrator, init, sensor_mask, coil_mask, {**NM_DEFAULTS, **(nm_options or {})})
    _fit_sphere(state, init.pose)
    rho_history = [state.rho()]
    displacement_history = []
    status, message = FitStatus.ITERATION_LIMIT, f"max_sweeps ({max_sweeps}) reached before the sensors settled"
    for _ in range(max_sweeps):
        displacement = _sweep_sensors(state)
        displacement_history.append(displacement)
        if fit_coils:
            _sweep_coils(state)
        rho_history.append(state.rho())
        if displacement < tol_displacement:
            status = FitStatus.SETTLED
            message = f"converged: largest sensor displacement {displacement:.3g} m below tol_displacement"
            break
    return _simplex_result(state, init, np.array(rho_history), np.array(displacement_history), status, message)


# --------------------------------------------------------------------------
# The three objectives, negated for minimisation. Each takes the Nelder-Mead
# point ``v`` first (positions in LENGTH_SCALE units, then angles) and the
# data it is fitted to as keywords, bound with functools.partial.


def _sphere_objective(v, *, pose, x, u, weights, coil_positions, coil_moments, scale, data):
    """``-rho`` of eq. (8): the whole calibrator moved rigidly by ``v`` from ``pose``."""
    moved = _sphere_pose(pose, v)
    H = _unit_readings(x, u, weights, moved.apply(coil_positions), moved.rotate(coil_moments))
    return -float(_correlation(data, (scale * H).ravel()))


def _sensor_objective(v, *, r0, theta0, phi0, points, directions, weights, intensities, centers, moments, data):
    """``-F`` of eq. (10): one sensor moved by ``v`` from ``r0`` and turned from ``theta0, phi0``."""
    x, u = _sensor_points(points, directions, r0 + LENGTH_SCALE * v[:3], theta0 + v[3], phi0 + v[4])
    return -float(_correlation(data, intensities * _unit_readings(x, u, weights, centers, moments)))


def _coil_objective(v, *, c0, theta0, phi0, moment, x, u, weights, gains, data):
    """``-F`` of eq. (13): one coil moved by ``v`` from ``c0`` and turned from ``theta0, phi0``."""
    q = moment * spherical_to_unit(theta0 + v[3], phi0 + v[4])
    H = _unit_readings(x, u, weights, (c0 + LENGTH_SCALE * v[:3])[None], q[None])[:, 0]
    return -float(_correlation(data, gains * H))


def _sphere_pose(pose: Pose, v) -> Pose:
    """The calibrator pose after the step ``v`` (translation, chart angles) of step 1."""
    return Pose(pose.rotation @ _sphere_rotation(v[3:]), pose.translation + LENGTH_SCALE * v[:3])


# --------------------------------------------------------------------------
# The state the paper's steps update in place, and the steps themselves.


@dataclass
class _State:
    """Everything steps 1 and 2 update: sensors, coils, and the bookkeeping of Nelder-Mead runs."""

    M: np.ndarray
    calibrator: CalibratorModel
    sensors: SensorArray
    sensors_idx: np.ndarray
    coils_idx: np.ndarray
    positions: np.ndarray
    normals: np.ndarray
    gains: np.ndarray
    intensities: np.ndarray
    centers: np.ndarray
    coil_normals: np.ndarray
    options: dict
    nfev: int = 0
    nm_failures: int = 0

    @classmethod
    def start(cls, M, calibrator, init: Geometry, sensor_mask, coil_mask, options) -> _State:
        return cls(
            M=M, calibrator=calibrator, sensors=init.sensors,
            sensors_idx=np.flatnonzero(sensor_mask), coils_idx=np.flatnonzero(coil_mask),
            positions=init.sensors.positions.copy(), normals=init.sensors.normals.copy(),
            gains=init.sensors.gains.astype(float), intensities=init.intensities.astype(float),
            centers=init.coil_centers(calibrator), coil_normals=init.pose.rotate(calibrator.normals),
            options=options,
        )

    @property
    def data(self) -> np.ndarray:
        """The amplitudes every sum runs over: active sensors by active coils."""
        return self.M[np.ix_(self.sensors_idx, self.coils_idx)]

    def minimise(self, objective, n_angle: int) -> np.ndarray:
        v, nfev, ok = _nelder_mead(objective, 3, n_angle, self.options)
        self.nfev += nfev
        self.nm_failures += not ok
        return v

    def active_sensor_points(self):
        i = self.sensors_idx
        return _sensor_points(self.sensors.points[i], self.sensors.directions[i], self.positions[i], *unit_to_spherical(self.normals[i]))

    def model(self) -> np.ndarray:
        """``S I H`` of the active sensors and coils, shape (n_active_sensors, n_active_coils)."""
        i, k = self.sensors_idx, self.coils_idx
        x, u = self.active_sensor_points()
        q = self.calibrator.moments[k, None] * self.coil_normals[k]
        H = _unit_readings(x, u, self.sensors.weights[i], self.centers[k], q)
        return self.gains[i, None] * self.intensities[None, k] * H

    def rho(self) -> float:
        return float(_correlation(self.data.ravel(), self.model().ravel()))


def _fit_sphere(state: _State, pose: Pose) -> None:
    """Step 1: the sphere's six parameters, relative to the initial pose, by maximising eq. (8)."""
    i, k, cal = state.sensors_idx, state.coils_idx, state.calibrator
    x, u = state.active_sensor_points()
    objective = partial(
        _sphere_objective, pose=pose, x=x, u=u, weights=state.sensors.weights[i],
        coil_positions=cal.positions[k], coil_moments=cal.moments[k, None] * cal.normals[k],
        scale=state.gains[i, None] * state.intensities[None, k], data=state.data.ravel(),
    )
    moved = _sphere_pose(pose, state.minimise(objective, 3))
    state.centers[k] = moved.apply(cal.positions[k])
    state.coil_normals[k] = moved.rotate(cal.normals[k])


def _sweep_sensors(state: _State) -> float:
    """Steps 2a-2b: each sensor against all active coils (eq. 10), then its gain (eq. 12).

    Returns the largest sensor displacement (m) of the sweep.
    """
    k, s = state.coils_idx, state.sensors
    previous = state.positions[state.sensors_idx].copy()
    coils = dict(
        intensities=state.intensities[k], centers=state.centers[k],
        moments=state.calibrator.moments[k, None] * state.coil_normals[k],
    )
    for i in state.sensors_idx:
        theta0, phi0 = unit_to_spherical(state.normals[i])
        shape = dict(points=s.points[i], directions=s.directions[i], weights=s.weights[i])
        r0 = state.positions[i]
        v = state.minimise(partial(_sensor_objective, r0=r0, theta0=theta0, phi0=phi0, **shape, **coils, data=state.M[i, k]), 2)
        state.positions[i] = r0 + LENGTH_SCALE * v[:3]
        state.normals[i] = spherical_to_unit(theta0 + v[3], phi0 + v[4])
        x, u = _sensor_points(shape["points"], shape["directions"], state.positions[i], theta0 + v[3], phi0 + v[4])
        H = _unit_readings(x, u, shape["weights"], coils["centers"], coils["moments"])
        state.gains[i] = _closed_form_scale(state.M[i, k], coils["intensities"] * H)
    return float(np.max(np.linalg.norm(state.positions[state.sensors_idx] - previous, axis=1)))


def _sweep_coils(state: _State) -> None:
    """Steps 2c-2d: each coil against all active sensors (eq. 13), then its intensity (after eq. 14)."""
    i = state.sensors_idx
    x, u = state.active_sensor_points()
    sensors = dict(x=x, u=u, weights=state.sensors.weights[i], gains=state.gains[i])
    for k in state.coils_idx:
        theta0, phi0 = unit_to_spherical(state.coil_normals[k])
        c0, moment = state.centers[k], state.calibrator.moments[k]
        v = state.minimise(partial(_coil_objective, c0=c0, theta0=theta0, phi0=phi0, moment=moment, **sensors, data=state.M[i, k]), 2)
        state.centers[k] = c0 + LENGTH_SCALE * v[:3]
        state.coil_normals[k] = spherical_to_unit(theta0 + v[3], phi0 + v[4])
        q = moment * state.coil_normals[k]
        H = _unit_readings(x, u, sensors["weights"], state.centers[k][None], q[None])[:, 0]
        state.intensities[k] = _closed_form_scale(state.M[i, k], sensors["gains"] * H)


def _simplex_result(state: _State, init: Geometry, rho_history, displacement_history, status, message) -> SimplexResult:
    """The paper's output with its diagnostics; the pose is the Kabsch fit of the coils onto their fitted centres."""
    i, k = state.sensors_idx, state.coils_idx
    predicted_active = state.model()
    predicted = np.zeros_like(state.M)
    predicted[np.ix_(i, k)] = predicted_active
    sensor_corr = np.full(len(state.M), np.nan)
    sensor_corr[i] = _correlation(state.data, predicted_active)
    coil_corr = np.full(state.M.shape[1], np.nan)
    coil_corr[k] = _correlation(state.data.T, predicted_active.T)
    R, t = kabsch(state.calibrator.positions[k], state.centers[k])
    rotations = init.sensors.rotations.copy()
    rotations[i] = frame_from_normal(state.normals[i])
    sensors = init.sensors.replace(positions=state.positions, rotations=rotations, gains=state.gains)
    return SimplexResult(
        geometry=replace(init, sensors=sensors, pose=Pose(R, t), intensities=state.intensities),
        coil_centers=state.centers,
        coil_normals=state.coil_normals,
        predicted=predicted,
        rho=float(rho_history[-1]),
        sensor_correlation=sensor_corr,
        coil_correlation=coil_corr,
        rho_history=rho_history,
        displacement_history=displacement_history,
        nm_failures=int(state.nm_failures),
        nit=len(displacement_history),
        nfev=state.nfev,
        status=status,
        message=message,
    )


def fit_simplex(problem: Problem) -> Fit:
    """The paper's algorithm as a :class:`~.fit.Solver`, from the initialisation's pose.

    It gives no uncertainties (NaN), fits no twist and leaves out nothing
    beyond what the data checks left out: the paper has no outlier test.
    """
    p = problem
    res = solve_simplex(p.amplitudes, p.sigma, p.calibrator, p.start, sensor_mask=p.channel_mask, coil_mask=p.coil_mask)
    none = np.full(len(p.channel_mask), np.nan)
    message = res.message + (f"; {res.nm_failures} Nelder-Mead runs hit their iteration limit" if res.nm_failures else "")
    return Fit(
        geometry=res.geometry,
        coil_centers=res.coil_centers,
        coil_normals=res.coil_normals,
        position_sd=none,
        normal_sd=none,
        gain_sd=none,
        twist_sd=none,
        gives_sd=False,
        in_fit=p.channel_mask,
        twist=np.zeros(len(p.channel_mask), bool),
        coil_mask=p.coil_mask,
        misfit_channels={},
        misfit_coils={},
        iterations=res.nit,
        status=res.status,
        message=message,
    )
