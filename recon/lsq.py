"""Batch least squares over intervals of magnetometer data with the full motion model — the
dissertation's "integral statistical method" (METHODS.md §1b, Φ (2)).

On an interval [t0, t1] the reconstruction is the solution of the motion equations of
:mod:`recon.dynamics` that minimises

    Φ = Σ_s Σ_i { Σ_n [h_si(n) − ĥ_si(t_n)]² − N_s Δ_si² } / σ_s²,   Δ_si = mean_n [h_si(n) − ĥ_si(t_n)]   (2)

where ĥ_s(t) = M_sᵀ G(t)ᵀ H(t) is the IGRF field H along the orbit, rotated into the body by
the model attitude G(t) and into sensor s by its nominal mounting M_s. The constant bias Δ of
every sensor axis is eliminated analytically (it is the residual mean), so Φ is a sum of
squares of *centred* residuals, and its Jacobian is the centred model Jacobian. With one
sensor and σ = 1 this is exactly (2); several sensors enter with weights 1/σ_s² from the
parameter file.

Unknowns z = (δφ, ω0, θ_free): δφ a body-frame rotation of the initial attitude about the
current reference quaternion (three independent parameters, so the norm holds exactly), ω0 the
initial absolute angular velocity and the torque parameters switched on in the parameter file.
Model values and their derivatives at *every* sample time come from the DOP853 dense output of
the motion equations and their variational equations (:mod:`recon.integrate`).

Search, needing no knowledge of the motion (:func:`first_guess`):

1. *Algebraic first guess* on a short window: attitude-independent biases (|h − b| = |H|),
   body rate from the rotation of the measured field vector, ḃ ≈ −ω × b, then a grid around it
   over which the initial attitude is solved in closed form (Wahba's problem by SVD) for a
   uniform rotation; the best few are polished by variable projection.
2. *Growing window*: each candidate is fitted with the full dynamics on windows that double in
   length up to the interval; torque parameters join once the window is long enough.
3. *Levenberg–Marquardt, then Gauss–Newton* on the whole interval (:func:`refine`), with
   iterative k·σ rejection of outliers.

Stopping rules (:func:`refine`): the fit has converged as soon as the undamped Gauss–Newton
step δ is below ``step_tol`` (1e-2) in the metric of the formal covariance,
√(δᵀ JᵀJ δ / σ²) ≤ 1e-2, i.e. any further change is irrelevant against the uncertainty even
along well-determined combinations of correlated parameters. LM (from λ = 1e-3, ×10 on a failed step, ÷10 on
success) hands over to GN when a step gains less than ``lm_tol`` (1e-6) of Φ or after
``lm_max_iter`` steps; GN fails after ``gn_max_iter`` steps (status ``not_converged``). When no
damped step decreases Φ any more, the fit counts as converged if that size is below 0.1
(a minimum to within the integration noise) and as not converged otherwise.

Along a chain of overlapping intervals (:func:`reconstruct`) each interval starts from the
previous solution, evaluated at the new start (it lies inside the previous interval), and falls
back to the global stage when that fit does not converge or its residuals are too large.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import dynamics
from . import quaternion as quat
from .constants import OMEGA_EARTH
from .integrate import N_Z, Z_NAMES, integrate_attitude

_WE = np.array([0.0, 0.0, OMEGA_EARTH])

STATUS_OK = "ok"
STATUS_FEW = "too_few_samples"
STATUS_UNOBSERVABLE = "unobservable"
STATUS_NOT_CONVERGED = "not_converged"
STATUS_BAD_FIT = "bad_fit"
STATUS_FAILED = "integration_failed"


# ------------------------------------------------------------------------------ set-up
@dataclass
class Model:
    """What the estimator knows of the satellite: inertia, sensor mountings and noise, the
    initial guesses of the torque parameters and which of them are estimated."""

    body: dynamics.RigidBody
    sensors: list
    mounts: np.ndarray  # (s, 3, 3) sensor → body
    sigma_nT: np.ndarray  # (s,)
    theta_prior: np.ndarray  # (12,)
    free: np.ndarray  # (18,) bool: which components of z are estimated

    @classmethod
    def from_params(cls, cfg: dict, sensors=None):
        """From a parameter file's dict; ``sensors`` defaults to those with ``use: true``."""
        mags = cfg["magnetometers"]
        if sensors is None:
            sensors = [s for s, m in mags.items() if m.get("use", True)]
        sensors = [str(s) for s in sensors]
        unknown = [s for s in sensors if s not in mags]
        if unknown:
            raise ValueError(f"sensors {unknown} are not in the parameter file (known: {list(mags)})")
        if not sensors:
            raise ValueError("no magnetometer selected for the reconstruction")
        mounts = np.array([np.asarray(mags[s]["sensor_to_body"], float) for s in sensors])
        sigma = np.array([float(mags[s].get("noise_nT", 200.0)) for s in sensors])
        blocks = [("aerodynamics", "p_m3"), ("gyrostatic", "k_kgm2_s"), ("dipole", "m_Am2"), ("constant_torque", "M0_Nm")]
        prior, free = [], [True] * 6
        for sec, key in blocks:
            c = cfg.get(sec) or {}
            prior += list(c.get(key, [0.0, 0.0, 0.0]))
            free += [bool(e) for e in c.get("estimate", [False, False, False])]
        return cls(dynamics.RigidBody(cfg["inertia_kgm2"]), sensors, mounts, sigma, np.array(prior, float), np.array(free))

    @property
    def n_sensors(self):
        return len(self.sensors)


@dataclass
class Measurements:
    """Magnetometer samples on an interval: times [s from the epoch], readings (n, s, 3) in
    each sensor's frame (NaN = missing) and a mask of samples rejected as outliers."""

    t_s: np.ndarray
    h_nT: np.ndarray
    rejected: np.ndarray = None  # (n, s) bool

    def __post_init__(self):
        if self.rejected is None:
            self.rejected = np.zeros(self.h_nT.shape[:2], bool)

    @property
    def valid(self):
        """(n, s) samples that enter Φ: all three axes finite and not rejected."""
        return np.all(np.isfinite(self.h_nT), axis=-1) & ~self.rejected

    def window(self, t_a, t_b):
        m = (self.t_s >= t_a) & (self.t_s <= t_b)
        return Measurements(self.t_s[m], self.h_nT[m], self.rejected[m])


@dataclass
class Guess:
    """A point of the search: initial attitude and absolute rate at t0, torque parameters."""

    t0: float
    q0: np.ndarray
    w0: np.ndarray
    theta: np.ndarray

    def updated(self, dz_full):
        """Multiplicative attitude update q_ref ⊗ exp(δφ/2), additive for the rest."""
        q = quat.normalize(quat.multiply(self.q0, quat.from_rotation_vector(dz_full[0:3])))
        return Guess(self.t0, q, self.w0 + dz_full[3:6], self.theta + dz_full[6:])


@dataclass
class Fit:
    """Result of one interval."""

    t0: float
    t1: float
    status: str
    guess: Guess = None
    solution: object = field(default=None, repr=False)
    bias_nT: np.ndarray = None  # (s, 3)
    covariance: np.ndarray = None  # (n_free, n_free) of the free components of z
    free: np.ndarray = None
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

    @property
    def ok(self):
        return self.status == STATUS_OK

    def sigma_z(self):
        """Formal 1-σ of all 18 components of z (NaN for the fixed ones)."""
        s = np.full(N_Z, np.nan)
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


# ------------------------------------------------------------------------ measurement model
def model_field(model: Model, solution, env, t_s, jacobian=False):
    """ĥ (n, s, 3) [nT] in each sensor's frame at t_s; with ``jacobian`` also ∂ĥ/∂z (n, s, 3, 18)."""
    q, _ = solution.state(t_s)
    b_g = env.at(t_s)[3]
    b_body = dynamics.to_body(q, b_g)
    h = np.einsum("sji,nj->nsi", model.mounts, b_body)
    if not jacobian:
        return h
    jb = np.einsum("nij,njk->nik", dynamics.to_body_jacobian(q, b_g), solution.sensitivity(t_s)[:, 0:4, :])
    return h, np.einsum("sji,njk->nsik", model.mounts, jb)


def centred_residuals(model: Model, meas: Measurements, h_model, jac=None, free=None):
    """Residuals of Φ (2) with the bias eliminated: r = (h − ĥ − Δ)/σ on the valid samples.

    Returns (r (m,), J_r (m, n_free) or None, Δ (s, 3), per-sample residual (n, s, 3) in nT,
    valid mask (n, s)). J_r = −(∂ĥ/∂z − mean)/σ, the exact Jacobian of the centred residual.
    """
    valid = meas.valid
    e = meas.h_nT - h_model
    n_s = valid.sum(axis=0)  # samples per sensor
    bias = np.full((model.n_sensors, 3), np.nan)
    rs, js = [], []
    for s in range(model.n_sensors):
        v = valid[:, s]
        if n_s[s] == 0:
            continue
        bias[s] = e[v, s].mean(axis=0)
        rs.append(((e[v, s] - bias[s]) / model.sigma_nT[s]).ravel())
        if jac is not None:
            j = jac[v, s][..., free]
            js.append((-(j - j.mean(axis=0)) / model.sigma_nT[s]).reshape(-1, j.shape[-1]))
    r = np.concatenate(rs) if rs else np.zeros(0)
    jr = (np.concatenate(js) if js else np.zeros((0, int(np.sum(free))))) if jac is not None else None
    return r, jr, bias, e - bias[None], valid


# ------------------------------------------------------------------------------ refinement
@dataclass
class Settings:
    """Search and stopping settings (``methods.lsq`` in the parameter file)."""

    reject_sigma: float = 4.0
    min_samples: int = 60
    lm_max_iter: int = 30
    lm_tol: float = 1e-6
    gn_max_iter: int = 15
    step_tol: float = 1e-2  # GN converged when the step's Mahalanobis size (formal covariance) ≤ step_tol
    max_rejection_rounds: int = 5
    max_condition: float = 1e12
    bad_fit_factor: float = 2.0  # weighted RMS above this × 1 means the model does not fit
    first_window_s: float = 300.0
    rtol: float = 1e-10

    @classmethod
    def from_params(cls, cfg: dict):
        c = dict((cfg.get("methods") or {}).get("lsq", {}))
        names = cls.__dataclass_fields__
        return cls(**{k: v for k, v in c.items() if k in names})


def _solve(model, env, meas, guess, t1, free, rtol, with_jac=True):
    sol = integrate_attitude(model.body, env, guess.t0, guess.q0, guess.w0, guess.theta, t1,
                             sensitivities=with_jac, rtol=rtol, columns=free)
    out = model_field(model, sol, env, meas.t_s, jacobian=with_jac)
    h, jac = out if with_jac else (out, None)
    r, jr, bias, res, valid = centred_residuals(model, meas, h, jac, free)
    return sol, r, jr, bias, res, valid


def _scatter(dz_free, free):
    dz = np.zeros(N_Z)
    dz[free] = dz_free
    return dz


def refine(model: Model, env, meas: Measurements, guess: Guess, t1, free=None, settings=None,
           lm=True):
    """Levenberg–Marquardt (Marquardt's diag(JᵀJ) scaling) then Gauss–Newton from ``guess``.

    Returns a :class:`Fit` (without the rejection loop, see :func:`fit_interval`).
    """
    settings = settings or Settings()
    free = model.free if free is None else free
    n_free = int(free.sum())
    try:
        sol, r, jr, bias, res, valid = _solve(model, env, meas, guess, t1, free, settings.rtol)
    except (RuntimeError, ValueError) as exc:
        return Fit(guess.t0, t1, STATUS_FAILED, guess, message=str(exc))
    phi = r @ r
    if _scaled_condition(jr.T @ jr) > settings.max_condition:
        # degenerate before any step: iterating would only wander along the null space
        fit = _finish(model, meas, guess, sol, t1, r, jr, bias, res, valid, free, phi, 0, STATUS_UNOBSERVABLE)
        fit.message = f"condition number {fit.condition:.3g} of the scaled normal matrix at the start"
        return fit
    lam = 1e-3 if lm else 0.0
    status = STATUS_NOT_CONVERGED
    it = gn_steps = 0
    dof = max(len(r) - n_free, 1)
    while True:
        jtj = jr.T @ jr
        g = jr.T @ r
        try:
            gn = -np.linalg.solve(jtj, g)
            # size of the undamped step in the metric of the formal covariance (σ² (JᵀJ)⁻¹):
            # marginal σ would hide steps along well-determined combinations of correlated parameters
            gn_size = np.sqrt(max(gn @ jtj @ gn, 0.0) / (phi / dof))
        except np.linalg.LinAlgError:
            gn, gn_size = np.full(n_free, np.inf), np.inf
        # converged: the undamped step is negligible against the formal uncertainty
        if gn_size <= settings.step_tol:
            status = STATUS_OK
            break
        if it >= settings.lm_max_iter + settings.gn_max_iter or (lam == 0.0 and gn_steps >= settings.gn_max_iter):
            break
        it += 1
        d = np.diag(jtj).copy()
        d[d <= 0] = 1.0
        accepted = False
        for _ in range(12):  # damping adjustments within one iteration
            step = gn if lam == 0.0 else -np.linalg.solve(jtj + lam * np.diag(d), g)
            trial = guess.updated(_scatter(step, free))
            try:
                out = _solve(model, env, meas, trial, t1, free, settings.rtol)
            except (RuntimeError, ValueError):
                out = None
            if out is not None and out[1] @ out[1] <= phi * (1 + 1e-12):
                accepted = True
                break
            lam = 1e-4 if lam == 0.0 else lam * 10.0  # a GN step that fails falls back to damping
        if not accepted:
            # no decrease possible: a minimum to within integration noise, if the step is small
            if gn_size <= 0.1:
                status = STATUS_OK
            break
        phi_new = out[1] @ out[1]
        rel = (phi - phi_new) / max(phi, 1e-300)
        guess = trial
        sol, r, jr, bias, res, valid = out
        phi = phi_new
        if lam > 0.0:
            lam /= 10.0
            if rel < settings.lm_tol or it >= settings.lm_max_iter or lam < 1e-9:
                lam = 0.0  # switch to Gauss–Newton
        else:
            gn_steps += 1
    return _finish(model, meas, guess, sol, t1, r, jr, bias, res, valid, free, phi, it, status)


def _scaled_condition(jtj):
    """Condition number of the normal matrix with unit diagonal (units drop out)."""
    sc = 1.0 / np.sqrt(np.maximum(np.diag(jtj), 1e-300))
    try:
        return float(np.linalg.cond(jtj * sc[:, None] * sc[None, :]))
    except np.linalg.LinAlgError:
        return np.inf


def _finish(model, meas, guess, sol, t1, r, jr, bias, res, valid, free, phi, it, status):
    m = len(r)
    n_free = int(free.sum())
    dof = max(m - n_free, 1)
    s2 = phi / dof
    jtj = jr.T @ jr
    cond = _scaled_condition(jtj)
    try:
        cov = np.linalg.inv(jtj) * s2
        with np.errstate(invalid="ignore"):  # a numerically singular case can have a negative diagonal
            corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
        maxcorr = float(np.max(np.abs(corr - np.eye(n_free))))
    except np.linalg.LinAlgError:
        cov, maxcorr = None, np.nan
    rms = np.full((model.n_sensors, 3), np.nan)
    for s in range(model.n_sensors):
        if valid[:, s].any():
            rms[s] = np.sqrt(np.mean(res[valid[:, s], s] ** 2, axis=0))
    return Fit(guess.t0, t1, status, guess, sol, bias, cov, free.copy(), s2, phi, rms, int(valid.sum()),
               int(meas.rejected.sum()), it, cond, maxcorr, rejected=meas.rejected.copy(), residual_nT=res)


def fit_interval(model: Model, env, meas: Measurements, guess: Guess, t1, settings=None, lm=True):
    """:func:`refine` with iterative k·σ rejection: a sample (one sensor's three axes) whose
    residual exceeds ``reject_sigma`` × that sensor-axis' RMS on any axis is rejected and the
    fit repeated from the current solution, until the rejected set stops changing."""
    settings = settings or Settings()
    if (meas.valid.sum(axis=1) > 0).sum() < settings.min_samples:
        return Fit(guess.t0, t1, STATUS_FEW, guess, message=f"{int((meas.valid.sum(axis=1) > 0).sum())} usable samples")
    fit = refine(model, env, meas, guess, t1, settings=settings, lm=lm)
    for _ in range(settings.max_rejection_rounds):
        if fit.status not in (STATUS_OK, STATUS_NOT_CONVERGED) or fit.solution is None:
            break
        with np.errstate(invalid="ignore"):
            bad = np.any(np.abs(fit.residual_nT) > settings.reject_sigma * fit.rms_nT[None], axis=-1)
        bad &= np.all(np.isfinite(meas.h_nT), axis=-1)
        new = meas.rejected | bad
        if np.array_equal(new, meas.rejected):
            break
        meas = Measurements(meas.t_s, meas.h_nT, new)
        fit = refine(model, env, meas, fit.guess, t1, settings=settings, lm=False)
    return _judge(fit, settings)


def _judge(fit: Fit, settings: Settings):
    """Status from the fit statistics: never a silent wrong answer."""
    if fit.status in (STATUS_OK, STATUS_UNOBSERVABLE):
        if not np.isfinite(fit.condition) or fit.condition > settings.max_condition or fit.covariance is None:
            fit.status, fit.message = STATUS_UNOBSERVABLE, f"condition number {fit.condition:.3g} of the scaled normal matrix"
        elif np.sqrt(fit.sigma2) > settings.bad_fit_factor:
            fit.status, fit.message = STATUS_BAD_FIT, f"weighted residual RMS {np.sqrt(fit.sigma2):.2f} (noise units)"
    return fit


# ------------------------------------------------------------------- global first stage
def _exp_rotation(w, tau):
    """exp([w]× τ) for rates w (K, 3) and times τ (n,): (K, n, 3, 3) by Rodrigues' formula."""
    phi = w[:, None, :] * tau[None, :, None]
    ang = np.linalg.norm(phi, axis=-1)
    safe = np.where(ang > 1e-12, ang, 1.0)
    kx = dynamics.skew(phi / safe[..., None])
    s, c = np.sin(ang)[..., None, None], (1.0 - np.cos(ang))[..., None, None]
    return np.eye(3) + s * kx + c * (kx @ kx)


def _wahba(w, tau, b_body, h_ref):
    """For uniform rotation at body rates w (K, 3) relative to the reference frame, the best
    initial orientation G0 (K, 3, 3) with b(τ) = exp(−[w]τ) G0ᵀ H(τ), and its cost Σ|G0 u − H|²."""
    e = _exp_rotation(w, tau)
    u = np.einsum("knij,nj->kni", e, b_body)
    bmat = np.einsum("ni,knj->kij", h_ref, u)
    uu, s, vt = np.linalg.svd(bmat)
    d = np.sign(np.linalg.det(uu) * np.linalg.det(vt))
    g0 = uu @ (np.concatenate([np.ones((len(w), 2)), d[:, None]], axis=1)[:, :, None] * vt)
    s[:, 2] *= d
    cost = np.sum(b_body**2) + np.sum(h_ref**2) - 2.0 * s.sum(axis=1)
    return g0, np.maximum(cost, 0.0)


def _field_derivative(t, b, half_width_s=45.0):
    """ḃ at every sample by local quadratic fits over ±``half_width_s``."""
    out = np.full_like(b, np.nan)
    for i, ti in enumerate(t):
        m = np.abs(t - ti) <= half_width_s
        if m.sum() >= 5:
            tau = t[m] - ti
            a = np.stack([np.ones_like(tau), tau, tau**2], 1)
            out[i] = np.linalg.lstsq(a, b[m], rcond=None)[0][1]
    return out


@dataclass
class Candidate:
    guess: Guess
    cost: float


def kinematic_candidates(model: Model, env, meas: Measurements, t0, window_s=300.0, n_keep=6):
    """Stage 1 of the global search: candidates (q0, ω0) at t0 from the first ``window_s`` of
    data, with no prior knowledge of the motion.

    Biases come from the attitude-independent fit |h − b| = |H| on all of ``meas``; the body
    rate relative to the Greenwich frame from ḃ ≈ b × ω (the rotation of the measured vector),
    then a grid of ±0.24 °/s around it, on which the initial attitude of a uniform rotation is
    solved in closed form (Wahba); the best ``n_keep`` are polished by variable projection.
    """
    from scipy.optimize import least_squares

    from .magnetometers import attitude_independent_bias

    b_model_all = env.at(meas.t_s)[3]
    mag_all = np.linalg.norm(b_model_all, axis=1)
    win = (meas.t_s >= t0) & (meas.t_s <= t0 + window_s)
    t_w = meas.t_s[win] - t0
    h_ref = b_model_all[win]
    bodies, refs, taus, weights = [], [], [], []
    for s in range(model.n_sensors):
        h = np.where(meas.valid[:, s, None], meas.h_nT[:, s], np.nan)
        if np.sum(np.all(np.isfinite(h), 1)) < 20:
            continue
        bias, _, _ = attitude_independent_bias(h, mag_all)
        hs = h[win] - bias
        dev = np.linalg.norm(hs, axis=1) - np.linalg.norm(h_ref, axis=1)
        ok = np.isfinite(dev)
        if ok.sum() < 10:
            continue
        mad = 1.4826 * np.median(np.abs(dev[ok] - np.median(dev[ok]))) + 1e-9
        ok &= np.abs(dev - np.median(dev[ok])) < 5.0 * max(mad, model.sigma_nT[s])
        bodies.append(hs[ok] @ model.mounts[s].T)  # into the body: v_body = M v_sensor
        refs.append(h_ref[ok])
        taus.append(t_w[ok])
        weights.append(np.full(ok.sum(), 1.0 / model.sigma_nT[s]))
    if not bodies or sum(len(t) for t in taus) < 20:
        return []
    order = np.argsort(np.concatenate(taus), kind="stable")
    tau = np.concatenate(taus)[order]
    b_body = np.concatenate(bodies)[order]
    h_ref = np.concatenate(refs)[order]
    # rate from the rotation of the field vector: [b]× ω = ḃ − Gᵀ Ḣ, the last term ignored here
    bdot = _field_derivative(tau, b_body)
    ok = np.all(np.isfinite(bdot), 1)
    bx = dynamics.skew(b_body[ok])
    w_est = np.linalg.lstsq(bx.reshape(-1, 3), bdot[ok].ravel(), rcond=1e-6)[0] if ok.sum() >= 3 else np.zeros(3)
    step = np.deg2rad(0.06)
    g = np.arange(-4, 5) * step
    grid = w_est + np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    _, cost = _wahba(grid, tau, b_body, h_ref)
    picks = []
    for k in np.argsort(cost):
        if all(np.linalg.norm(grid[k] - grid[j]) > 1.5 * step for j in picks):
            picks.append(k)
        if len(picks) >= n_keep:
            break
    out = []
    for k in picks:
        def resid(w):
            g0, _ = _wahba(w[None], tau, b_body, h_ref)
            e = _exp_rotation(w[None], tau)[0]
            return (np.einsum("ij,nj->ni", g0[0], np.einsum("nij,nj->ni", e, b_body)) - h_ref).ravel()

        res = least_squares(resid, grid[k], method="lm", x_scale=step)
        g0, c = _wahba(res.x[None], tau, b_body, h_ref)
        q0 = quat.from_matrix(g0[0])
        w_abs = res.x + g0[0].T @ _WE
        out.append(Candidate(Guess(t0, q0, w_abs, model.theta_prior.copy()), float(c[0])))
    out.sort(key=lambda c: c.cost)
    return _distinct(out, [])


_DISTINCT_ANGLE, _DISTINCT_RATE = np.deg2rad(3.0), np.deg2rad(0.02)  # candidates closer than this are one


def _distinct(cands, tried, min_angle_rad=_DISTINCT_ANGLE, min_rate=_DISTINCT_RATE):
    out = []
    for c in cands:
        if all(quat.angle_between(c.guess.q0, o.guess.q0) > min_angle_rad or np.linalg.norm(c.guess.w0 - o.guess.w0) > min_rate
               for o in tried + out):
            out.append(c)
    return out


def first_guess(model: Model, env, meas: Measurements, t0, t1, settings=None):
    """Global stage: kinematic candidates, each grown with the full dynamics on windows that
    double in length up to the interval end. Returns (best Guess at t0 or None, message).

    A short first window can be ambiguous (the field turns little, and a uniform rotation about
    another axis fits as well), a long one violates the uniform-rotation model; the candidates
    of windows of 1, ½, 2 and 4 × ``first_window_s`` are tried in turn until one fits. The
    windows start at the first sample of the interval (a telemetry gap may open it) and, when
    none of those fits, at the first samples after one and two thirds of it; a solution found
    from a later start is propagated back to t0 with the motion equations.
    """
    settings = settings or Settings()
    has_data = meas.valid.any(axis=1)
    t_data = meas.t_s[has_data]
    if len(t_data) < 20:
        return None, "too few samples for the first guess"
    tried, best, best_rms = [], None, np.inf
    for frac in (0.0, 1.0 / 3.0, 2.0 / 3.0):
        i = np.searchsorted(t_data, t0 + frac * (t1 - t0))
        if i >= len(t_data) or t1 - t_data[i] < 0.3 * (t1 - t0):
            continue
        ts = float(t_data[i])
        for factor in (1.0, 0.5, 2.0, 4.0):
            window = factor * settings.first_window_s
            cands = _distinct(kinematic_candidates(model, env, meas, ts, window), tried)
            tried += cands
            guess, rms = _grow(model, env, meas, ts, t1, cands, window, settings)
            if guess is not None and rms < best_rms:
                best, best_rms = guess, rms
            if best_rms <= settings.bad_fit_factor:
                break
        if best_rms <= settings.bad_fit_factor:
            break
    if best is None:
        return None, f"no candidate of {len(tried)} fits the interval"
    if best.t0 > t0 + 1e-6:
        try:
            back = integrate_attitude(model.body, env, best.t0, best.q0, best.w0, best.theta, t0, sensitivities=False)
        except (RuntimeError, ValueError) as exc:
            return None, f"the solution from {best.t0 - t0:.0f} s could not be propagated back: {exc}"
        q, w = back.state(t0)
        best = Guess(t0, quat.normalize(q), w, best.theta)
    return best, f"global stage: weighted RMS {best_rms:.2f} after growing"


def _grow(model, env, meas, t0, t1, cands, window_s, settings):
    quick = Settings(**{**settings.__dict__, "lm_max_iter": 15, "gn_max_iter": 2})
    theta_free = model.free.copy()
    kin_free = theta_free.copy()
    kin_free[6:] = False
    best, best_rms = None, np.inf
    for cand in cands:
        guess = cand.guess
        t_w = 2.0 * window_s
        ok = True
        while True:
            t_end = min(t0 + t_w, t1)
            sub = meas.window(t0, t_end)
            free = theta_free if (t_end - t0) >= 2400.0 else kin_free
            fit = refine(model, env, sub, guess, t_end, free=free, settings=quick)
            if fit.solution is None:
                ok = False
                break
            guess = fit.guess
            rms = np.sqrt(fit.sigma2)
            if rms > 3.0 * settings.bad_fit_factor:  # lost: next candidate
                ok = False
                break
            if t_end >= t1:
                break
            t_w *= 2.0
        if ok and rms < best_rms:
            best, best_rms = guess, rms
            if rms <= settings.bad_fit_factor:
                break
    return best, best_rms


# ------------------------------------------------------------------------------ the chain
def interval_bounds(t_first, t_last, interval_s, overlap_s):
    """Chain of intervals of ``interval_s`` overlapping by ``overlap_s`` over [t_first, t_last];
    the last one ends at t_last (its overlap with the previous one may be longer)."""
    if not (interval_s > 0 and 0 <= overlap_s < interval_s):
        raise ValueError(f"need interval_s > overlap_s ≥ 0, got {interval_s}, {overlap_s}")
    span = t_last - t_first
    if span <= interval_s * (1 + 1e-9):
        return [(t_first, t_last)]
    step = interval_s - overlap_s
    n = int(np.ceil((span - interval_s) / step - 1e-9)) + 1
    out = [(t_first + k * step, t_first + k * step + interval_s) for k in range(n)]
    out[-1] = (t_last - interval_s, t_last)  # full length; it starts after its predecessor (n is minimal)
    return out


@dataclass
class Chain:
    """Fits of a chain of intervals (seconds from ``epoch``)."""

    epoch: np.datetime64
    model: Model
    fits: list
    bounds: list
    meas: Measurements  # all samples of the segment, sensors as in ``model``
    orbit: object
    envs: list = field(repr=False, default=None)  # the environment of each interval


def _tel_measurements(tel, model: Model, epoch):
    from .epochs import seconds_since

    names = [str(s) for s in tel["sensor"].values]
    missing = [s for s in model.sensors if s not in names]
    if missing:
        raise ValueError(f"sensors {missing} are not in the telemetry (it has {names})")
    idx = [names.index(s) for s in model.sensors]
    return Measurements(seconds_since(tel["time_mag"].values, epoch), np.asarray(tel["mag"].values[:, idx, :], float))


def telemetry_orbit(tel, epoch):
    """The orbit of a telemetry set: its Greenwich ephemeris if present, else its TLE."""
    from .epochs import seconds_since
    from .orbit import Ephemeris, TLEOrbit

    if "position" in tel and "velocity" in tel:
        return Ephemeris(epoch, seconds_since(tel["time_orbit"].values, epoch), tel["position"].values, tel["velocity"].values)
    if "tle_line1" in tel.attrs:
        return TLEOrbit(tel.attrs["tle_line1"], tel.attrs["tle_line2"], epoch)
    raise ValueError("the telemetry carries neither position/velocity nor TLE attributes: no orbit")


def environment_factory(cfg: dict, orbit, epoch, t_span):
    """f(t0, t1) → Environment with the estimator's atmosphere and IGRF on [t0, t1].

    ``atmosphere.model`` in the parameter file: GOST R 25645.166-2004 (the dissertation's model,
    the default) or NRLMSIS 2.1. On our simulated flights NRLMSIS *is* the truth atmosphere, so
    every accuracy figure we quote uses GOST; the option is for real data. ``atmosphere.indices``
    overrides the historical indices: {f107, f81, kp} for GOST, {f107, f107a, ap} for NRLMSIS.
    """
    from .environment import Environment
    from .orbit import gost_density_function

    atm = cfg.get("atmosphere") or {}
    indices = atm.get("indices")
    name = str(atm.get("model", "GOST")).lower()
    if name.startswith("gost"):
        rho = gost_density_function(epoch, t_span, indices)
    elif "msis" in name:
        from . import msis

        def rho(r, times):
            return msis.density(r, times, indices)
    else:
        raise ValueError(f"atmosphere.model {atm.get('model')!r}: use 'GOST R 25645.166-2004' or 'NRLMSIS 2.1'")

    def make(t0, t1):
        return Environment.from_orbit(orbit, t0, t1, density=rho, field=True, step_s=20.0, margin_s=60.0)

    return make


def reconstruct(tel, cfg: dict, *, start=None, duration_s=None, sensors=None, interval_s=None, overlap_s=None,
                global_every_interval=False, settings=None, progress=None) -> Chain:
    """Batch least squares on a chain of overlapping intervals of a telemetry set.

    ``tel`` is a validated telemetry Dataset (:func:`recon.io.read_telemetry`), ``cfg`` the
    parameter file's dict. Each interval starts from its predecessor's solution and falls back to
    the global stage (:func:`first_guess`) when that does not give an ``ok`` fit; with
    ``global_every_interval`` every interval is solved from the global stage alone (to measure
    how often it converges without help). ``progress`` is an optional callable(k, n, fit).
    """
    from .epochs import as_datetime64

    lsq_cfg = (cfg.get("methods") or {}).get("lsq", {})
    interval_s = float(interval_s or lsq_cfg.get("interval_s", 6200.0))
    overlap_s = float(overlap_s if overlap_s is not None else lsq_cfg.get("overlap_s", 800.0))
    settings = settings or Settings.from_params(cfg)
    model = Model.from_params(cfg, sensors)
    times = tel["time_mag"].values
    epoch = as_datetime64(times[0] if start is None else start)
    meas_all = _tel_measurements(tel, model, epoch)
    t_first = max(0.0, float(meas_all.t_s[0]))
    t_last = float(meas_all.t_s[-1]) if duration_s is None else min(float(meas_all.t_s[-1]), t_first + float(duration_s))
    if t_last - t_first < 0.1 * interval_s:
        raise ValueError(f"the selected span ({t_last - t_first:.0f} s) is too short for intervals of {interval_s:.0f} s")
    keep = (meas_all.t_s >= t_first) & (meas_all.t_s <= t_last)
    meas_all = Measurements(meas_all.t_s[keep], meas_all.h_nT[keep])
    orbit = telemetry_orbit(tel, epoch)
    make_env = environment_factory(cfg, orbit, epoch, (t_first - 60.0, t_last + 60.0))
    bounds = interval_bounds(t_first, t_last, interval_s, overlap_s)
    fits, envs = [], []
    prev = None
    for k, (a, b) in enumerate(bounds):
        meas = meas_all.window(a, b)
        env = make_env(a, b)
        envs.append(env)
        fit = None
        if prev is not None and prev.ok and not global_every_interval:
            q, w = prev.solution.state(a)
            fit = fit_interval(model, env, meas, Guess(a, quat.normalize(q), w, prev.guess.theta.copy()), b, settings)
        if fit is None or not fit.ok:
            if (meas.valid.sum(axis=1) > 0).sum() < settings.min_samples:
                fit = Fit(a, b, STATUS_FEW, message="too few samples for the interval")
            else:
                guess, msg = first_guess(model, env, meas, a, b, settings)
                if guess is None:
                    fit = Fit(a, b, STATUS_NOT_CONVERGED, message=msg)
                else:
                    fit = fit_interval(model, env, meas, guess, b, settings)
                    fit.message = (fit.message + "; " if fit.message else "") + msg
            fit.global_stage = True
        fits.append(fit)
        prev = fit
        if progress is not None:
            progress(k, len(bounds), fit)
    return Chain(epoch, model, fits, bounds, meas_all, orbit, envs)


def overlap_mismatch(fa: Fit, fb: Fit, step_s=10.0):
    """Attitude angle (max and RMS, rad) and ω difference (RMS of the norm, rad/s) between two
    neighbouring solutions on their overlap."""
    lo, hi = max(fa.t0, fb.t0), min(fa.t1, fb.t1)
    if not (fa.ok and fb.ok) or hi <= lo:
        return np.nan, np.nan, np.nan
    t = np.linspace(lo, hi, max(int((hi - lo) / step_s), 2) + 1)
    qa, wa = fa.solution.state(t)
    qb, wb = fb.solution.state(t)
    ang = quat.angle_between(quat.normalize(qa), quat.normalize(qb))
    return float(ang.max()), float(np.sqrt(np.mean(ang**2))), float(np.sqrt(np.mean(np.sum((wa - wb) ** 2, -1))))


def owners(chain: Chain, t_s):
    """Index of the interval whose solution the stitched series uses at each time: the switch
    from one interval to the next is at the middle of their overlap."""
    switch = [0.5 * (chain.bounds[k + 1][0] + chain.bounds[k][1]) for k in range(len(chain.bounds) - 1)]
    return np.searchsorted(np.asarray(switch), t_s, side="right")


def stitched_state(chain: Chain, t_s):
    """(q, ω, attitude σ, ω σ, owner) of the stitched series at t_s; NaN where the owning
    interval has no ``ok`` solution."""
    t_s = np.asarray(t_s, float)
    own = owners(chain, t_s)
    q = np.full((len(t_s), 4), np.nan)
    w = np.full((len(t_s), 3), np.nan)
    sa = np.full((len(t_s), 3), np.nan)
    sw = np.full((len(t_s), 3), np.nan)
    for k, fit in enumerate(chain.fits):
        m = own == k
        if not m.any() or not fit.ok:
            continue
        tk = np.clip(t_s[m], fit.t0, fit.t1)
        q[m], w[m] = fit.solution.state(tk)
        sa[m], sw[m] = fit.state_sigma(tk)
    q[np.isfinite(q[:, 0])] = quat.normalize(q[np.isfinite(q[:, 0])])
    return q, w, sa, sw, own


def product(chain: Chain, tel, *, step_s=10.0):
    """The ``lsq_dynamic`` product (CONVENTIONS): the stitched series on a uniform grid, the
    per-interval series, per-interval estimates with covariances and fit statistics, overlap
    mismatches, and the residuals and rejection flags of every magnetometer sample."""
    import xarray as xr

    from . import frames
    from .epochs import at_seconds, seconds_since

    model, fits, epoch = chain.model, chain.fits, chain.epoch
    t_a, t_b = chain.bounds[0][0], chain.bounds[-1][1]
    t = np.arange(t_a, t_b + 1e-9, step_s)
    q, w, sa, sw, _ = stitched_state(chain, t)
    r, v = chain.orbit.state(t)
    good = np.isfinite(q[:, 0])
    gam, dlt, bet = (np.full(len(t), np.nan) for _ in range(3))
    if good.any():
        q[good] = quat.make_continuous(q[good])
        gam[good], dlt[good], bet[good] = frames.quaternion_to_angles(q[good], r[good], v[good])
    n_i, n_s = len(fits), model.n_sensors
    # residuals of every telemetry sample of the segment, from the interval owning its time
    tm_all = seconds_since(tel["time_mag"].values, epoch)
    in_seg = (tm_all >= t_a) & (tm_all <= t_b)
    names = [str(s) for s in tel["sensor"].values]
    residual = np.full((len(tm_all), len(names), 3), np.nan)
    rejected = np.zeros((len(tm_all), len(names)), np.int8)
    own = owners(chain, tm_all)
    idx = [names.index(s) for s in model.sensors]
    meas_t = chain.meas.t_s
    for k, fit in enumerate(fits):
        m = in_seg & (own == k)
        if not m.any() or not fit.ok:
            continue
        tk = np.clip(tm_all[m], fit.t0, fit.t1)
        h = model_field(model, fit.solution, chain.envs[k], tk)
        raw = np.asarray(tel["mag"].values[m][:, idx, :], float)
        residual[np.ix_(np.flatnonzero(m), idx)] = raw - h - fit.bias_nT[None]
        # the fit's rejection flags are on its own samples; map them by time
        sub = (meas_t >= fit.t0) & (meas_t <= fit.t1)
        pos = np.searchsorted(meas_t[sub], tm_all[m])
        pos = np.clip(pos, 0, max(sub.sum() - 1, 0))
        if fit.rejected is not None and len(fit.rejected):
            rejected[np.ix_(np.flatnonzero(m), idx)] = fit.rejected[pos].astype(np.int8)
    n_samp = max(int(round((b - a) / step_s)) + 1 for a, b in chain.bounds)
    t_int = np.full((n_i, n_samp), np.nan)
    q_int = np.full((n_i, n_samp, 4), np.nan)
    w_int = np.full((n_i, n_samp, 3), np.nan)
    cov = np.full((n_i, N_Z, N_Z), np.nan)
    est = np.full((n_i, N_Z), np.nan)
    q0 = np.full((n_i, 4), np.nan)
    bias = np.full((n_i, n_s, 3), np.nan)
    rms = np.full((n_i, n_s, 3), np.nan)
    stats = {k: np.full(n_i, np.nan) for k in ("phi", "weighted_rms", "condition", "max_correlation", "overlap_max", "overlap_rms",
                                               "overlap_omega_rms")}
    ints = {k: np.zeros(n_i, int) for k in ("iterations", "n_used", "n_rejected", "global_stage")}
    status = []
    for k, fit in enumerate(fits):
        status.append(fit.status)
        ints["iterations"][k], ints["n_used"][k], ints["n_rejected"][k], ints["global_stage"][k] = (
            fit.iterations, fit.n_used, fit.n_rejected, int(fit.global_stage))
        if not fit.ok:
            continue
        tk = np.arange(fit.t0, fit.t1 + 1e-9, step_s)[:n_samp]
        t_int[k, : len(tk)] = tk
        qk, wk = fit.solution.state(tk)
        qk = quat.make_continuous(quat.normalize(qk))
        i0 = min(int(round((tk[0] - t_a) / step_s)), len(q) - 1)
        if np.isfinite(q[i0, 0]) and qk[0] @ q[i0] < 0:  # same sign as the stitched series
            qk = -qk
        q_int[k, : len(tk)], w_int[k, : len(tk)] = qk, wk
        est[k] = np.concatenate([np.zeros(3), fit.guess.w0, fit.guess.theta])
        q0[k] = fit.guess.q0
        full = np.full((N_Z, N_Z), np.nan)
        full[np.ix_(fit.free, fit.free)] = fit.covariance
        cov[k] = full
        bias[k], rms[k] = fit.bias_nT, fit.rms_nT
        stats["phi"][k], stats["weighted_rms"][k] = fit.phi, np.sqrt(fit.sigma2)
        stats["condition"][k], stats["max_correlation"][k] = fit.condition, fit.max_correlation
        if k > 0:
            stats["overlap_max"][k], stats["overlap_rms"][k], stats["overlap_omega_rms"][k] = overlap_mismatch(fits[k - 1], fit)
    ds = xr.Dataset(
        {"quaternion": (("time", "component"), q, {"units": "1", "long_name": "body x relative to Greenwich Y, scalar first (stitched)"}),
         "omega": (("time", "axis"), w, {"units": "rad s-1", "long_name": "absolute angular velocity in body axes (stitched)"}),
         "gamma": ("time", gam, {"units": "rad"}), "delta": ("time", dlt, {"units": "rad"}), "beta": ("time", bet, {"units": "rad"}),
         "attitude_sigma": (("time", "axis"), sa, {"units": "rad", "long_name": "formal 1-sigma, body-frame small angles"}),
         "omega_sigma": (("time", "axis"), sw, {"units": "rad s-1", "long_name": "formal 1-sigma"}),
         "interval_index": ("time", owners(chain, t).astype(np.int16), {"long_name": "interval whose solution the stitched series uses"}),
         "residual": (("time_mag", "sensor", "axis"), residual, {"units": "nT", "long_name": "measured minus model minus bias"}),
         "rejected": (("time_mag", "sensor"), rejected, {"long_name": "1 = rejected as an outlier (k-sigma) or unused"}),
         "mag_bias": (("interval", "sensor_used", "axis"), bias, {"units": "nT", "long_name": "estimated bias, residual mean (2)"}),
         "residual_rms": (("interval", "sensor_used", "axis"), rms, {"units": "nT"}),
         "interval_start": ("interval", at_seconds(np.array([f.t0 for f in fits]), epoch)),
         "interval_end": ("interval", at_seconds(np.array([f.t1 for f in fits]), epoch)),
         "status": ("interval", np.array(status)),
         "phi": ("interval", stats["phi"], {"long_name": "Phi (2) at the solution, weighted by 1/sigma^2"}),
         "weighted_rms": ("interval", stats["weighted_rms"], {"long_name": "residual RMS in units of the assumed noise"}),
         "condition": ("interval", stats["condition"], {"long_name": "condition number of the column-scaled normal matrix"}),
         "max_correlation": ("interval", stats["max_correlation"]),
         "iterations": ("interval", ints["iterations"]), "n_used": ("interval", ints["n_used"]),
         "n_rejected": ("interval", ints["n_rejected"]), "global_stage": ("interval", ints["global_stage"].astype(np.int8)),
         "overlap_max_angle": ("interval", stats["overlap_max"], {"units": "rad", "long_name": "max attitude mismatch with the previous interval"}),
         "overlap_rms_angle": ("interval", stats["overlap_rms"], {"units": "rad"}),
         "overlap_omega_rms": ("interval", stats["overlap_omega_rms"], {"units": "rad s-1"}),
         "initial_quaternion": (("interval", "component"), q0),
         "estimate": (("interval", "parameter"), est, {"long_name": "z at the interval start: dphi (0 at the solution), omega0, theta"}),
         "estimate_sigma": (("interval", "parameter"), np.sqrt(np.diagonal(cov, axis1=1, axis2=2))),
         "covariance": (("interval", "parameter", "parameter2"), cov, {"long_name": "formal covariance sigma^2 (J^T J)^-1, NaN = fixed"}),
         "interval_time": (("interval", "sample"), t_int, {"units": "s", "long_name": f"seconds since {np.datetime_as_string(epoch)}"}),
         "interval_quaternion": (("interval", "sample", "component"), q_int),
         "interval_omega": (("interval", "sample", "axis"), w_int, {"units": "rad s-1"})},
        coords={"time": at_seconds(t, epoch), "component": ["q0", "q1", "q2", "q3"], "axis": ["x", "y", "z"],
                "time_mag": tel["time_mag"].values, "sensor": names, "sensor_used": model.sensors,
                "interval": np.arange(n_i), "parameter": list(Z_NAMES), "parameter2": list(Z_NAMES)},
        attrs={"epoch": np.datetime_as_string(epoch), "sensors_used": " ".join(model.sensors)})
    ds = ds.isel(time_mag=np.flatnonzero(in_seg))
    return ds
