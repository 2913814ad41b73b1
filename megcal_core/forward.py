"""The field of every calibrator coil along every sensor, with its derivatives.

Room of the house: the physics: dipole fields and their derivatives.

Each coil is a magnetic dipole of moment ``q`` (A m^2) at ``c`` (m); its
field at ``x`` is

    B(x) = mu0 / (4 pi) * (3 d (q . d) / |d|^5 - q / |d|^3),   d = x - c.

:func:`coil_fields` evaluates the reading of every sensor (see
:mod:`megcal_core.sensors`) for every coil at once, and optionally its exact
derivatives with respect to the sensor position, a rotation of the sensor
about its own local axes, the coil centre, the coil moment and a planar
gradiometer's imbalance. Derivatives with respect to log-gain and
log-intensity are the reading itself.

A gradiometer's imbalance is read by three point magnetometers at its
origin along its own ``ex, ey, ez``, weighted by ``100 b`` (MaxFilter's and
MNE's convention, :data:`megcal_core.sensors.IMBALANCE_SCALE`), and scaled by
the gain like the rest of the reading.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .sensors import IMBALANCE_SCALE, SensorArray

MU0_OVER_4PI = 1e-7  # T m / A


@dataclass(frozen=True)
class CoilFields:
    """Sensor readings and their derivatives, one row per sensor, one column per coil.

    Attributes
    ----------
    value : ndarray, shape (n_sensors, n_coils)
        Readings (T).
    d_position : ndarray, shape (n_sensors, n_coils, 3) | None
        Derivative with respect to the sensor position (T/m).
    d_rotation : ndarray, shape (n_sensors, n_coils, 3) | None
        Derivative with respect to a small rotation ``R -> R exp([delta]_x)``
        of the sensor about its local axes (T/rad).
    d_moment : ndarray, shape (n_sensors, n_coils, 3) | None
        Derivative with respect to the coil moment (T / A m^2): the lead field
        of a dipole at the coil centre. The derivative with respect to the
        coil centre is ``-d_position``.
    d_imbalance : ndarray, shape (n_sensors, n_coils, 3) | None
        Derivative with respect to the three imbalance terms (T/m per unit);
        zero for sensors that carry none (see :attr:`SensorArray.imbalanced`).
    """

    value: np.ndarray
    d_position: np.ndarray | None = None
    d_rotation: np.ndarray | None = None
    d_moment: np.ndarray | None = None
    d_imbalance: np.ndarray | None = None


def _geometry(sensors: SensorArray, centers):
    x, u = sensors.integration_points()
    d = x[:, :, None, :] - np.asarray(centers, float)[None, None, :, :]  # (N, P, K, 3)
    r2 = np.einsum("npkc,npkc->npk", d, d)
    inv_r3 = r2**-1.5
    inv_r5 = inv_r3 / r2
    ud = np.einsum("npc,npkc->npk", u, d)
    return d, u, inv_r3, inv_r5, ud, r2


def coil_fields(sensors: SensorArray, centers, moments, *, jacobian: bool = False) -> CoilFields:
    """Readings of every sensor for every coil dipole, imbalance included.

    Parameters
    ----------
    sensors : SensorArray
        Sensor geometry and gains in the helmet frame.
    centers : ndarray, shape (n_coils, 3)
        Coil centres in the helmet frame (m).
    moments : ndarray, shape (n_coils, 3)
        Coil dipole moments in the helmet frame (A m^2).
    jacobian : bool
        Also return the derivatives.

    Returns
    -------
    fields : CoilFields
    """
    fields = _balanced_fields(sensors, centers, moments, jacobian)
    imbalanced = sensors.imbalanced
    if not imbalanced.any():  # every Jacobian has the same parts, whichever sensors it is of
        return replace(fields, d_imbalance=np.zeros(fields.value.shape + (3,))) if jacobian else fields
    sub = sensors.subset(imbalanced)
    # the pickups' readings per unit imbalance: 100 gain (R^T B(r)), T/m
    B = dipole_field(sub.positions, centers, moments)  # (n, K, 3)
    per_term = IMBALANCE_SCALE * sub.gains[:, None, None] * np.einsum("nab,nka->nkb", sub.rotations, B)
    value = fields.value.copy()
    value[imbalanced] += np.einsum("nkb,nb->nk", per_term, sub.imbalance)
    if not jacobian:
        return CoilFields(value)
    d_imbalance = np.zeros(value.shape + (3,))
    d_imbalance[imbalanced] = per_term
    out = [fields.d_position.copy(), fields.d_rotation.copy(), fields.d_moment.copy()]
    if np.any(sub.imbalance):
        pickups = _balanced_fields(_pickups(sub), centers, moments, True)
        for total, part in zip(out, (pickups.d_position, pickups.d_rotation, pickups.d_moment)):
            total[imbalanced] += part
    return CoilFields(value, *out, d_imbalance)


def _pickups(sensors: SensorArray) -> SensorArray:
    """Each sensor's imbalance as one point pickup at its origin.

    The three point magnetometers along ``ex, ey, ez``, weighted ``100 b``, sit
    at one point, so together they read ``100 (R b) . B``: one point along the
    (not unit) local direction ``b``, weighted 100. Every formula of
    :func:`_balanced_fields` is linear in a point's direction.
    """
    n = len(sensors)
    return sensors.replace(
        points=np.zeros((n, 1, 3)),
        directions=sensors.imbalance[:, None, :].copy(),
        weights=np.full((n, 1), IMBALANCE_SCALE),
        imbalance=np.zeros((n, 3)),  # the pickup itself is balanced
    )


def _balanced_fields(sensors: SensorArray, centers, moments, jacobian: bool) -> CoilFields:
    """The readings through the integration points alone, and their derivatives."""
    q = np.asarray(moments, float)
    d, u, inv_r3, inv_r5, ud, r2 = _geometry(sensors, centers)
    w = sensors.weights[:, :, None] * sensors.gains[:, None, None]  # (N, P, 1)
    qd = np.einsum("kc,npkc->npk", q, d)
    uq = np.einsum("npc,kc->npk", u, q)
    along = 3 * ud * qd * inv_r5 - uq * inv_r3  # u . B / (mu0/4pi)
    value = MU0_OVER_4PI * np.einsum("npk,npk->nk", w, along)
    if not jacobian:
        return CoilFields(value)

    inv_r7 = inv_r5 / r2
    # gradient of u . B with respect to the point position
    grad = (
        3 * inv_r5[..., None] * (qd[..., None] * u[:, :, None, :] + ud[..., None] * q + uq[..., None] * d)
        - 15 * (ud * qd * inv_r7)[..., None] * d
    )
    d_position = MU0_OVER_4PI * np.einsum("npk,npkc->nkc", w, grad)
    lead = 3 * (ud * inv_r5)[..., None] * d - inv_r3[..., None] * u[:, :, None, :]
    d_moment = MU0_OVER_4PI * np.einsum("npk,npkc->nkc", w, lead)

    # a local rotation delta moves point j to r + R exp(delta) p_j and turns its direction
    # to R exp(delta) v_j: the reading changes by v_j x (R^T B) + p_j x (R^T grad)
    B = 3 * (qd * inv_r5)[..., None] * d - inv_r3[..., None] * q
    R = sensors.rotations
    B_local = np.einsum("nab,npka->npkb", R, B)
    turn = np.cross(sensors.directions[:, :, None, :], B_local)
    if np.any(sensors.points):
        turn += np.cross(sensors.points[:, :, None, :], np.einsum("nab,npka->npkb", R, grad))
    d_rotation = MU0_OVER_4PI * np.einsum("npk,npkc->nkc", w, turn)
    return CoilFields(value, d_position, d_rotation, d_moment)


def dipole_field(points, centers, moments) -> np.ndarray:
    """Field vectors (T) at ``points`` (..., 3) of every dipole: shape (..., n_coils, 3).

    ``centers`` and ``moments`` are (n_coils, 3), or broadcast against the
    leading axes of ``points``, e.g. (n, 1, n_coils, 3) for points (n, c, 3).
    """
    d = np.asarray(points, float)[..., None, :] - np.asarray(centers, float)
    q = np.asarray(moments, float)
    r2 = d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2
    inv_r3 = 1.0 / (r2 * np.sqrt(r2))
    qd = d[..., 0] * q[..., 0] + d[..., 1] * q[..., 1] + d[..., 2] * q[..., 2]
    return MU0_OVER_4PI * (3 * (qd * inv_r3 / r2)[..., None] * d - inv_r3[..., None] * q)


def dipole_leadfield(sensors: SensorArray, centers) -> np.ndarray:
    """Readings of every sensor for unit dipoles along x, y and z.

    Parameters
    ----------
    sensors : SensorArray
    centers : ndarray, shape (n_points, 3)
        Dipole positions in the helmet frame (m).

    Returns
    -------
    leadfield : ndarray, shape (n_points, n_sensors, 3)
        T per A m^2.
    """
    d, u, inv_r3, inv_r5, ud, _ = _geometry(sensors, centers)
    w = sensors.weights[:, :, None] * sensors.gains[:, None, None]
    lead = 3 * (ud * inv_r5)[..., None] * d - inv_r3[..., None] * u[:, :, None, :]
    leadfield = MU0_OVER_4PI * np.einsum("npk,npkc->knc", w, lead)
    imbalanced = sensors.imbalanced & np.any(sensors.imbalance != 0, axis=1)
    if imbalanced.any():
        leadfield[:, imbalanced] += dipole_leadfield(_pickups(sensors.subset(imbalanced)), centers)
    return leadfield
