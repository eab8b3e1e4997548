"""The least-squares engine every batch estimator shares: Levenberg–Marquardt then Gauss–Newton
on the bias-eliminated residuals of Φ (2), the formal covariance and its condition, iterative
k·σ rejection of outliers, and the verdict on the fit (METHODS.md §1b).

A *problem* knows how to evaluate the residuals and their Jacobian at a point of its unknowns and
how to step from a point; the engine knows nothing of what the unknowns are:

    problem.evaluate(point, meas, free) -> Evaluation     (raises RuntimeError/ValueError when the
                                                            model cannot be evaluated there)
    problem.step(point, dz_full) -> point                  (dz over all components; zeros where fixed)
    problem.interval -> (t0, t1)

Stopping rules (:func:`refine`): converged as soon as the undamped Gauss–Newton step δ is below
``step_tol`` in the metric of the formal covariance, √(δᵀ JᵀJ δ / σ²) ≤ step_tol, i.e. any further
change is irrelevant against the uncertainty even along well-determined combinations of correlated
parameters. LM (from λ = 1e-3, ×10 on a failed step, ÷10 on success) hands over to GN when a step
gains less than ``lm_tol`` of Φ or after ``lm_max_iter`` steps; GN fails after ``gn_max_iter``
steps (``not_converged``). When no damped step decreases Φ any more, the fit counts as converged
if the step is below 0.1 (a minimum to within the integration noise) and as not converged
otherwise. And when an accepted step gains less than :data:`STALL_GAIN` = 1e-3 σ² of Φ while the
GN step is below :data:`STALL_STEP` = 0.5, the fit has *stalled* and counts as converged, with
the step size in its message: on an ill-conditioned, curved problem (the torque parameters on
intervals shorter than an orbit, condition ≳ 1e9) the full GN step overshoots the curved valley
— measured on a 1800-s M-3 interval: predicted gain 0.0013, actual loss 0.012 — and damped steps
creep along it by ~1e-3 σ² per iteration for ever; the estimate is then within half its 1-σ
ellipsoid of the minimum of the quadratic model, which the formal covariance already covers.

``settings`` is any object with the attributes of ``methods.lsq`` in the parameter file
(:class:`recon.params` holds their defaults).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import dynamics
from .status import Status

__all__ = ["Evaluation", "IntervalFit", "refine", "fit_with_rejection", "judge", "scaled_condition", "with_overrides",
           "consider_covariance", "STALL_STEP", "STALL_GAIN"]

#: Largest Mahalanobis GN step accepted as converged once the accepted steps gain nothing (a stall).
STALL_STEP = 0.5
#: A Gauss–Newton step gaining less than this × σ² of Φ has stalled (module docstring).
STALL_GAIN = 1e-3


@dataclass
class Evaluation:
    """Residuals at one point: r (m,) and J_r (m, n_free) in noise units, the eliminated biases
    Δ (s, 3) [nT], per-sample residuals (n, s, 3) [nT], the valid mask (n, s) and the model
    solution (what :meth:`IntervalFit.state` evaluates)."""

    r: np.ndarray
    jac: np.ndarray
    bias_nT: np.ndarray
    residual_nT: np.ndarray
    valid: np.ndarray
    solution: object
    n_prior: int = 0  # the last rows of r and jac are a prior's pseudo-residuals, not data

    def data_condition(self) -> float:
        """Scaled condition of the normal matrix of the data rows alone: whether the *data*
        determine the unknowns (a prior would hide an unobservable problem)."""
        j = self.jac[: len(self.r) - self.n_prior]
        return scaled_condition(j.T @ j)


@dataclass
class IntervalFit:
    """Result of one interval of any batch method, built by keyword.

    ``point`` is the estimate (a method-specific object with the initial state), ``solution`` the
    model solution over the interval, with ``state(t) -> (q, ω)`` and ``sensitivity(t)`` giving
    ∂(q, ω)/∂z (…, 7, n_z); ``covariance`` is that of the free components of z.
    """

    t0: float
    t1: float
    status: Status
    point: object = None
    solution: object = field(default=None, repr=False)
    bias_nT: np.ndarray = None  # (s, 3)
    covariance: np.ndarray = None  # (n_free, n_free)
    free: np.ndarray = None  # (n_z,) bool
    sigma2: float = np.nan  # variance factor (weighted residual variance)
    phi: float = np.nan
    rms_nT: np.ndarray = None  # (s, 3)
    n_used: int = 0
    n_rejected: int = 0
    iterations: int = 0
    condition: float = np.nan
    max_correlation: float = np.nan
    global_stage: bool = False
    message: str = ""
    rejected: np.ndarray = field(default=None, repr=False)  # (n, s) on the interval's samples
    residual_nT: np.ndarray = field(default=None, repr=False)  # (n, s, 3) h − ĥ − bias on them
    mounting_gain: np.ndarray = field(default=None, repr=False)  # (n_free, 3 s) ∂ẑ/∂δ when mountings are considered

    @property
    def ok(self) -> bool:
        return self.status == Status.OK

    def state(self, t_s):
        """(q body → Greenwich, ω [rad/s]) of the solution at times t_s."""
        return self.solution.state(t_s)

    def sigma_z(self):
        """Formal 1-σ of every component of z (NaN for the fixed ones)."""
        s = np.full(len(self.free), np.nan)
        if self.covariance is not None:
            s[self.free] = np.sqrt(np.diag(self.covariance))
        return s

    def state_sigma(self, t_s):
        """Formal 1-σ of the attitude (body-frame small angles, rad) and of ω (rad/s) at t_s,
        propagated through the sensitivities: P_y = S P_z Sᵀ."""
        s = self.solution.sensitivity(t_s)[..., self.free]
        q, _ = self.solution.state(t_s)
        # δθ = 2 Ξ(q)ᵀ δq maps a quaternion perturbation to a body-frame rotation
        xi_t = np.swapaxes(dynamics.xi(q), -1, -2)
        sa = 2.0 * np.einsum("...ij,...jk->...ik", xi_t, s[..., 0:4, :])
        sw = s[..., 4:7, :]
        pa = np.einsum("...ik,kl,...jl->...ij", sa, self.covariance, sa)
        pw = np.einsum("...ik,kl,...jl->...ij", sw, self.covariance, sw)
        return np.sqrt(np.diagonal(pa, axis1=-2, axis2=-1)), np.sqrt(np.diagonal(pw, axis1=-2, axis2=-1))


def with_overrides(settings, **changes):
    """A copy of ``settings`` (a pydantic model or a dataclass) with some fields changed."""
    if hasattr(settings, "model_copy"):
        return settings.model_copy(update=changes)
    from dataclasses import replace

    return replace(settings, **changes)


def consider_covariance(normal, j_z, j_c, cov_c):
    """What consider parameters c add to the covariance of ẑ: (G P_c Gᵀ, G).

    ẑ minimises Σ r(z, c)² at the assumed c = 0. G = ∂ẑ/∂c = −(J_zᵀ J_z)⁻¹ J_zᵀ J_c is how ẑ moves
    with the c put into the model (``normal`` = J_zᵀ J_z, prior rows included; ``j_z``, ``j_c`` the
    whitened Jacobians of the data rows with respect to z and c), so data made with a true c give
    ẑ − z = −G c, and Cov ẑ = σ̂² (J_zᵀ J_z)⁻¹ + G P_c Gᵀ (Bierman's consider covariance).
    """
    gain = -np.linalg.solve(normal, j_z.T @ j_c)
    return gain @ cov_c @ gain.T, gain


def scaled_condition(jtj) -> float:
    """Condition number of the normal matrix with unit diagonal (units drop out)."""
    sc = 1.0 / np.sqrt(np.maximum(np.diag(jtj), 1e-300))
    try:
        return float(np.linalg.cond(jtj * sc[:, None] * sc[None, :]))
    except np.linalg.LinAlgError:
        return np.inf


def _scatter(dz_free, free):
    dz = np.zeros(len(free))
    dz[free] = dz_free
    return dz


def refine(problem, meas, point, settings, free, lm=True, trace=None) -> IntervalFit:
    """Levenberg–Marquardt (Marquardt's diag(JᵀJ) scaling) then Gauss–Newton from ``point``.

    Returns an :class:`IntervalFit` (without the rejection loop, see :func:`fit_with_rejection`).
    ``trace``, a list, receives (iteration, λ, Φ, GN step size) of every iteration (diagnostics).
    """
    t0, t1 = problem.interval
    n_free = int(free.sum())
    try:
        ev = problem.evaluate(point, meas, free)
    except (RuntimeError, ValueError) as exc:
        return IntervalFit(t0=t0, t1=t1, status=Status.INTEGRATION_FAILED, point=point, free=free.copy(), message=str(exc))
    phi = ev.r @ ev.r
    if ev.data_condition() > settings.max_condition:
        # degenerate before any step: iterating would only wander along the null space
        fit = _finish(problem, meas, point, ev, free, phi, 0, Status.UNOBSERVABLE)
        fit.message = f"condition number {fit.condition:.3g} of the scaled normal matrix at the start"
        return fit
    lam = 1e-3 if lm else 0.0
    status, stalled = Status.NOT_CONVERGED, None
    it = gn_steps = 0
    dof = max(len(ev.r) - n_free, 1)
    while True:
        # normal equations JᵀJ δ = −Jᵀr
        jtj = ev.jac.T @ ev.jac
        g = ev.jac.T @ ev.r
        try:
            gn = -np.linalg.solve(jtj, g)
            # size of the undamped step in the metric of the formal covariance (σ² (JᵀJ)⁻¹):
            # marginal σ would hide steps along well-determined combinations of correlated parameters
            gn_size = np.sqrt(max(gn @ jtj @ gn, 0.0) / (phi / dof))
        except np.linalg.LinAlgError:
            gn, gn_size = np.full(n_free, np.inf), np.inf
        if trace is not None:
            trace.append((it, lam, phi, gn_size))
        if gn_size <= settings.step_tol:
            status = Status.OK
            break
        if it >= settings.lm_max_iter + settings.gn_max_iter or (lam == 0.0 and gn_steps >= settings.gn_max_iter):
            break
        it += 1
        d = np.diag(jtj).copy()
        d[d <= 0] = 1.0
        accepted = False
        for _ in range(12):  # damping adjustments within one iteration
            # (JᵀJ + λ diag(JᵀJ)) δ = −Jᵀr
            step = gn if lam == 0.0 else -np.linalg.solve(jtj + lam * np.diag(d), g)
            trial = problem.step(point, _scatter(step, free))
            try:
                out = problem.evaluate(trial, meas, free)
            except (RuntimeError, ValueError):
                out = None
            if out is not None and out.r @ out.r <= phi * (1 + 1e-12):
                accepted = True
                break
            lam = 1e-4 if lam == 0.0 else lam * 10.0  # a GN step that fails falls back to damping
        if not accepted:
            # no decrease possible: a minimum to within integration noise, if the step is small
            if gn_size <= 0.1:
                status = Status.OK
            break
        phi_new = out.r @ out.r
        rel = (phi - phi_new) / max(phi, 1e-300)
        gain = phi - phi_new
        point, ev, phi = trial, out, phi_new
        if gn_size <= STALL_STEP and gain < STALL_GAIN * phi / dof:
            # stalled a statistically negligible distance from the minimum (module docstring): the
            # full GN step no longer gains against the integration noise of Φ, damped ones creep
            status, stalled = Status.OK, gn_size
            if trace is not None:
                trace.append((it, lam, phi, gn_size))
            break
        if lam > 0.0:
            lam /= 10.0
            if rel < settings.lm_tol or it >= settings.lm_max_iter or lam < 1e-9:
                lam = 0.0  # switch to Gauss–Newton
        else:
            gn_steps += 1
    fit = _finish(problem, meas, point, ev, free, phi, it, status)
    if stalled is not None:
        fit.message = f"stalled at a Gauss–Newton step of {stalled:.2f} σ (gain < {STALL_GAIN:g} σ² a step)"
    return fit


def _finish(problem, meas, point, ev: Evaluation, free, phi, it, status) -> IntervalFit:
    t0, t1 = problem.interval
    n_free = int(free.sum())
    dof = max(len(ev.r) - n_free, 1)
    s2 = phi / dof
    jtj = ev.jac.T @ ev.jac
    cond = ev.data_condition()
    try:
        # formal covariance σ² (JᵀJ)⁻¹
        cov = np.linalg.inv(jtj) * s2
        with np.errstate(invalid="ignore"):  # a numerically singular case can have a negative diagonal
            corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
        maxcorr = float(np.max(np.abs(corr - np.eye(n_free))))
    except np.linalg.LinAlgError:
        cov, maxcorr = None, np.nan
    n_s = ev.valid.shape[1]
    rms = np.full((n_s, 3), np.nan)
    for s in range(n_s):
        if ev.valid[:, s].any():
            rms[s] = np.sqrt(np.mean(ev.residual_nT[ev.valid[:, s], s] ** 2, axis=0))
    return IntervalFit(t0=t0, t1=t1, status=status, point=point, solution=ev.solution, bias_nT=ev.bias_nT, covariance=cov,
                       free=free.copy(), sigma2=s2, phi=phi, rms_nT=rms, n_used=int(ev.valid.sum()),
                       n_rejected=int(meas.rejected.sum()), iterations=it, condition=cond, max_correlation=maxcorr,
                       rejected=meas.rejected.copy(), residual_nT=ev.residual_nT)


def fit_with_rejection(problem, meas, point, settings, free, lm=True) -> IntervalFit:
    """:func:`refine` with iterative k·σ rejection: a sample (one sensor's three axes) whose
    residual exceeds ``reject_sigma`` × that sensor-axis' RMS on any axis is rejected and the
    fit repeated from the current solution, until the rejected set stops changing; then
    :func:`judge`."""
    t0, t1 = problem.interval
    if meas.n_usable_times() < settings.min_samples:
        return IntervalFit(t0=t0, t1=t1, status=Status.TOO_FEW_SAMPLES, point=point, free=free.copy(),
                           message=f"{meas.n_usable_times()} usable samples")
    fit = refine(problem, meas, point, settings, free, lm=lm)
    for _ in range(settings.max_rejection_rounds):
        if fit.status not in (Status.OK, Status.NOT_CONVERGED) or fit.solution is None:
            break
        with np.errstate(invalid="ignore"):
            bad = np.any(np.abs(fit.residual_nT) > settings.reject_sigma * fit.rms_nT[None], axis=-1)
        bad &= np.all(np.isfinite(meas.h_nT), axis=-1)
        new = meas.rejected | bad
        if np.array_equal(new, meas.rejected):
            break
        meas = meas.with_rejected(new)
        fit = refine(problem, meas, fit.point, settings, free, lm=False)
    return judge(fit, settings)


def judge(fit: IntervalFit, settings) -> IntervalFit:
    """Status from the fit statistics: never a silent wrong answer."""
    if fit.status in (Status.OK, Status.UNOBSERVABLE):
        if not np.isfinite(fit.condition) or fit.condition > settings.max_condition or fit.covariance is None:
            fit.status, fit.message = Status.UNOBSERVABLE, f"condition number {fit.condition:.3g} of the scaled normal matrix"
        elif np.sqrt(fit.sigma2) > settings.bad_fit_factor:
            fit.status, fit.message = Status.BAD_FIT, f"weighted residual RMS {np.sqrt(fit.sigma2):.2f} (noise units)"
    return fit
