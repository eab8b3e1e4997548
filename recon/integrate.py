"""DOP853 integration of the attitude equations together with their variational equations,
with dense output (METHODS.md §1a, "Integration").

The estimation vector is z = (δφ, ω0, θ): δφ (3) a small body-frame rotation of the initial
attitude about a reference quaternion, q(t0) = q_ref ⊗ exp(δφ/2) — three independent
parameters, so the unit norm holds exactly —, ω0 (3) the initial absolute angular velocity and
θ (12) the torque parameters of :mod:`recon.dynamics`. Alongside y = (q, ω) we integrate
S = ∂y/∂z (7×18):  Ṡ = ∂f/∂y S + [0 | ∂f/∂θ],  S(t0) = [½ Ξ(q_ref), 0, 0; 0, I, 0].

``AttitudeSolution.state(t)`` and ``.sensitivity(t)`` evaluate the DOP853 dense-output
polynomials (7th order) at any, vectorised, times in the span: model measurements at every
sample time come from these polynomials, not from integrating to each sample.

The integrator is the compiled DOP853 of :mod:`recon.dop853` (the whole stepping loop, the
environment splines and the variational equations in one numba call); ``method="scipy"`` runs
scipy's ``solve_ivp(method="DOP853")`` on the same compiled right-hand side instead — the same
method and step control, kept for verification and as the fallback for an environment the
compiled path cannot read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

from . import dop853, dynamics

__all__ = ["N_Z", "Z_NAMES", "Z_UNITS", "Z_ATTITUDE", "Z_OMEGA", "Z_THETA", "MAX_RATE_RAD_S", "MAX_NFEV", "METHODS",
           "AttitudeSolution", "initial_sensitivity", "integrate_attitude"]

N_Z = 6 + dynamics.N_PARAM
Z_NAMES = ("dphi1", "dphi2", "dphi3", "omega1", "omega2", "omega3") + dynamics.PARAM_NAMES
Z_UNITS = ("rad",) * 3 + ("rad s-1",) * 3 + dynamics.PARAM_UNITS
#: Layout of z: the attitude increment δφ, the initial rate ω0 and the torque parameters θ.
Z_ATTITUDE = slice(0, 3)
Z_OMEGA = slice(3, 6)
Z_THETA = slice(6, N_Z)
#: Largest initial rate |ω0| [rad/s] accepted (≈ 57 °/s): beyond it no satellite but a diverged
#: estimate or bad data — and DOP853's cost grows with the rate (≈ 1.7e5 evaluations for 6200 s at 1 rad/s).
MAX_RATE_RAD_S = 1.0
#: Default cap on right-hand-side evaluations of one integration (≈ 8 times the 2.4e5 of the whole
#: simulated 12-day Foton M-3 flight); beyond it the integration stops with a RuntimeError.
MAX_NFEV = 2_000_000
#: Integrators of :func:`integrate_attitude`: the compiled DOP853 (default) and scipy's.
METHODS = ("dop853", "scipy")


@dataclass
class AttitudeSolution:
    """Dense solution of the attitude equations over [t0, t1] (seconds from ``epoch``)."""

    epoch: np.datetime64
    t0: float
    t1: float
    solution: object = field(repr=False)  # dop853.DenseSolution, or scipy's OdeSolution (method="scipy")
    with_sensitivity: bool
    nfev: int
    n_steps: int
    columns: np.ndarray = None  # which of the 18 columns of S were integrated (None: all)

    def _eval(self, t, lo=0, hi=None):
        """Components lo:hi of the dense solution at times t, shape t.shape + (hi − lo,)."""
        t = np.asarray(t, dtype=float)
        a, b = min(self.t0, self.t1), max(self.t0, self.t1)
        if np.any((t < a - 1e-6) | (t > b + 1e-6)):
            raise ValueError(f"time outside the integrated span {a:g}…{b:g} s")
        if isinstance(self.solution, dop853.DenseSolution):  # only the components asked for
            return self.solution.at(t, lo, hi)
        return np.moveaxis(self.solution(t), 0, -1)[..., lo:hi]

    def state(self, t):
        """(q body→Greenwich, ω rad/s) at times t; shapes (..., 4), (..., 3)."""
        y = self._eval(t, 0, dynamics.N_STATE)
        return y[..., 0:4], y[..., 4:7]

    def state_sensitivity(self, t):
        """(q, ω, S) at times t from one evaluation of the dense output: q (..., 4), ω (..., 3) and
        S (..., 7, n) the *integrated* columns of ∂(q, ω)/∂z only (``columns``, in that order; all
        18 when None), without the zero columns :meth:`sensitivity` fills in."""
        if not self.with_sensitivity:
            raise ValueError("this solution was integrated without variational equations")
        y = self._eval(t)
        n = dynamics.N_STATE
        return y[..., 0:4], y[..., 4:n], y[..., n:].reshape(y.shape[:-1] + (n, (y.shape[-1] - n) // n))

    def sensitivity(self, t):
        """∂(q, ω)/∂z at times t, shape (..., 7, 18); columns not integrated are zero."""
        if not self.with_sensitivity:
            raise ValueError("this solution was integrated without variational equations")
        y = self._eval(t, dynamics.N_STATE)
        cols = np.arange(N_Z) if self.columns is None else self.columns
        s = y.reshape(y.shape[:-1] + (dynamics.N_STATE, len(cols)))
        if len(cols) == N_Z:
            return s
        out = np.zeros(y.shape[:-1] + (dynamics.N_STATE, N_Z))
        out[..., cols] = s
        return out


def initial_sensitivity(q_ref):
    """S(t0) for q(t0) = q_ref ⊗ exp(δφ/2), ω(t0) = ω0."""
    s = np.zeros((dynamics.N_STATE, N_Z))
    s[0:4, Z_ATTITUDE] = 0.5 * dynamics.xi(q_ref)
    s[4:7, Z_OMEGA] = np.eye(3)
    return s


def _unit(q):
    """q / |q| of one finite quaternion (the value of :func:`recon.quaternion.normalize`, in floats:
    it runs before every integration)."""
    c = q.tolist()
    n = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2] + c[3] * c[3])
    if n == 0.0:
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return q / n


def integrate_attitude(body: dynamics.RigidBody, env, t0, q0, w0, theta, t1, *, sensitivities=True,
                       rtol=1e-10, atol_q=1e-13, atol_w=1e-15, atol_s=1e-9, epoch=None,
                       max_step=np.inf, columns=None, max_rate=MAX_RATE_RAD_S, max_nfev=MAX_NFEV,
                       method="dop853") -> AttitudeSolution:
    """Integrate from (q0, ω0) at t0 to t1 (either direction); DOP853 with dense output.

    ``columns`` (indices or a boolean mask over the 18 components of z) limits the variational
    equations to the parameters being estimated; the others' sensitivities read as zero.
    ``method`` is ``"dop853"`` (compiled, :mod:`recon.dop853`) or ``"scipy"`` (``solve_ivp``,
    same method, tolerances and step control; also used when ``env`` has no spline the compiled
    path can evaluate).

    Raises ``ValueError`` on non-finite input or a non-physical initial rate (|ω0| > ``max_rate``
    rad/s) and ``RuntimeError`` if the integrator cannot finish the interval, or not within
    ``max_nfev`` right-hand-side evaluations.
    """
    if method not in METHODS:
        raise ValueError(f"unknown integration method {method!r}: one of {METHODS}")
    q0 = np.asarray(q0, float)
    w0 = np.asarray(w0, float)
    theta = np.asarray(theta, float)
    if q0.shape != (4,) or w0.shape != (3,) or theta.shape != (dynamics.N_PARAM,):
        raise ValueError(f"q0, ω0, θ must have 4, 3 and {dynamics.N_PARAM} components")
    if not (np.isfinite(q0).all() and np.isfinite(w0).all() and np.isfinite(theta).all()):
        raise ValueError(f"non-finite initial state or parameters: q0={q0}, ω0={w0}, θ={theta}")
    w_abs = float(np.linalg.norm(w0))
    if w_abs > max_rate:
        raise ValueError(f"non-physical initial rate |ω0| = {w_abs:.3g} rad/s ({np.rad2deg(w_abs):.3g} °/s), "
                         f"above {max_rate:g} rad/s")
    if not np.isfinite(t1 - t0) or t1 == t0:
        raise ValueError(f"bad integration interval {t0}…{t1}")
    if env is not None:
        env.check_span(t0, t1)
    q0 = _unit(q0)
    n = dynamics.N_STATE
    if columns is None:
        cols = np.arange(N_Z)
    elif np.asarray(columns).dtype == bool and np.shape(columns) == (N_Z,):  # a mask: the common case, without isin
        cols = np.flatnonzero(columns)
    else:
        cols = np.flatnonzero(np.isin(np.arange(N_Z), np.arange(N_Z)[columns]))
    nc = len(cols) if sensitivities else 0
    # y0 = (q0, ω0, S(t0) of the carried columns), atol per component
    y0 = np.concatenate([q0, w0, initial_sensitivity(q0)[:, cols].ravel()] if sensitivities else [q0, w0])
    atol = np.repeat([atol_q, atol_w, atol_s], [4, 3, n * nc])
    epoch = epoch if epoch is not None else getattr(env, "epoch", None)
    spline = dop853.spline_arrays(env) if env is not None else None
    if method == "dop853" and (env is None or spline is not None):
        return _integrate_compiled(body, env, spline, float(t0), float(t1), y0, theta, rtol, atol, max_step,
                                   max_nfev, cols if sensitivities else None, epoch, None if columns is None else cols)
    if sensitivities:
        th_cols = cols[cols >= 6] - 6  # θ columns carried, as indices into ∂f/∂θ
        th_pos = np.flatnonzero(cols >= 6)

        def fun(t, y):
            f, a, b = dynamics.rhs(t, y[:n], theta, body, env, jacobian=True)
            s = y[n:].reshape(n, nc)
            ds = a @ s
            ds[:, th_pos] += b[:, th_cols]
            return np.concatenate([f, ds.ravel()])
    else:

        def fun(t, y):
            return dynamics.rhs(t, y, theta, body, env)

    nfev = 0

    def counted(t, y):
        nonlocal nfev
        nfev += 1
        if nfev > max_nfev:
            raise RuntimeError(f"attitude integration stopped at t = {t:.1f} s (target {t1}): more than {max_nfev:.3g} "
                               f"right-hand-side evaluations (|ω| = {np.linalg.norm(y[4:7]):.3g} rad/s)")
        return fun(t, y)

    sol = solve_ivp(counted, (float(t0), float(t1)), y0, method="DOP853", rtol=rtol, atol=atol,
                    dense_output=True, max_step=max_step)
    if sol.status != 0:
        raise RuntimeError(f"attitude integration stopped at t = {sol.t[-1]:.1f} s (target {t1}): {sol.message}")
    return AttitudeSolution(epoch, float(t0), float(t1), sol.sol, sensitivities, sol.nfev, len(sol.t) - 1,
                            None if columns is None else cols)


_NO_SPLINE = (np.zeros(2), np.zeros((4, 1, 10)))  # placeholders when no torque needs the environment
_RTOL_FLOOR = 100 * np.finfo(float).eps  # scipy's validate_tol: a smaller rtol is raised to it
_NFEV_LIMIT = np.iinfo(np.int64).max // 2


def _integrate_compiled(body, env, spline, t0, t1, y0, theta, rtol, atol, max_step, max_nfev, cols, epoch,
                        columns) -> AttitudeSolution:
    """The :mod:`recon.dop853` path of :func:`integrate_attitude` (inputs already checked)."""
    flags = dop853.rhs_flags(body, env is not None, spline is not None and spline[2])
    sx, sc = (spline[0], spline[1]) if flags[5] else _NO_SPLINE
    if cols is None:
        nc, th_cols, th_pos = 0, np.zeros(0, np.int64), np.zeros(0, np.int64)
    else:
        nc = len(cols)
        th_cols = (cols[cols >= 6] - 6).astype(np.int64)
        th_pos = np.flatnonzero(cols >= 6).astype(np.int64)
    rtol = max(float(rtol), _RTOL_FLOOR)
    cap = int(min(max_nfev, _NFEV_LIMIT))
    status, n_steps, ts, y_old, coeffs, nfev, t_at, w_at = dop853.integrate(
        t0, t1, np.ascontiguousarray(y0, dtype=float), rtol, np.ascontiguousarray(atol, dtype=float), float(max_step),
        cap, np.ascontiguousarray(theta, dtype=float), body.inertia_kgm2, float(body.gm), flags, sx, sc, nc, th_cols,
        th_pos)
    if status == dop853.NFEV_CAP:
        raise RuntimeError(f"attitude integration stopped at t = {t_at:.1f} s (target {t1}): more than {max_nfev:.3g} "
                           f"right-hand-side evaluations (|ω| = {w_at:.3g} rad/s)")
    if status == dop853.TOO_SMALL_STEP:  # scipy's message for the same failure
        raise RuntimeError(f"attitude integration stopped at t = {t_at:.1f} s (target {t1}): Required step size is "
                           f"less than spacing between numbers.")
    if status == dop853.NON_FINITE:
        raise RuntimeError(f"attitude integration stopped at t = {t_at:.1f} s (target {t1}): non-finite state or "
                           f"right-hand side (|ω| = {w_at:.3g} rad/s)")
    return AttitudeSolution(epoch, t0, t1, dop853.DenseSolution(ts, y_old, coeffs), cols is not None, int(nfev),
                            int(n_steps), columns)
