"""Joint weighted least squares over all sensors and coil intensities (Levenberg-Marquardt).

Room of the house: the joint solver. :func:`solve_lm` is the iteration (as
``trf`` is to ``least_squares``); :func:`fit_lm` is the :class:`~.fit.Solver`
the calibration calls, which decides which twists the data determine, gives
misfit channels a second start and leaves out what the model cannot explain.

Each residual ``(M[i, k] - model[i, k]) / sigma[i, k]`` depends on the seven
parameters of sensor ``i`` (position, three rotations of its frame, log-gain;
the twist about the normal is held where the data do not determine it),
on a planar gradiometer's three imbalance terms where they are fitted,
and on the intensity of coil ``k``. The normal matrix is therefore block-arrow
shaped: one small block per sensor and one dense block for the intensities.
Each step eliminates the sensor blocks (Schur complement) and solves only the
intensity system, so a step costs O(n_sensors) rather than O(n_sensors^3).
With the intensities held the sensors share nothing, and each one takes or
refuses its own step with its own damping (:func:`_solve_separately`).

Gauge. Readings are unchanged by a rigid motion of sensors and calibrator
together, and by scaling every gain by ``s`` and every intensity by ``1/s``.
The solver removes both: the calibrator pose is held at the reference it is
given, and the log-intensities of the fitted coils keep their mean (the
calibrator's moments are trusted on average). :func:`megcal_core.calibrate`
then moves the result into the helmet frame.

Orientation and gain are updated on the manifold (``R <- R exp([delta]_x)``,
``gain <- gain exp(delta)``), so gains stay positive and no spherical-angle
singularity exists.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial

import numpy as np

from .._validate import _check_option
from ..forward import CoilFields
from ..frames import rotation_between, rotvec_to_matrix
from ..initial import sensor_starts
from ..model import CalibratorModel, Geometry, predict
from ..quality import misfit_channels, misfit_coils
from .fit import Fit, FitStatus, Problem, sensor_parameters


@dataclass(frozen=True)
class LMResult:
    """Outcome of :func:`solve_lm`.

    Attributes
    ----------
    geometry : Geometry
        The solution, in the gauge of the initial calibrator pose.
    sensor_covariance : ndarray, shape (n_sensors, 7, 7)
        Covariance of each sensor's tangent parameters ``(dr_x, dr_y, dr_z,
        rotation about ex, ey, ez, d log gain)``; NaN for sensors left out of
        the fit; the twist entry is meaningless where it is not observable.
    log_intensity_covariance : ndarray, shape (n_coils, n_coils)
    residual : ndarray, shape (n_sensors, n_coils)
        Whitened residuals ``(M - model) / sigma``; zero where masked.
    chi2 : float
        Sum of squared whitened residuals over the fitted data.
    dof : int
        Fitted residuals minus free parameters.
    nit : int
        Accepted steps.
    nfev : int
        Model evaluations.
    status : FitStatus
        ``STEP``, ``COST``, ``STALLED`` (no step decreases the cost: a minimum
        to rounding) or ``ITERATION_LIMIT``.
    message : str
    twist : ndarray of bool, shape (n_sensors,)
        Sensors whose twist about the normal was fitted.
    imbalance : ndarray of bool, shape (n_sensors, 3)
        Imbalance terms fitted; where any is, ``sensor_covariance`` has ten
        parameters, the last three the imbalance (MaxFilter's units).
    """

    geometry: Geometry
    sensor_covariance: np.ndarray
    log_intensity_covariance: np.ndarray
    residual: np.ndarray
    chi2: float
    dof: int
    nit: int
    nfev: int
    status: FitStatus
    message: str
    twist: np.ndarray
    imbalance: np.ndarray

    @property
    def chi2_per_dof(self) -> float:
        return self.chi2 / max(self.dof, 1)


def _intensity_basis(coil_mask, fit_intensities):
    """Columns span log-intensity changes of fitted coils with zero sum."""
    active = np.flatnonzero(coil_mask)
    K = len(coil_mask)
    if not fit_intensities or len(active) < 2:
        return np.zeros((K, 0))
    # orthonormal basis of the zero-sum subspace of the active coils
    Q, _ = np.linalg.qr(np.eye(len(active)) - 1.0 / len(active))
    basis = np.zeros((K, len(active) - 1))
    basis[active] = Q[:, : len(active) - 1]
    return basis


def _robust_weights(e, loss, f_scale):
    if loss == "linear":
        return np.ones_like(e)
    a = np.abs(e) / f_scale
    if loss == "huber":
        return np.where(a <= 1, 1.0, 1.0 / np.maximum(a, 1e-300))
    return 1.0 / (1.0 + a**2)  # cauchy


def _robust_cost_rows(e, loss, f_scale):
    """Each sensor's robust cost: the sum over its row of whitened residuals."""
    if loss == "linear":
        return np.sum(e**2, axis=-1)
    a2 = (e / f_scale) ** 2
    if loss == "huber":
        a = np.sqrt(a2)
        return f_scale**2 * np.sum(np.where(a <= 1, a2, 2 * a - 1), axis=-1)
    return f_scale**2 * np.sum(np.log1p(a2), axis=-1)


def _robust_cost(e, loss, f_scale):
    return float(np.sum(_robust_cost_rows(e, loss, f_scale)))


LOSSES = ("linear", "huber", "cauchy")
TWIST = 5  # the parameter of the rotation about the normal
IMBALANCE = slice(7, 10)  # the imbalance terms, where any is fitted
F_SCALE = 3.0  # whitened residual (sd) where the robust losses leave the quadratic
RESTART_OFFSET = 0.003  # m: a second start's step from the nominal position, the scale of a cooldown's shifts
MAX_COIL_ROUNDS = 4  # rounds of leaving out coils, the worst alone each with fresh starts, all still accused in the last


def _no_imbalance(n):
    return np.zeros((n, 3), bool)


def _jacobian_columns(fields, twist, imbalance=None):
    """Per sensor and coil, the derivative with respect to the tangent parameters.

    The twist column is zero for sensors that cannot see a twist. The three
    imbalance columns are there only where some term is fitted (ten
    parameters), zero for the terms held.
    """
    d_rotation = fields.d_rotation * np.stack([np.ones_like(twist), np.ones_like(twist), twist], axis=-1)[:, None, :]
    columns = [fields.d_position, d_rotation, fields.value[..., None]]
    if imbalance is not None and imbalance.any():
        columns.append(fields.d_imbalance * imbalance[:, None, :])
    return np.concatenate(columns, axis=-1)


def _normal_blocks(J, y, r, sw, basis):
    Jw = J * sw[..., None]
    U = Jw.transpose(0, 2, 1) @ J
    W = (Jw * y[..., None]).transpose(0, 2, 1) @ basis
    V = basis.T @ (np.sum(sw * y * y, axis=0)[:, None] * basis)
    g_s = np.sum(Jw * r[..., None], axis=1)
    g_z = basis.T @ np.sum(sw * y * r, axis=0)
    return U, W, V, g_s, g_z


def _regularise(U, sensor_mask, twist, imbalance=None):
    """Keep sensor blocks invertible.

    Identity for sensors out of the fit and for unobservable twists and held
    imbalance terms (their steps are then exactly zero), and a tiny ridge otherwise.
    """
    p = U.shape[-1]
    scale = np.trace(U, axis1=1, axis2=2) / p
    ridge = 1e-12 * np.where(scale > 0, scale, 1.0)
    U = U + ridge[:, None, None] * np.eye(p)
    U[~twist, TWIST, TWIST] = 1.0
    if p > IMBALANCE.start:
        for j in range(3):
            U[~imbalance[:, j], IMBALANCE.start + j, IMBALANCE.start + j] = 1.0
    U[~sensor_mask] = np.eye(p)
    return U


def _schur_solve(U, W, V, g_s, g_z):
    # one batched solve for both right-hand sides: the per-matrix overhead dominates at 7x7
    Uinv_gW = np.linalg.solve(U, np.concatenate([g_s[..., None], W], axis=2))
    Uinv_g, Uinv_W = Uinv_gW[..., 0], Uinv_gW[..., 1:]
    Wt = W.reshape(W.shape[0] * W.shape[1], W.shape[2]).T  # explicit shape: m may be 0
    S = V - Wt @ Uinv_W.reshape(Wt.shape[::-1])
    rhs = g_z - Wt @ Uinv_g.reshape(-1)
    dz = np.linalg.solve(S, rhs) if S.size else np.zeros(0)
    ds = Uinv_g - Uinv_W @ dz
    return ds, dz


def schur_covariance(U, W, V):
    """Diagonal sensor blocks and intensity block of the inverse of the block-arrow matrix.

    Parameters
    ----------
    U : ndarray, shape (n_sensors, p, p)
    W : ndarray, shape (n_sensors, p, m)
    V : ndarray, shape (m, m)

    Returns
    -------
    sensor_blocks : ndarray, shape (n_sensors, p, p)
    global_block : ndarray, shape (m, m)
    """
    Uinv = np.linalg.inv(U)
    Uinv_W = Uinv @ W
    Wt = W.reshape(W.shape[0] * W.shape[1], W.shape[2]).T  # explicit shape: m may be 0
    S = V - Wt @ Uinv_W.reshape(Wt.shape[::-1])
    Sinv = np.linalg.inv(S) if S.size else S
    blocks = Uinv + (Uinv_W @ Sinv) @ Uinv_W.transpose(0, 2, 1)
    return blocks, Sinv


def _apply_step(geometry, ds, dz, basis, sensor_mask):
    sensors = _moved(geometry.sensors, np.where(sensor_mask[:, None], ds, 0.0))
    intensities = geometry.intensities * np.exp(basis @ dz)
    return replace(geometry, sensors=sensors, intensities=intensities)


def _moved(sensors, ds):
    """The sensors after a tangent step: on the manifold for frame and gain, linear in the imbalance."""
    changes = dict(
        positions=sensors.positions + ds[:, :3],
        rotations=sensors.rotations @ rotvec_to_matrix(ds[:, 3:6]),
        gains=sensors.gains * np.exp(ds[:, 6]),
    )
    if ds.shape[1] > IMBALANCE.start:
        changes["imbalance"] = sensors.imbalance + ds[:, IMBALANCE]
    return sensors.replace(**changes)


def _limit_step(ds, max_translation, max_rotation):
    """Shrink each sensor's step to at most the given translation (m) and rotation (rad)."""
    dr = np.linalg.norm(ds[:, :3], axis=1)
    dw = np.linalg.norm(ds[:, 3:6], axis=1)
    scale = np.minimum(1.0, np.minimum(max_translation / np.maximum(dr, 1e-300), max_rotation / np.maximum(dw, 1e-300)))
    return ds * scale[:, None]


def solve_lm(
    amplitudes,
    sigma,
    calibrator: CalibratorModel,
    init: Geometry,
    *,
    sensor_mask=None,
    coil_mask=None,
    fit_intensities: bool = True,
    twist=None,
    imbalance=None,
    loss: str = "linear",
    f_scale: float = F_SCALE,
    max_iterations: int = 100,
    xtol: float = 1e-10,
    ftol: float = 1e-12,
    stol: float = 1e-3,
    ctol: float = 1e-2,
    max_translation: float = 5e-3,
    max_rotation: float = 0.1,
) -> LMResult:
    """Fit every sensor's geometry and gain, and the coil intensities, jointly.

    Parameters
    ----------
    amplitudes : ndarray, shape (n_sensors, n_coils)
        Lock-in amplitudes (T).
    sigma : ndarray, shape (n_sensors, n_coils)
        Their standard errors (T).
    calibrator : CalibratorModel
    init : Geometry
        Starting point; its calibrator pose fixes the gauge and is not changed.
    sensor_mask, coil_mask : ndarray of bool | None
        Which sensors and coils take part; the others keep their initial values.
    fit_intensities : bool
        Fit the coil intensities (with their mean log held fixed).
    twist : ndarray of bool, shape (n_sensors,) | None
        Sensors whose twist about the normal is fitted; by default those whose
        shape is built to see it (``init.sensors.twist``).
    imbalance : ndarray of bool, shape (n_sensors, 3) | None
        Imbalance terms fitted (planar gradiometers only); by default none.
    loss : {"linear", "huber", "cauchy"}
        Applied to whitened residuals by iterative reweighting; ``f_scale`` is
        the whitened residual where it departs from least squares.
    max_iterations : int
    xtol : float
        Stop when no sensor moves more than this (m) in a step.
    ftol : float
        Stop when the relative cost decrease falls below this.
    stol : float
        Stop when no sensor moves by more than this many of its standard
        deviations in a step (the step's length in the metric of the sensor's
        Fisher information). Robust reweighting of channels the model cannot
        explain converges only linearly, by ever smaller steps that change
        nothing the data can tell; this ends that crawl.
    ctol : float
        Stop when a step lowers the cost (chi2 for the linear loss, the robust
        cost otherwise; each sensor's own when the intensities are held) by
        less than this, what a tenth of an sd along one parameter changes a
        chi2 by. Under robust reweighting a weak parameter can crawl by 0.05 sd
        a step, each worth 0.005 (a circular coil's twist in MNE's six-point
        rule, 100 steps).
    max_translation, max_rotation : float
        Largest position (m) and rotation (rad) change of one sensor in one
        step; bounds the step where the model is far from linear.

    Returns
    -------
    result : LMResult
    """
    _check_option("loss", loss, LOSSES)
    M = np.asarray(amplitudes, float)
    N, K = M.shape
    sensor_mask = np.ones(N, bool) if sensor_mask is None else np.asarray(sensor_mask, bool)
    coil_mask = np.ones(K, bool) if coil_mask is None else np.asarray(coil_mask, bool)
    data_mask = sensor_mask[:, None] & coil_mask[None, :]
    inv_sigma = np.where(data_mask, 1.0 / np.where(data_mask, sigma, 1.0), 0.0)
    twist = init.sensors.twist if twist is None else np.asarray(twist, bool)
    imbalance = _no_imbalance(N) if imbalance is None else np.asarray(imbalance, bool) & init.sensors.imbalanced[:, None]
    basis = _intensity_basis(coil_mask, fit_intensities)
    limits = (max_translation, max_rotation)
    if basis.shape[1] == 0:  # nothing shared: every sensor is its own problem
        geometry, fields, e, stop = _solve_separately(
            M, inv_sigma, calibrator, init, sensor_mask, (twist, imbalance), (loss, f_scale), limits,
            (xtol, ftol, stol, ctol), max_iterations,
        )
        return _lm_result(
            geometry, calibrator, sigma, fields, e, data_mask, (twist, imbalance), basis, loss, f_scale,
            (sensor_mask, coil_mask, fit_intensities), stop,
        )
    geometry = init
    fields, e = _evaluate_rows(geometry, calibrator, M, inv_sigma)
    nfev, nit, lam = 1, 0, 1e-3
    status, message = FitStatus.ITERATION_LIMIT, f"iteration limit ({max_iterations}) reached"
    for _ in range(max_iterations):
        rw = _robust_weights(e, loss, f_scale)
        cost = _robust_cost(e, loss, f_scale)
        sw = rw * inv_sigma**2
        J = _jacobian_columns(fields, twist, imbalance)
        U, W, V, g_s, g_z = _normal_blocks(J, fields.value, M - fields.value, sw, basis)
        U = _regularise(U, sensor_mask, twist, imbalance)
        step_of = partial(_step, geometry, (U, W, V, g_s, g_z), basis, sensor_mask, limits)
        while True:  # raise the damping until a step decreases the cost, or give up
            ds, trial = step_of(lam)
            trial_fields, trial_e = _evaluate_rows(trial, calibrator, M, inv_sigma)
            nfev += 1
            trial_cost = _robust_cost(trial_e, loss, f_scale)
            if trial_cost <= cost or lam > 1e12:
                break
            lam *= 4.0
        if trial_cost > cost:
            status, message = FitStatus.STALLED, "no step decreases the cost"
            break
        geometry, fields, e = trial, trial_fields, trial_e
        nit += 1
        lam = max(lam / 3.0, 1e-12)
        step = float(np.max(np.linalg.norm(ds[:, :3], axis=1), initial=0.0))
        if step < xtol or np.max(_step_in_sd(ds, U), initial=0.0) < stol:
            status, message = FitStatus.STEP, "converged: sensor steps below xtol, or below stol standard deviations"
            break
        if cost - trial_cost <= max(ftol * cost, ctol):
            status, message = FitStatus.COST, "converged: cost decrease below ftol (relative) or ctol (chi2)"
            break

    return _lm_result(
        geometry, calibrator, sigma, fields, e, data_mask, (twist, imbalance), basis, loss, f_scale,
        (sensor_mask, coil_mask, fit_intensities), (nit, nfev, status, message),
    )


def _solve_separately(M, inv_sigma, calibrator, init, sensor_mask, free, robust, limits, tolerances, max_iterations):
    """Levenberg-Marquardt for sensors that share no parameter, each with its own damping.

    With the intensities held, a sensor's residuals depend on its own
    parameters alone, so each sensor accepts or rejects its own step and
    keeps its own damping: a few sensors far from their minimum (a nonlinear
    start) no longer keep the damping high, and the step short, for all the
    others. A sensor that has converged is no longer evaluated.

    Returns the geometry, the model with its Jacobian and the whitened
    residuals there (every sensor), and ``(nit, nfev, status, message)``.
    """
    loss, f_scale = robust
    (twist, imbalance), (xtol, ftol, stol, ctol) = free, tolerances
    geometry, N = init, len(init.sensors)
    fields, e = _evaluate_rows(geometry, calibrator, M, inv_sigma)
    lam, active, stalled = np.full(N, 1e-3), sensor_mask.copy(), np.zeros(N, bool)
    nit, nfev = 0, 1
    for _ in range(max_iterations):
        if not active.any():
            break
        sub = active.copy()  # the sensors still moving; ``active`` is updated below
        J = _jacobian_columns(_rows(fields, sub), twist[sub], imbalance[sub])
        sw = _robust_weights(e[sub], loss, f_scale) * inv_sigma[sub] ** 2
        Jw = J * sw[..., None]
        U = _regularise(Jw.transpose(0, 2, 1) @ J, np.ones(sub.sum(), bool), twist[sub], imbalance[sub])
        Ul = U + lam[sub, None, None] * np.einsum("npp->np", U)[..., None] * np.eye(U.shape[-1])
        g = np.sum(Jw * (M[sub] - fields.value[sub])[..., None], axis=1)
        ds = _limit_step(np.linalg.solve(Ul, g[..., None])[..., 0], *limits)
        trial = _moved(geometry.sensors.subset(sub), ds)
        trial_fields, trial_e = _evaluate_rows(replace(geometry, sensors=trial), calibrator, M[sub], inv_sigma[sub])
        nfev += 1
        cost, trial_cost = _robust_cost_rows(e[sub], loss, f_scale), _robust_cost_rows(trial_e, loss, f_scale)
        better = trial_cost <= cost
        idx = np.flatnonzero(sub)
        geometry, fields, e = _accept_rows(geometry, fields, e, idx[better], trial, trial_fields, trial_e, better)
        nit += int(better.any())
        lam[idx] = np.where(better, np.maximum(lam[idx] / 3.0, 1e-12), lam[idx] * 4.0)
        small = (np.linalg.norm(ds[:, :3], axis=1) < xtol) | (cost - trial_cost <= np.maximum(ftol * cost, ctol)) | (_step_in_sd(ds, U) < stol)
        stalled[idx] = ~better & (lam[idx] > 1e12)
        active[idx] = ~((better & small) | stalled[idx])
    if active.any():
        return geometry, fields, e, (nit, nfev, FitStatus.ITERATION_LIMIT, f"iteration limit ({max_iterations}) reached")
    if stalled.any():
        return geometry, fields, e, (nit, nfev, FitStatus.STALLED, f"{int(stalled.sum())} sensors: no step decreases the cost")
    return geometry, fields, e, (nit, nfev, FitStatus.STEP, "converged: every sensor's step or cost decrease below tolerance")


def _step_in_sd(ds, U):
    """Each sensor's step in units of its standard deviation: ``sqrt(ds^T U ds)`` with ``U`` its Fisher block."""
    return np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", ds, U, ds), 0.0))


def _evaluate_rows(geometry, calibrator, M, inv_sigma):
    """The model with its Jacobian and the whitened residuals of ``geometry``'s sensors."""
    fields = predict(geometry, calibrator, jacobian=True)
    return fields, (M - fields.value) * inv_sigma


FITTED_ROWS = ("value", "d_position", "d_rotation", "d_imbalance")  # what the separate fits read of the model
SENSOR_ROWS = ("positions", "rotations", "gains", "imbalance")  # and change of the sensors


def _rows(fields, rows):
    return CoilFields(**{k: _take(getattr(fields, k), rows) for k in FITTED_ROWS})


def _take(a, rows):
    return None if a is None else a[rows]


def _accept_rows(geometry, fields, e, idx, trial, trial_fields, trial_e, better):
    """``geometry``, ``fields`` and ``e`` with the rows ``idx`` taken from the trial's rows ``better``."""
    sensors = geometry.sensors
    changed = {k: getattr(sensors, k).copy() for k in SENSOR_ROWS}
    for k in SENSOR_ROWS:
        changed[k][idx] = getattr(trial, k)[better]
    model = {k: _take(getattr(fields, k), slice(None)) for k in FITTED_ROWS}
    for k in FITTED_ROWS:
        if model[k] is not None:
            model[k] = model[k].copy()
            model[k][idx] = getattr(trial_fields, k)[better]
    e = e.copy()
    e[idx] = trial_e[better]
    return replace(geometry, sensors=sensors.replace(**changed)), CoilFields(**model), e


def _step(geometry, blocks, basis, sensor_mask, limits, lam):
    """The Levenberg-Marquardt step at damping ``lam``: the tangent step and the geometry it leads to."""
    U, W, V, g_s, g_z = blocks
    Ul = U + lam * np.einsum("npp->np", U)[..., None] * np.eye(U.shape[-1])
    Vl = V + lam * np.diag(np.diag(V))
    ds, dz = _schur_solve(Ul, W, Vl, g_s, g_z)
    ds = _limit_step(ds, *limits)
    return ds, _apply_step(geometry, ds, dz, basis, sensor_mask)


def _lm_result(geometry, calibrator, sigma, fields, e, data_mask, free, basis, loss, f_scale, masks, stop) -> LMResult:
    """Covariance, chi2 and degrees of freedom at the solution."""
    sensor_mask, coil_mask, fit_intensities = masks
    twist, imbalance = free
    weights = _robust_weights(e, loss, f_scale)
    blocks, log_intensity_cov = covariance(
        geometry, calibrator, sigma, sensor_mask=sensor_mask, coil_mask=coil_mask,
        fit_intensities=fit_intensities, weights=weights, fields=fields, twist=twist, imbalance=imbalance,
    )
    chi2 = float(np.sum((e * data_mask) ** 2))
    n_params = int(np.sum(sensor_parameters(twist[sensor_mask], imbalance[sensor_mask]))) + basis.shape[1]
    dof = int(data_mask.sum()) - n_params
    # never report less uncertainty than the noise implies; inflate when the model fits worse
    blocks = blocks * max(1.0, chi2 / max(dof, 1))
    nit, nfev, status, message = stop
    return LMResult(
        geometry=geometry,
        sensor_covariance=blocks,
        log_intensity_covariance=log_intensity_cov,
        residual=e * data_mask,
        chi2=chi2,
        dof=dof,
        nit=nit,
        nfev=nfev,
        status=status,
        message=message,
        twist=twist,
        imbalance=imbalance,
    )


def covariance(
    geometry: Geometry,
    calibrator: CalibratorModel,
    sigma,
    *,
    sensor_mask=None,
    coil_mask=None,
    fit_intensities: bool = True,
    weights=None,
    fields=None,
    twist=None,
    imbalance=None,
):
    """Covariance of the sensor parameters and log-intensities in the solver's gauge.

    The inverse of the Fisher information ``J^T W J`` at ``geometry``: at the
    solution, the estimate's covariance; at the truth, the Cramer-Rao bound.

    Parameters
    ----------
    geometry : Geometry
    calibrator : CalibratorModel
    sigma : ndarray, shape (n_sensors, n_coils)
        Standard errors of the amplitudes (T).
    sensor_mask, coil_mask : ndarray of bool | None
    fit_intensities : bool
    weights : ndarray, shape (n_sensors, n_coils) | None
        Extra per-residual weights (robust reweighting).
    fields : CoilFields | None
        The model at ``geometry`` with its Jacobian, if already computed.
    twist : ndarray of bool | None
        Sensors whose twist is a parameter; by default ``geometry.sensors.twist``.
    imbalance : ndarray of bool, shape (n_sensors, 3) | None
        Imbalance terms that are parameters; by default none.

    Returns
    -------
    sensor_blocks : ndarray, shape (n_sensors, n_params, n_params)
        NaN for sensors out of the fit.
    log_intensity_covariance : ndarray, shape (n_coils, n_coils)
    """
    N, K = np.shape(sigma)
    sensor_mask = np.ones(N, bool) if sensor_mask is None else np.asarray(sensor_mask, bool)
    coil_mask = np.ones(K, bool) if coil_mask is None else np.asarray(coil_mask, bool)
    data_mask = sensor_mask[:, None] & coil_mask[None, :]
    sw = np.where(data_mask, 1.0 / np.where(data_mask, np.asarray(sigma, float), 1.0) ** 2, 0.0)
    if weights is not None:
        sw = sw * weights
    if fields is None:
        fields = predict(geometry, calibrator, jacobian=True)
    basis = _intensity_basis(coil_mask, fit_intensities)
    twist = geometry.sensors.twist if twist is None else np.asarray(twist, bool)
    imbalance = _no_imbalance(N) if imbalance is None else np.asarray(imbalance, bool) & geometry.sensors.imbalanced[:, None]
    J = _jacobian_columns(fields, twist, imbalance)
    U, W, V, _, _ = _normal_blocks(J, fields.value, np.zeros_like(fields.value), sw, basis)
    blocks, Sinv = schur_covariance(_regularise(U, sensor_mask, twist, imbalance), W, V)
    blocks[~sensor_mask] = np.nan
    return blocks, basis @ Sinv @ basis.T


def standard_deviations(sensor_blocks, gains):
    """Per-sensor position sd (m), normal sd (rad) and gain sd from covariance blocks.

    The position sd is the root of the trace of the 3x3 position block, the
    RMS length of the position error; likewise the normal sd is the RMS angle
    between true and estimated normal, from the rotations about ``ex`` and
    ``ey`` (a twist about the normal leaves it in place).
    """
    C = np.asarray(sensor_blocks)
    position = _root(np.trace(C[:, :3, :3], axis1=1, axis2=2))
    normal = _root(C[:, 3, 3] + C[:, 4, 4])
    gain = np.asarray(gains) * _root(C[:, 6, 6])
    return position, normal, gain


def _root(variance):
    """Square root of variances; NaN where a variance is not positive (the data leave it undetermined)."""
    v = np.asarray(variance, float)
    return np.sqrt(np.where(v > 0, v, np.nan))


def observable_twist(
    geometry: Geometry, calibrator: CalibratorModel, sigma, *, sensor_mask, coil_mask, max_sd: float, free_axisymmetric: bool = True
):
    """Which sensors' twist about the normal the data determine, from the Fisher information.

    Every sensor's twist is made a parameter, and its standard deviation is
    read from the inverse of the Fisher information at ``geometry`` (with
    every other parameter of the sensor and the intensities free). A twist
    is fitted where that sd is at most ``max_sd``; on an axisymmetric sensor
    (:attr:`~megcal_core.sensors.SensorArray.axisymmetric`) only when
    ``free_axisymmetric``. A point magnetometer's reading does not change with its twist at all
    (infinite sd); a planar gradiometer's changes to first order; an extended
    magnetometer (MNE's accurate square of coil 3024) in between, depending on
    how close the coils come.

    MNE describes a circular coil (CTF, KIT, Magnes) by its centre and six
    points 60 degrees apart, a rule that sees a twist within ~2 cm of a coil.
    A simulation with that rule has one; a real circle has none. Freed far
    from the solution, such a twist wandered 10 degrees while the sensor came
    home, and crawled back at 0.2 degrees a step to the iteration limit
    (CTF275, a coil 18 mm away), so :func:`fit_lm` frees it only at the joint
    solution, from its nominal twist.

    Returns
    -------
    twist : ndarray of bool, shape (n_sensors,)
    twist_sd : ndarray, shape (n_sensors,)
        The sd (rad) the data would give each twist; NaN outside ``sensor_mask``.
    """
    every = np.ones(len(geometry.sensors), bool)
    fields = predict(geometry, calibrator, jacobian=True)
    blocks, _ = covariance(
        geometry, calibrator, sigma, sensor_mask=sensor_mask, coil_mask=coil_mask, twist=every, fields=fields
    )
    variance = blocks[:, TWIST, TWIST]
    # the twist's information with everything else known: zero for a reading blind to it, and a
    # bound the marginal sd cannot beat, so that an ill-posed inverse cannot make a twist look seen
    data = (np.asarray(sensor_mask, bool)[:, None] & np.asarray(coil_mask, bool)[None, :]).astype(float)
    weight = data / np.where(data > 0, np.asarray(sigma, float), 1.0) ** 2
    own = np.sum(weight * _jacobian_columns(fields, every)[..., TWIST] ** 2, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        sd = np.where(variance > 0, np.sqrt(np.abs(variance)), np.inf)
        seen = (sd <= max_sd) & (1.0 / np.sqrt(own) <= max_sd) & (sd * np.sqrt(own) >= 1 - 1e-9)
    if not free_axisymmetric:
        seen &= ~geometry.sensors.axisymmetric
    return np.asarray(sensor_mask, bool) & seen, np.where(sensor_mask, sd, np.nan)


MAX_IMBALANCE_SD = 3e-3  # MaxFilter's units, half a 1% imbalance: a term known worse is held at 0 (see observable_imbalance)


def observable_imbalance(
    geometry: Geometry, calibrator: CalibratorModel, sigma, candidate, *, sensor_mask, coil_mask, twist,
    max_sd: float = MAX_IMBALANCE_SD,
):
    """Which imbalance terms the data determine, from the Fisher information.

    Every ``candidate`` term is made a parameter beside the sensor's geometry,
    gain and ``twist``, and the intensities. A term is fitted where its sd
    is at most ``max_sd`` (a typical imbalance is 6e-4 to 6e-3, MaxFilter's
    units: 0.1-1% of one pickup loop's response to a homogeneous field) and
    where its information with everything else known is not mostly shared
    with the other parameters (the marginal sd is then ill-posed).

    Returns
    -------
    imbalance : ndarray of bool, shape (n_sensors, 3)
    imbalance_sd : ndarray, shape (n_sensors, 3)
        The sd each candidate term would have; NaN elsewhere.
    """
    candidate = np.asarray(candidate, bool) & np.asarray(sensor_mask, bool)[:, None]
    if not candidate.any():
        return candidate, np.full(candidate.shape, np.nan)
    fields = predict(geometry, calibrator, jacobian=True)
    blocks, _ = covariance(
        geometry, calibrator, sigma, sensor_mask=sensor_mask, coil_mask=coil_mask, fields=fields,
        twist=twist, imbalance=candidate,
    )
    variance = np.diagonal(blocks[:, IMBALANCE, IMBALANCE], axis1=1, axis2=2)
    data = (np.asarray(sensor_mask, bool)[:, None] & np.asarray(coil_mask, bool)[None, :]).astype(float)
    weight = data / np.where(data > 0, np.asarray(sigma, float), 1.0) ** 2
    own = np.einsum("nk,nkj->nj", weight, fields.d_imbalance**2)
    with np.errstate(invalid="ignore", divide="ignore"):
        sd = np.where(variance > 0, np.sqrt(np.abs(variance)), np.inf)
        seen = candidate & (sd <= max_sd) & (sd * np.sqrt(own) >= 1 - 1e-9)
    return seen, np.where(candidate, sd, np.nan)


def fit_lm(problem: Problem) -> Fit:
    """The joint fit as a :class:`~.fit.Solver`: starts, misfits, restarts, and the twists the data see.

    1. each sensor starts at the best candidate of a scan around its nominal
       geometry (:func:`megcal_core.initial.sensor_starts`), and is fitted
       alone at the start's intensities, with its own damping; there the
       Fisher information frees the twists the data see (an axisymmetric
       sensor's only in step 3), and channels still unexplained get second
       starts, their nominal geometry among them (:func:`_refine_alone`);
    2. a first joint fit with those twists free; coils whose outliers
       spread over many channels are left out one at a time, the worst first,
       and steps 1-2 done again without it (``MAX_COIL_ROUNDS`` rounds, the
       last leaving out every coil still accused);
       channels the fit cannot explain get a second start
       (:func:`_restart_misfits`);
    3. at the joint solution the Fisher information decides again which
       twists the data determine (:func:`observable_twist`, limit
       ``problem.limits.max_twist_sd``); if that differs, the fit goes on from
       there with those twists free and the others nominal. Freeing a twist
       only near the solution keeps a weakly coupled angle from absorbing the
       start's tilt errors and wandering into another basin (MNE's rule of
       a circle repeats every 60 degrees: those twists are freed here and
       not in step 1; a square magnetometer's, which repeats every 90, is
       freed in step 1, and a quarter turn off is the same sensor, which the
       helmet frame turns back: ``SensorArray.twists_nearest``). A channel the
       fit then cannot explain, whose twist is held but seen to
       ``problem.limits.max_misfit_twist_sd``, has it freed too, and the freed fit is
       kept if fewer channels misfit: a held twist assumes the few degrees a
       mounting holds, and a larger one contradicts it;
    4. channels still unexplained are left out of a last fit, unless they are
       so many that they accuse the model (then the chi2 gate says so).
    """
    p = problem
    M, S, cal, limits = p.amplitudes, p.sigma, p.calibrator, p.limits
    channel_mask, coil_mask = p.channel_mask, p.coil_mask.copy()
    nominal = p.start.sensors
    twist, imbalance, solve, result = _first_fit(problem, coil_mask)
    bad_coils: dict[int, str] = {}
    for round_ in range(MAX_COIL_ROUNDS):
        bad = misfit_coils(result.residual, channel_mask, coil_mask, limits)
        if not bad:
            break
        # the worst alone, and every sensor started again without it: its field drags the
        # sensors' starts and spreads outliers over the coils beside it (a coil 2 mm from its
        # place took five sound ones out with it, and a sound channel came out turned 88 degrees);
        # in the last round every coil still accused
        worst = max(bad, key=lambda k: np.median(np.abs(result.residual[channel_mask, k])))
        out = list(bad) if round_ == MAX_COIL_ROUNDS - 1 else [worst]
        bad_coils.update({k: bad[k] for k in out})
        coil_mask[out] = False
        twist, imbalance, solve, result = _first_fit(problem, coil_mask)
    result = _restart_misfits(problem, result, solve, coil_mask)
    twist, twist_sd = observable_twist(
        result.geometry, cal, S, sensor_mask=channel_mask, coil_mask=coil_mask, max_sd=limits.max_twist_sd
    )
    if np.any(twist != result.twist):
        solve = partial(solve_lm, M, S, cal, twist=twist, imbalance=imbalance, loss=p.loss)
        held = replace(result.geometry, sensors=_nominal_twist(result.geometry.sensors, nominal, ~twist))
        result = solve(held, sensor_mask=channel_mask, coil_mask=coil_mask)
    misfit = _misfits(p, result.residual, channel_mask, coil_mask, twist, imbalance)
    # a held twist the data contradict: a mounting twist beyond the few degrees that holding it
    # assumes (at 8 degrees, Vectorview magnetometers held nominal misfit at chi2 83-218 over 25)
    contradicted = np.zeros_like(twist)
    contradicted[list(misfit)] = True
    contradicted &= ~twist & (twist_sd <= limits.max_misfit_twist_sd)
    if contradicted.any():
        freed = twist | contradicted
        solve_freed = partial(solve_lm, M, S, cal, twist=freed, imbalance=imbalance, loss=p.loss)
        trial = solve_freed(result.geometry, sensor_mask=channel_mask, coil_mask=coil_mask)
        still = _misfits(p, trial.residual, channel_mask, coil_mask, freed, imbalance)
        if len(still) < len(misfit):
            twist, result, misfit, solve = freed, trial, still, solve_freed
    # what the model cannot explain must not weigh on the rest: leave it out and fit again;
    # misfits at most channels accuse the model instead, and the chi2 gate says so
    in_fit = channel_mask.copy()
    if misfit and len(misfit) <= channel_mask.sum() / 3:
        in_fit[list(misfit)] = False
        result = solve(result.geometry, sensor_mask=in_fit, coil_mask=coil_mask)
    result = _held_twists_considered(p, result, in_fit, coil_mask)
    return _as_fit(result, cal, in_fit, coil_mask, misfit, bad_coils)


def _held_twists_considered(problem: Problem, result: LMResult, in_fit, coil_mask) -> LMResult:
    """The result with each held twist's a-priori sd (``limits.held_twist_sd``) carried into its
    sensor's covariance, the estimates as they are.

    A twist the data see worse than ``limits.max_twist_sd`` is held nominal, but a mounting
    still turns it by a degree or two, and where the data see it at all that error moves the
    sensor's other parameters with it: OPM boxes at ten times the usual signal-to-noise came
    out 1.7-1.8 times their position sd. With ``C`` a sensor's covariance with its twist free,
    ``c`` its twist's column and ``tau`` the a-priori sd, the held fit's covariance plus the
    error the held twist brings (Schmidt's consider covariance, ``K tau^2 K'``) is
    ``C_pp - c c' / C_tt (1 - tau^2 / C_tt)``; the coupling through the intensities is left out.
    An axisymmetric rule's twist is the rule's, not the coil's (:attr:`~.sensors.SensorArray.axisymmetric`).
    """
    p, g = problem, result.geometry
    held = in_fit & ~result.twist & ~g.sensors.axisymmetric
    if not held.any():
        return result
    free = result.twist | held
    # the weights and the chi2 inflation of the result's own covariance (_lm_result)
    weights = _robust_weights(result.residual, p.loss, F_SCALE)
    C, _ = covariance(g, p.calibrator, p.sigma, sensor_mask=in_fit, coil_mask=coil_mask, weights=weights, twist=free,
                      imbalance=result.imbalance)
    C = C[held] * max(1.0, result.chi2 / max(result.dof, 1))
    c, c_tt = C[:, :, TWIST], C[:, TWIST, TWIST]
    considered = C - c[:, :, None] * c[:, None, :] / c_tt[:, None, None] * (1 - p.limits.held_twist_sd**2 / c_tt)[:, None, None]
    considered[:, TWIST, :], considered[:, :, TWIST] = 0.0, 0.0  # the held twist's own entries, as the result has them
    considered[:, TWIST, TWIST] = result.sensor_covariance[held, TWIST, TWIST]
    blocks = result.sensor_covariance.copy()
    blocks[held] = considered
    return replace(result, sensor_covariance=blocks)


def _first_fit(problem: Problem, coil_mask):
    """Steps 1 and 2's first joint fit with these coils: the twists and imbalance terms freed, the
    solver that holds them, and its result."""
    p = problem
    M, S, cal, nominal = p.amplitudes, p.sigma, p.calibrator, p.start.sensors
    starts = sensor_starts(p.scan, M, S, p.start.coil_centers(cal), p.start.coil_moments(cal), coil_mask=coil_mask)
    starts = nominal.replace(positions=starts.positions, rotations=starts.rotations, gains=starts.gains)
    # the scan's linearised start may turn a frame about its normal; a twist held stays nominal
    starts = _nominal_twist(starts, nominal, ~nominal.twist)
    first_guess = replace(p.start, sensors=starts.where(p.channel_mask, nominal))
    first_guess, twist, imbalance = _refine_alone(problem, first_guess, coil_mask)
    solve = partial(solve_lm, M, S, cal, twist=twist, imbalance=imbalance, loss=p.loss)
    return twist, imbalance, solve, solve(first_guess, sensor_mask=p.channel_mask, coil_mask=coil_mask)


def _refine_alone(problem: Problem, start: Geometry, coil_mask):
    """Each sensor fitted alone at the start's intensities, then with the twists its data see.

    Alone, each sensor has its own damping, so a far start comes home in a
    few steps; near home the Fisher information says which twists the data
    determine, and those sensors are refitted with the twist free. The joint
    fit then starts near its minimum with every channel explained: a channel
    held at a twist its data contradict would make the joint fit crawl by
    robust reweighting towards a minimum that explains nothing.

    The planar gradiometers' imbalance terms (``problem.imbalance_terms``)
    are fitted from the start, since a 1% imbalance is a misfit of many
    sigma; those the Fisher information does not determine
    (:func:`observable_imbalance`) are then held at 0.

    Channels still unexplained get a second start (:func:`_restart_misfits`).
    Returns the refined geometry, the twists and the imbalance terms to fit.
    """
    p = problem
    nominal, mask = p.start.sensors, p.channel_mask
    candidate = nominal.imbalanced[:, None] & (np.arange(3) < p.imbalance_terms)
    # least squares, not the robust loss: at the start's pose and intensities every residual may lie
    # far out in the robust loss's linear part, whose reweighting stalls; the joint fit is robust
    solve = partial(solve_lm, p.amplitudes, p.sigma, p.calibrator, sensor_mask=mask, coil_mask=coil_mask)
    # near home is enough here: a channel held at a twist its data see only crawls on
    alone = solve(start, twist=nominal.twist, imbalance=candidate, fit_intensities=False, max_iterations=10)
    seen = dict(sensor_mask=mask, coil_mask=coil_mask)
    twist, _ = observable_twist(alone.geometry, p.calibrator, p.sigma, max_sd=p.limits.max_twist_sd, free_axisymmetric=False, **seen)
    imbalance, _ = observable_imbalance(alone.geometry, p.calibrator, p.sigma, candidate, twist=twist, **seen)
    solve = partial(solve, twist=twist, imbalance=imbalance, fit_intensities=False)
    if np.any(twist != alone.twist) or np.any(imbalance != alone.imbalance):
        sensors = alone.geometry.sensors
        alone = solve(replace(alone.geometry, sensors=sensors.replace(imbalance=np.where(imbalance, sensors.imbalance, 0.0))))
    misfit = _misfits(p, alone.residual, mask, coil_mask, twist, imbalance)
    if len(misfit) > mask.sum() / 3:  # misfits at most channels accuse the start's pose and intensities
        return alone.geometry, twist, imbalance
    # a start in another basin (the scan judges extended coils as points) gets its second start here,
    # where a fit costs one sensor, rather than after a joint fit that it holds back; by least squares
    # (which the start's systematic error cannot stall), then robustly (a channel far from home may
    # have coils it cannot explain yet); each second start is kept only where it fits better
    for loss in dict.fromkeys(("linear", p.loss)):
        alone = _restart_misfits(problem, alone, partial(solve, loss=loss), coil_mask)
    return alone.geometry, twist, imbalance


def _nominal_twist(sensors, nominal, mask):
    """``sensors`` with the frames under ``mask`` turned back to their nominal twist about the normal.

    The frame becomes the nominal one tilted by the smallest rotation that
    takes the nominal normal onto the current one.
    """
    tilt = rotation_between(nominal.normals[mask], sensors.normals[mask])
    rotations = sensors.rotations.copy()
    rotations[mask] = tilt @ nominal.rotations[mask]
    return sensors.replace(rotations=rotations)


def _as_fit(result: LMResult, cal: CalibratorModel, in_fit, coil_mask, misfit, bad_coils) -> Fit:
    g = result.geometry
    position_sd, normal_sd, gain_sd = standard_deviations(result.sensor_covariance, g.sensors.gains)
    twist_sd = np.where(result.twist & in_fit, _root(result.sensor_covariance[:, TWIST, TWIST]), np.nan)
    imbalance = result.imbalance & in_fit[:, None]
    imbalance_sd = np.full(imbalance.shape, np.nan)
    if imbalance.any():
        variance = np.diagonal(result.sensor_covariance[:, IMBALANCE, IMBALANCE], axis1=1, axis2=2)
        imbalance_sd = np.where(imbalance, _root(variance), np.nan)
    return Fit(
        geometry=g,
        coil_centers=g.coil_centers(cal),
        coil_normals=g.pose.rotate(cal.normals),
        position_sd=position_sd,
        normal_sd=normal_sd,
        gain_sd=gain_sd,
        twist_sd=twist_sd,
        gives_sd=True,
        in_fit=in_fit,
        twist=result.twist & in_fit,
        coil_mask=coil_mask,
        misfit_channels=misfit,
        misfit_coils=bad_coils,
        iterations=result.nit,
        status=result.status,
        message=result.message,
        imbalance_fitted=imbalance,
        imbalance_sd=imbalance_sd,
    )


def _misfits(problem: Problem, residual, sensor_mask, coil_mask, twist, imbalance) -> dict[int, str]:
    """:func:`~megcal_core.quality.misfit_channels` by ``problem``'s limits and noise, of a fit with
    these twists and imbalance terms free."""
    return misfit_channels(residual, sensor_mask, coil_mask, sensor_parameters(twist, imbalance), problem.limits, problem.noise_dof)


def _restart_misfits(problem: Problem, result: LMResult, solve, coil_mask) -> LMResult:
    """Give the channels the joint fit cannot explain, or leaves turned as if their data were
    another sensor's (``limits.max_turn``), second starts, and keep one if it fits better.

    A channel whose first start fell in another basin ends with a chi2 far
    above the noise, or, beside coils close to it, in a basin that explains
    its data about as well: an OPM 22 mm from two coils of a 70 mm calibrator
    fitted its twist 75 degrees off at chi2 24.7-25 (its nominal twist's
    basin: 11.5-25.3) and was flagged ``turned``. The starts:

    - a misfit: scanned again, finer and against every coil, and its nominal
      geometry; if still unexplained, its nominal geometry moved
      ``RESTART_OFFSET`` along each axis (a Vectorview gradiometer 16 mm from
      two coils reached chi2 25 from one of those six, 10^4-10^5 from the
      other starts);
    - a turned one: its nominal geometry, and its own fit at its nominal twist.

    Each start is refitted alone, and judged by its chi2 plus its fitted
    twist's against a mounting's (``limits.held_twist_sd``): the data decide
    where they can, the mounting between basins they explain alike (a swapped
    cable's 90 degrees fits its data by far more). The joint fit is redone
    if any channel improved.
    """
    M, S, cal, channel_mask = problem.amplitudes, problem.sigma, problem.calibrator, problem.channel_mask
    g, nominal = result.geometry, problem.start.sensors
    sensors = g.sensors

    def misfits(residual):
        out = np.zeros(len(sensors), bool)
        out[list(_misfits(problem, residual, channel_mask, coil_mask, result.twist, result.imbalance))] = True
        return out

    misfit = misfits(result.residual)
    # what the turned flag would call another sensor's data (the helmet frame's turn, to the solver's gauge)
    turns = sensors.twists_nearest(nominal.rotations).turns_from(nominal.rotations, result.twist)
    turned = channel_mask & ~misfit & (turns > problem.limits.max_turn)
    if not (misfit.any() or turned.any()):
        return result

    def cost(fitted, residual):
        # chi2, and a fitted twist against a mounting's (held_twist_sd): where two basins explain
        # the data alike, as a twist that repeats in a rod's half turn may, the mounting tells them apart
        twisted = np.where(result.twist, fitted.twists_from(nominal.rotations) / problem.limits.held_twist_sd, 0.0)
        return np.sum(residual**2, axis=1) + twisted**2

    before = cost(sensors, result.residual)
    merged, best, residual = sensors, before, result.residual.copy()

    def try_starts(starts, mask):
        nonlocal merged, best
        for start in starts:
            alone = solve(replace(g, sensors=start.where(mask, sensors)), sensor_mask=mask, coil_mask=coil_mask, fit_intensities=False)
            trial = cost(alone.geometry.sensors, alone.residual)
            better = mask & (trial < best)
            merged, best = alone.geometry.sensors.where(better, merged), np.where(better, trial, best)
            residual[better] = alone.residual[better]

    # from the nominal geometry: the scan judges sensors as points, which a planar gradiometer
    # within 2 cm of a coil is not (its 16.8 mm baseline), and its best point may lie in another basin
    if misfit.any():
        rescan = sensor_starts(
            problem.scan.subset(misfit), M[misfit], S[misfit], g.coil_centers(cal), g.coil_moments(cal),
            coil_mask=coil_mask, n_per_axis=7, n_coils=M.shape[1],
        )
        positions, rotations, gains = sensors.positions.copy(), sensors.rotations.copy(), sensors.gains.copy()
        positions[misfit], rotations[misfit], gains[misfit] = rescan.positions, rescan.rotations, rescan.gains
        try_starts([sensors.replace(positions=positions, rotations=rotations, gains=gains), nominal], misfit)
    if turned.any():
        try_starts([_nominal_twist(sensors, nominal, turned), nominal], turned)
    # a channel still unexplained: from nominal moved along each axis (a few channels, close to coils)
    hard = misfit & misfits(residual)
    if hard.any():
        try_starts([nominal.replace(positions=nominal.positions + offset) for offset in np.concatenate([np.eye(3), -np.eye(3)]) * RESTART_OFFSET], hard)
    if not np.any(best < before):
        return result
    return solve(replace(g, sensors=merged), sensor_mask=channel_mask, coil_mask=coil_mask)
