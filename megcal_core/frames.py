"""Rotations, spherical angles and rigid alignment (Kabsch).

Room of the house: the geometry toolbox. Rotations come from
``scipy.spatial.transform.Rotation`` (rotation vectors, Euler angles, and
``align_vectors`` for the weighted Kabsch fit); what scipy has no word for
(the cross-product matrix, the smallest rotation between two vectors in a
batch, a frame around a normal, spherical angles) is written here once.

All functions broadcast over leading axes: a rotation vector of shape
``(..., 3)`` maps to a matrix of shape ``(..., 3, 3)``.
"""

from __future__ import annotations

import numpy as np
import scipy  # scipy.spatial loads on first use: at the top it costs 0.3 s of every start-up


def skew(v):
    """The cross-product matrix ``[v]_x`` such that ``[v]_x @ a == cross(v, a)``."""
    v = np.asarray(v, float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def rotvec_to_matrix(w):
    """The rotation by angle ``|w|`` about ``w / |w|`` (rad), as matrices."""
    w = np.asarray(w, float)
    return scipy.spatial.transform.Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def rotation_between(a, b):
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.sum(a * b, axis=-1, keepdims=True)
    angle = np.arctan2(s, c)
    # antiparallel vectors: rotate by pi about any axis orthogonal to a
    fallback = tangent_basis(a)[0]
    unit_axis = np.where(s > 1e-12, axis / np.where(s > 1e-12, s, 1.0), fallback)
    return rotvec_to_matrix(unit_axis * angle)


def tangent_basis(n):
    """Two unit vectors ``(e1, e2)`` completing unit ``n`` to a right-handed frame."""
    n = np.asarray(n, float)
    helper = np.where(np.abs(n[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    e1 = np.cross(helper, n)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(n, e1)
    return e1, e2


def frame_from_normal(n):
    """A rotation whose third column is unit ``n``: a sensor's local frame."""
    e1, e2 = tangent_basis(n)
    return np.stack([e1, e2, np.asarray(n, float)], axis=-1)


def spherical_to_unit(theta, phi):
    """Unit vector from polar angle ``theta`` and azimuth ``phi`` (rad)."""
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=-1)


def unit_to_spherical(n):
    """Polar angle and azimuth (rad) of unit vectors ``n``."""
    n = np.asarray(n, float)
    return np.arccos(np.clip(n[..., 2], -1, 1)), np.arctan2(n[..., 1], n[..., 0])


def euler_to_matrix(alpha, beta, gamma):
    """Rotation from z-y-z Euler angles (rad), the convention of the seed paper: ``Rz(alpha) Ry(beta) Rz(gamma)``."""
    return scipy.spatial.transform.Rotation.from_euler("ZYZ", [alpha, beta, gamma]).as_matrix()


def kabsch(source, target, weights=None):
    """The rigid motion that best maps ``source`` points onto ``target``.

    Minimises ``sum_i w_i |R source_i + t - target_i|^2`` (Kabsch 1976).

    Parameters
    ----------
    source, target : ndarray, shape (n, 3)
    weights : ndarray, shape (n,) | None

    Returns
    -------
    rotation : ndarray, shape (3, 3)
    translation : ndarray, shape (3,)
    """
    P = np.asarray(source, float)
    Q = np.asarray(target, float)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"kabsch needs two (n, 3) point sets; got {P.shape} and {Q.shape}")
    w = np.ones(len(P)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    pc, qc = w @ P, w @ Q
    R = scipy.spatial.transform.Rotation.align_vectors(Q - qc, P - pc, weights=w)[0].as_matrix()
    return R, qc - R @ pc


def angle_between(a, b):
    """Angle (rad) between vectors along the last axis, safe near 0 and pi."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))
