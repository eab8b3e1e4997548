"""Rotational motion: Euler's equations with gravity-gradient, aerodynamic, gyrostatic and
magnetic-dipole torques, and the quaternion kinematics of body x relative to the Greenwich
frame Y (METHODS.md §1a).

State y = (q, ω): q (4) body → Greenwich (scalar-first), ω (3) absolute angular velocity in x.

    I ω̇ + ω × (I ω + k) = M_gg + M_a + M_m                         (Euler, gyrostat k)
    q̇ = ½ q ⊗ (0, ω − Gᵀ ω_E e3) + κ (1 − |q|²) q                  (kinematics, G = R(q))
    M_gg = 3 μ / |r|⁵ · r_x × I r_x                                  (gravity gradient)
    M_a  = ρ |v_x| · v_x × p,   p = ½ C_D S c  [m³]                  (restoring aerodynamic)
    M_m  = m × B_x,             B in tesla                            (own magnetic dipole)
    M_0  = const in x                                                (body-fixed torque, KIAM 2007-32)

r_x, v_x, B_x are the Greenwich position, velocity relative to the (co-rotating) atmosphere and
field expressed in x. The model parameters θ = (p, k, m, M_0) ∈ R¹² enter linearly, which keeps their
sensitivities cheap. The term κ(1 − |q|²) q (κ = 1e-3 s⁻¹) vanishes on the unit sphere and
pulls integration error in the norm back to it (a Baumgarte-type stabilisation), so that the
norm drift stays bounded instead of accumulating. All Jacobians are analytic (tests compare them with finite differences).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .constants import GM_EARTH, OMEGA_EARTH_VECTOR
from .quaternion import skew

__all__ = ["N_STATE", "N_PARAM", "PARAM_NAMES", "PARAM_UNITS", "THETA_AERO", "THETA_GYRO", "THETA_DIPOLE", "THETA_TORQUE",
           "NORM_GAIN", "xi", "to_body", "to_body_jacobian", "Torques", "RigidBody", "rhs", "omega_dot_and_sigma",
           "kinetic_energy", "angular_momentum_body"]

N_STATE = 7
N_PARAM = 12
PARAM_NAMES = ("aero_p1", "aero_p2", "aero_p3", "gyro_k1", "gyro_k2", "gyro_k3", "dipole_m1", "dipole_m2", "dipole_m3",
               "torque_m1", "torque_m2", "torque_m3")
PARAM_UNITS = ("m3",) * 3 + ("kg m2 s-1",) * 3 + ("A m2",) * 3 + ("N m",) * 3
#: Blocks of θ (the compiled kernel indexes them with these same bounds).
THETA_AERO = slice(0, 3)      # p = ½ C_D S c [m³]
THETA_GYRO = slice(3, 6)      # gyrostatic moment k [kg m² s⁻¹]
THETA_DIPOLE = slice(6, 9)    # own magnetic dipole m [A m²]
THETA_TORQUE = slice(9, 12)   # constant body torque M0 [N m]
NORM_GAIN = 1e-3  # κ [1/s]


#: Ξ(q) as a gather of q's components with signs: rows (−q1 −q2 −q3; q0 −q3 q2; q3 q0 −q1; −q2 q1 q0)
_XI_INDEX = np.array([[1, 2, 3], [0, 3, 2], [3, 0, 1], [2, 1, 0]])
_XI_SIGN = np.array([[-1.0, -1.0, -1.0], [1.0, -1.0, 1.0], [1.0, 1.0, -1.0], [-1.0, 1.0, 1.0]])


def xi(q):
    """4×3 Ξ(q) with q ⊗ (0, w) = Ξ(q) w, for quaternions (..., 4) → (..., 4, 3)."""
    # one gather and one (exact) sign flip: it is built for every filter and LSQ evaluation
    return np.asarray(q, dtype=float)[..., _XI_INDEX] * _XI_SIGN


def _cross_last(a, b):
    """a × b over the last axis: np.cross's arithmetic, without its axis handling (the costlier part)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def to_body(q, u):
    """R(q)ᵀ u for a (possibly non-unit) q, quadratic in q as in the matrix formula; q (..., 4),
    u (..., 3). The compiled :func:`_to_body` is the same formula for one vector."""
    q, u = np.asarray(q, dtype=float), np.asarray(u, dtype=float)
    q0, qv = q[..., :1], q[..., 1:]
    return ((q0 * q0 - np.sum(qv * qv, -1, keepdims=True)) * u + 2.0 * np.sum(qv * u, -1, keepdims=True) * qv
            - 2.0 * q0 * _cross_last(qv, u))


def to_body_jacobian(q, u):
    """∂(R(q)ᵀ u)/∂q, (..., 3, 4) (compiled twin: :func:`_to_body_jacobian`)."""
    q, u = np.asarray(q, dtype=float), np.asarray(u, dtype=float)
    q0, qv = q[..., 0], q[..., 1:]
    j = np.empty(np.broadcast_shapes(q.shape[:-1], u.shape[:-1]) + (3, 4))
    j[..., 0] = 2.0 * q0[..., None] * u - 2.0 * _cross_last(qv, u)
    j[..., 1:] = (-2.0 * u[..., :, None] * qv[..., None, :] + 2.0 * np.sum(qv * u, -1)[..., None, None] * np.eye(3)
                  + 2.0 * qv[..., :, None] * u[..., None, :] + 2.0 * q0[..., None, None] * skew(u))
    return j


@dataclass
class Torques:
    """Which torques act (each can be switched off, e.g. for invariant tests)."""

    gravity_gradient: bool = True
    aerodynamic: bool = True
    gyrostatic: bool = True
    magnetic: bool = True
    constant: bool = True


@dataclass
class RigidBody:
    """Principal moments of inertia [kg m²] and the torque switches."""

    inertia_kgm2: np.ndarray
    torques: Torques = field(default_factory=Torques)
    gm: float = GM_EARTH

    def __post_init__(self):
        self.inertia_kgm2 = np.asarray(self.inertia_kgm2, dtype=float)
        i = self.inertia_kgm2
        if i.shape != (3,) or np.any(i <= 0) or not np.all(np.isfinite(i)):
            raise ValueError(f"inertia must be three positive principal moments, got {i}")
        if i[0] > i[1] + i[2] or i[1] > i[0] + i[2] or i[2] > i[0] + i[1]:
            raise ValueError(f"principal moments {i} violate the triangle inequality of a rigid body")


def rhs(t, y, theta, body: RigidBody, env, jacobian=False):
    """f(t, y; θ) and, with ``jacobian``, (∂f/∂y 7×7, ∂f/∂θ 7×12).

    ``env`` is a :class:`recon.environment.Environment` (or ``None`` when no torque needs it).
    The arithmetic is compiled (:func:`_rhs_core`): it runs for every step of every fit.
    """
    tq = body.torques
    needs_env = env is not None and (tq.gravity_gradient or tq.aerodynamic or tq.magnetic)
    if needs_env:
        r_g, v_g, rho, b_g = env.at(t)
    else:
        r_g = v_g = b_g = _ZERO3
        rho = 0.0
    f, a, b = _rhs_core(np.asarray(y[:7], float), np.asarray(theta, float), body.inertia_kgm2, np.asarray(r_g, float),
                        np.asarray(v_g, float), float(rho), np.asarray(b_g, float), body.gm,
                        needs_env and tq.gravity_gradient, needs_env and tq.aerodynamic, bool(tq.gyrostatic),
                        needs_env and tq.magnetic, bool(tq.constant), bool(jacobian))
    if not jacobian:
        return f
    return f, a, b


_ZERO3 = np.zeros(3)


def omega_dot_and_sigma(body: RigidBody, env, t, q, w, theta, dy_dx, cov_x, theta_of_x, drag_relative_sigma=0.0):
    """ω̇ (n, 3) [rad/s²] along a solution (q, ω)(t) with torque parameters θ (12,), and its 1-σ (n, 3).

    ``dy_dx`` (n, 7, m) is ∂(q, ω)/∂x of the solution with respect to an estimator's unknowns x
    (m), ``cov_x`` (m, m) their covariance, ``theta_of_x`` (m,) the θ index each x is (−1: none).
    Then (docs/METHODS.md, microaccelerations)

        ∂ω̇/∂x = ∂f_ω/∂y · ∂y/∂x + ∂f_ω/∂θ,      P_ω̇ = (∂ω̇/∂x) P_x (∂ω̇/∂x)ᵀ + (ε_D I⁻¹ M_a)²

    the last term the density model's error ε_D = ``drag_relative_sigma`` in the aerodynamic torque
    (per axis: the data fix q and ω, not the torque's variation, so a model's ω̇ carries it
    directly). One :func:`rhs` with its Jacobian per time.
    """
    t = np.atleast_1d(np.asarray(t, float))
    out = [rhs(ti, np.concatenate([qi, wi]), theta, body, env, jacobian=True) for ti, qi, wi in zip(t, q, w, strict=True)]
    wdot = np.array([o[0][4:7] for o in out]).reshape(-1, 3)
    f_y = np.array([o[1][4:7] for o in out]).reshape(-1, 3, N_STATE)
    f_theta = np.array([o[2][4:7] for o in out]).reshape(-1, 3, N_PARAM)
    jac = f_y @ dy_dx
    is_theta = np.asarray(theta_of_x) >= 0
    jac[:, :, is_theta] += f_theta[:, :, np.asarray(theta_of_x)[is_theta]]
    var = np.einsum("nik,kl,nil->ni", jac, cov_x, jac)
    aero = f_theta[:, :, THETA_AERO] @ np.asarray(theta, float)[THETA_AERO]  # M_a is linear in p: I⁻¹ M_a = ∂f_ω/∂p · p
    return wdot, np.sqrt(np.maximum(var, 0.0) + (drag_relative_sigma * aero) ** 2)


@njit(cache=True)
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def _skew(a):
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@njit(cache=True)
def _to_body(q, u):
    qv = q[1:]
    return (q[0] * q[0] - qv @ qv) * u + 2.0 * (qv @ u) * qv - 2.0 * q[0] * _cross(qv, u)


@njit(cache=True)
def _to_body_jacobian(q, u):
    q0, qv = q[0], q[1:]
    j = np.empty((3, 4))
    j[:, 0] = 2.0 * q0 * u - 2.0 * _cross(qv, u)
    j[:, 1:] = -2.0 * np.outer(u, qv) + 2.0 * (qv @ u) * np.eye(3) + 2.0 * np.outer(qv, u) + 2.0 * q0 * _skew(u)
    return j


@njit(cache=True)
def _rhs_core(y, theta, inertia, r_g, v_g, rho, b_g, gm, gg, aero, gyro, mag, const, jacobian):
    q, w = y[:4].copy(), y[4:7].copy()
    p, k, m = theta[0:3].copy(), theta[3:6].copy(), theta[6:9].copy()
    torque = theta[9:12].copy() if const else np.zeros(3)
    dm_dq = np.zeros((3, 4))
    dm_dth = np.zeros((3, 12))
    if gg:
        rb = _to_body(q, r_g)
        rn = np.sqrt(r_g @ r_g)
        c = 3.0 * gm / rn**5
        irb = inertia * rb
        torque += c * _cross(rb, irb)
        if jacobian:
            dm_dq += c * (_skew(rb) @ np.diag(inertia) - _skew(irb)) @ _to_body_jacobian(q, r_g)
    if aero:
        vb = _to_body(q, v_g)
        s = rho * np.sqrt(v_g @ v_g)
        torque += s * _cross(vb, p)
        if jacobian:
            dm_dq += -s * _skew(p) @ _to_body_jacobian(q, v_g)
            dm_dth[:, 0:3] = s * _skew(vb)
    if mag:
        b_t = b_g * 1e-9
        bb = _to_body(q, b_t)
        torque += _cross(m, bb)
        if jacobian:
            dm_dq += _skew(m) @ _to_body_jacobian(q, b_t)
            dm_dth[:, 6:9] = -_skew(bb)
    momentum = inertia * w + (k if gyro else np.zeros(3))  # I ω + k, body axes
    wdot = (torque - _cross(w, momentum)) / inertia
    we = OMEGA_EARTH_VECTOR
    w_rel = w - _to_body(q, we)
    norm_err = 1.0 - q @ q
    x = np.array([[-q[1], -q[2], -q[3]], [q[0], -q[3], q[2]], [q[3], q[0], -q[1]], [-q[2], q[1], q[0]]])
    qdot = 0.5 * x @ w_rel + NORM_GAIN * norm_err * q
    f = np.concatenate((qdot, wdot))
    a = np.zeros((N_STATE, N_STATE))
    b = np.zeros((N_STATE, N_PARAM))
    if not jacobian:
        return f, a, b
    # q̇ = ½ Ξ(q) w_rel: Ξ is linear in q, so ∂(Ξ(q) w)/∂q = Ω(w)
    wr = w_rel
    om = np.array([[0.0, -wr[0], -wr[1], -wr[2]], [wr[0], 0.0, wr[2], -wr[1]],
                   [wr[1], -wr[2], 0.0, wr[0]], [wr[2], wr[1], -wr[0], 0.0]])
    a[0:4, 0:4] = 0.5 * om - 0.5 * x @ _to_body_jacobian(q, we) + NORM_GAIN * (norm_err * np.eye(4) - 2.0 * np.outer(q, q))
    a[0:4, 4:7] = 0.5 * x
    for i in range(3):
        a[4 + i, 0:4] = dm_dq[i] / inertia[i]
    hx = _skew(momentum)
    wx = _skew(w)
    for i in range(3):
        for j in range(3):
            a[4 + i, 4 + j] = (-wx[i, j] * inertia[j] + hx[i, j]) / inertia[i]
    if const:
        dm_dth[:, 9:12] = np.eye(3)
    for i in range(3):
        b[4 + i, :] = dm_dth[i] / inertia[i]
        if gyro:
            b[4 + i, 3:6] = -wx[i] / inertia[i]
    return f, a, b


def kinetic_energy(w, inertia):
    """½ ωᵀ I ω [J] (absolute rotation)."""
    return 0.5 * np.sum(np.asarray(inertia) * np.asarray(w) ** 2, axis=-1)


def angular_momentum_body(w, inertia, k=0.0):
    """I ω + k in body axes [kg m²/s]."""
    return np.asarray(inertia) * np.asarray(w) + k
