"""The kinematic Kalman filter of Chapter 2 (METHODS.md, Chapter 2; the dissertation's result 3):
rate-sensor data drive the quaternion kinematics, magnetometer data update it; method name
``kf_kinematic``. No dynamic equations: it holds for controlled and uncontrolled flight under any
torques, like the batch kinematic method (:mod:`recon.estimation.lsq_kinematic`).

The generic algebra (prediction, the f1 update by Gauss–Newton, innovations and k·σ rejection,
the RTS smoother) is :mod:`recon.estimation.information`; the multiplicative attitude chart and
its re-centring follow the Chapter 1 filter (:mod:`recon.estimation.kalman`: ``chart_change``,
``run_smoother``, the step record ``FilterStep``). This module supplies F_n, G_n, L_n, K_n.

**Two time grids.** The nodes t_n are the rate-sensor sample times (a uniform 12-s grid on the
Foton files); the magnetometer samples keep their own times. Step n is (t_{n−1}, t_n].

**State** at node t_n (:class:`KinematicLayout`), dimension 6 + 3 n_s (+ 3 n_s):

    x = (δφ, b_g, b_1, …, b_s [, δ_1, …, δ_s]),      q(t_n) = q_ref,n ⊗ exp(δφ/2)

δφ a body-frame rotation about the node's reference quaternion, b_g the rate-sensor bias [rad/s,
sensor frame, as ``lsq_kinematic``'s ``gyro_bias``], b_s the bias [nT] of magnetometer s in its
frame. The rate is not a state: the measured rate is the input of the kinematics. When any
sensor has ``mounting_sigma_deg`` > 0 the state also holds each sensor's small mounting rotation
δ_s (body axes; constant, started at 0 with that σ; the model reading ĥ_s + M_sᵀ [b×] δ_s): a
mounting error turns the fitted attitude, whose rate then differs from the sensor's by ≈ δ × ω,
and without these states the rate-sensor bias absorbed it (3.2 σ off on the controlled flight;
≤ 1.7 σ with them).

**F_n** (:meth:`KinematicFilterModel.transition`). The absolute body rate is
ω(t) = M_g (s(t) − b_g), M_g = ``gyro.sensor_to_body``, s(t) the rate readings interpolated
between the samples (below); the kinematics q̇ = ½ q ⊗ (ω − R(q)ᵀ ω_E e3) are integrated from
t_{n−1} to t_n by the second-order norm-preserving scheme of
:func:`recon.estimation.kinematics.propagate` (exponential midpoint rule, the Earth's rotation
exactly) on the step divided into ``substeps`` (default 4, as the batch method: 3 s for 12-s data),
the midpoint rates ω̄_j = M_g (s(t_j + h/2) − b_g). The end attitude is expressed about the
reference of node n, δφ_n = 2 log(q_ref,n⁻¹ ⊗ q(t_n)); its Jacobian is the scheme's variational
form with the right Jacobians of the chart at both ends (exact for the discrete scheme):

    ∂δφ_n/∂x = J_r(δφ_n)⁻¹ δθ(t_n),   δθ_0 = J_r(δφ_{n−1}) δφ-perturbation,   ∂ω̄_j/∂b_g = −M_g

(identity on b_g and the magnetometer biases).

*Rate between samples* (:class:`RateSession`): the 4-point Lagrange (cubic) interpolation of the
readings through the samples n−2 … n+1 (shifted inwards at the ends of a session), or linear
(``interpolation="linear"``; with ``substeps=1`` this is the plain midpoint of the two samples,
ω̄ = M_g ((s_{n−1} + s_n)/2 − b_g)). Cubic is the default: with 12-s samples the error of the
scheme on the truth rates of the embedded flights is 0.005° after a whole 83-min session, against
0.16° (linear, 4 substeps) and 0.30° (midpoint of two samples, one step) — on Foton M-2 at
1.1 °/s the latter is a drift of the size of the attitude tolerance, which the filter would
partly take into b_g. The cubic stencil reads one rate sample ahead (t_{n+1}): the filter is
applied a posteriori, and the rate is an input, not a measurement.

**L_n** (:func:`process_noise`), variances, diagonal:

* attitude: σ_g² Δt_g · Δt_n per axis, σ_g = ``gyro.noise_rad_s`` the white noise of one reading,
  Δt_g the rate-sample step: the rate noise integrated over the step, as a random walk of density
  σ_g² Δt_g (rad²/s, the spectral density of white noise of variance σ_g² sampled every Δt_g), so
  that a step of one sample interval gets (σ_g Δt)². (σ_g² Δt_n alone would not be a variance in
  rad²; it would be 12 times too small at 12 s.) The interpolation shares samples between steps,
  so the step errors are slightly correlated; the density is right over many steps.
* rate-sensor bias: a random walk of ``gyro_bias_rw`` = :data:`GYRO_BIAS_RW` = 1e-9 rad/s/√s
  (our choice, no parameter key: over one 83-min session 7e-8 rad/s, far below the bias's σ, so
  the bias is in effect constant over a session, yet the filter is not frozen over a long run);
* magnetometer biases: ``methods.kalman.process_noise.bias_nT_per_sqrt_s``² Δt_n.

``noise_scale`` multiplies every density (for NIS tuning, as :func:`recon.estimation.kalman.tune_process_noise`).

**G_n, K_n** (:meth:`KinematicFilterModel.measurement_model`): every valid sample of every used
magnetometer in (t_{n−1}, t_n] (possibly none: then the prediction is kept), h = M_sᵀ R(q(t))ᵀ H(t)
+ b_s, q(t) by the first-order quaternion interpolation between the scheme's nodes
(:meth:`recon.estimation.kinematics.QuaternionPath.at`) of the step's path *ending* at the state
x_n (the f1 update is at t_n): q(t) = E(t − t_n) ⊗ q_n ⊗ P(t_n)⁻¹ ⊗ P(t), P the body part of the
scheme driven by the step's rate; K_n = diag(σ_s²). Update by **f1**
(:func:`recon.estimation.information.update_f1`, Gauss–Newton from the prediction, stopping as
the Chapter 1 filter, ``kalman.GN_OPTIONS``); samples whose standardised innovation exceeds
``methods.kalman.innovation_reject_sigma`` are dropped, flagged and counted.

**Re-centring** after every update (as the Chapter 1 filter): the reference of node n is first
the predicted attitude, then moved onto the estimate, q_ref,n ← q_ref,n ⊗ exp(δφ̂/2), δφ̂ ← 0,
the covariance reset by J = J_r(δφ̂) (:func:`recon.estimation.kalman.chart_change`), and the
step's prediction (x'_n, P'_n, A_n, F_n, L_n) re-expressed in the same chart for the smoother.

**Sessions, start, restarts.** The rate samples form sessions (:func:`recon.estimation.lsq_kinematic.rate_sessions`:
samples with a stuck axis or a missing component taken out, a gap of 3 steps or more ends a
session; shorter gaps are bridged by a longer step). Each session starts with no prior knowledge
from the batch kinematic method (:func:`initial_estimate`: ``lsq_kinematic.fit_session`` on the
session's first ``methods.kinematic.session_s``): its q0 and b_g with their covariance (with the
rate-smoothing noise) inflated by ``prior_inflation`` (100, as the Chapter 1 filter: the prior
uses the same data as the first steps), the magnetometer biases from the fit's residual means with
σ = 100 nT. Across a gap between sessions there is no rate to propagate with: the filter restarts
at the next session from its own batch solution, and the node is flagged (``restart``); a session
whose batch fit fails is skipped (said in the messages; no solution there). Within a session the
node is flagged ``diverged`` when, over the last ``methods.kalman.nis_window`` steps with data,
the summed NIS exceeds its 99.9 % χ² quantile and ``divergence_nis_ratio`` × its degrees of
freedom, or more than half of the window's samples were rejected; the filter then restarts from
a batch solution at that node (at most ``max_restarts``).

**Smoother** (:func:`run_smoother`): the nonlinear RTS smoother
(:func:`recon.estimation.information.smooth`), piecewise between restarts
(:func:`recon.estimation.kalman.run_smoother`).

**Product** (:func:`product`, ``run.to_dataset()``): on a uniform ``step_s`` grid (10 s) from the
first node, each time from the step (t_{n−1}, t_n] that contains it — the path the update fitted,
from x̂_n (x̃_n for the smoother) —, NaN across the gaps between sessions; ω(t) = M_g (s(t) − b̂_g)
the interpolated readings less the filtered (smoothed) bias, absolute; ``omega_dot`` the
difference of the rate across the step, M_g (s_n − s_{n−1}) / (t_n − t_{n−1}) (constant on the
step, NaN outside the sessions: the rate sensor's white noise makes it noisy, ≈ √2 σ_g / Δt_g
= 1.2e-6 rad/s² at 12 s; the batch method's derivative of the smooth rate is the one to use for
microaccelerations); ``attitude_sigma`` the node covariance carried along the step's path,
``omega_sigma`` from σ_g and the bias covariance. Per node: the state and its σ, ``gyro_bias``,
``mag_bias``, NIS, rejections, status, ``restart``. A smoothed product also carries the forward
filter's series (``filter_quaternion`` …).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .. import dynamics
from .. import quaternion as quat
from . import information as inf
from .chain import interval_bounds
from .kalman import GN_OPTIONS, Estimate0, FilterStep, _mounting_prior, _restart_update, _step_data, _with_mounting, chart_change
from .kalman import run_smoother as _run_smoother_piecewise
from .kinematics import earth_factor, propagate, screen_rate_samples
from .lsq_kinematic import GRID_SUBSTEPS, MIN_RATE_SAMPLES, KinematicModel, _check_rate_units, fit_session, rate_sessions
from .products import attitude_series, sample_residuals, sensor_mountings
from .progress import Progress
from .sensors import RateSensor, SensorModel, field_in_sensors
from .status import Status, flag_attributes

__all__ = ["METHOD", "GYRO_BIAS_RW", "KinematicLayout", "RateSession", "KinematicFilterModel", "KinematicStep",
           "KinematicFilterRun", "process_noise", "initial_estimate", "filter_step", "run_kinematic_filter", "run_smoother",
           "product"]

METHOD = "kf_kinematic"
#: random-walk density of the rate-sensor bias [rad/s/√s] (module docstring: a documented choice)
GYRO_BIAS_RW = 1e-9
#: 1-σ of the rate-sensor bias held fixed (``gyro.bias_estimate: false``) [rad/s]
FIXED_BIAS_SIGMA = 1e-10
INTERPOLATIONS = ("cubic", "linear")


@dataclass(frozen=True)
class KinematicLayout:
    """Layout of the state: δφ (3), rate-sensor bias b_g (3), 3 biases per magnetometer and, with
    ``mounting``, a small mounting rotation δ_s (3, body axes) per magnetometer (constant states
    with the prior ``mounting_sigma_deg``: the filter's counterpart of the batch method's consider
    parameters — without them the rate-sensor bias absorbed δ × ω and came out 3.2 σ off on the
    controlled flight)."""

    sensors: tuple
    mounting: bool = False

    attitude = slice(0, 3)
    gyro_bias = slice(3, 6)

    @property
    def n_sensors(self) -> int:
        return len(self.sensors)

    @property
    def dim(self) -> int:
        return 6 + 3 * self.n_sensors * (2 if self.mounting else 1)

    @property
    def mag_bias(self) -> slice:
        return slice(6, 6 + 3 * self.n_sensors)

    @property
    def mount(self) -> slice:
        """The mounting rotations (empty without ``mounting``)."""
        return slice(6 + 3 * self.n_sensors, self.dim)

    def names(self) -> list[str]:
        return (["dphi1", "dphi2", "dphi3", "gyro_bias_x", "gyro_bias_y", "gyro_bias_z"]
                + [f"bias_{s}_{a}" for s in self.sensors for a in "xyz"]
                + ([f"mounting_{s}_{a}" for s in self.sensors for a in "xyz"] if self.mounting else []))

    def units(self) -> list[str]:
        return (["rad"] * 3 + ["rad s-1"] * 3 + ["nT"] * (3 * self.n_sensors)
                + (["rad"] * (3 * self.n_sensors) if self.mounting else []))


@dataclass
class RateSession:
    """The usable rate samples of one session: times (n,), readings (n, 3) [rad/s, sensor frame],
    their indices into the segment's rate samples, and the interpolation between them."""

    t: np.ndarray
    s: np.ndarray
    index: np.ndarray
    interpolation: str = "cubic"

    @property
    def n(self) -> int:
        return len(self.t)

    def value(self, t_s) -> np.ndarray:
        """Readings (q, 3) interpolated at t_s: 4-point Lagrange through the two samples either side
        (the stencil shifted inwards at the session's ends), or linear."""
        tq = np.atleast_1d(np.asarray(t_s, float))
        m = min(4 if self.interpolation == "cubic" else 2, self.n)
        k = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, self.n - 2)
        i0 = np.clip(k - (m // 2 - 1), 0, self.n - m)
        idx = i0[:, None] + np.arange(m)[None, :]  # (q, m)
        tt = self.t[idx]
        w = np.ones((len(tq), m))
        for j in range(m):
            for i in range(m):
                if i != j:
                    w[:, j] *= (tq - tt[:, i]) / (tt[:, j] - tt[:, i])
        return np.einsum("qm,qma->qa", w, self.s[idx])

    def step_input(self, k: int, substeps: int):
        """Scheme nodes (substeps + 1,) and midpoint readings (substeps, 3) of the step between
        samples k − 1 and k."""
        nodes = np.linspace(self.t[k - 1], self.t[k], substeps + 1)
        return nodes, self.value(0.5 * (nodes[1:] + nodes[:-1]))


@dataclass
class KinematicFilterModel:
    """F_n and G_n of the kinematic filter over a segment: the magnetometers, the rate sensor, the
    Greenwich field at every magnetometer sample, and the scheme's substeps per step."""

    layout: KinematicLayout
    sensors: SensorModel
    rate_sensor: RateSensor
    t_mag: np.ndarray  # (n_t,) magnetometer sample times of the segment
    h_green: np.ndarray = field(repr=False)  # (n_t, 3) IGRF in the Greenwich frame at t_mag [nT]
    substeps: int = GRID_SUBSTEPS

    def __post_init__(self):
        lay = self.layout
        self._omega_jac = np.zeros((self.substeps, 3, lay.dim))
        self._omega_jac[:, :, lay.gyro_bias] = -self.rate_sensor.mount  # ∂ω̄/∂b_g = −M_g
        self._cache = {}  # the last evaluations (the filter asks for the same point several times)

    def _cached(self, name, key, compute):
        hit = self._cache.get(name)
        if hit is None or hit[0] != key:
            hit = (key, compute())
            self._cache[name] = hit
        return hit[1]

    @staticmethod
    def _key(x, q_ref, nodes, *extra):
        return (np.asarray(x, float).tobytes(), np.asarray(q_ref, float).tobytes(), float(nodes[0]), float(nodes[-1])) + extra

    # ------------------------------------------------------------------ state ↔ kinematics
    def start(self, x, q_ref) -> np.ndarray:
        """q = q_ref ⊗ exp(δφ/2) of a state."""
        return quat.normalize(quat.multiply(q_ref, quat.from_rotation_vector(x[self.layout.attitude])))

    def rates(self, x, s_mid) -> np.ndarray:
        """Absolute body rate ω̄ = M_g (s − b_g) (…, 3) of rate readings s (sensor frame)."""
        return (np.asarray(s_mid) - x[self.layout.gyro_bias]) @ self.rate_sensor.mount.T

    omega = rates

    # ------------------------------------------------------------------ F_n
    def forward_path(self, x, q_ref, nodes, s_mid, sensitivities=True):
        """The scheme from the state x at nodes[0] (attitude about q_ref) over the step; with the
        variational form δθ(t) with respect to x (3, dim)."""
        lay = self.layout
        if not sensitivities:
            return propagate(nodes, self.rates(x, s_mid), self.start(x, q_ref))
        theta0 = np.zeros((3, lay.dim))
        theta0[:, lay.attitude] = quat.right_jacobian(x[lay.attitude])  # q_ref ⊗ exp((δφ + ε)/2) = q ⊗ exp(J_r ε / 2)
        return propagate(nodes, self.rates(x, s_mid), self.start(x, q_ref), omega_jac=self._omega_jac, theta0_jac=theta0)

    def _end(self, x, q_ref, nodes, s_mid):
        """(q(t_n), δθ(t_n) (3, dim)) of the scheme from x at t_{n−1}: q_N = E(Δt) ⊗ q0 ⊗ P_N and
        δθ_N = R(P_N)ᵀ D_N (:class:`~recon.estimation.kinematics.QuaternionPath`)."""
        def compute():
            path = self.forward_path(x, q_ref, nodes, s_mid)
            q_end = quat.multiply(earth_factor(nodes[-1] - nodes[0]), quat.multiply(path.q0, path.p[-1]))
            return quat.normalize(q_end), quat.to_matrix(path.p[-1]).T @ path.d[-1]
        return self._cached("end", self._key(x, q_ref, nodes), compute)

    def end_attitude(self, x, q_ref, nodes, s_mid) -> np.ndarray:
        """q(t_n) of the scheme from x at t_{n−1}."""
        return self._end(x, q_ref, nodes, s_mid)[0].copy()

    def transition(self, x, q_ref_in, nodes, s_mid, q_ref_out):
        """(F_n(x), A_n): the state at t_n with its attitude about ``q_ref_out``."""
        lay = self.layout
        q_end, theta = self._end(x, q_ref_in, nodes, s_mid)
        dphi = quat.to_rotation_vector(quat.multiply(quat.conjugate(q_ref_out), q_end))
        a = np.eye(lay.dim)
        # δφ_n = J_r(δφ_n)⁻¹ δθ(t_n)
        a[lay.attitude] = quat.right_jacobian_inverse(dphi) @ theta
        x_out = np.array(x, float)
        x_out[lay.attitude] = dphi
        return x_out, a

    # ------------------------------------------------------------------ G_n
    def backward_path(self, x, q_ref, nodes, s_mid, sensitivities=True):
        """The step's path that ends at the state x at t_n = nodes[−1] (attitude about q_ref):
        q(t) = E(t − t_n) ⊗ q_n ⊗ P(t_n)⁻¹ ⊗ P(t), as a QuaternionPath over the step, with δθ(t)
        with respect to x when ``sensitivities``."""
        lay = self.layout
        rel = propagate(nodes, self.rates(x, s_mid), np.array([1.0, 0.0, 0.0, 0.0]),
                        omega_jac=self._omega_jac if sensitivities else None)
        p_end = rel.p[-1]
        q0 = quat.multiply(earth_factor(nodes[0] - nodes[-1]), quat.multiply(self.start(x, q_ref), quat.conjugate(p_end)))
        if not sensitivities:
            return replace(rel, q0=quat.normalize(q0))
        # δθ_0 = R(P_N) J_r(δφ) (attitude) − D_N (rate: the start moves so that q(t_n) does not);
        # D_k = δθ_0 + Σ_{j<k} … (kinematics docstring), so a start perturbation adds to every D_k
        theta0 = -rel.d[-1]
        theta0[:, lay.attitude] += quat.to_matrix(p_end) @ quat.right_jacobian(x[lay.attitude])
        return replace(rel, q0=quat.normalize(q0), d=rel.d + theta0[None])

    def measurement_model(self, x, q_ref, nodes, s_mid, pairs):
        """(ĥ + b (m,), ∂/∂x (m, dim)) at the magnetometer samples ``pairs`` = (time index, sensor
        index) of the step, from the state x at t_n (attitude about q_ref)."""
        return self._cached("g", self._key(x, q_ref, nodes, id(pairs[0])),
                            lambda: self._measurement_model(x, q_ref, nodes, s_mid, pairs))

    def _measurement_model(self, x, q_ref, nodes, s_mid, pairs):
        lay = self.layout
        ti, si = pairs
        path = self.backward_path(x, q_ref, nodes, s_mid)
        q, theta = path.at(self.t_mag[ti], sensitivities=True)  # (k, 4), (k, 3, dim)
        h, dh_dq = field_in_sensors(self.sensors, q, self.h_green[ti], jacobian=True)  # (k, s, 3), (k, s, 3, 4)
        dq = 0.5 * np.einsum("kij,kjd->kid", dynamics.xi(q), theta)  # ∂q/∂x = ½ Ξ(q) δθ
        k = np.arange(len(ti))
        g = h[k, si] + x[lay.mag_bias].reshape(lay.n_sensors, 3)[si]
        jac = np.einsum("kij,kjd->kid", dh_dq[k, si], dq)
        for a in range(3):
            jac[k, a, lay.mag_bias.start + 3 * si + a] = 1.0
        if lay.mounting:  # ĥ_s + M_sᵀ [b×] δ_s (SensorModel.mounting_jacobian), linear in δ
            j_m = self.sensors.mounting_jacobian(h)[k, si]  # (k, 3, 3 s)
            g = g + j_m @ x[lay.mount]
            jac[:, :, lay.mount] += j_m
        return g.reshape(-1), jac.reshape(-1, lay.dim)

    def model_field(self, x, q_ref, nodes, s_mid, t_s, h_green):
        """ĥ (k, s, 3) in every used sensor at times t_s inside the step, from x at t_n (no bias;
        with the mounting states, the sensors turned by them)."""
        q = self.backward_path(x, q_ref, nodes, s_mid, sensitivities=False).at(t_s)
        h = field_in_sensors(self.sensors, q, h_green)
        if self.layout.mounting:
            h = h + self.sensors.mounting_jacobian(h) @ x[self.layout.mount]
        return h


def process_noise(layout: KinematicLayout, rate_sensor: RateSensor, rate_step_s, kalman_settings, dt_s, *,
                  gyro_bias_rw=GYRO_BIAS_RW, fix_gyro_bias=False) -> np.ndarray:
    """L_n as variances (dim,) for a step of ``dt_s`` (module docstring): attitude σ_g² Δt_g Δt,
    rate-sensor bias ``gyro_bias_rw``² Δt, magnetometer biases ``bias_nT_per_sqrt_s``² Δt."""
    att = rate_sensor.sigma_rad_s**2 * rate_step_s
    bias_rw = 0.0 if fix_gyro_bias else gyro_bias_rw
    dens = np.concatenate([np.full(3, att), np.full(3, bias_rw**2),
                           np.full(3 * layout.n_sensors, kalman_settings.process_noise.bias_nT_per_sqrt_s**2),
                           np.zeros(layout.dim - 6 - 3 * layout.n_sensors)])  # the mountings are constant
    # a zero density would make L_n singular: the Chapter 1 filter's floor (1e-15 per √s)
    return np.maximum(dens, 1e-30) * dt_s


@dataclass
class KinematicStep(FilterStep):
    """A :class:`~recon.estimation.kalman.FilterStep` with the step's rate input: scheme nodes
    (substeps + 1,), midpoint readings (substeps, 3) [sensor frame], the session and the index of
    its end sample in it; ``gap`` marks the step across a gap between sessions (no rate, no path)."""

    nodes: np.ndarray = field(default=None, repr=False)
    s_mid: np.ndarray = field(default=None, repr=False)
    session: int = -1
    k: int = -1
    gap: bool = False


@dataclass
class KinematicFilterRun:
    """A forward pass (and, after :func:`run_smoother`, the smoothed states) over a segment."""

    segment: object = field(repr=False)
    model: KinematicFilterModel = field(repr=False)
    sessions: list = field(repr=False)  # RateSession of every session of the span
    t_nodes: np.ndarray
    x0: np.ndarray
    info0: np.ndarray
    q_ref0: np.ndarray
    steps: list = field(repr=False)
    rate_step_s: float = 12.0
    session0: int = 0  # session of the first node
    smoothed: object = None  # information.Smoothed
    messages: list = field(default_factory=list)
    rate_messages: list = field(default_factory=list)
    rate_flag: np.ndarray = field(default=None, repr=False)  # (n_gyro, 3)
    session_status: list = field(default_factory=list)  # (t_first, t_last, status, message) per session
    env: object = field(default=None, repr=False)  # the segment's environment (the field H along the orbit)

    method = METHOD

    @property
    def afm(self):  # the name recon.estimation.kalman.run_smoother reads the layout by
        return self.model

    @property
    def n_restarts(self) -> int:
        return int(sum(s.restart for s in self.steps))

    def nis_per_dof(self) -> float:
        """Σ NIS / Σ dof over the run."""
        dof = sum(s.update.dof for s in self.steps)
        return sum(s.update.nis for s in self.steps) / dof if dof else np.nan

    def node_states(self, smoothed=False):
        """(x_n (N+1, dim), P_n (N+1, dim, dim), q_ref_n (N+1, 4)) at the nodes."""
        q_ref = np.array([self.q_ref0] + [s.q_ref1 for s in self.steps])
        if smoothed:
            if self.smoothed is None:
                raise ValueError("the run has not been smoothed: call run_smoother(run) first")
            return self.smoothed.x, self.smoothed.cov, q_ref
        x = np.array([self.x0] + [s.update.x for s in self.steps])
        cov = np.array([inf.Gaussian(x=self.x0, info=self.info0).covariance()]
                       + [s.update.state.covariance() for s in self.steps])
        return x, cov, q_ref

    def to_dataset(self, smoothed=None, **kw):
        """The ``kf_kinematic`` product (:func:`product`); the smoother's when smoothed."""
        return product(self, smoothed=smoothed, **kw)


# ------------------------------------------------------------------------------ start

def initial_estimate(segment, lsq_model: KinematicModel, layout: KinematicLayout, session: RateSession, t, *,
                     prior_inflation=100.0, bias_sigma_nT=100.0, rate_step_s=None) -> tuple[Estimate0 | None, str]:
    """The filter's start with no prior knowledge at time t of a session: the batch kinematic method
    (``lsq_kinematic.fit_session``) on [t, t + session_s] of the session (on its last session_s when
    fewer than half remain), the state at t with its covariance, (δφ, b_g) inflated by
    ``prior_inflation``, the magnetometer biases from the fit's residual means with 1-σ
    ``bias_sigma_nT``. Returns (Estimate0 or None, message)."""
    params = segment.params
    cfg = params.methods.kinematic
    t_lo, t_hi = float(session.t[0]), float(session.t[-1])
    a, b = interval_bounds(t, t_hi, cfg.session_s, cfg.overlap_s)[0] if t_hi > t else (t, t)
    if b - a < 0.5 * min(cfg.session_s, t_hi - t_lo):
        a, b = max(t_lo, t_hi - cfg.session_s), t_hi
    sel = (session.t >= a - 1e-9) & (session.t <= b + 1e-9)
    fit = fit_session(lsq_model, segment.make_env(a, b), session.t[sel], session.s[sel], segment.meas.window(a, b), a, b,
                      params.methods.lsq, rate_step_s)
    where = f"batch start on [{a:.0f}, {b:.0f}] s"
    if not fit.ok:
        return None, f"{where}: {fit.status}: {fit.message}"
    lay = layout
    free = fit.free
    q_t, _ = fit.state(t)
    s = np.zeros((6, int(free.sum())))  # ∂(δθ(t), b_g)/∂z_free
    sens = fit.solution.sensitivity(t)[:, free]  # (7, n_free)
    s[0:3] = 2.0 * dynamics.xi(q_t).T @ sens[0:4]  # δθ = 2 Ξ(q)ᵀ δq
    s[3:6] = np.eye(6)[3:6][:, free]
    x = np.zeros(lay.dim)
    x[lay.gyro_bias] = fit.point.bias
    x[lay.mag_bias] = fit.bias_nT.reshape(-1)
    cov = np.zeros((lay.dim, lay.dim))
    cov[:6, :6] = s @ fit.covariance @ s.T * prior_inflation
    if not free[3:6].all():  # bias held (gyro.bias_estimate: false)
        fixed = 3 + np.flatnonzero(~free[3:6])
        cov[fixed, fixed] = FIXED_BIAS_SIGMA**2
    cov[lay.mag_bias, lay.mag_bias] = np.eye(3 * lay.n_sensors) * bias_sigma_nT**2
    if lay.mounting:
        cov[lay.mount, lay.mount] = _mounting_prior(segment.sensors)
    return Estimate0(t, x, cov, quat.normalize(q_t), f"{where}: {fit.message}"), where


# ------------------------------------------------------------------------------ one step

def filter_step(model: KinematicFilterModel, x, info, q_ref, nodes, s_mid, pairs, y, kvar, L, *, reject_sigma=None,
                options=GN_OPTIONS, step=None):
    """Predict and update one step (t_{n−1}, t_n] = (nodes[0], nodes[−1]], then re-centre; returns
    (the update in the final chart of node n, its reference). ``pairs``, ``y``, ``kvar``: the step's
    magnetometer samples (as ``kalman._step_data``), possibly empty; ``L`` the process-noise variances."""
    lay = model.layout
    prior = x if isinstance(x, inf.Gaussian) else inf.Gaussian(x=x, info=info)
    x = prior.x
    q_pred = model.end_attitude(x, q_ref, nodes, s_mid)

    def transition_to(q_out):
        def fn(xx):
            return model.transition(xx, q_ref, nodes, s_mid, q_out)
        return fn

    step = (float(nodes[0]), float(nodes[-1])) if step is None else step
    pred = inf.predict(prior, None, transition_to(q_pred), L, step=step)
    m = len(y)

    def G(xx):
        return model.measurement_model(xx, q_pred, nodes, s_mid, pairs)

    up = inf.update_f1(pred, y if m else None, G if m else None, kvar if m else None, reject_sigma=reject_sigma, step=step,
                       options=options)
    # re-centre node n on the estimate: δφ̂ → 0, P ← J P Jᵀ with J = J_r(δφ̂)
    q_new = model.start(up.x, q_pred)
    x_new, j = chart_change(lay, up.x, q_pred, q_new)
    x_new[lay.attitude] = 0.0
    j_inv = np.linalg.inv(j)
    # the step's prediction in the same chart, for the smoother
    x_pred_new, jp = chart_change(lay, pred.x, q_pred, q_new)
    jp_inv = np.linalg.inv(jp)
    f_final, a_final = model.transition(x, q_ref, nodes, s_mid, q_new)

    def F_final(xx):  # F_n about the final reference; its value at x̂_{n−1} kept (the smoother starts there)
        if np.array_equal(xx, x):
            return f_final.copy(), a_final.copy()
        return model.transition(xx, q_ref, nodes, s_mid, q_new)

    l_final = jp @ np.diag(np.asarray(L, float)) @ jp.T
    pred_final = replace(pred, state=inf.Gaussian(x=x_pred_new, info=jp_inv.T @ pred.info @ jp_inv), A=a_final, F=F_final,
                         L=l_final)
    return replace(up, state=inf.Gaussian(x=x_new, info=j_inv.T @ up.info @ j_inv), prediction=pred_final), q_new


def _diverged(window, kset) -> bool:
    """The Chapter 1 filter's divergence test on a window of (nis, dof, n_rejected, n_samples)."""
    from scipy.stats import chi2

    if len(window) < kset.nis_window:
        return False
    nis_sum, dof_sum = sum(w[0] for w in window), sum(w[1] for w in window)
    n_rej, n_all = sum(w[2] for w in window), sum(w[3] for w in window)
    return bool((dof_sum > 0 and nis_sum > kset.divergence_nis_ratio * dof_sum and nis_sum > chi2.ppf(0.999, dof_sum))
                or n_rej > 0.5 * n_all)


# ------------------------------------------------------------------------------ the run

def _sessions(seg, interpolation):
    """Usable rate samples (finite, no stuck axis) grouped into sessions; flags per sample and messages."""
    t_g, y_g = seg.gyro.t_s, seg.gyro.omega_sensor_rad_s
    good, flag, _, messages = screen_rate_samples(t_g, y_g, "excluded, the session is split there")
    ranges, step = rate_sessions(t_g, good)
    out = []
    for i0, i1 in ranges:
        idx = np.arange(i0, i1 + 1)[good[i0:i1 + 1]]
        out.append(RateSession(t_g[idx], y_g[idx], idx, interpolation))
    return out, step, flag, messages


def run_kinematic_filter(segment, *, start=None, reject_sigma=None, prior_inflation=100.0, bias_sigma_nT=100.0,
                         substeps=GRID_SUBSTEPS, interpolation="cubic", gyro_bias_rw=GYRO_BIAS_RW, noise_scale=1.0,
                         max_restarts=10, progress=None) -> KinematicFilterRun:
    """The forward pass of the kinematic filter over a prepared segment (module docstring).

    Parameters
    ----------
    segment : Segment
        From :func:`recon.estimation.prepare`; it must carry rate-sensor data (``gyro``).
    start : Estimate0, optional
        The start at the first session's first node (default: :func:`initial_estimate` there).
    reject_sigma : float, optional
        Innovation rejection threshold (default ``methods.kalman.innovation_reject_sigma``).
    prior_inflation, bias_sigma_nT : float
        Inflation of the batch start's covariance, 1-σ of the start's magnetometer biases [nT].
    substeps : int
        Scheme steps per rate step. ``interpolation``: ``"cubic"`` or ``"linear"`` rate between samples.
    gyro_bias_rw : float
        Random-walk density of the rate-sensor bias [rad/s/√s].
    noise_scale : float
        Multiplies every process-noise density.
    max_restarts : int
        Restarts after divergence allowed (the restarts at new sessions are not counted).
    progress : bool or callable, optional
        True shows a bar (rate steps done), a callable receives the updates.
    """
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    if int(substeps) < 1:
        raise ValueError(f"substeps must be ≥ 1, got {substeps}")
    seg = segment
    if seg.gyro is None or len(seg.gyro.t_s) == 0:
        raise ValueError("the telemetry has no rate-sensor data ('gyro') in the span: the kinematic filter needs them")
    _check_rate_units(seg)
    params = seg.params
    kset = params.methods.kalman
    reject_sigma = float(reject_sigma or kset.innovation_reject_sigma)
    lay = KinematicLayout(tuple(seg.sensors.sensors), mounting=seg.sensors.has_mounting_error)
    env = seg.make_env(seg.t_first, seg.t_last)
    model = KinematicFilterModel(lay, seg.sensors, seg.rate_sensor, seg.meas.t_s, env.at(seg.meas.t_s)[3], int(substeps))
    lsq_model = KinematicModel.from_params(params, seg.sensors.sensors)
    fix_bias = not bool(params.gyro.bias_estimate)
    sessions, rate_step, rate_flag, rate_messages = _sessions(seg, interpolation)
    messages = list(rate_messages)
    run = None
    n_total = sum(max(s.n - 1, 0) for s in sessions)
    bar = Progress(progress, n_total, METHOD, "step")
    done = n_failed = n_restarts = 0
    session_status = []
    for si, ses in enumerate(sessions):
        if ses.n < MIN_RATE_SAMPLES:
            msg = f"session {ses.t[0]:.0f}–{ses.t[-1]:.0f} s: {ses.n} usable rate samples, fewer than {MIN_RATE_SAMPLES}: skipped"
            messages.append(msg)
            session_status.append((ses.t[0], ses.t[-1], Status.TOO_FEW_SAMPLES, msg))
            done += max(ses.n - 1, 0)
            continue
        if run is None and start is not None:
            if abs(start.t - ses.t[0]) > 1e-6:
                raise ValueError(f"start.t = {start.t} s is not the first rate sample of the first session ({ses.t[0]} s)")
            est, where = _with_mounting(start, lay, seg.sensors), "given start"
        else:
            est, where = initial_estimate(seg, lsq_model, lay, ses, float(ses.t[0]), prior_inflation=prior_inflation,
                                          bias_sigma_nT=bias_sigma_nT, rate_step_s=rate_step)
        if est is None:
            msg = f"session {ses.t[0]:.0f}–{ses.t[-1]:.0f} s: no batch solution to start from ({where}): skipped"
            messages.append(msg)
            session_status.append((ses.t[0], ses.t[-1], Status.NO_DATA, msg))
            done += ses.n - 1
            continue
        session_status.append((ses.t[0], ses.t[-1], Status.OK, est.message))
        messages.append(f"session {ses.t[0]:.0f}–{ses.t[-1]:.0f} s: {est.message}")
        state = inf.Gaussian.from_covariance(est.x, est.cov)
        q_ref = est.q_ref
        if run is None:
            run = KinematicFilterRun(seg, model, sessions, np.array([est.t]), est.x.copy(), state.info.copy(), q_ref.copy(), [],
                                     rate_step_s=rate_step, session0=si, messages=messages, rate_messages=rate_messages,
                                     rate_flag=rate_flag, session_status=session_status, env=env)
            t_nodes = [est.t]
        else:
            # across the gap there is no rate: restart from the session's batch solution
            t_prev = t_nodes[-1]
            up = _restart_update(model, est, t_prev, est.t)
            run.steps.append(KinematicStep(t_prev, est.t, run.steps[-1].q_ref1 if run.steps else run.q_ref0, q_ref, up,
                                           (np.zeros(0, int), np.zeros(0, int)), np.zeros(0, bool), restart=True,
                                           session=si, k=0, gap=True))
            t_nodes.append(est.t)
        rate_flag[ses.index[0]] = 0
        nis_hist = []
        for k in range(1, ses.n):
            t_a, t_b = float(ses.t[k - 1]), float(ses.t[k])
            nodes, s_mid = ses.step_input(k, model.substeps)
            pairs, y, kvar = _step_data(seg, t_a, t_b)
            L = process_noise(lay, seg.rate_sensor, rate_step, kset, t_b - t_a, gyro_bias_rw=gyro_bias_rw,
                              fix_gyro_bias=fix_bias) * noise_scale**2
            status, restart, stop = Status.OK, False, False
            try:
                up, q_next = filter_step(model, state, None, q_ref, nodes, s_mid, pairs, y, kvar, L, reject_sigma=reject_sigma)
            except (inf.FilterError, ValueError) as exc:
                up, status = None, Status.NOT_CONVERGED
                messages.append(f"step {t_a:.0f}–{t_b:.0f} s: {exc}")
            if up is not None and len(up.mask):
                nis_hist.append((up.nis, up.dof, int((~up.mask).sum()), len(up.mask)))
            diverged = _diverged(nis_hist[-kset.nis_window:], kset)
            if up is None or diverged:
                status = Status.DIVERGED if up is not None else status
                new, where = (None, "restarts exhausted") if n_restarts >= max_restarts else initial_estimate(
                    seg, lsq_model, lay, ses, t_b, prior_inflation=prior_inflation, bias_sigma_nT=bias_sigma_nT,
                    rate_step_s=rate_step)
                n_restarts += 1
                if new is None:
                    messages.append(f"at {t_b:.0f} s: {status}, {where}; the rest of the session is skipped")
                    if up is None:
                        break
                    stop = True
                else:
                    messages.append(f"at {t_b:.0f} s: {status} (windowed NIS), restarted: {new.message}")
                    nis_hist.clear()
                    restart = True
                    if up is None:
                        up = _restart_update(model, new, t_a, t_b)
                    up = replace(up, state=inf.Gaussian.from_covariance(new.x, new.cov))
                    q_next = new.q_ref
            rej = np.zeros(len(pairs[0]), bool)
            if up.mask is not None and len(up.mask):
                rej = ~up.mask.reshape(-1, 3).all(axis=1)
            run.steps.append(KinematicStep(t_a, t_b, q_ref, q_next, up, pairs, rej, restart, status, nodes=nodes, s_mid=s_mid,
                                           session=si, k=k))
            state, q_ref = up.state, q_next
            t_nodes.append(t_b)
            rate_flag[ses.index[k]] = 0
            done += 1
            n_failed += status != Status.OK
            bar.update(done, n_total, failed=n_failed)
            if stop:
                break
    bar.close()
    if run is None:
        raise RuntimeError("the kinematic filter found no session with a batch solution to start from: "
                           + "; ".join(messages[-3:]))
    run.t_nodes = np.array(t_nodes)
    run.messages = messages
    return run


def run_smoother(run: KinematicFilterRun) -> KinematicFilterRun:
    """The nonlinear RTS smoother after the forward pass, piecewise between restarts (the gaps
    between sessions and the restarts after divergence), in place; returns ``run``."""
    return _run_smoother_piecewise(run)


# ------------------------------------------------------------------------------ product

def _step_owner(run, t_s):
    """Index of the step (t_{n−1}, t_n] holding each time, −1 outside every step with a path (before
    the first node, across the gaps); a time on a session's first node goes to that session's first step."""
    t_nodes = run.t_nodes
    t_s = np.asarray(t_s, float)
    own = np.searchsorted(t_nodes, t_s, side="left") - 1
    own = np.where(t_s == t_nodes[0], 0, own)
    n = len(run.steps)
    own = np.where((own >= 0) & (own < n), own, -1)
    gap = np.array([s.gap for s in run.steps] + [False])
    on_node = (own >= 0) & gap[np.maximum(own, 0)] & (np.abs(t_s - t_nodes[np.minimum(own + 1, n)]) <= 1e-9)
    own = np.where(on_node & (own + 1 < n), own + 1, own)
    return np.where((own >= 0) & ~gap[np.maximum(own, 0)], own, -1)


def _series(run, smoothed, t):
    """q, ω, σ, ω̇ and its σ on times t from the steps' paths (NaN outside)."""
    model, lay = run.model, run.model.layout
    x, cov, q_ref = run.node_states(smoothed)
    own = _step_owner(run, t)
    q = np.full((len(t), 4), np.nan)
    w, sa, sw, wdot, swdot = (np.full((len(t), 3), np.nan) for _ in range(5))
    mount = model.rate_sensor.mount
    sig_g2 = model.rate_sensor.sigma_rad_s**2
    for k in np.unique(own[own >= 0]):
        st = run.steps[k]
        m = own == k
        tk = np.clip(t[m], st.t0, st.t1)
        path = model.backward_path(x[k + 1], q_ref[k + 1], st.nodes, st.s_mid)
        q[m], th = path.at(tk, sensitivities=True)
        sa[m] = np.sqrt(np.maximum(np.einsum("nid,de,nie->ni", th, cov[k + 1], th), 0.0))
        ses = run.sessions[st.session]
        w[m] = model.omega(x[k + 1], ses.value(tk))
        pb = cov[k + 1][lay.gyro_bias, lay.gyro_bias]
        sw[m] = np.sqrt(np.diag(mount @ (sig_g2 * np.eye(3) + pb) @ mount.T))
        wdot[m] = (ses.s[st.k] - ses.s[st.k - 1]) @ mount.T / (st.t1 - st.t0)
        # two independent readings of white noise σ_g (the bias cancels); M_g orthogonal keeps it per axis
        swdot[m] = np.sqrt(2.0 * sig_g2) / (st.t1 - st.t0)
    return q, w, sa, sw, wdot, swdot, own


def product(run: KinematicFilterRun, *, smoothed=None, step_s=10.0):
    """The ``kf_kinematic`` product (module docstring): the smoother's series when ``smoothed``
    (default: when the run has been smoothed, then with the forward filter's series as
    ``filter_*``), the filter's otherwise."""
    import xarray as xr

    from ..epochs import at_seconds

    smoothed = run.smoothed is not None if smoothed is None else bool(smoothed)
    seg, model = run.segment, run.model
    lay = model.layout
    epoch = seg.epoch
    x, cov, q_ref = run.node_states(smoothed)
    t_nodes = run.t_nodes
    t = np.arange(t_nodes[0], t_nodes[-1] + 1e-9, step_s)
    q, w, sa, sw, wdot, swdot, own = _series(run, smoothed, t)
    label = "RTS smoother" if smoothed else "kinematic filter"
    data = attitude_series(t, q, w, sa, sw, seg.orbit, label=label)
    data["omega"][2]["long_name"] = f"absolute angular velocity in body axes: rate readings less the {label}'s bias"
    data["omega_sigma"][2]["long_name"] = "formal 1-sigma: rate-sensor noise and the bias covariance"
    data["omega_dot"] = (("time", "axis"), wdot, {"units": "rad s-2", "long_name": "absolute angular acceleration in body "
                                                  "axes: difference of the rate readings across the filter step (noisy)"})
    data["omega_dot_sigma"] = (("time", "axis"), swdot, {"units": "rad s-2", "long_name": "1-sigma of omega_dot from the "
                                                         "rate-sensor noise, sqrt(2) sigma_g / step (not the change of "
                                                         "omega_dot within the step)"})
    data["step_index"] = ("time", own.astype(np.int32), {"long_name": "filter step (t_{n-1}, t_n] whose path gives the series, "
                                                                       "-1 = none (gap between sessions)"})
    n_steps = len(run.steps)

    # residuals: one "fit" per piece between restarts, the model of each sample from its own step
    piece = np.cumsum([s.restart for s in run.steps])
    n_pieces = int(piece[-1]) + 1 if n_steps else 1
    n_t = len(seg.meas.t_s)
    rejected_all = np.zeros((n_t, lay.n_sensors), bool)
    for st in run.steps:
        if len(st.pairs[0]):
            rejected_all[st.pairs[0], st.pairs[1]] = st.rejected

    class _Piece:  # what the residual builder reads of a fit
        t0, t1, ok = -np.inf, np.inf, True
        bias_nT = np.zeros((lay.n_sensors, 3))  # the model below includes each step's bias
        rejected = rejected_all

    env = run.env if run.env is not None else seg.make_env(seg.t_first, seg.t_last)

    def owner(ts):
        o = _step_owner(run, ts)
        return np.where(o >= 0, piece[np.maximum(o, 0)], -1)

    def model_field(_, ts):
        o = _step_owner(run, ts)
        h = np.full((len(ts), lay.n_sensors, 3), np.nan)
        hg = env.at(ts)[3]
        for k in np.unique(o[o >= 0]):
            st, m = run.steps[k], o == k
            h[m] = model.model_field(x[k + 1], q_ref[k + 1], st.nodes, st.s_mid, ts[m], hg[m])
            h[m] += x[k + 1][lay.mag_bias].reshape(lay.n_sensors, 3)[None]
        return h

    res, in_seg = sample_residuals(seg.telemetry, epoch, seg.t_first, seg.t_last, seg.sensors.sensors, owner,
                                   [_Piece() for _ in range(n_pieces)], model_field, seg.meas.t_s)
    # samples of the used sensors that no step used (before the first node, across the gaps): unused
    from ..epochs import seconds_since

    tm_all = seconds_since(seg.telemetry["time_mag"].values, epoch)
    names = [str(s) for s in seg.telemetry["sensor"].values]
    idx = [names.index(s) for s in seg.sensors.sensors]
    unused = in_seg & (_step_owner(run, tm_all) < 0)
    res["rejected"][1][np.ix_(np.flatnonzero(unused), idx)] = 1
    data.update(res)

    sig = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
    n_nodes = len(t_nodes)
    nis = np.full(n_nodes, np.nan)
    dof, n_rej, iters = (np.zeros(n_nodes, np.int32) for _ in range(3))
    restart = np.zeros(n_nodes, np.int8)
    status = np.full(n_nodes, Status.OK.value, dtype=object)
    session = np.full(n_nodes, run.session0, np.int32)
    for k, st in enumerate(run.steps):
        up = st.update
        nis[k + 1] = up.nis if up.dof else np.nan
        dof[k + 1], n_rej[k + 1], iters[k + 1] = up.dof, int(st.rejected.sum()), up.iterations
        restart[k + 1], status[k + 1], session[k + 1] = int(st.restart), str(st.status), st.session
    data.update({
        "node_time": ("node", at_seconds(t_nodes, epoch), {"long_name": "filter nodes t_n: the rate-sensor sample times"}),
        "node_quaternion": (("node", "component"), q_ref,
                            {"units": "1", "long_name": "attitude reference at the node (dphi about it)"}),
        "node_state": (("node", "state"), x, {"long_name": "state x_n: dphi, rate-sensor bias, magnetometer biases"
                                                            + (", mounting rotations" if lay.mounting else "")}),
        "node_state_sigma": (("node", "state"), sig, {"long_name": "formal 1-sigma of x_n"}),
        "gyro_bias": (("node", "axis"), x[:, lay.gyro_bias],
                      {"units": "rad s-1", "long_name": f"rate-sensor bias, sensor frame ({label})"}),
        "gyro_bias_sigma": (("node", "axis"), sig[:, lay.gyro_bias],
                            {"units": "rad s-1", "long_name": "formal 1-sigma of gyro_bias"}),
        "mag_bias": (("node", "sensor_used", "axis"), x[:, lay.mag_bias].reshape(n_nodes, lay.n_sensors, 3),
                     {"units": "nT", "long_name": "estimated magnetometer bias, sensor frame"}),
        "mag_bias_sigma": (("node", "sensor_used", "axis"), sig[:, lay.mag_bias].reshape(n_nodes, lay.n_sensors, 3),
                           {"units": "nT"}),
        "nis": ("node", nis, {"long_name": "normalised innovation squared of the step ending at the node"}),
        "nis_dof": ("node", dof, {"long_name": "degrees of freedom of the NIS (magnetometer components used)"}),
        "n_rejected": ("node", n_rej, {"long_name": "magnetometer samples rejected by the innovation test in the step"}),
        "gn_iterations": ("node", iters),
        "restart": ("node", restart, {"long_name": "1 = the filter restarted from a batch solution here (new session or "
                                                   "divergence)", "flag_values": [0, 1], "flag_meanings": "continued restarted"}),
        "status": ("node", status.astype(str), {"allowed_values": " ".join(s.value for s in Status)}),
        "session_index": ("node", session, {"long_name": "rate-sensor session of the node"}),
        "rate_flag": (("time_gyro", "axis"), run.rate_flag,
                      {"long_name": "rate-sensor sample flag", "flag_values": [0, 2, 3],
                       "flag_meanings": "used_as_node stuck_axis_excluded unused"}),
    })
    data["status_code"] = ("node", np.array([list(Status).index(Status(v)) for v in status], np.int8), flag_attributes())
    ss = run.session_status
    data.update({
        "session_start": ("session", at_seconds(np.array([s[0] for s in ss], float), epoch)),
        "session_end": ("session", at_seconds(np.array([s[1] for s in ss], float), epoch)),
        "session_status": ("session", np.array([str(s[2]) for s in ss]), {"long_name": "status of the session's batch start"}),
        "session_message": ("session", np.array([s[3] for s in ss], dtype=str)),
    })
    data.update(sensor_mountings(seg.sensors.sensors, seg.sensors.mounts))
    data["state_units"] = ("state", np.array(lay.units()), {"long_name": "units of each state component"})
    if smoothed:
        qf, wf, saf, _, _, _, _ = _series(run, False, t)
        xf, covf, _ = run.node_states(False)
        sigf = np.sqrt(np.maximum(np.diagonal(covf, axis1=1, axis2=2), 0.0))
        fdata = attitude_series(t, qf, wf, saf, saf, seg.orbit, label="kinematic filter")
        data["filter_quaternion"] = fdata["quaternion"]
        data["filter_omega"] = fdata["omega"]
        data["filter_attitude_sigma"] = fdata["attitude_sigma"]
        for name in ("gamma", "delta", "beta"):
            data[f"filter_{name}"] = fdata[name]
        data["filter_gyro_bias"] = (("node", "axis"), xf[:, lay.gyro_bias],
                                    {"units": "rad s-1", "long_name": "rate-sensor bias of the forward filter"})
        data["filter_gyro_bias_sigma"] = (("node", "axis"), sigf[:, lay.gyro_bias], {"units": "rad s-1"})
    ds = xr.Dataset(data, coords={"time": at_seconds(t, epoch), "component": ["q0", "q1", "q2", "q3"], "axis": ["x", "y", "z"],
                                  "row": ["x", "y", "z"], "col": ["x", "y", "z"], "time_mag": seg.telemetry["time_mag"].values,
                                  "sensor": names, "sensor_used": list(seg.sensors.sensors), "node": np.arange(n_nodes),
                                  "state": lay.names(), "time_gyro": at_seconds(seg.gyro.t_s, epoch),
                                  "session": np.arange(len(ss))},
                    attrs={"epoch": np.datetime_as_string(epoch), "sensors_used": " ".join(seg.sensors.sensors),
                           "sensor_selection": seg.sensor_selection, "orbit_source": seg.orbit_source,
                           "smoothed": int(smoothed),
                           "rate_step_s": float(run.rate_step_s), "scheme_substeps": int(model.substeps),
                           "rate_interpolation": run.sessions[run.session0].interpolation,
                           "n_restarts": run.n_restarts, "nis_per_dof": float(run.nis_per_dof()),
                           "messages": "\n".join(run.messages), "rate_messages": "; ".join(run.rate_messages)})
    ds["state"].attrs["units"] = " ".join(lay.units())
    return ds.isel(time_mag=np.flatnonzero(in_seg))
