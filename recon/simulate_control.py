"""Attitude-controlled flight: the truth rotation of a satellite whose reaction wheels keep the
long axis x1 on the Sun while it rolls slowly about x1, with large re-pointing slews on command
and magnetorquers that dump the wheel momentum — integrated by its own code, independent of
:func:`recon.dynamics.rhs` and :func:`recon.integrate.integrate_attitude` (different state,
frame and right-hand side), so that each integrator checks the other (``tests/test_controlled.py``).

State and equations
-------------------
y = (q, L, h), 10 numbers:

* q (4): the body → **inertial** quaternion (scalar first). The inertial frame is the one of
  :mod:`recon.frames` (equatorial, of date): v_inertial = R3(S(t)) v_Greenwich with
  S(t) = GMST(epoch) + ω_E t (:func:`recon.frames.gmst`, ω_E = :data:`recon.constants.OMEGA_EARTH`;
  the Greenwich frame rotates about Y3 at ω_E, as in the estimators' equations).
* L (3): the **total** angular momentum about the centre of mass — rigid body, wheels and the
  constant gyrostatic moment k — in inertial axes [N m s]. Internal torques (the wheels) do not
  change it; only external torques do.
* h (3): the wheels' angular momentum relative to the body, in body axes [N m s].

::

    ω = I⁻¹ (R(q)ᵀ L − h − k)                   absolute angular velocity, body axes
    q̇ = ½ q ⊗ (0, ω)
    L̇ = R(q) (M_gg + M_a + M_m + M_0)            external torques, body axes
    ḣ = −τ_w                                     τ_w: the wheels' torque on the body
    M_gg = 3 μ / |r|⁵ · r_b × I r_b              r_b = R(q)ᵀ R3(S) r_G
    M_a  = ρ |v| · v_b × p                       v_b = R(q)ᵀ R3(S) v_G (velocity relative to the
                                                 co-rotating atmosphere), p = ½ C_D S c
    M_m  = (m + m_c) × B_b                       B_b = R(q)ᵀ R3(S) B_G [T]; m own dipole, m_c magnetorquers
    M_0  = const in body axes

In body axes this is I ω̇ + ω × (I ω + h + k) = M + τ_w: with the wheels at rest relative to the
body (h constant, τ_w = 0, no magnetorquers) it is the gyrostat of :mod:`recon.dynamics`. Integrated
by scipy ``solve_ivp`` DOP853 (rtol 1e-10) with dense output, restarted at every slew command
(the only discontinuities of the right-hand side). The position, velocity, density and field come
from the same :class:`recon.environment.Environment` splines as the free flights' truth.

Control law (``simulation.control``, :class:`recon.params.SimControl`)
---------------------------------------------------------------------
Target frame T(t) (its axes a1, a2, a3 in inertial components): with s the Sun direction,
p = unit(e3 × s) and n = s × p, a1 = cos α s + sin α n (α, the commanded Sun offset, is 0 until
the first slew command and then each command's ``sun_offset_deg``: a rotation about p, towards
the celestial north); a2, a3 are p and a1 × p turned about a1 by the roll angle
φ = φ0 + ω_r t (``roll_rate_deg_s``, ``roll_phase_deg``).

Error: δq = q_T* ⊗ q (body → target), e its rotation vector (|e| ≤ π, body axes); the target's
rate in body axes ω_T = R(δq)ᵀ (ω_r, 0, 0) (the Sun's motion, ~1°/day, is left to the feedback).
Rate command (an eigen-axis slew): ω_c = ω_T − g(|e|) e/|e|, g(x) = ω_max tanh(f(x)/ω_max),
f(x) = k_a x / √(1 + k_a² x / (2a)), k_a = ω_n / (2ζ), a = ½ τ_max / max(I): linear near the
target, the braking curve √(2 a x) of half the worst axis's angular acceleration far from it,
capped at ω_max (``max_slew_rate_deg_s``). Wheel torque per axis
τ_w = τ_max tanh(u/τ_max), u = I K_w (ω_c − ω) + ω × (I ω + h + k), K_w = 2ζω_n: near the target a
PD law with natural frequency ω_n and damping ζ (K_p = K_w k_a = ω_n², K_d = K_w = 2ζω_n), with
the gyroscopic term compensated. Momentum dumping per axis m_c = m_max tanh(u_m/m_max),
u_m = k_d (h × B_b)/|B_b|²: the torque m_c × B_b = −k_d h_⊥ (until saturation) drains the wheel
momentum across the field; the wheels hold the attitude against it. The smooth saturations
(tanh) keep the right-hand side smooth, so DOP853 keeps its order between the slew commands.

Sun: the low-precision solar coordinates of the Astronomical Almanac (mean longitude
L = 280.460° + 0.9856474° n, mean anomaly g = 357.528° + 0.9856003° n, ecliptic longitude
λ = L + 1.915° sin g + 0.020° sin 2g, obliquity ε = 23.439° − 4e-7° n; n days from J2000;
≈ 0.01°) — the formula of :func:`recon.frames.sun_direction_inertial`, written here for one float
time (the right-hand side calls it at every evaluation). The direction from the Earth's centre is
used: the parallax of the orbit (≤ 7000 km / 1 AU ≈ 0.003°) is neglected.

Not modelled: the magnetorquers' field at the magnetometers (taken as calibrated out), wheel
friction, speed limits and jitter, sensor/actuator noise of the controller itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

from .constants import GM_EARTH, OMEGA_EARTH
from .epochs import julian_date
from .frames import gmst

__all__ = ["ControlLaw", "ControlledAttitude", "sun_direction", "greenwich_angle", "target_frame", "target_quaternion",
           "integrate_truth", "integrate_controlled", "truth_variables", "MAX_NFEV"]

#: Cap on right-hand-side evaluations of one integration (a 1-day controlled flight takes ~1e5).
MAX_NFEV = 3_000_000
_E3 = np.array([0.0, 0.0, 1.0])


# ------------------------------------------------------------------------------ small helpers (own code)
def _qmul(p, q):
    p0, p1, p2, p3 = p
    q0, q1, q2, q3 = q
    return np.array([p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3, p0 * q1 + p1 * q0 + p2 * q3 - p3 * q2,
                     p0 * q2 - p1 * q3 + p2 * q0 + p3 * q1, p0 * q3 + p1 * q2 - p2 * q1 + p3 * q0])


def _qmat(q):
    """R(q) of a (normalised here) quaternion: v_frame = R v_body."""
    q0, q1, q2, q3 = q / math.sqrt(q @ q)
    return np.array([[q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)],
                     [2 * (q1 * q2 + q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3, 2 * (q2 * q3 - q0 * q1)],
                     [2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3]])


def _mat_to_quat(m):
    """Unit quaternion (scalar first) of a rotation matrix (Shepperd's method)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    k = int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]]))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 - m[0, 0] + m[1, 1] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 - m[0, 0] - m[1, 1] + m[2, 2])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def _earth(s_rad):
    """Quaternion of R3(S), Greenwich → inertial."""
    return np.array([math.cos(0.5 * s_rad), 0.0, 0.0, math.sin(0.5 * s_rad)])


def _r3(s_rad):
    c, s = math.cos(s_rad), math.sin(s_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _rotvec(q):
    """Rotation vector (angle·axis, angle ≤ π) of a unit quaternion."""
    if q[0] < 0:
        q = -q
    v = q[1:]
    s = math.sqrt(v @ v)
    if s < 1e-12:
        return 2.0 * v
    return (2.0 * math.atan2(s, q[0]) / s) * v


# ------------------------------------------------------------------------------ Sun and the Greenwich angle
def sun_direction(t_s, jd0):
    """Unit vector to the Sun, inertial frame of date, at ``t_s`` seconds after the Julian date ``jd0``
    (low-precision Almanac formula, ≈ 0.01°; see the module docstring). Scalar or array t_s → (..., 3)."""
    n = jd0 - 2451545.0 + np.asarray(t_s, float) / 86400.0
    mean_lon = np.deg2rad(280.460 + 0.9856474 * n)
    g = np.deg2rad(357.528 + 0.9856003 * n)
    lam = mean_lon + np.deg2rad(1.915) * np.sin(g) + np.deg2rad(0.020) * np.sin(2.0 * g)
    eps = np.deg2rad(23.439 - 4e-7 * n)
    # ecliptic (cos λ, sin λ, 0) turned by the obliquity about the equinox direction
    return np.stack([np.cos(lam), np.cos(eps) * np.sin(lam), np.sin(eps) * np.sin(lam)], -1)


def greenwich_angle(epoch, t_s):
    """S(t) = GMST(epoch) + ω_E t [rad] (not wrapped, so that quaternions built from it stay continuous)."""
    return float(gmst(np.asarray(np.datetime64(epoch, "ns")))) + OMEGA_EARTH * np.asarray(t_s, float)


# ------------------------------------------------------------------------------ the control law
@dataclass(frozen=True)
class ControlLaw:
    """The numbers of the control law (:class:`recon.params.SimControl` in SI units)."""

    roll_rate: float = math.radians(0.1)  # ω_r [rad/s]
    roll_phase: float = 0.0  # φ0 [rad]
    bandwidth: float = 0.02  # ω_n [rad/s]
    damping: float = 0.9  # ζ
    max_torque: float = 0.05  # τ_max [N m per axis]
    max_slew_rate: float = math.radians(0.2)  # ω_max [rad/s]
    dump_gain: float = 1e-3  # k_d [1/s]
    max_dipole: float = 400.0  # m_max [A m² per axis]
    initial_wheel_momentum: tuple = (0.0, 0.0, 0.0)  # h0 [N m s, body]
    slews: tuple = ()  # ((at_s, offset_rad), ...) in time order

    @classmethod
    def from_params(cls, control) -> ControlLaw:
        """From ``simulation.control`` (a :class:`recon.params.SimControl`)."""
        return cls(math.radians(control.roll_rate_deg_s), math.radians(control.roll_phase_deg), control.bandwidth_rad_s,
                   control.damping, control.max_torque_Nm, math.radians(control.max_slew_rate_deg_s), control.dump_gain_s_inv,
                   control.max_dipole_Am2, tuple(control.initial_wheel_momentum_Nms),
                   tuple((s.at_s, math.radians(s.sun_offset_deg)) for s in control.slews))

    def offset(self, t_s):
        """Commanded Sun offset α [rad] at t_s (the last command at or before t_s)."""
        a = 0.0
        for at, off in self.slews:
            if t_s >= at:
                a = off
        return a

    def offsets(self, t_s):
        """:meth:`offset` of an array of times."""
        t = np.asarray(t_s, float)
        out = np.zeros(t.shape)
        for at, off in self.slews:
            out = np.where(t >= at, off, out)
        return out


def target_frame(law: ControlLaw, jd0, t_s, offset=None):
    """3×3 matrix whose columns are the target body axes in inertial components (see the module docstring)."""
    s = sun_direction(float(t_s), jd0)
    p = _cross(_E3, s)
    p /= math.sqrt(p @ p)
    n = _cross(s, p)
    a = law.offset(t_s) if offset is None else offset
    a1 = math.cos(a) * s + math.sin(a) * n
    b3 = _cross(a1, p)
    phi = law.roll_phase + law.roll_rate * t_s
    a2 = math.cos(phi) * p + math.sin(phi) * b3
    a3 = -math.sin(phi) * p + math.cos(phi) * b3
    return np.stack([a1, a2, a3], -1)


def target_quaternion(law: ControlLaw, epoch, t_s):
    """Target attitude body → Greenwich (scalar first, q0 ≥ 0) at times t_s (array), e.g. for the
    initial quaternion of a parameter file."""
    jd0 = float(julian_date(np.asarray(np.datetime64(epoch, "ns"))))
    t = np.atleast_1d(np.asarray(t_s, float))
    out = np.empty((len(t), 4))
    for i, ti in enumerate(t):
        qi = _qmul(_earth(-greenwich_angle(epoch, ti)), _mat_to_quat(target_frame(law, jd0, ti)))
        out[i] = qi if qi[0] >= 0 else -qi
    return out.reshape(np.shape(t_s) + (4,))


# ------------------------------------------------------------------------------ the integrator
@dataclass
class _Model:
    inertia: np.ndarray
    env: object
    epoch: np.datetime64
    jd0: float
    s0: float  # GMST(epoch)
    theta: np.ndarray  # (p, k, m, M0) as in recon.dynamics
    law: ControlLaw | None
    gravity_gradient: bool = True
    aerodynamic: bool = True
    magnetic: bool = True
    gm: float = GM_EARTH

    def __post_init__(self):
        self.p, self.k, self.m, self.m0 = (np.asarray(self.theta[i:i + 3], float) for i in (0, 3, 6, 9))
        if self.law is not None:
            self.k_w = 2.0 * self.law.damping * self.law.bandwidth
            self.k_a = self.law.bandwidth / (2.0 * self.law.damping)
            self.acc = 0.5 * self.law.max_torque / float(np.max(self.inertia))

    def omega(self, y):
        r = _qmat(y[0:4])
        return (r.T @ y[4:7] - y[7:10] - self.k) / self.inertia, r

    def control(self, t, y, w, r, b_body, offset):
        """(τ_w wheel torque on the body, m_c magnetorquer dipole, attitude error vector e) at (t, y),
        with the commanded Sun offset ``offset`` [rad]."""
        law = self.law
        h = y[7:10]
        rd = target_frame(law, self.jd0, t, offset).T @ r  # body → target
        e = _rotvec(_mat_to_quat(rd))
        x = math.sqrt(e @ e)
        w_t = rd.T @ np.array([law.roll_rate, 0.0, 0.0])
        if x > 0.0:
            f = self.k_a * x / math.sqrt(1.0 + self.k_a ** 2 * x / (2.0 * self.acc))
            g = law.max_slew_rate * math.tanh(f / law.max_slew_rate)
            w_c = w_t - (g / x) * e
        else:
            w_c = w_t
        u = self.inertia * (self.k_w * (w_c - w)) + _cross(w, self.inertia * w + h + self.k)
        tau = law.max_torque * np.tanh(u / law.max_torque)
        if law.dump_gain > 0.0 and b_body is not None:
            um = law.dump_gain * _cross(h, b_body) / (b_body @ b_body)
            m_c = law.max_dipole * np.tanh(um / law.max_dipole)
        else:
            m_c = np.zeros(3)
        return tau, m_c, e

    def rhs(self, t, y, offset=0.0):
        w, r = self.omega(y)
        need = self.gravity_gradient or self.aerodynamic or self.magnetic or (self.law is not None and self.law.dump_gain > 0)
        torque = self.m0.copy()
        b_body = None
        if need:
            r_g, v_g, rho, b_g = self.env.at(t)
            rs = r.T @ _r3(self.s0 + OMEGA_EARTH * t)  # Greenwich components → body components
            if self.gravity_gradient:
                rb = rs @ r_g
                rn = math.sqrt(r_g @ r_g)
                torque += (3.0 * self.gm / rn ** 5) * _cross(rb, self.inertia * rb)
            if self.aerodynamic:
                vb = rs @ v_g
                torque += (float(rho) * math.sqrt(v_g @ v_g)) * _cross(vb, self.p)
            if self.magnetic or self.law is not None:
                b_body = rs @ (np.asarray(b_g, float) * 1e-9)
        m_total = self.m.copy() if self.magnetic else np.zeros(3)
        tau = np.zeros(3)
        if self.law is not None:
            tau, m_c, _ = self.control(t, y, w, r, b_body, offset)
            m_total = m_total + m_c
        if b_body is not None:
            torque += _cross(m_total, b_body)
        q = y[0:4]
        qdot = 0.5 * _qmul(q, np.array([0.0, w[0], w[1], w[2]]))
        return np.concatenate([qdot, r @ torque, -tau])


@dataclass
class ControlledAttitude:
    """Dense solution of the controlled (or free) rotation over [t0, t1], s from ``epoch``.

    :meth:`state` gives what the free flights' truth gives (q body → Greenwich, ω body), so the
    simulator's measurement generation takes either.
    """

    epoch: np.datetime64
    t0: float
    t1: float
    pieces: list = field(repr=False)  # [(ta, tb, dense solution, Sun offset)], ta < tb, contiguous
    model: _Model = field(repr=False)
    nfev: int = 0
    n_steps: int = 0

    def _y(self, t):
        t = np.atleast_1d(np.asarray(t, float))
        if np.any((t < self.t0 - 1e-6) | (t > self.t1 + 1e-6)):
            raise ValueError(f"time outside the integrated span {self.t0:g}…{self.t1:g} s")
        ends = np.array([p[1] for p in self.pieces])
        k = np.minimum(np.searchsorted(ends, t, side="left"), len(self.pieces) - 1)
        y = np.empty((len(t), 10))
        for j in np.unique(k):
            m = k == j
            y[m] = self.pieces[j][2](t[m]).T
        return y, k

    def state_inertial(self, t):
        """(q body → inertial normalised, L inertial [N m s], h wheels [N m s, body]) at times t."""
        y, _ = self._y(t)
        q = y[:, 0:4] / np.linalg.norm(y[:, 0:4], axis=1, keepdims=True)
        shape = np.shape(t)
        return q.reshape(shape + (4,)), y[:, 4:7].reshape(shape + (3,)), y[:, 7:10].reshape(shape + (3,))

    def state(self, t):
        """(q body → Greenwich, normalised, scalar first; ω absolute, body axes [rad/s]) at times t."""
        y, _ = self._y(t)
        tt = np.atleast_1d(np.asarray(t, float))
        q = np.empty((len(tt), 4))
        w = np.empty((len(tt), 3))
        for i, (ti, yi) in enumerate(zip(tt, y, strict=True)):
            w[i], _ = self.model.omega(yi)
            qi = _qmul(_earth(-(self.model.s0 + OMEGA_EARTH * ti)), yi[0:4])
            q[i] = qi / math.sqrt(qi @ qi)
        shape = np.shape(t)
        return q.reshape(shape + (4,)), w.reshape(shape + (3,))

    def controls(self, t):
        """Wheel torque on the body [N m], magnetorquer dipole [A m²], attitude error vector [rad]
        (body axes) at times t; zeros without a control law."""
        y, k = self._y(t)
        tt = np.atleast_1d(np.asarray(t, float))
        out = np.zeros((3, len(tt), 3))
        if self.model.law is None:
            return tuple(o.reshape(np.shape(t) + (3,)) for o in out)
        for i, (ti, yi, ki) in enumerate(zip(tt, y, k, strict=True)):
            w, r = self.model.omega(yi)
            b_g = self.model.env.at(ti)[3]
            b_body = r.T @ _r3(self.model.s0 + OMEGA_EARTH * ti) @ (np.asarray(b_g, float) * 1e-9)
            out[0, i], out[1, i], out[2, i] = self.model.control(ti, yi, w, r, b_body, self.pieces[ki][3])
        return tuple(o.reshape(np.shape(t) + (3,)) for o in out)

    def sun_body(self, t):
        """Unit Sun vector in body axes at times t."""
        q, _, _ = self.state_inertial(t)
        s = np.reshape(sun_direction(t, self.model.jd0), (-1, 3))
        out = np.array([_qmat(qi).T @ si for qi, si in zip(np.reshape(q, (-1, 4)), s, strict=True)])
        return out.reshape(np.shape(t) + (3,))

    def target_x1(self, t):
        """Commanded direction of x1 (inertial), at times t."""
        law = self.model.law
        _, k = self._y(t)
        tt = np.atleast_1d(np.asarray(t, float))
        return np.array([target_frame(law, self.model.jd0, ti, self.pieces[ki][3])[:, 0]
                         for ti, ki in zip(tt, k, strict=True)]).reshape(np.shape(t) + (3,))


def integrate_truth(inertia_kgm2, env, epoch, t0, q0, w0, t1, *, theta=None, law: ControlLaw | None = None,
                    gravity_gradient=True, aerodynamic=True, magnetic=True, rtol=1e-10, atol_q=1e-13, atol_l=1e-10,
                    atol_h=1e-10, max_nfev=MAX_NFEV) -> ControlledAttitude:
    """Integrate the rotation from (q0 body → Greenwich, ω0 absolute body [rad/s]) at t0 to t1 > t0.

    Parameters
    ----------
    inertia_kgm2 : (3,)
        Principal moments [kg m²].
    env : recon.environment.Environment
        Position, velocity, density and field along the orbit (may be None when no torque needs it).
    epoch : datetime64
        Time origin of t0, t1 (UTC).
    theta : (12,), optional
        (p, k, m, M0) as in :mod:`recon.dynamics` (zeros by default).
    law : ControlLaw, optional
        The control law; None: no wheel torque and no magnetorquers (a free gyrostat).
    gravity_gradient, aerodynamic, magnetic : bool
        Which environmental torques act (the magnetic one is the own dipole m; the magnetorquers
        follow the law).
    rtol, atol_q, atol_l, atol_h
        DOP853 tolerances (q, L [N m s], h [N m s]).
    """
    inertia = np.asarray(inertia_kgm2, float)
    theta = np.zeros(12) if theta is None else np.asarray(theta, float)
    if inertia.shape != (3,) or np.any(inertia <= 0) or theta.shape != (12,):
        raise ValueError("inertia must be 3 positive moments and θ 12 numbers")
    if not t1 > t0:
        raise ValueError(f"bad integration interval {t0}…{t1}")
    epoch = np.datetime64(epoch, "ns")
    jd0 = float(julian_date(np.asarray(epoch)))
    s0 = float(gmst(np.asarray(epoch)))
    model = _Model(inertia, env, epoch, jd0, s0, theta, law, gravity_gradient, aerodynamic, magnetic)
    q0 = np.asarray(q0, float)
    q0 = q0 / np.linalg.norm(q0)
    qi0 = _qmul(_earth(s0 + OMEGA_EARTH * t0), q0)
    h0 = np.asarray(law.initial_wheel_momentum if law is not None else (0.0, 0.0, 0.0), float)
    l0 = _qmat(qi0) @ (inertia * np.asarray(w0, float) + h0 + model.k)
    y = np.concatenate([qi0, l0, h0])
    atol = np.concatenate([np.full(4, atol_q), np.full(3, atol_l), np.full(3, atol_h)])
    cuts = [t0] + ([at for at, _ in law.slews if t0 < at < t1] if law is not None else []) + [t1]
    nfev = 0

    def fun(t, yy, offset):
        nonlocal nfev
        nfev += 1
        if nfev > max_nfev:
            raise RuntimeError(f"controlled-attitude integration stopped at t = {t:.1f} s: more than {max_nfev:.3g} "
                               f"right-hand-side evaluations")
        return model.rhs(t, yy, offset)

    pieces, n_steps = [], 0
    for ta, tb in zip(cuts[:-1], cuts[1:], strict=True):
        # the command at ta holds on the whole piece [ta, tb] (the next one starts at tb)
        offset = law.offset(ta) if law is not None else 0.0
        sol = solve_ivp(fun, (ta, tb), y, method="DOP853", rtol=rtol, atol=atol, dense_output=True, args=(offset,))
        if sol.status != 0:
            raise RuntimeError(f"controlled-attitude integration stopped at t = {sol.t[-1]:.1f} s: {sol.message}")
        pieces.append((ta, tb, sol.sol, offset))
        n_steps += len(sol.t) - 1
        y = sol.y[:, -1]
    return ControlledAttitude(epoch, float(t0), float(t1), pieces, model, nfev, n_steps)


def integrate_controlled(sim, epoch, env, t1) -> ControlledAttitude:
    """The truth rotation of a controlled flight from ``simulation`` (:class:`recon.params.Simulation`
    with ``control``) over [0, t1]: called by :func:`recon.simulate.simulate`."""
    law = ControlLaw.from_params(sim.control)
    theta = np.concatenate([sim.p_m3, sim.k_kgm2_s, sim.m_Am2, sim.torque_Nm])
    return integrate_truth(sim.inertia_kgm2, env, epoch, 0.0, np.asarray(sim.initial_quaternion, float),
                           np.deg2rad(np.asarray(sim.initial_omega_deg_s, float)), t1, theta=theta, law=law)


def truth_variables(att: ControlledAttitude, t_s) -> dict:
    """Extra truth variables of a controlled flight at the truth times (xarray ``(dims, data, attrs)``)."""
    _, _, h = att.state_inertial(t_s)
    tau, m_c, e = att.controls(t_s)
    s_body = att.sun_body(t_s)
    q, _, _ = att.state_inertial(t_s)
    x1 = np.array([_qmat(qi)[:, 0] for qi in q])
    target = att.target_x1(t_s)
    law = att.model.law
    return {
        "wheel_momentum": (("time", "axis"), h, {"units": "N m s", "long_name": "reaction-wheel angular momentum, body axes"}),
        "control_torque": (("time", "axis"), tau, {"units": "N m", "long_name": "wheel torque on the body, body axes"}),
        "magnetorquer_dipole": (("time", "axis"), m_c, {"units": "A m2", "long_name": "momentum-dumping dipole, body axes"}),
        "attitude_error": ("time", np.linalg.norm(e, axis=1),
                           {"units": "rad", "long_name": "rotation angle from the target attitude"}),
        "sun_body": (("time", "axis"), s_body, {"units": "1", "long_name": "unit Sun vector in body axes"}),
        "sun_angle": ("time", np.arccos(np.clip(s_body[:, 0], -1.0, 1.0)), {"units": "rad", "long_name": "angle x1 to the Sun"}),
        "pointing_error": ("time", np.arccos(np.clip(np.sum(x1 * target, axis=1), -1.0, 1.0)),
                           {"units": "rad", "long_name": "angle of x1 from its commanded direction"}),
        "sun_offset_command": ("time", law.offsets(t_s), {"units": "rad", "long_name": "commanded angle of x1 from the Sun"}),
    }
