"""Chapter 2 kinematics (METHODS.md, Chapter 2): smoothing of rate-sensor data by trigonometric
polynomials, a second-order norm-preserving scheme for the quaternion of the body relative to
the Greenwich frame driven by the rate, its variational form, and first-order quaternion
interpolation between the nodes of the scheme.

**(a) Smoothing** (:func:`smooth_rate`). On [t0, t1] each axis of the rate-sensor readings (in
the sensor's own frame, where its noise, stuck axes and spikes are per axis) is fitted by least
squares with

    ω_i(t) ≈ a_0 + Σ_{k=1..K} [a_k cos(2πkτ/T) + b_k sin(2πkτ/T)],      τ = t − t0,   p = 2K + 1

and the smooth readings are turned into body axes by the sensor-to-body matrix (a linear map of
the coefficients). T = ``period_factor`` · (t1 − t0), by default 1.1 (t1 − t0): a little longer
than the interval, so that the series is *not* forced to take the same value and slope at both
ends (a basis of period t1 − t0 would tie ω(t0) to ω(t1); with T longer the wrap-around falls in
the 10 % of the period that holds no data, where the series is free). The order K of each axis
is chosen among 0 … ``max_order`` (and p ≤ n − 10) by generalised cross-validation,

    GCV(K) = n · RSS(K) / (n − p)²

(or AIC = n ln(RSS/n) + 2p, BIC = n ln(RSS/n) + p ln n, ``criterion``), all nested models from one
QR factorisation of the design matrix with columns (1, cos 1, sin 1, cos 2, …). Robustness:

* *stuck axis* — an axis whose readings repeat exactly (|Δ| ≤ ``stuck_tol``) over at least
  ``stuck_min_run`` consecutive samples is a bad sample run (:func:`stuck_runs`): those readings
  of that axis are excluded from its fit, flagged (``RateFit.stuck``) and named in
  ``RateFit.messages``; the smooth series bridges the run;
* *spikes* — iterative k·σ rejection per axis: after each fit, readings with a residual beyond
  ``reject_sigma`` × σ (σ from the median absolute deviation, so that a spike does not raise its
  own threshold) are rejected, the order is re-chosen and the fit repeated until the rejected set
  stops changing (at most ``max_rounds``). The set is re-decided each round from the current fit,
  so the neighbours of a spike that the first fit was pulled towards come back; the rejected
  readings are flagged (``RateFit.rejected``) and counted.

**(b) Kinematics.** The quaternion q of body x relative to Greenwich Y obeys

    q̇ = ½ q ⊗ (0, ω_rel),     ω_rel = ω − R(q)ᵀ ω_E e3

(ω the absolute rate in body axes, ω_E e3 = :data:`recon.constants.OMEGA_EARTH_VECTOR`). Since
q ⊗ (0, R(q)ᵀ u) = (0, u) ⊗ q, this is q̇ = ½ q ⊗ ω − ½ (0, ω_E e3) ⊗ q, a right and a left
multiplication that commute, so that exactly

    q(t) = E(t − t0) ⊗ q0 ⊗ P(t),     E(τ) = exp(−½ ω_E e3 τ),     Ṗ = ½ P ⊗ (0, ω),  P(t0) = 1

The scheme (:func:`propagate`) on nodes t_0 < … < t_N, Δt_k = t_{k+1} − t_k, with the midpoint
rate ω̄_k = ω(t_k + Δt_k/2):

    P_{k+1} = P_k ⊗ exp(½ Δt_k ω̄_k),      q_k = E(t_k − t_0) ⊗ q0 ⊗ P_k

i.e. q_{k+1} = E(Δt_k) ⊗ q_k ⊗ exp(½ Δt_k ω̄_k): the Earth-rotation part exactly, the body part
by the exponential midpoint rule (the second-order Magnus step). It agrees with
q_k ⊗ exp(½ Δt_k ω̄_rel,k+½) to second order, is exact for a constant rate, and every factor is a
unit quaternion, so |q| = 1 holds in exact arithmetic; each P_{k+1} is renormalised, which removes
only the floating-point rounding (≈ 1e-16 per step) that would otherwise random-walk.

*Variational form* (the Jacobian of the discrete scheme, exact): with the body-frame perturbation
δθ of q (q + δq = q ⊗ exp(δθ/2), δq = ½ Ξ(q) δθ, :func:`recon.dynamics.xi`),

    δθ_{k+1} = R(x_k)ᵀ δθ_k + Δt_k J_r(Δt_k ω̄_k) δω̄_k,      x_k = exp(½ Δt_k ω̄_k)

(J_r the right Jacobian, :func:`recon.quaternion.right_jacobian`); a perturbation δφ0 of the
initial attitude, q0 ⊗ exp(δφ0/2), enters as δθ_0 = δφ0. Computed in closed form:
R(P_k) δθ_k = δθ_0 + Σ_{j<k} R(P_{j+1}) Δt_j J_r(Δt_j ω̄_j) δω̄_j (a cumulative sum).

**(c) Interpolation** between nodes (:meth:`QuaternionPath.at`), first order in the rate:

    q(t) = E(t − t_0) ⊗ q0 ⊗ P_k ⊗ exp(½ (t − t_k) ω̄_k),      t_k ≤ t ≤ t_{k+1}

= q_k ⊗ exp(½ (t − t_k) ω_rel,k+½) to first order; its sensitivity is
δθ(t) = R(x)ᵀ δθ_k + (t − t_k) J_r((t − t_k) ω̄_k) δω̄_k.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular

from .. import quaternion as quat
from ..constants import OMEGA_EARTH_VECTOR
from .status import Status

__all__ = ["screen_rate_samples", "RateFit", "smooth_rate", "stuck_runs", "trig_design", "select_order", "QuaternionPath",
           "propagate", "earth_factor", "uniform_nodes", "PERIOD_FACTOR"]

PERIOD_FACTOR = 1.1  # T / (t1 − t0) of the trigonometric basis
AXES = ("x", "y", "z")


# ------------------------------------------------------------------------------ (a) smoothing

def trig_design(t, t0, period_s, order):
    """Design matrix (n, 2K + 1) with columns 1, cos(2πkτ/T), sin(2πkτ/T), k = 1..K (τ = t − t0),
    ordered so that the first 2K' + 1 columns are the basis of order K' ≤ K."""
    tau = np.asarray(t, float) - t0
    a = np.empty((len(tau), 2 * order + 1))
    a[:, 0] = 1.0
    if order:
        arg = 2.0 * np.pi * np.outer(tau, np.arange(1, order + 1)) / period_s
        a[:, 1::2] = np.cos(arg)
        a[:, 2::2] = np.sin(arg)
    return a


def select_order(rss, n, criterion="gcv"):
    """Criterion values (K_max + 1, …) for the residual sums of squares ``rss`` (K_max + 1, …) of
    the nested models of orders 0 … K_max on n samples, and the chosen order (…) (the minimum)."""
    rss = np.asarray(rss, float)
    p = (2 * np.arange(rss.shape[0]) + 1).reshape((-1,) + (1,) * (rss.ndim - 1))
    tiny = np.finfo(float).tiny
    if criterion == "gcv":
        c = n * rss / (n - p) ** 2.0
    elif criterion == "aic":
        c = n * np.log(np.maximum(rss, tiny) / n) + 2.0 * p
    elif criterion == "bic":
        c = n * np.log(np.maximum(rss, tiny) / n) + p * np.log(n)
    else:
        raise ValueError(f"order criterion {criterion!r}: use gcv, aic or bic")
    return c, np.argmin(c, axis=0)


def stuck_runs(t, y, min_run=10, tol=0.0):
    """Runs of at least ``min_run`` consecutive samples over which one axis of ``y`` (n, 3) does not
    change by more than ``tol``: (mask (n,) of the samples in such a run, list of
    (axis, first index, last index, value))."""
    y = np.asarray(y, float)
    mask = np.zeros(len(y), bool)
    runs = []
    if len(y) < max(min_run, 2):
        return mask, runs
    for a in range(y.shape[1]):
        same = np.abs(np.diff(y[:, a])) <= tol  # NaN compares False: a missing sample ends a run
        edges = np.diff(np.concatenate([[0], same.astype(np.int8), [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # same[s:e] all True
        for s, e in zip(starts, ends, strict=True):
            if e - s + 1 >= min_run:  # samples s … e
                mask[s:e + 1] = True
                runs.append((a, int(s), int(e), float(y[s, a])))
    return mask, runs


def screen_rate_samples(t_s, readings, consequence="excluded"):
    """The usable rate-sensor samples: finite, outside stuck-axis runs (:func:`stuck_runs`).

    Returns (good (n,) bool, flag (n, 3) int8 — 3 usable, 2 in a stuck run —, the stuck runs
    (axis, first, last, value) and a message naming each and ``consequence``, what the caller does
    with it)."""
    flag = np.full(readings.shape, 3, np.int8)
    stuck_any, runs = stuck_runs(t_s, readings)
    messages = [f"rate-sensor axis {'xyz'[a]} stuck at {v:.6g} rad/s over {e - s + 1} samples (t = {t_s[s]:.0f}–{t_s[e]:.0f} s): "
                f"{consequence}" for a, s, e, v in runs]
    for a, s, e, _ in runs:
        flag[s:e + 1, a] = 2
    return np.all(np.isfinite(readings), axis=1) & ~stuck_any, flag, runs, messages


@dataclass
class RateFit:
    """Trigonometric-polynomial smoothing of the rate-sensor readings on [t0, t1] (module docstring).

    Each *sensor* axis is fitted on its own (its own order, stuck runs and outliers); calling the
    fit gives the smooth rate turned by ``mount`` (sensor → body, ω_body = M ω_sensor: the body
    rate with the rate-sensor bias still in it), :meth:`sensor_value` the smooth readings.
    Per-sample masks (n, 3) are on the samples given to :func:`smooth_rate`, per axis."""

    t0: float
    t1: float
    period_s: float
    status: Status
    order: np.ndarray  # (3,) chosen K per sensor axis
    coef: np.ndarray = field(repr=False, default=None)  # (p_max, 3) sensor-frame coefficients, zero beyond 2K + 1
    cov: np.ndarray = field(repr=False, default=None)  # (3, p_max, p_max) formal covariance of each axis' coefficients
    rms: np.ndarray = None  # (3,) residual RMS on the used samples [rad/s]
    criterion: str = "gcv"
    criterion_values: np.ndarray = field(repr=False, default=None)  # (K_max + 1, 3), NaN beyond an axis' limit
    t_s: np.ndarray = field(repr=False, default=None)  # sample times
    residual: np.ndarray = field(repr=False, default=None)  # (n, 3) reading − smooth reading
    used: np.ndarray = field(repr=False, default=None)  # (n, 3) in the fit
    rejected: np.ndarray = field(repr=False, default=None)  # (n, 3) k·σ outliers
    stuck: np.ndarray = field(repr=False, default=None)  # (n, 3) in a stuck-axis run
    mount: np.ndarray = field(repr=False, default=None)  # (3, 3) sensor → body
    rounds: int = 0
    messages: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.status == Status.OK

    @property
    def n_used(self) -> int:
        """Samples with all three axes in the fit."""
        return int(self.used.all(axis=1).sum()) if self.used is not None else 0

    @property
    def n_rejected(self) -> int:
        """Samples with at least one axis rejected as an outlier."""
        return int(self.rejected.any(axis=1).sum()) if self.rejected is not None else 0

    @property
    def n_stuck(self) -> int:
        """Samples with at least one axis in a stuck run."""
        return int(self.stuck.any(axis=1).sum()) if self.stuck is not None else 0

    @property
    def message(self) -> str:
        return "; ".join(self.messages)

    def _design(self, t):
        if self.coef is None:
            raise ValueError(f"no rate fit on {self.t0:.0f}–{self.t1:.0f} s: {self.status}: {self.message}")
        return trig_design(np.atleast_1d(np.asarray(t, float)), self.t0, self.period_s, (self.coef.shape[0] - 1) // 2)

    def sensor_value(self, t):
        """The smooth rate-sensor readings (n, 3) at t [rad/s], sensor frame."""
        return self._design(t) @ self.coef

    def __call__(self, t):
        """The smooth rate in body axes (n, 3) at t [rad/s] (M ω_sensor, bias not removed)."""
        return self.sensor_value(t) @ self.mount.T

    def _design_derivative(self, t):
        """d/dt of the trigonometric basis at t, (n, 2 K_max + 1)."""
        t = np.atleast_1d(np.asarray(t, float))
        order = (self.coef.shape[0] - 1) // 2
        a = np.zeros((len(t), 2 * order + 1))
        if order:
            k = 2.0 * np.pi * np.arange(1, order + 1) / self.period_s
            arg = np.outer(t - self.t0, k)
            a[:, 1::2] = -k * np.sin(arg)  # d/dt cos = −k sin
            a[:, 2::2] = k * np.cos(arg)  # d/dt sin = k cos
        return a

    def derivative(self, t):
        """d/dt of the smooth body rate (n, 3) at t [rad/s²]: the angular acceleration ω̇ of the
        kinematic solution (the bias is constant), from the derivative of the trigonometric basis."""
        return (self._design_derivative(t) @ self.coef) @ self.mount.T

    def derivative_sigma(self, t):
        """Formal 1-σ (n, 3) [rad/s²] of :meth:`derivative` (ȧᵀ Cov ȧ per sensor axis, independent
        sensor axes turned into the body as :meth:`sigma` does): the smoothing noise alone, not the
        truncation of the series."""
        a = self._design_derivative(t)
        var = np.maximum(np.einsum("np,kpq,nq->nk", a, self.cov, a), 0.0)
        return np.sqrt(var @ (self.mount**2).T)

    def sensor_sigma(self, t):
        """Formal 1-σ (n, 3) of the smooth readings at t (aᵀ Cov a per axis)."""
        a = self._design(t)
        return np.sqrt(np.maximum(np.einsum("np,kpq,nq->nk", a, self.cov, a), 0.0))

    def sigma(self, t):
        """Formal 1-σ (n, 3) of the smooth body rate at t (independent sensor axes)."""
        return np.sqrt(self.sensor_sigma(t) ** 2 @ (self.mount**2).T)


def _fit_axis(t, y, usable, t0, period, k_max, criterion, reject_sigma, max_rounds, order):
    """One axis: order by the criterion and k·σ rejection, re-decided each round from the current
    fit (a rejected sample returns when it fits again; the spikes' neighbours, pulled by the first
    fit, are not lost). Returns (K, coef, cov, residual, used, rejected, criterion values, rounds)."""
    rejected = np.zeros(len(t), bool)
    for rnd in range(max_rounds + 1):
        use = usable & ~rejected
        n = int(use.sum())
        k_cap = int(min(k_max, (n - 10 - 1) // 2))
        a = trig_design(t, t0, period, k_cap)
        qm, rm = np.linalg.qr(a[use])
        yc = y[use] - y[use].mean()
        c = qm.T @ yc  # projections on the nested orthonormal bases
        rss = np.maximum(yc @ yc - np.cumsum(c**2)[0::2], 0.0)  # orders 0 … k_cap
        crit, k = select_order(rss, n, criterion)
        k = int(k) if order is None else min(int(order), k_cap)
        p = 2 * k + 1
        coef = solve_triangular(rm[:p, :p], qm[:, :p].T @ y[use])  # the nested least-squares solution
        res = y - a[:, :p] @ coef
        # robust σ (median absolute deviation): a spike does not raise its own threshold
        med = np.median(res[use])
        sig = 1.4826 * np.median(np.abs(res[use] - med))
        with np.errstate(invalid="ignore"):
            new = usable & (np.abs(res - med) > reject_sigma * max(sig, 1e-300))
        if np.array_equal(new, rejected) or rnd == max_rounds:
            break
        rejected = new
    use = usable & ~rejected
    r_inv = solve_triangular(rm[:p, :p], np.eye(p))
    s2 = float(res[use] @ res[use]) / max(int(use.sum()) - p, 1)
    return k, coef, s2 * (r_inv @ r_inv.T), res, use, rejected, crit, rnd


def smooth_rate(t, readings, t0=None, t1=None, *, mount=None, max_order=40, criterion="gcv", period_factor=PERIOD_FACTOR,
                reject_sigma=4.0, max_rounds=5, stuck_min_run=10, stuck_tol=0.0, min_samples=30, order=None) -> RateFit:
    """Least-squares smoothing of rate-sensor readings (n, 3) [rad/s] at times t by trigonometric
    polynomials on [t0, t1] (default: the first and last sample), each sensor axis with its own
    order chosen by ``criterion``, stuck runs excluded and k·σ outliers rejected (module docstring).

    ``mount`` (3, 3) is the sensor-to-body matrix the fit applies to give body rates. Each axis
    needs at least max(2 (2K + 1), ``min_samples``) usable samples for its chosen order K;
    otherwise the result has status ``too_few_samples`` (and no coefficients). ``order`` fixes K
    on every axis instead of choosing it (for comparisons).
    """
    t = np.asarray(t, float)
    y = np.asarray(readings, float)
    t0 = float(t[0]) if t0 is None else float(t0)
    t1 = float(t[-1]) if t1 is None else float(t1)
    mount = np.eye(3) if mount is None else np.asarray(mount, float)
    period = period_factor * (t1 - t0) if t1 > t0 else 1.0
    n_all = len(t)
    stuck_any, runs = stuck_runs(t, y, stuck_min_run, stuck_tol)
    stuck = np.zeros((n_all, 3), bool)
    for a, s, e, _ in runs:
        stuck[s:e + 1, a] = True
    usable = np.isfinite(y) & ~stuck
    messages = [f"rate-sensor axis {AXES[a]} stuck at {v:.6g} rad/s over {e - s + 1} samples (t = {t[s]:.0f}–{t[e]:.0f} s): "
                f"excluded as a bad sample run" for a, s, e, v in runs]
    n_missing = int((~np.isfinite(y)).any(axis=1).sum())
    if n_missing:
        messages.append(f"{n_missing} rate samples not finite (missing)")
    out = RateFit(t0=t0, t1=t1, period_s=period, status=Status.TOO_FEW_SAMPLES, order=np.zeros(3, int), criterion=criterion,
                  t_s=t, used=usable.copy(), rejected=np.zeros((n_all, 3), bool), stuck=stuck, mount=mount, messages=messages)
    n_use = usable.sum(axis=0)
    if n_use.min() < min_samples:
        worst = int(np.argmin(n_use))
        out.messages.append(f"{int(n_use[worst])} usable rate samples on axis {AXES[worst]}, fewer than {min_samples}")
        return out
    k_max = int(min(max_order if order is None else order, (n_use.min() - 10 - 1) // 2))
    axes = [_fit_axis(t, y[:, a], usable[:, a], t0, period, k_max, criterion, reject_sigma, max_rounds, order) for a in range(3)]
    p_max = 2 * max(ax[0] for ax in axes) + 1
    coef, cov = np.zeros((p_max, 3)), np.zeros((3, p_max, p_max))
    crit = np.full((k_max + 1, 3), np.nan)
    residual, used, rejected = np.empty((n_all, 3)), np.zeros((n_all, 3), bool), np.zeros((n_all, 3), bool)
    for a, (k, c, cv, res, use, rej, cr, _) in enumerate(axes):
        p = 2 * k + 1
        coef[:p, a], cov[a, :p, :p] = c, cv
        crit[: len(cr), a] = cr
        residual[:, a], used[:, a], rejected[:, a] = res, use, rej
    order_k = np.array([ax[0] for ax in axes], int)
    out.order, out.coef, out.cov, out.criterion_values = order_k, coef, cov, crit
    out.residual, out.used, out.rejected, out.rounds = residual, used, rejected, max(ax[7] for ax in axes)
    out.rms = np.array([np.sqrt(np.mean(residual[used[:, a], a] ** 2)) for a in range(3)])
    if rejected.any():
        out.messages.append(f"{int(rejected.any(axis=1).sum())} rate samples rejected beyond {reject_sigma:g} sigma "
                            f"(x, y, z: {', '.join(str(int(v)) for v in rejected.sum(axis=0))})")
    n_fit = used.sum(axis=0)
    need = np.maximum(2 * (2 * order_k + 1), min_samples)
    if np.any(n_fit < need):
        a = int(np.argmax(need - n_fit))
        out.status, out.coef = Status.TOO_FEW_SAMPLES, None
        out.messages.append(f"{int(n_fit[a])} usable rate samples on axis {AXES[a]}: its order K = {int(order_k[a])} needs "
                            f"at least max(2 (2K + 1), {min_samples}) = {int(need[a])}")
        return out
    out.status = Status.OK
    if order is None and np.any(order_k == k_max) and k_max < max_order:
        out.messages.append(f"order limited to K = {k_max} by the number of samples")
    return out


# ------------------------------------------------------------------------------ (b), (c) kinematics

def earth_factor(tau):
    """E(τ) = exp(−½ ω_E e3 τ) (…, 4): the Greenwich frame's rotation seen from the body over τ [s]."""
    return quat.from_rotation_vector(-np.asarray(tau, float)[..., None] * OMEGA_EARTH_VECTOR)


def uniform_nodes(t0, t1, step_s):
    """Nodes t0, t0 + h, …, t1 with h ≤ ``step_s`` the largest step that divides [t0, t1] evenly."""
    n = max(int(np.ceil((t1 - t0) / step_s - 1e-9)), 1)
    return np.linspace(t0, t1, n + 1)


def _mul(a, b):
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    return (a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3, a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1, a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0)


@dataclass
class QuaternionPath:
    """Result of :func:`propagate`: nodes, q0, the body-relative factors P_k, the midpoint rates and
    (optionally) the accumulated sensitivities D_k = R(P_k) δθ_k (N + 1, 3, n_z)."""

    t: np.ndarray  # (N + 1,) nodes
    q0: np.ndarray  # (4,)
    p: np.ndarray  # (N + 1, 4)
    omega_mid: np.ndarray  # (N, 3) absolute body rate on each step [rad/s]
    omega_jac: np.ndarray = field(repr=False, default=None)  # (N, 3, n_z) ∂ω̄_k/∂z
    d: np.ndarray = field(repr=False, default=None)  # (N + 1, 3, n_z)

    @property
    def q(self):
        """q_k at the nodes (N + 1, 4)."""
        return quat.multiply(earth_factor(self.t - self.t[0]), quat.multiply(self.q0, self.p))

    def _locate(self, t_s):
        t_s = np.atleast_1d(np.asarray(t_s, float))
        k = np.clip(np.searchsorted(self.t, t_s, side="right") - 1, 0, len(self.t) - 2)
        return t_s, k, t_s - self.t[k]

    def relative(self, t_s):
        """P(t) (n, 4), interpolated: the body's rotation since t_0, R(P) taking body components at t
        to those of the body frame at t_0 held fixed in inertial space."""
        _, k, tau = self._locate(t_s)
        return quat.multiply(self.p[k], quat.from_rotation_vector(tau[:, None] * self.omega_mid[k]))

    def at(self, t_s, sensitivities=False):
        """q(t) (n, 4) by the first-order interpolation (c); with ``sensitivities`` also the
        body-frame δθ(t) (n, 3, n_z), so that ∂q/∂z = ½ Ξ(q) δθ."""
        t_s, k, tau = self._locate(t_s)
        phi = tau[:, None] * self.omega_mid[k]
        x = quat.from_rotation_vector(phi)
        q = quat.multiply(earth_factor(t_s - self.t[0]), quat.multiply(self.q0, quat.multiply(self.p[k], x)))
        if not sensitivities:
            return q
        if self.d is None:
            raise ValueError("this path was propagated without the variational form (omega_jac)")
        # δθ_k = R(P_k)ᵀ D_k, then across the partial step
        rp = quat.to_matrix(self.p[k])
        theta_k = np.einsum("nji,njz->niz", rp, self.d[k])
        rx = quat.to_matrix(x)
        theta = np.einsum("nji,njz->niz", rx, theta_k)
        theta += tau[:, None, None] * np.einsum("nij,njz->niz", quat.right_jacobian(phi), self.omega_jac[k])
        return q, theta


def propagate(t_nodes, omega_mid, q0, *, omega_jac=None, theta0_jac=None, renormalise=True) -> QuaternionPath:
    """The second-order scheme (b) on the nodes ``t_nodes`` (N + 1,) with the absolute body rate
    ``omega_mid`` (N, 3) [rad/s] at the middle of each step, from q0 (body → Greenwich) at t_0.

    ``omega_jac`` (N, 3, n_z) = ∂ω̄_k/∂z and ``theta0_jac`` (3, n_z) = ∂δθ_0/∂z switch on the
    variational form; ``renormalise`` removes the floating-point rounding of the norm at each step.
    """
    t_nodes = np.asarray(t_nodes, float)
    omega_mid = np.asarray(omega_mid, float)
    dt = np.diff(t_nodes)
    if len(dt) != len(omega_mid) or np.any(dt <= 0):
        raise ValueError("need strictly increasing nodes and one midpoint rate per step")
    phi = dt[:, None] * omega_mid
    x = quat.from_rotation_vector(phi)
    p = np.empty((len(t_nodes), 4))
    cur = (1.0, 0.0, 0.0, 0.0)
    p[0] = cur
    for k, xk in enumerate(x.tolist()):
        cur = _mul(cur, xk)
        if renormalise:
            s = (cur[0] * cur[0] + cur[1] * cur[1] + cur[2] * cur[2] + cur[3] * cur[3]) ** -0.5
            cur = (cur[0] * s, cur[1] * s, cur[2] * s, cur[3] * s)
        p[k + 1] = cur
    path = QuaternionPath(t_nodes, quat.normalize(np.asarray(q0, float)), p, omega_mid)
    if omega_jac is not None:
        omega_jac = np.asarray(omega_jac, float)
        n_z = omega_jac.shape[-1]
        theta0 = np.zeros((3, n_z)) if theta0_jac is None else np.asarray(theta0_jac, float)
        # R(P_{k+1}) Δt_k J_r(φ_k) δω̄_k, summed: D_k = R(P_k) δθ_k
        inc = np.einsum("kij,kjl,klz->kiz", quat.to_matrix(p[1:]), quat.right_jacobian(phi) * dt[:, None, None], omega_jac)
        d = np.empty((len(t_nodes), 3, n_z))
        d[0] = theta0
        d[1:] = theta0[None] + np.cumsum(inc, axis=0)
        path.omega_jac, path.d = omega_jac, d
    return path
