"""The batch kinematic method of Chapter 2 (METHODS.md, Chapter 2): rate-sensor data smoothed by
trigonometric polynomials, substituted into the quaternion kinematics, and the magnetometer data
fitted by minimising Φ (2); method name ``lsq_kinematic``.

No dynamic equations: the rotation over an interval is q(t) = E(t − t0) ⊗ q0 ⊗ P(t), P driven by
the absolute body rate ω(t) = M_g (s(t) − b_g), s(t) the smooth rate-sensor readings
(:func:`recon.estimation.kinematics.smooth_rate`, each sensor axis with its order chosen by GCV,
stuck runs and k·σ spikes excluded) and M_g the sensor-to-body matrix (``gyro.sensor_to_body``),
integrated by the second-order quaternion scheme of :mod:`recon.estimation.kinematics` on the
rate grid refined ``substeps`` times (default 4: 3 s for 12-s data), with first-order quaternion
interpolation to the magnetometer times. The method therefore holds for controlled and
uncontrolled flight under any torques.

Unknowns z = (δφ, b_g) (:data:`Z_NAMES`): δφ a body-frame rotation of the initial attitude about
the current reference, q0 ← q0 ⊗ exp(δφ/2) (as :meth:`recon.estimation.lsq_dynamic.InitialState.updated`),
and the constant rate-sensor bias b_g [rad/s, sensor frame] when ``gyro.bias_estimate`` is true
(held at 0 otherwise). Φ (2) with the magnetometer biases eliminated
(:func:`recon.estimation.sensors.centred_residuals`) is minimised by the shared engine
(:func:`recon.estimation.engine.fit_with_rejection`: LM → GN, formal covariance, k·σ rejection,
verdict); the Jacobian is exact for the discrete scheme (its variational form,
:func:`recon.estimation.kinematics.propagate`).

Start, with no prior knowledge (:func:`initial_state`): the body field b(t) = R(q(t))ᵀ H(t) with
q(t) = E ⊗ q0 ⊗ P(t) gives R(q0) R(P(t)) b(t) = R(E(t))ᵀ H(t), a Wahba problem for q0
(:func:`recon.estimation.first_stage.wahba_rotation`) on the measured fields, each sensor's
attitude-independent bias (:func:`~recon.estimation.first_stage.attitude_independent_bias`)
removed first and P from the rate with zero bias.

Intervals (:func:`rate_sessions`, :func:`reconstruct`): the rate samples form sessions, runs
whose consecutive samples are less than 3 steps apart (samples with a stuck axis are taken out
first, so a stuck run ends a session: the kinematics cannot be carried across an unknown rate);
a session longer than ``methods.kinematic.session_s`` is covered by intervals of that length
overlapping by ``methods.kinematic.overlap_s`` (:func:`recon.estimation.chain.interval_bounds`).
Every interval is solved on its own from the Wahba start. A session whose rate fit has fewer
than max(2 (2K + 1), 30) samples for its chosen order K is skipped with status
``too_few_samples``. Outside the intervals the product holds no solution (NaN).

Formal uncertainty: the engine's covariance of z is σ̂² (JᵀJ)⁻¹ from the magnetometer residuals
alone. The rate-sensor noise that the smoothing passes on is added as a *consider* parameter
(``consider_rate_noise``, default on): with c the smoothing coefficients (covariance P_c from the
rate fit), G = ∂ẑ/∂c = −(JᵀJ)⁻¹ Jᵀ ∂r/∂c and P_z = σ̂² (JᵀJ)⁻¹ + G P_c Gᵀ (the fit's
``covariance``, hence ``gyro_bias_sigma``). The attitude and rate σ of the series
(:meth:`KinematicFit.state_sigma`, used by :func:`recon.estimation.chain.stitched_state`) add
the direct effect of c on q(t) and ω(t) the same way. Without it the bias σ would be several
times too small: the mean of the rate noise over a session (σ_g/√n) goes straight into the bias.
The sensors' mounting errors δ_s (a small rotation of each magnetometer, 1-σ
``magnetometers.<id>.mounting_sigma_deg`` per axis) are consider parameters the same way:
∂ĥ_s/∂δ_s = M_sᵀ [b×] (:meth:`recon.estimation.sensors.SensorModel.mounting_jacobian`),
G_δ = −(JᵀJ)⁻¹ Jᵀ ∂r/∂δ, P_z += G_δ P_δ G_δᵀ, and the series σ add S_z G_δ P_δ (S_z G_δ)ᵀ. Without
it the bias σ was too small wherever the body turns: a mounting error δ makes the fitted attitude
q ⊗ δ, whose rate differs from the sensor's by ≈ δ × ω, and b_g absorbs it — measured on the
controlled flight (0.1 °/s roll, misalignments 0.01–0.06°): bias errors of 3.4–3.6 σ without,
≤ 1.4 σ with, and ≤ 1.7 σ on the same flight simulated without misalignment.
Not in the σ: the scheme's discretisation error (< 0.003° with 4 substeps on M-2).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields

import numpy as np

from .. import dynamics
from .. import quaternion as quat
from .chain import Chain, interval_bounds, owners, stitched_state
from .engine import Evaluation, IntervalFit, consider_covariance, fit_with_rejection
from .first_stage import attitude_independent_bias, wahba_rotation
from .kinematics import (
    PERIOD_FACTOR,
    RateFit,
    earth_factor,
    propagate,
    screen_rate_samples,
    smooth_rate,
    trig_design,
    uniform_nodes,
)
from .products import attitude_series, interval_series, interval_tables, sample_residuals
from .progress import Progress
from .sensors import Measurements, RateMeasurements, RateSensor, SensorModel, centred_residuals, field_in_sensors
from .status import Status

__all__ = ["METHOD", "Z_NAMES", "Z_UNITS", "Z_ATTITUDE", "Z_BIAS", "KinematicModel", "KinematicState", "KinematicSolution",
           "KinematicProblem", "KinematicFit", "KinematicChain", "rate_sessions", "initial_state", "fit_session", "reconstruct",
           "product"]

METHOD = "lsq_kinematic"
Z_NAMES = ("dphi1", "dphi2", "dphi3", "gyro_bias1", "gyro_bias2", "gyro_bias3")
Z_UNITS = ("rad",) * 3 + ("rad s-1",) * 3
Z_ATTITUDE, Z_BIAS = slice(0, 3), slice(3, 6)
GRID_SUBSTEPS = 4  # scheme steps per rate-sensor step
SESSION_GAP_STEPS = 3.0  # consecutive rate samples this many steps apart or more start a new session
MIN_RATE_SAMPLES = 30
log = logging.getLogger("recon")


@dataclass(frozen=True)
class KinematicModel:
    """What the method knows of the satellite: the magnetometers, the rate sensor, which components
    of z are estimated, the ``methods.kinematic`` settings and the scheme's refinement."""

    sensors: SensorModel
    rate_sensor: RateSensor
    free: np.ndarray  # (6,) bool
    settings: object  # recon.params.KinematicSettings
    substeps: int = GRID_SUBSTEPS
    consider_rate_noise: bool = True

    @classmethod
    def from_params(cls, params, sensors=None, *, substeps=GRID_SUBSTEPS, consider_rate_noise=True) -> KinematicModel:
        """From a parameter file (path, dict or SatelliteParams); ``sensors`` defaults to ``use: true``."""
        from ..params import load_params

        params = load_params(params)
        free = np.concatenate([np.ones(3, bool), np.full(3, bool(params.gyro.bias_estimate))])
        return cls(SensorModel.from_params(params, sensors), RateSensor.from_params(params), free, params.methods.kinematic,
                   int(substeps), bool(consider_rate_noise))


@dataclass(frozen=True)
class KinematicState:
    """A point of the search: attitude q0 (body → Greenwich) at t0 and rate-sensor bias [rad/s]."""

    t0: float
    q0: np.ndarray
    bias: np.ndarray

    def updated(self, dz_full) -> KinematicState:
        """Multiplicative attitude update q0 ⊗ exp(δφ/2), additive bias."""
        q = quat.normalize(quat.multiply(self.q0, quat.from_rotation_vector(dz_full[Z_ATTITUDE])))
        return KinematicState(self.t0, q, self.bias + dz_full[Z_BIAS])

    def z(self) -> np.ndarray:
        """z at the solution (δφ = 0 about q0)."""
        return np.concatenate([np.zeros(3), self.bias])


@dataclass
class KinematicSolution:
    """q(t) and ω(t) on an interval from the rate fit and the scheme, with ∂(q, ω)/∂z."""

    path: object  # recon.estimation.kinematics.QuaternionPath
    rate: RateFit
    bias: np.ndarray
    mount: np.ndarray
    t0: float
    t1: float

    def state(self, t_s):
        """(q body → Greenwich, absolute ω [rad/s] in body axes) at t_s."""
        scalar = np.ndim(t_s) == 0
        t = np.atleast_1d(np.asarray(t_s, float))
        q = self.path.at(t)
        w = self.rate(t) - self.mount @ self.bias
        return (q[0], w[0]) if scalar else (q, w)

    def sensitivity(self, t_s):
        """∂(q, ω)/∂z (n, 7, 6), z = (δφ, b_g)."""
        scalar = np.ndim(t_s) == 0
        t = np.atleast_1d(np.asarray(t_s, float))
        q, theta = self.path.at(t, sensitivities=True)
        s = np.zeros((len(t), 7, len(Z_NAMES)))
        s[:, 0:4] = 0.5 * np.einsum("nij,njz->niz", dynamics.xi(q), theta[..., : len(Z_NAMES)])
        s[:, 4:7, Z_BIAS] = -self.mount
        return s[0] if scalar else s

    def rate_sensitivity(self, t_s):
        """∂(q, ω)/∂c (n, 7, n_c) with respect to the smoothing coefficients c (the consider
        parameters; needs a path propagated with their columns)."""
        t = np.atleast_1d(np.asarray(t_s, float))
        q, theta = self.path.at(t, sensitivities=True)
        n_c = theta.shape[-1] - len(Z_NAMES)
        s = np.zeros((len(t), 7, n_c))
        s[:, 0:4] = 0.5 * np.einsum("nij,njz->niz", dynamics.xi(q), theta[..., len(Z_NAMES):])
        s[:, 4:7] = _rate_columns(self.rate, self.mount, t)
        return s


def _rate_columns(rate: RateFit, mount, t):
    """∂ω_body(t)/∂c (n, 3, 3 p): c = the sensor-axis coefficients, axis-major."""
    a = trig_design(t, rate.t0, rate.period_s, (rate.coef.shape[0] - 1) // 2)
    p = a.shape[1]
    out = np.zeros((len(t), 3, 3 * p))
    for j in range(3):
        out[:, :, j * p:(j + 1) * p] = mount[:, j][None, :, None] * a[:, None, :]
    return out


def _rate_cov(rate: RateFit):
    p = rate.coef.shape[0]
    cov = np.zeros((3 * p, 3 * p))
    for j in range(3):
        cov[j * p:(j + 1) * p, j * p:(j + 1) * p] = rate.cov[j]
    return cov


@dataclass
class KinematicProblem:
    """Φ (2) on [t0, t1] for the :mod:`recon.estimation.engine`, the rate given by ``rate``."""

    model: KinematicModel
    env: object
    rate: RateFit
    t0: float
    t1: float
    rate_step_s: float = 12.0
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self.nodes = uniform_nodes(self.t0, self.t1, self.rate_step_s / self.model.substeps)
        mid = 0.5 * (self.nodes[1:] + self.nodes[:-1])
        self.mid = mid
        self.omega_mid_meas = self.rate(mid)  # body axes, bias not removed

    @property
    def interval(self):
        return self.t0, self.t1

    def solution(self, point: KinematicState, jacobian=True, consider=False) -> KinematicSolution:
        mount = self.model.rate_sensor.mount
        w_mid = self.omega_mid_meas - mount @ point.bias
        jac = theta0 = None
        if jacobian:
            n_c = 3 * self.rate.coef.shape[0] if consider else 0
            jac = np.zeros((len(w_mid), 3, len(Z_NAMES) + n_c))
            jac[:, :, Z_BIAS] = -mount
            if consider:
                jac[:, :, len(Z_NAMES):] = _rate_columns(self.rate, mount, self.mid)
            theta0 = np.zeros((3, jac.shape[-1]))
            theta0[:, Z_ATTITUDE] = np.eye(3)
        path = propagate(self.nodes, w_mid, point.q0, omega_jac=jac, theta0_jac=theta0)
        return KinematicSolution(path, self.rate, np.asarray(point.bias, float).copy(), mount, self.t0, self.t1)

    def field(self, t_s):
        """H [nT] in the Greenwich frame at t_s, kept for the same array (the engine evaluates the
        same samples again and again)."""
        if self._cache.get("t_s") is not t_s:
            self._cache.update(t_s=t_s, value=self.env.at(t_s)[3])
        return self._cache["value"]

    def model_field(self, sol: KinematicSolution, t_s, jacobian=True):
        """ĥ (n, s, 3) in each sensor at t_s; with ``jacobian`` also ∂ĥ/∂(z, c) (n, s, 3, n)."""
        b_g = self.field(t_s)
        if not jacobian:
            return field_in_sensors(self.model.sensors, sol.path.at(t_s), b_g), None
        q, theta = sol.path.at(t_s, sensitivities=True)
        h, dh_dq = field_in_sensors(self.model.sensors, q, b_g, jacobian=True)
        dq = 0.5 * np.einsum("nij,njz->niz", dynamics.xi(q), theta)
        return h, np.einsum("nsik,nkz->nsiz", dh_dq, dq)

    def evaluate(self, point: KinematicState, meas: Measurements, free, jacobian=True) -> Evaluation:
        sol = self.solution(point, jacobian=jacobian)
        h, jac = self.model_field(sol, meas.t_s, jacobian=jacobian)
        r, jr, bias, res, valid = centred_residuals(self.model.sensors, meas, h, jac, free)
        return Evaluation(r, jr, bias, res, valid, sol)

    def step(self, point: KinematicState, dz_full) -> KinematicState:
        return point.updated(dz_full)


def rate_sessions(t_s, good=None, step_s=None, gap_steps=SESSION_GAP_STEPS):
    """Sessions of rate samples: index ranges [(i0, i1), …] (inclusive, into ``t_s``) of runs of
    ``good`` samples whose consecutive times are less than ``gap_steps`` steps apart; ``step_s``
    defaults to the median spacing. Returns (sessions, step_s)."""
    t_s = np.asarray(t_s, float)
    good = np.ones(len(t_s), bool) if good is None else np.asarray(good, bool)
    idx = np.flatnonzero(good)
    if step_s is None:
        step_s = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 1.0
    if len(idx) == 0:
        return [], step_s
    breaks = np.flatnonzero(np.diff(t_s[idx]) >= gap_steps * step_s * (1.0 - 1e-6))
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(idx) - 1]])
    return [(int(idx[a]), int(idx[b])) for a, b in zip(starts, ends, strict=True)], step_s


def initial_state(model: KinematicModel, problem: KinematicProblem, meas: Measurements):
    """q0 at t0 with no prior knowledge (module docstring): Wahba on the measured fields carried
    back to t0 by the rate-driven kinematics (zero bias), each sensor's attitude-independent bias
    removed first. Returns (KinematicState or None, message)."""
    start = KinematicState(problem.t0, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
    sol = problem.solution(start, jacobian=False)
    h_g = problem.env.at(meas.t_s)[3]
    mag = np.linalg.norm(h_g, axis=1)
    v_all = quat.rotate_inverse(earth_factor(meas.t_s - problem.t0), h_g)  # R(E)ᵀ H
    p_all = sol.path.relative(meas.t_s)
    m = np.zeros((3, 3))
    used = []
    for s in range(model.sensors.n_sensors):
        ok = meas.valid[:, s]
        if ok.sum() < 20:
            continue
        h = np.where(ok[:, None], meas.h_nT[:, s], np.nan)
        b, _, _ = attitude_independent_bias(h, mag)
        body = (meas.h_nT[ok, s] - b) @ model.sensors.mounts[s].T  # v_body = M v_sensor
        u = quat.rotate(p_all[ok], body)  # R(P) b: the field in the body frame of t0
        m += np.einsum("ni,nj->ij", v_all[ok], u) / model.sensors.sigma_nT[s] ** 2
        used.append(model.sensors.sensors[s])
    if not used:
        return None, "no sensor with 20 valid samples for the initial attitude"
    r0, _ = wahba_rotation(m)
    return KinematicState(problem.t0, quat.from_matrix(r0), np.zeros(3)), f"initial attitude by Wahba on {' '.join(used)}"


def _consider_covariance(problem: KinematicProblem, meas: Measurements, fit: KinematicFit):
    """Covariance of z with the rate-smoothing coefficients c and the sensors' mounting errors δ as
    consider parameters (module docstring), from one evaluation of the model and its Jacobian.
    Returns (P_z, ∂ẑ/∂c (n_free, n_c), the solution with the c columns, ∂ẑ/∂δ (n_free, 3 s) or
    None, P_δ or None); without a mounting σ on any sensor δ is left out."""
    sol = problem.solution(fit.point, jacobian=True, consider=True)
    h, jac = problem.model_field(sol, meas.t_s, jacobian=True)
    n_z = len(Z_NAMES)
    sensors = problem.model.sensors
    with_mounting = sensors.has_mounting_error
    if with_mounting:  # ∂ĥ/∂δ beside ∂ĥ/∂(z, c): one centring and whitening for all columns
        jac = np.concatenate([jac, sensors.mounting_jacobian(h)], axis=-1)
    full_free = np.concatenate([fit.free, np.ones(jac.shape[-1] - n_z, bool)])
    _, jr, _, _, _ = centred_residuals(sensors, meas, h, jac, full_free)
    nf = int(fit.free.sum())
    n_c = 3 * problem.rate.coef.shape[0]
    j_z, j_c, j_d = jr[:, :nf], jr[:, nf:nf + n_c], jr[:, nf + n_c:]
    normal = j_z.T @ j_z
    add_c, gain = consider_covariance(normal, j_z, j_c, _rate_cov(problem.rate))
    cov = fit.mag_covariance + add_c
    if not with_mounting:
        return cov, gain, sol, None, None
    p_m = sensors.mounting_covariance()
    add_m, gain_m = consider_covariance(normal, j_z, j_d, p_m)
    return cov + add_m, gain, sol, gain_m, p_m


@dataclass
class KinematicFit(IntervalFit):
    """An :class:`~recon.estimation.engine.IntervalFit` of the kinematic method, with its rate fit
    and the consider analysis of the rate-smoothing noise (module docstring).

    ``covariance`` is that of z with the smoothing noise (P_z), ``mag_covariance`` the engine's
    σ̂² (JᵀJ)⁻¹ alone, ``consider_gain`` ∂ẑ/∂c; :meth:`state_sigma` adds the smoothing noise's
    direct effect on q(t) and ω(t) (``IntervalFit.state_sigma(fit, t)`` is the part through z)."""

    rate: RateFit = field(default=None, repr=False)
    mag_covariance: np.ndarray = None
    consider_gain: np.ndarray = field(default=None, repr=False)  # (n_free, n_c)
    consider_solution: object = field(default=None, repr=False)  # the solution with the c columns
    mounting_cov: np.ndarray = field(default=None, repr=False)  # (3 s, 3 s) P_δ

    @classmethod
    def from_fit(cls, fit: IntervalFit, rate=None) -> KinematicFit:
        return cls(**{f.name: getattr(fit, f.name) for f in fields(IntervalFit)}, rate=rate, mag_covariance=fit.covariance)

    def state_sigma(self, t_s):
        """Formal 1-σ of the attitude (rad, body-frame small angles) and of ω (rad/s) at t_s with the
        rate-smoothing noise c as a consider parameter:
        Cov = S_z P_mag S_zᵀ + (S_z G + S_c) P_c (S_z G + S_c)ᵀ, G = ∂ẑ/∂c."""
        sol = self.consider_solution
        if sol is None or self.consider_gain is None:
            return super().state_sigma(t_s)
        t = np.atleast_1d(np.asarray(t_s, float))
        s_z = sol.sensitivity(t)[..., self.free]
        total = sol.rate_sensitivity(t) + np.einsum("nik,kc->nic", s_z, self.consider_gain)
        q, _ = sol.state(t)
        to_angle = 2.0 * np.swapaxes(dynamics.xi(q), -1, -2)  # δθ = 2 Ξ(q)ᵀ δq

        def var(a, cov):
            return np.einsum("nik,kl,nil->ni", a, cov, a)

        p_c = _rate_cov(sol.rate)
        att_z = np.einsum("nij,njk->nik", to_angle, s_z[:, 0:4])
        att_c = np.einsum("nij,njk->nik", to_angle, total[:, 0:4])
        va = var(att_z, self.mag_covariance) + var(att_c, p_c)
        vw = var(s_z[:, 4:7], self.mag_covariance) + var(total[:, 4:7], p_c)
        if self.mounting_gain is not None:
            va = va + var(np.einsum("nik,kd->nid", att_z, self.mounting_gain), self.mounting_cov)
            vw = vw + var(np.einsum("nik,kd->nid", s_z[:, 4:7], self.mounting_gain), self.mounting_cov)
        sa, sw = np.sqrt(va), np.sqrt(vw)
        return (sa[0], sw[0]) if np.ndim(t_s) == 0 else (sa, sw)


def fit_session(model: KinematicModel, env, rate_t, rate_readings, meas: Measurements, t0, t1, settings,
                rate_step_s=None) -> KinematicFit:
    """One interval: smooth the rate, start from Wahba, LM → GN with k·σ rejection (engine), then
    the consider covariance of the rate-smoothing noise. ``settings`` are the engine's
    (``methods.lsq``); the rate fit uses its ``reject_sigma``."""
    cfg = model.settings
    rate = smooth_rate(rate_t, rate_readings, t0, t1, mount=model.rate_sensor.mount, max_order=cfg.max_order,
                       criterion=cfg.order_criterion, reject_sigma=settings.reject_sigma, min_samples=MIN_RATE_SAMPLES)

    def failed(status, message):
        return KinematicFit(t0=t0, t1=t1, status=status, free=model.free.copy(), message=message, rate=rate, global_stage=True)

    if not rate.ok:
        return failed(rate.status, "rate fit: " + rate.message)
    if meas.n_usable_times() < settings.min_samples:
        return failed(Status.TOO_FEW_SAMPLES, f"{meas.n_usable_times()} usable magnetometer samples")
    step = rate_step_s if rate_step_s is not None else float(np.median(np.diff(rate_t)))
    problem = KinematicProblem(model, env, rate, t0, t1, step)
    guess, msg = initial_state(model, problem, meas)
    if guess is None:
        return failed(Status.NO_DATA, msg)
    fit = KinematicFit.from_fit(fit_with_rejection(problem, meas, guess, settings, model.free), rate)
    fit.global_stage = True  # every interval starts from no prior knowledge
    fit.message = "; ".join(m for m in (fit.message, msg, rate.message) if m)
    if fit.ok and model.consider_rate_noise and fit.covariance is not None:
        kept = meas.with_rejected(fit.rejected)
        (fit.covariance, fit.consider_gain, fit.consider_solution, fit.mounting_gain,
         fit.mounting_cov) = _consider_covariance(problem, kept, fit)
    return fit


@dataclass
class KinematicChain(Chain):
    """A :class:`~recon.estimation.chain.Chain` with the rate fit of each interval and the
    per-sample flags of the rate data."""

    rate_flag: np.ndarray = field(default=None, repr=False)  # (n_gyro, 3) 0 used, 1 rejected, 2 stuck, 3 unused
    rate_residual: np.ndarray = field(default=None, repr=False)  # (n_gyro, 3) reading − smooth reading
    rate_messages: list = field(default_factory=list)
    rate_step_s: float = np.nan

    @property
    def rate_fits(self) -> list:
        """The rate fit of each interval."""
        return [f.rate for f in self.fits]

    def inside(self, t_s):
        """Times that lie in some interval."""
        t_s = np.asarray(t_s, float)
        m = np.zeros(t_s.shape, bool)
        for a, b in self.bounds:
            m |= (t_s >= a) & (t_s <= b)
        return m

    def owner(self, t_s):
        """Index of the interval whose solution the series uses at t_s, −1 outside every interval."""
        own = owners(self.bounds, t_s)
        return np.where(self.inside(t_s), own, -1)


def _check_rate_units(seg):
    tel = seg.telemetry
    if "gyro" in tel:
        units = tel["gyro"].attrs.get("units")
        if units != "rad s-1":
            raise ValueError(f"the telemetry's 'gyro' has units {units!r}: the kinematic method takes validated telemetry in "
                             "rad s-1 (read it with recon.io.read_telemetry or pass it through recon.io.validate_telemetry, "
                             "which require a units attribute and convert deg/s)")


def reconstruct(telemetry, params=None, *, start=None, duration_s=None, sensors=None, session_s=None, overlap_s=None,
                settings=None, progress=None, pair_product=None, screen=True, substeps=GRID_SUBSTEPS,
                consider_rate_noise=True) -> KinematicChain:
    """The batch kinematic method on every rate-sensor session of a span.

    Parameters
    ----------
    telemetry : Segment, path or xarray.Dataset
        A prepared :class:`~recon.estimation.segment.Segment`, or telemetry (with ``params``,
        ``start``, ``duration_s``, ``sensors``, ``pair_product`` and ``screen`` passed to
        :func:`~recon.estimation.segment.prepare`). It must carry rate-sensor data (``gyro``).
    session_s, overlap_s : float, optional
        Interval length and overlap [s] for long sessions; ``methods.kinematic`` when None.
    settings : optional
        The engine settings (``methods.lsq`` of the parameter file when None).
    substeps : int
        Steps of the quaternion scheme per rate-sensor step.
    progress : bool or callable, optional
        As in :func:`recon.estimation.lsq_dynamic.reconstruct`.
    """
    from .segment import Segment, prepare

    seg = telemetry if isinstance(telemetry, Segment) else prepare(telemetry, params, start=start, duration_s=duration_s,
                                                                   sensors=sensors, pair_product=pair_product, screen=screen)
    if seg.gyro is None or len(seg.gyro.t_s) == 0:
        raise ValueError("the telemetry has no rate-sensor data ('gyro') in the span: the kinematic method needs them")
    _check_rate_units(seg)
    kin_cfg = seg.params.methods.kinematic
    settings = settings or seg.params.methods.lsq
    session_s = float(session_s or kin_cfg.session_s)
    overlap_s = float(overlap_s if overlap_s is not None else kin_cfg.overlap_s)
    model = KinematicModel.from_params(seg.params, seg.sensors.sensors, substeps=substeps,
                                       consider_rate_noise=consider_rate_noise)
    gyro: RateMeasurements = seg.gyro
    t_g, y_g = gyro.t_s, gyro.omega_sensor_rad_s
    good, flag, runs, messages = screen_rate_samples(t_g, y_g, "excluded as a bad sample run")
    sessions, step = rate_sessions(t_g, good)
    bounds = []
    for i0, i1 in sessions:
        bounds += interval_bounds(float(t_g[i0]), float(t_g[i1]), session_s, overlap_s)
    if not bounds:
        raise ValueError("no usable rate-sensor sample in the span")
    for msg in messages:
        log.warning("%s: %s", METHOD, msg)
    bar = Progress(progress, len(bounds), METHOD, "interval")
    fits, envs = [], []
    residual = np.full(y_g.shape, np.nan)
    for k, (a, b) in enumerate(bounds):
        sel = (t_g >= a) & (t_g <= b) & good
        env = seg.make_env(a, b)
        envs.append(env)
        fit = fit_session(model, env, t_g[sel], y_g[sel], seg.meas.window(a, b), a, b, settings, step)
        near = [m for (_, s, e, _), m in zip(runs, messages, strict=True)
                if t_g[e] >= a - SESSION_GAP_STEPS * step and t_g[s] <= b + SESSION_GAP_STEPS * step]
        if near:
            fit.message = "; ".join([fit.message] + near) if fit.message else "; ".join(near)
        fits.append(fit)
        bar.update(k + 1, len(bounds), failed=sum(not f.ok for f in fits), fit=fit)
    bar.close()
    chain = KinematicChain(seg, model, fits, bounds, envs, method=METHOD, builder=product, rate_messages=messages,
                           rate_step_s=step)
    # per-sample flags and residuals of the rate data, from the interval that owns each time
    own = chain.owner(t_g)
    for k, rate in enumerate(chain.rate_fits):
        m = np.flatnonzero((own == k) & good)
        if not len(m) or rate.used is None:
            continue
        sel = np.flatnonzero((t_g >= bounds[k][0]) & (t_g <= bounds[k][1]) & good)
        pos = np.searchsorted(sel, m)
        f = np.where(rate.rejected[pos], 1, np.where(rate.stuck[pos], 2, np.where(rate.used[pos], 0, 3)))
        flag[m] = f if rate.ok else 3
        if rate.ok and rate.residual is not None:
            residual[m] = rate.residual[pos]
    chain.rate_flag, chain.rate_residual = flag, residual
    failed = [f for f in fits if not f.ok]
    if failed:
        log.warning("%s: %d of %d intervals failed: %s", METHOD, len(failed), len(fits),
                    "; ".join(f"{f.t0:.0f}–{f.t1:.0f} s {f.status}: {f.message}" for f in failed[:10]))
    return chain


def product(chain: KinematicChain, *, step_s=10.0):
    """The ``lsq_kinematic`` product (CONVENTIONS): the series on a uniform grid (NaN outside the
    intervals), the per-interval estimates (δφ, rate-sensor bias) with covariances and fit
    statistics, the rate fit (smooth readings, order, residual RMS, rejected samples), and the
    residuals and rejection flags of every magnetometer and rate sample."""
    import xarray as xr

    from ..epochs import at_seconds

    seg, model, fits, epoch = chain.segment, chain.model, chain.fits, chain.epoch
    tel = seg.telemetry
    bounds = chain.bounds
    t_a, t_b = bounds[0][0], bounds[-1][1]
    t = np.arange(t_a, t_b + 1e-9, step_s)
    inside = chain.inside(t)
    own = chain.owner(t)
    q, w, sa, sw, _ = stitched_state(fits, bounds, t)  # σ with the rate-smoothing noise (KinematicFit.state_sigma)
    smooth = np.full((len(t), 3), np.nan)
    smooth_sigma = np.full((len(t), 3), np.nan)
    wdot = np.full((len(t), 3), np.nan)
    wdot_sigma = np.full((len(t), 3), np.nan)
    for k, fit in enumerate(fits):
        m = own == k
        if m.any() and fit.ok:
            smooth[m] = fit.rate.sensor_value(t[m])
            smooth_sigma[m] = fit.rate.sensor_sigma(t[m])
            wdot[m] = fit.rate.derivative(t[m])
            wdot_sigma[m] = fit.rate.derivative_sigma(t[m])
    q[~inside], w[~inside], sa[~inside], sw[~inside] = np.nan, np.nan, np.nan, np.nan
    data = attitude_series(t, q, w, sa, sw, chain.orbit, label="stitched")
    data["omega_sigma"][2]["long_name"] = "formal 1-sigma: magnetometer fit and rate-data smoothing"
    data["attitude_sigma"][2]["long_name"] = "formal 1-sigma, body-frame small angles: magnetometer fit and rate-data smoothing"
    data["interval_index"] = ("time", own.astype(np.int16), {"long_name": "interval whose solution the series uses, -1 = none"})
    data["gyro_smooth"] = (("time", "axis"), smooth, {"units": "rad s-1", "long_name": "trigonometric-polynomial smoothing "
                                                      "of the rate-sensor readings (sensor frame, bias included)"})
    wdot[~inside], wdot_sigma[~inside] = np.nan, np.nan
    data["omega_dot"] = (("time", "axis"), wdot, {"units": "rad s-2", "long_name": "absolute angular acceleration in body axes: "
                                                  "derivative of the smoothed rate"})
    data["omega_dot_sigma"] = (("time", "axis"), wdot_sigma, {"units": "rad s-2", "long_name": "formal 1-sigma of omega_dot "
                                                              "from the rate-smoothing noise"})
    data["gyro_smooth_sigma"] = (("time", "axis"), smooth_sigma,
                                 {"units": "rad s-1", "long_name": "formal 1-sigma of gyro_smooth"})

    def field_k(k, ts):
        return field_in_sensors(model.sensors, fits[k].solution.state(ts)[0], chain.envs[k].at(ts)[3])

    res, in_seg = sample_residuals(tel, epoch, t_a, t_b, model.sensors.sensors, chain.owner, fits, field_k, chain.meas.t_s)
    data.update(res)
    data.update(interval_tables(fits, epoch, model.sensors.n_sensors, Z_NAMES, lambda f: f.point.z(), lambda f: f.point.q0))
    data.update(interval_series(fits, epoch, bounds, t_a, step_s, data["quaternion"][1]))
    n_i = len(fits)
    est, sig = data["estimate"][1], data["estimate_sigma"][1]
    data["gyro_bias"] = (("interval", "axis"), est[:, Z_BIAS],
                         {"units": "rad s-1", "long_name": "estimated rate-sensor bias, sensor frame"})
    data["gyro_bias_sigma"] = (("interval", "axis"), sig[:, Z_BIAS],
                               {"units": "rad s-1",
                                "long_name": "formal 1-sigma of gyro_bias (rate-smoothing noise and mounting errors as consider "
                                             "parameters)"})
    rf = chain.rate_fits
    data["rate_order"] = (("interval", "axis"), np.array([r.order for r in rf], np.int16).reshape(n_i, 3),
                          {"long_name": "order K of the trigonometric polynomial per rate-sensor axis, chosen by " +
                           str(model.settings.order_criterion)})
    data["rate_fit_rms"] = (("interval", "axis"), np.array([r.rms if r.rms is not None else np.full(3, np.nan) for r in rf]),
                            {"units": "rad s-1", "long_name": "residual RMS of the rate fit"})
    data["rate_period"] = ("interval", np.array([r.period_s for r in rf]), {"units": "s", "long_name": "period T of the basis"})
    data["rate_n_used"] = ("interval", np.array([r.n_used for r in rf]), {"long_name": "rate samples in the fit (all axes)"})
    data["rate_n_rejected"] = ("interval", np.array([r.n_rejected for r in rf]),
                               {"long_name": "rate samples with an axis rejected beyond k sigma"})
    data["rate_n_stuck"] = ("interval", np.array([r.n_stuck for r in rf]), {"long_name": "rate samples in a stuck-axis run"})
    t_g = seg.gyro.t_s
    data["rate_flag"] = (("time_gyro", "axis"), chain.rate_flag,
                         {"long_name": "rate-sensor sample flag", "flag_values": [0, 1, 2, 3],
                          "flag_meanings": "used rejected_k_sigma stuck_axis_excluded unused"})
    data["rate_residual"] = (("time_gyro", "axis"), chain.rate_residual, {"units": "rad s-1",
                                                                           "long_name": "rate reading minus smooth reading"})
    names = [str(s) for s in tel["sensor"].values]
    ds = xr.Dataset(data_vars=data,
                    coords={"time": at_seconds(t, epoch), "component": ["q0", "q1", "q2", "q3"], "axis": ["x", "y", "z"],
                            "time_mag": tel["time_mag"].values, "sensor": names, "sensor_used": list(model.sensors.sensors),
                            "interval": np.arange(n_i), "parameter": list(Z_NAMES), "parameter2": list(Z_NAMES),
                            "time_gyro": at_seconds(t_g, epoch)},
                    attrs={"epoch": np.datetime_as_string(epoch), "sensors_used": " ".join(model.sensors.sensors),
                           "sensor_selection": seg.sensor_selection, "orbit_source": seg.orbit_source,
                           "rate_period_factor": PERIOD_FACTOR,
                           "order_criterion": str(model.settings.order_criterion), "rate_step_s": float(chain.rate_step_s),
                           "scheme_step_s": float(chain.rate_step_s / model.substeps),
                           "rate_messages": "; ".join(chain.rate_messages)})
    ds["estimate"].attrs["long_name"] = "z at the interval start: dphi (0 at the solution), rate-sensor bias"
    ds["parameter"].attrs["units"] = " ".join(Z_UNITS)
    return ds.isel(time_mag=np.flatnonzero(in_seg))
