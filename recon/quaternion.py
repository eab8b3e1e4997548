"""Quaternions: scalar-first ``(q0, q1, q2, q3)``, Hamilton product, unit norm.

A quaternion ``q`` here is the orientation of a frame x relative to a frame Y; its matrix
``R(q)`` maps components in x to components in Y (``v_Y = R(q) v_x``), i.e. the
dissertation's ‖g_ij‖ for x = body, Y = Greenwich. All functions broadcast over leading axes.
scipy's ``Rotation`` is scalar-last; :func:`to_scipy` / :func:`from_scipy` are the only
places that convert.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["multiply", "conjugate", "normalize", "to_matrix", "from_matrix", "rotate", "rotate_inverse", "from_rotation_vector",
           "to_rotation_vector", "angle_between", "standardize", "make_continuous", "to_scipy", "from_scipy", "omega_matrix",
           "right_jacobian", "right_jacobian_inverse", "skew"]


def _as(q):
    q = np.asarray(q, dtype=float)
    if q.shape[-1] != 4:
        raise ValueError(f"a quaternion has 4 components, got shape {q.shape}")
    return q


def multiply(p, q):
    """Hamilton product ``p ⊗ q`` (compose: R(p ⊗ q) = R(p) R(q))."""
    p, q = _as(p), _as(q)
    p0, p1, p2, p3 = np.moveaxis(p, -1, 0)
    q0, q1, q2, q3 = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3,
            p0 * q1 + p1 * q0 + p2 * q3 - p3 * q2,
            p0 * q2 - p1 * q3 + p2 * q0 + p3 * q1,
            p0 * q3 + p1 * q2 - p2 * q1 + p3 * q0,
        ],
        axis=-1,
    )


def conjugate(q):
    """Conjugate (the inverse of a unit quaternion)."""
    q = _as(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def normalize(q):
    """Unit quaternion; raises on a zero or non-finite quaternion."""
    q = _as(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n == 0):
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return q / n


def to_matrix(q):
    """Rotation matrix R(q) from frame x to frame Y (``v_Y = R v_x``), shape (..., 3, 3)."""
    q = _as(q)
    q0, q1, q2, q3 = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([q0**2 + q1**2 - q2**2 - q3**2, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)], -1),
            np.stack([2 * (q1 * q2 + q0 * q3), q0**2 - q1**2 + q2**2 - q3**2, 2 * (q2 * q3 - q0 * q1)], -1),
            np.stack([2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), q0**2 - q1**2 - q2**2 + q3**2], -1),
        ],
        axis=-2,
    )


def from_matrix(m):
    """Unit quaternion (q0 ≥ 0) of a rotation matrix from x to Y."""
    m = np.asarray(m, dtype=float)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"a rotation matrix is 3×3, got shape {m.shape}")
    return standardize(from_scipy(Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat()).reshape(m.shape[:-2] + (4,)))


def rotate(q, v):
    """Components in Y of a vector given in x: ``R(q) v``."""
    return np.einsum("...ij,...j->...i", to_matrix(q), np.asarray(v, dtype=float))


def rotate_inverse(q, v):
    """Components in x of a vector given in Y: ``R(q)ᵀ v``."""
    return np.einsum("...ji,...j->...i", to_matrix(q), np.asarray(v, dtype=float))


def from_rotation_vector(phi):
    """Quaternion ``exp(phi/2)`` of a rotation vector (angle·axis, rad)."""
    phi = np.asarray(phi, dtype=float)
    ang = np.linalg.norm(phi, axis=-1, keepdims=True)
    half = 0.5 * ang
    # sin(x)/x series near zero keeps the map smooth at the identity
    k = np.where(ang > 1e-8, np.sin(half) / np.where(ang > 1e-8, ang, 1.0), 0.5 - ang**2 / 48.0)
    return np.concatenate([np.cos(half), k * phi], axis=-1)


def to_rotation_vector(q):
    """Rotation vector (angle·axis, |angle| ≤ π) of a unit quaternion."""
    q = standardize(_as(q))
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-12, ang / np.where(s > 1e-12, s, 1.0), 2.0)
    return k * q[..., 1:]


def angle_between(p, q):
    """Rotation angle [rad] between two orientations (0…π)."""
    # atan2 of the relative quaternion stays accurate for tiny angles, where arccos does not
    r = multiply(conjugate(_as(p)), _as(q))
    return 2.0 * np.arctan2(np.linalg.norm(r[..., 1:], axis=-1), np.abs(r[..., 0]))


def standardize(q):
    """Sign with q0 ≥ 0 (for comparisons; not for time series)."""
    q = _as(q)
    return np.where(q[..., :1] < 0, -q, q)


def make_continuous(q):
    """Flip signs along axis 0 so that consecutive samples satisfy q·q_prev ≥ 0."""
    q = np.array(_as(q), copy=True)
    if q.ndim < 2 or len(q) < 2:
        return q
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0))
    q[1:] *= flips[:, None]
    return q


def to_scipy(q) -> Rotation:
    """scipy ``Rotation`` of the same rotation (scipy is scalar-last)."""
    q = _as(q)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def from_scipy(r):
    """Scalar-first quaternion of a scipy ``Rotation`` (or of its scalar-last array)."""
    xyzw = r.as_quat() if isinstance(r, Rotation) else np.asarray(r, dtype=float)
    return np.concatenate([xyzw[..., 3:], xyzw[..., :3]], axis=-1)


def omega_matrix(w):
    """4×4 matrix Ω(w) with ``q ⊗ [0, w] = Ω(w) q`` (kinematics q̇ = ½ Ω(w) q)."""
    w = np.asarray(w, dtype=float)
    wx, wy, wz = np.moveaxis(w, -1, 0)
    z = np.zeros_like(wx)
    return np.stack(
        [
            np.stack([z, -wx, -wy, -wz], -1),
            np.stack([wx, z, wz, -wy], -1),
            np.stack([wy, -wz, z, wx], -1),
            np.stack([wz, wy, -wx, z], -1),
        ],
        axis=-2,
    )


def right_jacobian(phi):
    """Right Jacobian J_r(φ) of the rotation-vector map: exp((φ + ε)/2) ≈ exp(φ/2) ⊗ exp(J_r(φ) ε / 2)
    to first order in ε, for φ (..., 3) [rad]; J_r = I − (1 − cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×², θ = |φ|."""
    phi = np.asarray(phi, dtype=float)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ths - np.sin(ths)) / ths**3)
    k = skew(phi)
    return np.eye(3) - a * k + b * (k @ k)


def right_jacobian_inverse(phi):
    """J_r(φ)⁻¹ = I + ½ [φ]× + (1/θ² − (1 + cos θ)/(2 θ sin θ)) [φ]×² (θ = |φ| < π)."""
    phi = np.asarray(phi, dtype=float)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0 + th**2 / 720.0, 1.0 / ths**2 - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(ths)))
    k = skew(phi)
    return np.eye(3) + 0.5 * k + c * (k @ k)


def skew(a):
    """[a]× with [a]× b = a × b, for vectors (..., 3) → (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    out = np.zeros(a.shape + (3,))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = a[..., 2], -a[..., 1], a[..., 0]
    return out
