"""Chapter 1 nonlinear Kalman filter (information form, variants f1 and f2) and nonlinear RTS
smoother for the rotational motion from magnetometer data (METHODS.md §1c); method names
``kf_f1``, ``kf_f2`` and ``rts``.

The generic filter algebra — prediction Z_n, P'_n^{-1}; the f1 and f2 costs minimised by
Gauss–Newton; the smoother's g and Q_n — is :mod:`recon.estimation.information`. This module
supplies the attitude models F_n, G_n for it and runs it over a segment.

State at node t_n (:class:`FilterLayout`), dimension 6 + n_θ + 3 n_s (+ 3 n_s) (15 for one sensor
with the aerodynamic p and the gyrostatic k, the dissertation's torque set):

    x = (δφ, ω, θ_free, b_1, …, b_s [, δ_1, …, δ_s]),  q(t_n) = q_ref,n ⊗ exp(δφ/2)

δφ a body-frame rotation about the node's reference quaternion, ω the absolute rate [rad/s],
θ_free the torque parameters the parameter file estimates (as the batch LSQ), b_s the bias [nT]
of each used magnetometer in its own frame. θ and b are constant on each step and receive
process noise: x_n = F_n(x_{n-1}) + η_n, L_n = diag(σ_block² Δt_n) with the random-walk densities
of ``methods.kalman.process_noise``. When any used sensor has ``mounting_sigma_deg`` > 0
(``SensorModel.has_mounting_error``; the default 0.1°) the state also holds each sensor's small
mounting rotation δ_s (body axes, the estimated mounting R(δ_s) M_s): constant, no process noise
(the 1e-15 floor of every zero density), started at 0 with the prior P_δ — the filter's
counterpart of the batch method's mounting consider parameters. Without them a mounting error of
hundredths of a degree turns the filtered body frame by the sensors' mean δ, which the attitude
σ does not hold (mean NEES of (δφ, ω) 124 against 6 on a simulated 6000-s interval with 0.1°).
With ``mounting_sigma_deg`` 0 everywhere the layout, and every result, is the one without.

F_n integrates the motion equations *and* their variational equations from t_{n-1} to t_n
(:func:`recon.integrate.integrate_attitude`) and expresses the end attitude about the reference
of node n: δφ_n = 2 log(q_ref,nᵀ ⊗ q(t_n)), so its Jacobian carries the right Jacobians of the
rotation-vector chart at both ends (exact, not a small-angle approximation):

    ∂δφ_n/∂x = J_r(δφ_n)⁻¹ · 2 Ξ(q(t_n))ᵀ · ∂q(t_n)/∂x,   ∂q(t_0)/∂δφ = ½ Ξ(q(t_0)) J_r(δφ).

G_n: every valid sample of every used sensor in (t_{n-1}, t_n], h = M_sᵀ R(q(t))ᵀ H(t) + b_s, q(t)
from the DOP853 dense output; for f1 integrated back from t_n to t_{n-1} (from x_n), for f2
forward from t_{n-1} (G̃_n = G_n ∘ F_n). K_n = diag(σ_s²). With mounting states the exact rotation
h = M_sᵀ R(δ_s)ᵀ R(q)ᵀ H + b_s, ∂h/∂δ_s = M_sᵀ [b′×] J_r(δ_s), b′ = R(δ_s)ᵀ R(q)ᵀ H (at δ_s = 0 the
batch method's linearisation ``SensorModel.mounting_jacobian``).

Re-centring (multiplicative attitude): the reference of node n is first the predicted attitude
(so x'_n has δφ = 0); after the update x̂_n has δφ̂ ≠ 0, and the reference is moved onto it,
q_ref,n ← q_ref,n ⊗ exp(δφ̂/2), δφ̂ ← 0. This change of chart, δφ_new = 2 log(exp(−δφ̂/2) ⊗
exp(δφ/2)), has the Jacobian J = J_r(δφ_new)⁻¹ J_r(δφ) on the attitude block (identity on the
rest), so the covariance is reset as P ← J P Jᵀ (information: J^{-T} P^{-1} J^{-1}) with J taken
at x̂_n; the prediction of the step (x'_n, P'_n, A_n, F_n, L_n) is re-expressed in the new chart as
well, so that the smoother sees one chart per node.

Grids: f2 on a uniform grid Δt (``methods.kalman.grid_s_f2``, 200 s and 500 s); f1 at the ends of
the integrator's own steps: from each node the state is integrated 100 s ahead and the next node
is the last DOP853 step end at least 50 s ahead (t_n − t_{n-1} ∈ [50, 100] s).

Start: with no prior knowledge, from the batch method's global first stage and fit on the first
interval (:func:`initial_estimate`); its formal covariance inflated by ``prior_inflation`` (the
prior uses the same data as the first filter steps). With mounting states the start is the joint
(ẑ, δ) of the fit that took δ = 0, [[k P_formal + D P_δ Dᵀ, −D P_δ], [−P_δ Dᵀ, P_δ]], D = ∂ẑ/∂δ_true.

Outliers: samples whose standardised innovation exceeds ``methods.kalman.innovation_reject_sigma``
are dropped from the update, flagged and counted. Divergence: the NIS summed over the last
``nis_window`` steps with data beyond its 99.9 % χ² quantile *and* above ``divergence_nis_ratio``
times its degrees of freedom, or more than half of the window's samples rejected by the innovation
test (a filter that has lost the track rejects its data rather than showing a large NIS), flags the
node ``diverged`` and the filter restarts from a batch
solution on the next interval (:func:`initial_estimate` at that time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from .. import dynamics
from .. import quaternion as quat
from ..integrate import N_Z, Z_ATTITUDE, Z_OMEGA, integrate_attitude
from . import information as inf
from .lsq_dynamic import DynamicModel, InitialState, fit_interval, screened_first_stage
from .progress import Progress
from .status import Status

__all__ = ["FilterLayout", "StepSamples", "AttitudeFilterModel", "FilterRun", "initial_estimate", "run_filter", "run_smoother",
           "next_f1_node", "tune_process_noise"]

F1_MIN_STEP_S, F1_MAX_STEP_S = 50.0, 100.0
#: Gauss–Newton stops when the step is below 0.01 σ in the metric of the cost's Hessian (as the batch LSQ's step_tol)
GN_OPTIONS = inf.GaussNewtonOptions(rtol=0.0, atol=1e-2, max_iter=30)


@dataclass(frozen=True)
class FilterLayout:
    """Layout of the filter state: δφ (3), ω (3), the estimated θ components, 3 biases per sensor
    and, with ``mounting``, a small mounting rotation δ_s (3, body axes) per sensor — constant
    states with the prior ``mounting_sigma_deg``, the filter's counterpart of the batch method's
    mounting consider parameters (METHODS.md §1b, §1c)."""

    theta_index: np.ndarray  # indices into the 12 components of θ
    sensors: tuple
    mounting: bool = False

    @classmethod
    def of(cls, model: DynamicModel) -> FilterLayout:
        """The layout for a dynamic model: the θ it estimates, its sensors, and mounting states when
        any of them has a mounting σ (``SensorModel.has_mounting_error``)."""
        return cls(np.flatnonzero(model.free[6:]), tuple(model.sensors.sensors), model.sensors.has_mounting_error)

    # cached: read at every evaluation of F_n and G_n
    @cached_property
    def n_theta(self) -> int:
        return len(self.theta_index)

    @cached_property
    def n_sensors(self) -> int:
        return len(self.sensors)

    @cached_property
    def dim(self) -> int:
        return 6 + self.n_theta + 3 * self.n_sensors * (2 if self.mounting else 1)

    attitude = slice(0, 3)
    omega = slice(3, 6)

    @cached_property
    def theta(self) -> slice:
        return slice(6, 6 + self.n_theta)

    @cached_property
    def bias(self) -> slice:
        return slice(6 + self.n_theta, 6 + self.n_theta + 3 * self.n_sensors)

    @cached_property
    def mount(self) -> slice:
        """The mounting rotations δ_s (empty without ``mounting``)."""
        return slice(self.bias.stop, self.dim)

    def names(self) -> list[str]:
        return (["dphi1", "dphi2", "dphi3", "omega1", "omega2", "omega3"] + [dynamics.PARAM_NAMES[i] for i in self.theta_index]
                + [f"bias_{s}_{a}" for s in self.sensors for a in "xyz"]
                + ([f"mounting_{s}_{a}" for s in self.sensors for a in "xyz"] if self.mounting else []))

    def units(self) -> list[str]:
        return (["rad"] * 3 + ["rad s-1"] * 3 + [dynamics.PARAM_UNITS[i] for i in self.theta_index]
                + ["nT"] * (3 * self.n_sensors) + (["rad"] * (3 * self.n_sensors) if self.mounting else []))

    def z_columns(self) -> np.ndarray:
        """Mask over the 18 components of z (δφ, ω0, θ) that the state carries."""
        free = np.zeros(N_Z, bool)
        free[:6] = True
        free[6 + self.theta_index] = True
        return free


@dataclass(frozen=True)
class StepSamples:
    """The samples of one step (t_{n-1}, t_n] as G_n needs them, fixed over the step's Gauss–Newton
    iterations and so evaluated once (:meth:`AttitudeFilterModel.step_samples`): the distinct sample
    times ``t`` (u,) and the model field H(t) ``field_nT`` (u, 3) [nT, Greenwich axes] there; for
    each of the k samples its time ``at`` (k,) (an index into ``t``), its sensor ``sensor`` (k,) and
    M_sᵀ ``mount_t`` (k, 3, 3) of that sensor. The sensors read at the same times: the motion and
    R(q)ᵀ H are evaluated once per time, not once per sensor."""

    t: np.ndarray
    field_nT: np.ndarray
    at: np.ndarray
    sensor: np.ndarray
    mount_t: np.ndarray


@dataclass
class AttitudeFilterModel:
    """F_n and G_n of the attitude filter over one environment (the whole segment)."""

    model: DynamicModel
    env: object
    layout: FilterLayout
    rtol: float = 1e-10

    def __post_init__(self):
        # the z columns the state carries, the same for every integration of the run
        self._z_mask = self.layout.z_columns()
        self._z_index = np.flatnonzero(self._z_mask)

    # ------------------------------------------------------------------ state ↔ motion
    def theta_full(self, x) -> np.ndarray:
        th = self.model.theta_prior.copy()
        th[self.layout.theta_index] = x[self.layout.theta]
        return th

    def start(self, x, q_ref) -> np.ndarray:
        """q = q_ref ⊗ exp(δφ/2) of a state."""
        return _exp_about(q_ref, x[self.layout.attitude])

    def integrate(self, x, q_ref, t_a, t_b, sensitivities=True):
        """Motion from state x at t_a (attitude about q_ref) to t_b, with ∂(q, ω)/∂(z columns)."""
        return integrate_attitude(self.model.body, self.env, t_a, self.start(x, q_ref), x[self.layout.omega], self.theta_full(x),
                                  t_b, sensitivities=sensitivities, rtol=self.rtol, columns=self._z_mask)

    def _motion(self, sol, t, x_start):
        """(q (…, 4), ω (…, 3), ∂(q, ω)/∂x_start (…, 7, dim)) at times t from one evaluation of the dense
        output: the z sensitivities with δφ through J_r(δφ), the biases zero."""
        lay = self.layout
        q, w, s = sol.state_sensitivity(t)  # s: the integrated z columns, (…, 7, 6 + nθ) from self.integrate
        cols = np.arange(N_Z) if sol.columns is None else sol.columns
        if not np.array_equal(cols, self._z_index):  # a solution integrated with other columns than the state's
            s = sol.sensitivity(t)[..., self._z_mask]
        out = np.zeros(s.shape[:-1] + (lay.dim,))
        dphi = x_start[lay.attitude]
        # J_r(0) = I exactly: a start on its reference (every prediction) needs no product
        out[..., :, lay.attitude] = s[..., :, Z_ATTITUDE] @ _right_jacobian(dphi) if dphi.any() else s[..., :, Z_ATTITUDE]
        out[..., :, Z_OMEGA.start:lay.theta.stop] = s[..., :, Z_OMEGA.start:]  # ω0 and θ: the state's own components
        return q, w, out

    def _state_columns(self, sol, t, x_start):
        """∂(q, ω)(t)/∂x_start (…, 7, dim): the z sensitivities with δφ through J_r(δφ), biases zero."""
        return self._motion(sol, t, x_start)[2]

    # ------------------------------------------------------------------ F_n
    def transition(self, x, q_ref_in, t_a, t_b, q_ref_out, sol=None):
        """(F_n(x), A_n) with the end attitude about ``q_ref_out``; ``sol`` reuses an integration."""
        sol = self.integrate(x, q_ref_in, t_a, t_b) if sol is None else sol
        q, w, s = self._motion(sol, t_b, x)
        return self._end_state(x, q, w, s, q_ref_out)

    def _end_state(self, x, q, w, s, q_ref_out):
        """(F_n(x), A_n) from the motion at t_n: q, ω and ∂(q, ω)/∂x (7, dim); attitude about ``q_ref_out``."""
        lay = self.layout
        q = _normalized(q)
        dphi = _log_about(q_ref_out, q)
        a = np.zeros((lay.dim, lay.dim))
        # δφ_n = J_r(δφ_n)⁻¹ · 2 Ξ(q)ᵀ δq
        a[lay.attitude] = _right_jacobian_inverse(dphi) @ (2.0 * dynamics.xi(q).T @ s[0:4])
        a[lay.omega] = s[4:7]
        # θ and the biases are constant on the step
        k = np.arange(lay.theta.start, lay.dim)
        a[k, k] = 1.0
        x_out = x.copy()
        x_out[lay.attitude], x_out[lay.omega] = dphi, w
        return x_out, a

    # ------------------------------------------------------------------ G_n
    def step_samples(self, t_samples, pairs) -> StepSamples:
        """The :class:`StepSamples` of ``pairs`` = (time index, sensor index) into ``t_samples``."""
        ti, si = pairs
        times, at = np.unique(ti, return_inverse=True)
        t = t_samples[times]
        return StepSamples(t, self.env.at(t)[3], at, si, np.swapaxes(self.model.sensors.mounts[si], -1, -2))

    def mounting_rotations(self, x) -> np.ndarray:
        """R(δ_s) (s, 3, 3) of the mounting states: the estimated mounting of sensor s is R(δ_s) M_s."""
        return np.array([_rotation_matrix(d) for d in x[self.layout.mount].reshape(self.layout.n_sensors, 3)])

    def sensor_mounts(self, x) -> np.ndarray:
        """The sensors' mountings (s, 3, 3) sensor → body at state x: R(δ_s) M_s with the mounting
        states, the nominal M_s without."""
        mounts = self.model.sensors.mounts
        return self.mounting_rotations(x) @ mounts if self.layout.mounting else mounts

    def _measurement(self, x, q, s, samples: StepSamples):
        """(ĥ + b (m,), ∂/∂x (m, dim)) from the motion at the sample times: q (u, 4), ∂(q, ω)/∂x (u, 7, dim)."""
        lay = self.layout
        nz = lay.theta.stop  # δφ, ω, θ: the columns of ∂q/∂x that are not zero
        # body field R(q)ᵀ H and its derivative ∂(R(q)ᵀ H)/∂q · ∂q/∂x, once per time
        b = dynamics.to_body(q, samples.field_nT)
        db_dx = dynamics.to_body_jacobian(q, samples.field_nT) @ s[:, 0:4, :nz]
        mount_t = samples.mount_t
        if lay.mounting:
            # ĥ_s = M_sᵀ R(δ_s)ᵀ R(q)ᵀ H: the exact rotation of each sensor by its mounting state
            rot = self.mounting_rotations(x)
            mount_t = np.swapaxes(rot @ self.model.sensors.mounts, -1, -2)[samples.sensor]
        # ĥ_s = M_sᵀ R(q)ᵀ H in each sample's own sensor, and its Jacobian
        h = np.einsum("kij,kj->ki", mount_t, b[samples.at])
        g = h + x[lay.bias].reshape(lay.n_sensors, 3)[samples.sensor]
        k = len(samples.at)
        jac = np.zeros((k, 3, lay.dim))
        jac[:, :, :nz] = mount_t @ db_dx[samples.at]
        # ∂(ĥ + b_s)/∂b_s = I
        axis = np.arange(3)
        rows = np.arange(k)[:, None]
        jac[rows, axis, lay.bias.start + 3 * samples.sensor[:, None] + axis] = 1.0
        if lay.mounting:
            # ∂ĥ_s/∂δ_s = M_sᵀ [b′×] J_r(δ_s) with b′ = R(δ_s)ᵀ b, since R(δ + ε) = R(δ) exp([J_r(δ) ε]×);
            # at δ = 0 this is SensorModel.mounting_jacobian. Written M_sᵀ R(δ_s)ᵀ [b×] R(δ_s) J_r(δ_s):
            # [b×] once per time, R J_r once per sensor
            rot_jr = rot @ np.array([_right_jacobian(d) for d in x[lay.mount].reshape(lay.n_sensors, 3)])
            j_m = mount_t @ quat.skew(b)[samples.at] @ rot_jr[samples.sensor]  # (k, 3, 3)
            cols = lay.mount.start + 3 * samples.sensor[:, None] + axis  # (k, 3): this sample's δ_s
            jac[rows[:, :, None], axis[None, :, None], cols[:, None, :]] = j_m
        return g.reshape(-1), jac.reshape(-1, lay.dim)

    def measurement_model(self, x, q_ref, t_from, t_to, samples: StepSamples, sol=None):
        """(ĥ + b (m,), ∂/∂x (m, dim), the integration) at the step's ``samples``, integrating from
        the state x at t_from (attitude about q_ref) to t_to; ``sol`` reuses that integration."""
        sol = self.integrate(x, q_ref, t_from, t_to) if sol is None else sol
        q, _, s = self._motion(sol, samples.t, x)
        g, jac = self._measurement(x, q, s, samples)
        return g, jac, sol

    def composed(self, x, q_ref, t_a, t_b, samples: StepSamples, q_ref_out, sol=None):
        """(G̃_n(x), U, F_n(x), A_n) of f2, G̃_n = G_n ∘ F_n: the samples of the step and the state
        at t_b from one forward integration from x at t_a and one evaluation of its dense output."""
        sol = self.integrate(x, q_ref, t_a, t_b) if sol is None else sol
        q, w, s = self._motion(sol, np.append(samples.t, t_b), x)
        g, jac = self._measurement(x, q[:-1], s[:-1], samples)
        return (g, jac) + self._end_state(x, q[-1], w[-1], s[-1], q_ref_out)

    # ------------------------------------------------------------------ re-centring
    def recentre(self, x, info, q_ref):
        """Move the reference onto the estimate: (x with δφ = 0, information in the new chart,
        new reference, J of the chart change at x)."""
        lay = self.layout
        dphi = x[lay.attitude].copy()
        j = np.eye(lay.dim)
        j[lay.attitude, lay.attitude] = _right_jacobian(dphi)
        # P ← J P Jᵀ  ⇔  P⁻¹ ← J⁻ᵀ P⁻¹ J⁻¹;  J is the identity outside its attitude block
        j_inv = _inverse_attitude_block(j, lay)
        x_new = x.copy()
        x_new[lay.attitude] = 0.0
        return x_new, j_inv.T @ info @ j_inv, self.start(x, q_ref), j


def _inverse_attitude_block(j, layout: FilterLayout):
    """J⁻¹ of a chart-change Jacobian, the identity but for its 3 × 3 attitude block."""
    j_inv = np.eye(layout.dim)
    j_inv[layout.attitude, layout.attitude] = np.linalg.inv(j[layout.attitude, layout.attitude])
    return j_inv


def chart_change(layout: FilterLayout, x, q_ref_old, q_ref_new):
    """x expressed about another reference, and the Jacobian of the change (attitude block
    J_r(δφ_new)⁻¹ J_r(δφ_old))."""
    dphi_new = _log_about(q_ref_new, _exp_about(q_ref_old, x[layout.attitude]))
    j = np.eye(layout.dim)
    j[layout.attitude, layout.attitude] = _right_jacobian_inverse(dphi_new) @ _right_jacobian(x[layout.attitude])
    x_new = x.copy()
    x_new[layout.attitude] = dphi_new
    return x_new, j


# ---------------------------------------------------------------------------------------------
# the rotation-vector chart of one quaternion, in plain floats
# ---------------------------------------------------------------------------------------------
# These are the formulas of recon.quaternion (from_rotation_vector, multiply, conjugate, normalize,
# to_rotation_vector, right_jacobian, right_jacobian_inverse) for a single quaternion or rotation
# vector: the filter evaluates them several times per Gauss–Newton point, and on 4-vectors numpy's
# per-call overhead is twenty times the arithmetic (tests/test_kalman.py compares them).


def _hamilton(p, q):
    """p ⊗ q of two quaternions given as 4 floats each (quat.multiply)."""
    p0, p1, p2, p3 = p
    q0, q1, q2, q3 = q
    return (p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3, p0 * q1 + p1 * q0 + p2 * q3 - p3 * q2,
            p0 * q2 - p1 * q3 + p2 * q0 + p3 * q1, p0 * q3 + p1 * q2 - p2 * q1 + p3 * q0)


def _unit(q):
    """q / |q| as floats (quat.normalize); ValueError on a zero or non-finite quaternion."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (math.isfinite(n) and n > 0.0):
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _normalized(q) -> np.ndarray:
    """The unit quaternion q / |q| of one quaternion (quat.normalize)."""
    return np.array(_unit(np.asarray(q, float).tolist()))


def _exp_about(q_ref, dphi) -> np.ndarray:
    """The unit quaternion q_ref ⊗ exp(δφ/2) of a rotation vector δφ [rad] about q_ref."""
    d1, d2, d3 = np.asarray(dphi, float).tolist()
    ang = math.sqrt(d1 * d1 + d2 * d2 + d3 * d3)
    half = 0.5 * ang
    # sin(x)/x series near zero keeps the map smooth at the identity (as quat.from_rotation_vector)
    k = math.sin(half) / ang if ang > 1e-8 else 0.5 - ang**2 / 48.0
    return np.array(_unit(_hamilton(np.asarray(q_ref, float).tolist(), (math.cos(half), k * d1, k * d2, k * d3))))


def _log_about(q_ref, q) -> np.ndarray:
    """δφ = 2 log(q_refᵀ ⊗ q) [rad], |δφ| ≤ π: the rotation vector of a unit quaternion q about q_ref."""
    r0, r1, r2, r3 = np.asarray(q_ref, float).tolist()
    d = _hamilton((r0, -r1, -r2, -r3), np.asarray(q, float).tolist())
    if d[0] < 0:  # the shorter of the two rotations (quat.standardize)
        d = (-d[0], -d[1], -d[2], -d[3])
    s = math.sqrt(d[1] * d[1] + d[2] * d[2] + d[3] * d[3])
    k = 2.0 * math.atan2(s, d[0]) / s if s > 1e-12 else 2.0
    return np.array([k * d[1], k * d[2], k * d[3]])


def _skew_terms(phi):
    """(θ², [φ]×, [φ]×² = φφᵀ − θ² I) of a rotation vector, as a float and nested lists."""
    a, b, c = np.asarray(phi, float).tolist()
    k = [[0.0, -c, b], [c, 0.0, -a], [-b, a, 0.0]]
    k2 = [[-c * c - b * b, b * a, c * a], [a * b, -c * c - a * a, c * b], [a * c, b * c, -b * b - a * a]]
    return a * a + b * b + c * c, k, k2


def _rotation_matrix(phi) -> np.ndarray:
    """R(φ) = exp([φ]×) = I + sin θ/θ [φ]× + (1 − cos θ)/θ² [φ]×², θ = |φ| (quat.to_matrix(quat.from_rotation_vector(φ)))."""
    th2, k, k2 = _skew_terms(phi)
    th = math.sqrt(th2)
    if th < 1e-6:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return np.array([[float(i == j) + a * k[i][j] + b * k2[i][j] for j in range(3)] for i in range(3)])


def _right_jacobian(phi) -> np.ndarray:
    """J_r(φ) = I − (1 − cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×², θ = |φ| (quat.right_jacobian)."""
    th2, k, k2 = _skew_terms(phi)
    th = math.sqrt(th2)
    if th < 1e-6:
        a, b = 0.5 - th**2 / 24.0, 1.0 / 6.0 - th**2 / 120.0
    else:
        a, b = (1.0 - math.cos(th)) / th**2, (th - math.sin(th)) / th**3
    return np.array([[float(i == j) - a * k[i][j] + b * k2[i][j] for j in range(3)] for i in range(3)])


def _right_jacobian_inverse(phi) -> np.ndarray:
    """J_r(φ)⁻¹ = I + ½ [φ]× + (1/θ² − (1 + cos θ)/(2 θ sin θ)) [φ]×², θ = |φ| < π (quat.right_jacobian_inverse)."""
    th2, k, k2 = _skew_terms(phi)
    th = math.sqrt(th2)
    c = 1.0 / 12.0 + th**2 / 720.0 if th < 1e-6 else 1.0 / th**2 - (1.0 + math.cos(th)) / (2.0 * th * math.sin(th))
    return np.array([[float(i == j) + 0.5 * k[i][j] + c * k2[i][j] for j in range(3)] for i in range(3)])


def process_noise(layout: FilterLayout, settings, dt_s) -> np.ndarray:
    """L_n as variances (dim,): random-walk densities σ² Δt per block (``methods.kalman.process_noise``);
    the mounting states are constant (density 0, floored as every zero density)."""
    pn = settings.process_noise
    per_theta = np.repeat([pn.aero_m3_per_sqrt_s, pn.gyrostatic_per_sqrt_s, pn.dipole_Am2_per_sqrt_s, pn.torque_Nm_per_sqrt_s], 3)
    sig = np.concatenate([np.full(3, pn.attitude_rad_per_sqrt_s), np.full(3, pn.omega_rad_s_per_sqrt_s),
                          per_theta[layout.theta_index], np.full(3 * layout.n_sensors, pn.bias_nT_per_sqrt_s),
                          np.zeros(layout.mount.stop - layout.mount.start)])
    # a zero density would make L_n singular: a floor far below any physical effect (1e-15 rad/√s on a
    # mounting state is 2.5e-13 rad over a 16-h span)
    return np.maximum(sig, 1e-15) ** 2 * dt_s


@dataclass
class Estimate0:
    """A starting point of the filter: state x at t (δφ = 0 about q_ref), its covariance and provenance."""

    t: float
    x: np.ndarray
    cov: np.ndarray
    q_ref: np.ndarray
    message: str = ""


def initial_estimate(segment, model: DynamicModel, layout: FilterLayout, t_start, *, prior_inflation=100.0,
                     bias_sigma_nT=100.0) -> Estimate0 | None:
    """The filter's start with no prior knowledge: the batch method's global first stage and fit
    on [t_start, t_start + interval_s]; the state and its formal covariance at t_start, the
    covariance inflated by ``prior_inflation``, biases from the fit (residual means) with 1-σ
    ``bias_sigma_nT``. None when no batch solution is found.

    With mounting states (``layout.mounting``) they start at 0 with the prior P_δ
    (``mounting_sigma_deg``), and the joint covariance of (ẑ, δ) is the consistent one of a fit
    that took δ = 0 (errors e = estimate − truth: e_z = D δ_true + noise, e_δ = −δ_true):

        [[k P_formal + D P_δ Dᵀ, −D P_δ], [−P_δ Dᵀ, P_δ]],      D = ∂ẑ/∂δ_true

    (D = −``fit.mounting_gain``, lsq_dynamic.with_mounting_consider; the fit's covariance is
    P_formal + D P_δ Dᵀ), only the data's part inflated by k = ``prior_inflation``: the mounting
    prior is not information from the data that the first filter steps use again."""
    settings = segment.params.methods.lsq
    t_end = min(t_start + settings.interval_s, segment.t_last)
    meas = segment.meas.window(t_start, t_end)
    env = segment.make_env(t_start, t_end)
    meas, guess, msg = screened_first_stage(model, env, meas, t_start, t_end, settings)
    if guess is None:
        return None
    fit = fit_interval(model, env, meas, guess, t_end, settings)
    if not fit.ok:
        return None
    p: InitialState = fit.point
    x = np.zeros(layout.dim)
    x[layout.omega] = p.w0
    x[layout.theta] = p.theta[layout.theta_index]
    x[layout.bias] = fit.bias_nT.reshape(-1)
    cov = np.zeros((layout.dim, layout.dim))
    cols = np.flatnonzero(fit.free)  # components of z in the fit's covariance
    want = np.flatnonzero(layout.z_columns())
    pos = [int(np.flatnonzero(cols == c)[0]) for c in want]
    z = slice(0, 6 + layout.n_theta)
    p_z = fit.covariance[np.ix_(pos, pos)]
    if layout.mounting:
        # D = ∂ẑ/∂δ_true = −G_δ: the consider gain G_δ is ∂ẑ/∂δ for a δ put into the model, and data
        # made with δ_true need the model at δ_true, so ẑ(0) ≈ z − G_δ δ_true (engine.consider_covariance)
        shift = -fit.mounting_gain[pos]
        formal = p_z - shift @ model.sensors.mounting_covariance() @ shift.T  # what with_mounting_consider added, taken off
        p_delta = _mounting_prior(model.sensors)
        cov[z, z] = formal * prior_inflation + shift @ p_delta @ shift.T
        cov[z, layout.mount] = -shift @ p_delta
        cov[layout.mount, z] = cov[z, layout.mount].T
        cov[layout.mount, layout.mount] = p_delta
    else:
        cov[z, z] = p_z * prior_inflation
    cov[layout.bias, layout.bias] = np.eye(3 * layout.n_sensors) * bias_sigma_nT**2
    return Estimate0(t_start, x, cov, p.q0, f"batch start on [{t_start:.0f}, {t_end:.0f}] s: {msg}")


def _mounting_prior(sensors) -> np.ndarray:
    """Covariance (3 s, 3 s) [rad²] of the mounting states at a start; a sensor given σ = 0 keeps
    a tiny one (1e-9 rad), since the information form needs a regular covariance."""
    return sensors.mounting_covariance(floor_rad=1e-9)


def _with_mounting(start: Estimate0, layout: FilterLayout, sensors) -> Estimate0:
    """A given start in the layout without mounting states, extended by them (0, with the prior
    ``mounting_sigma_deg``, uncorrelated) when the filter has them; any other size is an error."""
    n = len(start.x)
    if n == layout.dim:
        return start
    if not (layout.mounting and n == layout.mount.start):
        raise ValueError(f"the given start has {n} state components, the filter {layout.dim} ({', '.join(layout.names())})")
    cov = np.zeros((layout.dim, layout.dim))
    cov[:n, :n] = start.cov
    cov[layout.mount, layout.mount] = _mounting_prior(sensors)
    return replace(start, x=np.concatenate([start.x, np.zeros(layout.dim - n)]), cov=cov)


def next_f1_node(afm: AttitudeFilterModel, x, q_ref, t_a, t_last):
    """Next f1 node after t_a: the last DOP853 step end in [t_a + 50, t_a + 100] s of the motion
    from x (the integrator's own steps), or t_a + 100 s when a step is longer; capped at t_last."""
    t_probe = min(t_a + F1_MAX_STEP_S, t_last)
    if t_probe - t_a <= F1_MIN_STEP_S:
        return t_probe
    sol = afm.integrate(x, q_ref, t_a, t_probe, sensitivities=False)
    ends = np.asarray(sol.solution.ts, float)
    ok = ends[(ends >= t_a + F1_MIN_STEP_S - 1e-9) & (ends <= t_probe + 1e-9)]
    return float(ok.max()) if len(ok) else t_probe


@dataclass
class FilterStep:
    """One step (t_{n-1}, t_n] of a run, in the final chart of each node."""

    t0: float
    t1: float
    q_ref0: np.ndarray  # reference of node n-1 (final)
    q_ref1: np.ndarray  # reference of node n (final)
    update: object  # information.Update (re-centred)
    pairs: tuple  # (time index, sensor index) of the step's samples in segment.meas
    rejected: np.ndarray  # (m_samples,) bool: a sample with any component rejected
    restart: bool = False
    status: Status = Status.OK


@dataclass
class FilterRun:
    """A forward pass (and, after :func:`run_smoother`, the smoothed states) over a segment."""

    segment: object = field(repr=False)
    afm: AttitudeFilterModel = field(repr=False)
    variant: str
    t_nodes: np.ndarray
    x0: np.ndarray
    info0: np.ndarray
    q_ref0: np.ndarray
    steps: list = field(repr=False)
    smoothed: object = None  # information.Smoothed
    messages: list = field(default_factory=list)

    @property
    def method(self) -> str:
        if self.smoothed is not None:
            return "rts"
        return "kf_f1" if self.variant == "f1" else "kf_f2"

    def node_states(self, smoothed=False):
        """(x_n (N+1, dim), P_n (N+1, dim, dim), q_ref_n (N+1, 4)) at the nodes."""
        q_ref = np.array([self.q_ref0] + [s.q_ref1 for s in self.steps])
        if smoothed:
            return self.smoothed.x, self.smoothed.cov, q_ref
        x = np.array([self.x0] + [s.update.x for s in self.steps])
        cov = np.array([inf.Gaussian(x=self.x0, info=self.info0).covariance()]
                       + [s.update.state.covariance() for s in self.steps])
        return x, cov, q_ref

    def to_dataset(self, **kw):
        from .kalman_products import filter_product

        return filter_product(self, **kw)


def _step_data(segment, t_a, t_b, valid=None):
    """Indices (time, sensor) of the valid samples in (t_a, t_b], and y (m,), K (m,) for them;
    ``valid`` is ``segment.meas.valid`` when the caller has it already (it is a pass over every sample)."""
    meas = segment.meas
    lo, hi = np.searchsorted(meas.t_s, [t_a, t_b], side="right")
    valid = (meas.valid if valid is None else valid)[lo:hi]
    ti, si = np.nonzero(valid)
    ti = ti + lo
    y = meas.h_nT[ti, si].reshape(-1)
    k = np.repeat(segment.sensors.sigma_nT[si] ** 2, 3)
    return (ti, si), y, k


def run_filter(segment, variant="f2", *, grid_s=None, start=None, reject_sigma=None, prior_inflation=100.0,
               progress=None, max_restarts=10, noise_scale=1.0) -> FilterRun:
    """The forward pass of variant ``"f1"`` or ``"f2"`` over a prepared segment.

    ``grid_s`` is the f2 grid step (default the first of ``methods.kalman.grid_s_f2``); ``start``
    an :class:`Estimate0` (default: :func:`initial_estimate` at the segment start; one without the
    mounting states of the layout is extended by them, uncorrelated, with their prior);
    ``noise_scale`` multiplies every process-noise density (for :func:`tune_process_noise`);
    ``progress`` True shows a bar (seconds of data done, failed steps), a callable receives the updates.
    """
    if variant not in ("f1", "f2"):
        raise ValueError(f"variant must be 'f1' or 'f2', got {variant!r}")
    params = segment.params
    kset = params.methods.kalman
    grid_s = float(grid_s or kset.grid_s_f2[0])
    reject_sigma = float(reject_sigma or kset.innovation_reject_sigma)
    model = DynamicModel.from_params(params, segment.sensors.sensors)
    layout = FilterLayout.of(model)
    afm = AttitudeFilterModel(model, segment.make_env(segment.t_first, segment.t_last), layout, params.methods.lsq.rtol)
    messages = []
    if start is not None:
        est = _with_mounting(start, layout, model.sensors)
    else:
        est = initial_estimate(segment, model, layout, segment.t_first, prior_inflation=prior_inflation)
    if est is None:
        raise RuntimeError("the filter found no batch solution to start from on the first interval")
    messages.append(est.message)
    x = est.x
    info = inf.Gaussian.from_covariance(est.x, est.cov).info
    q_ref = est.q_ref
    t = est.t
    run = FilterRun(segment, afm, variant, np.array([t]), x.copy(), info.copy(), q_ref.copy(), [], messages=messages)
    t_nodes = [t]
    bar = Progress(progress, int(round(segment.t_last - segment.t_first)), f"kf_{variant}", "s")
    nis_hist = []
    n_restarts = n_failed = 0
    valid = segment.meas.valid  # once, not per step: it scans every sample of the segment
    while t < segment.t_last - 1e-6:
        t_next = next_f1_node(afm, x, q_ref, t, segment.t_last) if variant == "f1" else min(t + grid_s, segment.t_last)
        restart = False
        status = Status.OK
        pairs, y, kvar = _step_data(segment, t, t_next, valid)
        try:
            up, q_ref_next = _one_step(afm, variant, x, info, q_ref, t, t_next, segment.meas.t_s, pairs, y, kvar, kset,
                                       reject_sigma, noise_scale)
        except (RuntimeError, ValueError) as exc:
            up, status = None, Status.INTEGRATION_FAILED
            messages.append(f"step {t:.0f}–{t_next:.0f} s: {exc}")
        if up is not None and len(up.mask):
            nis_hist.append((up.nis, up.dof, int((~up.mask).sum()), len(up.mask)))
        window = nis_hist[-kset.nis_window:]
        diverged = False
        if len(window) >= kset.nis_window:
            nis_sum, dof_sum = sum(a for a, *_ in window), sum(b for _, b, *_ in window)
            n_rej, n_all = sum(w[2] for w in window), sum(w[3] for w in window)
            # a filter that has lost the track rejects its data instead of showing a large NIS: count both
            diverged = (dof_sum > 0 and nis_sum > _chi2_quantile(0.999, dof_sum)
                        and nis_sum > kset.divergence_nis_ratio * dof_sum) or n_rej > 0.5 * n_all
        if up is None or diverged:
            status = Status.DIVERGED if up is not None else status
            if n_restarts >= max_restarts:
                messages.append(f"at {t_next:.0f} s: {status}, restarts exhausted; stopping")
                break
            new = initial_estimate(segment, model, layout, t_next, prior_inflation=prior_inflation)
            n_restarts += 1
            if new is None:
                messages.append(f"at {t_next:.0f} s: {status} and no batch solution to restart from; stopping")
                break
            messages.append(f"at {t_next:.0f} s: {status} (windowed NIS), restarted: {new.message}")
            nis_hist.clear()
            restart = True
            if up is None:
                up = _restart_update(afm, new, t, t_next)
            # the next node starts from the batch solution, not from the filtered state
            x_next, info_next, q_ref_next = new.x, inf.Gaussian.from_covariance(new.x, new.cov).info, new.q_ref
            up = replace(up, state=inf.Gaussian(x=x_next, info=info_next))
        rej = np.zeros(len(pairs[0]), bool)
        if up.mask is not None and len(up.mask):
            rej = ~up.mask.reshape(-1, 3).all(axis=1)
        run.steps.append(FilterStep(t, t_next, q_ref, q_ref_next, up, pairs, rej, restart, status))
        n_failed += status != Status.OK
        x, info, q_ref, t = up.x, up.info, q_ref_next, t_next
        t_nodes.append(t)
        bar.update(int(round(t - segment.t_first)), int(round(segment.t_last - segment.t_first)), failed=n_failed)
    bar.close()
    run.t_nodes = np.array(t_nodes)
    return run


def _chi2_quantile(p, dof):
    """The p-quantile of χ²(dof), 2 P⁻¹(dof/2, p) with P the regularised lower incomplete gamma function:
    the formula of ``scipy.stats.chi2.ppf``, without importing scipy.stats (0.65 s, a sixth of a 16-h run)."""
    from scipy.special import gammaincinv

    return 2.0 * gammaincinv(dof / 2, p)


def _restart_update(afm, new: Estimate0, t_a, t_b):
    """A placeholder update for a step that could not be computed (its state is replaced)."""
    g = inf.Gaussian.from_covariance(new.x, new.cov)

    def f(x):
        return x, np.eye(len(x))

    pred = inf.Prediction(state=g, A=np.eye(len(new.x)), prior=g, F=f, L=np.full(len(new.x), 1e-30), step=(t_a, t_b))
    return inf.Update(state=g, prediction=pred, variant="restart", nis=0.0, dof=0, innovation=np.zeros(0),
                      innovation_std=np.zeros(0), standardized=np.zeros(0), mask=np.zeros(0, bool), iterations=0, converged=False,
                      status="restart", cost=0.0)


def _one_step(afm: AttitudeFilterModel, variant, x, info, q_ref, t_a, t_b, seg_t, pairs, y, kvar, kset, reject_sigma,
              noise_scale=1.0):
    """Predict and update one step, then re-centre; returns (update in the final chart of node n, its reference)."""
    lay = afm.layout
    sol_hat = afm.integrate(x, q_ref, t_a, t_b)
    q_pred = _normalized(sol_hat.state(t_b)[0])
    cache = {"x": x.copy(), "sol": sol_hat, "final": None}
    samples = afm.step_samples(seg_t, pairs)  # times, field and mountings: the same at every Gauss–Newton iteration

    def transition_to(q_out, final=False):
        def fn(xx):
            if np.array_equal(xx, cache["x"]):
                if final and cache["final"] is not None:
                    return cache["final"][0].copy(), cache["final"][1].copy()
                return afm.transition(xx, q_ref, t_a, t_b, q_out, sol=cache["sol"])
            return afm.transition(xx, q_ref, t_a, t_b, q_out)
        return fn

    F = transition_to(q_pred)
    L = process_noise(lay, kset, t_b - t_a) * noise_scale**2
    pred = inf.predict(x, info, F, L, step=(t_a, t_b))
    m = len(y)
    if variant == "f1":
        def G(xx):
            g, jac, _ = afm.measurement_model(xx, q_pred, t_b, t_a, samples)
            return g, jac
        up = inf.update_f1(pred, y if m else None, G if m else None, kvar if m else None, reject_sigma=reject_sigma,
                           step=(t_a, t_b), options=GN_OPTIONS)
    else:
        at_prior = {}

        def composed(xx):
            # G̃_n = G_n ∘ F_n in one forward integration from t_{n-1}: the samples and the state at t_n
            if not np.array_equal(xx, x):
                return afm.composed(xx, q_ref, t_a, t_b, samples, q_pred)
            # x̂_{n-1} is asked for twice (the innovations, the first Gauss–Newton point) and was integrated
            # for the prediction already: one evaluation, on that integration
            if not at_prior:
                at_prior["value"] = afm.composed(xx, q_ref, t_a, t_b, samples, q_pred, sol=sol_hat)
            return at_prior["value"]
        up = inf.update_f2(None, None, y if m else None, F, None, L, kvar if m else None, prediction=pred,
                           reject_sigma=reject_sigma, step=(t_a, t_b), composed=composed if m else None,
                           options=GN_OPTIONS)
    # re-centre node n on the estimate, and carry the step's prediction into the same chart
    x_new, info_new, q_new, _ = afm.recentre(up.x, up.info, q_pred)
    x_pred_new, jp = chart_change(lay, pred.x, q_pred, q_new)
    jp_inv = _inverse_attitude_block(jp, lay)
    F_final = transition_to(q_new, final=True)
    f_final, a_final = F_final(x)
    # the smoother needs F_n at x̂_{n-1} again: keep its value, not the dense solution (memory over a whole flight)
    cache["final"], cache["sol"] = (f_final, a_final), None
    l_final = jp @ np.diag(L) @ jp.T
    pred_final = replace(pred, state=inf.Gaussian(x=x_pred_new, info=jp_inv.T @ pred.info @ jp_inv), A=a_final, F=F_final,
                         L=l_final)
    return replace(up, state=inf.Gaussian(x=x_new, info=info_new), prediction=pred_final), q_new


def run_smoother(run: FilterRun) -> FilterRun:
    """The nonlinear RTS smoother after a forward pass (METHODS.md §1c), in place; returns ``run``.

    Steps after a restart are not smoothed across: the chain is smoothed piecewise between restarts.
    """
    pieces, cur = [], []
    for k, st in enumerate(run.steps):
        if st.restart and cur:
            pieces.append(cur)
            cur = []
        cur.append(k)
    if cur:
        pieces.append(cur)
    n = len(run.steps)
    dim = run.afm.layout.dim
    xs = np.empty((n + 1, dim))
    cov = np.empty((n + 1, dim, dim))
    iters = np.zeros(n + 1, int)
    for piece in pieces:
        ups = [run.steps[k].update for k in piece]
        if run.steps[piece[0]].restart:
            # the node before a restart is not linked to the restarted state: smooth from the restart on
            ups = ups[1:]
            k0 = piece[0] + 1
            xs[piece[0] + 1] = run.steps[piece[0]].update.x
            cov[piece[0] + 1] = run.steps[piece[0]].update.state.covariance()
        else:
            k0 = piece[0]
        if not ups:
            continue
        sm = inf.smooth(ups, options=GN_OPTIONS)
        xs[k0:k0 + len(ups) + 1] = sm.x
        cov[k0:k0 + len(ups) + 1] = sm.cov
        iters[k0:k0 + len(ups) + 1] = sm.iterations
    run.smoothed = inf.Smoothed(x=xs, cov=cov, iterations=iters, converged=np.ones(n + 1, bool), cost=np.zeros(n + 1))
    return run


def tune_process_noise(segment, scales=(0.1, 1.0, 10.0), *, variant="f2", grid_s=None, truth=None):
    """The NIS-based tuning procedure: run the filter with every process-noise density scaled by
    each of ``scales`` and report NIS per degree of freedom (and, given a ``truth`` Dataset, the
    attitude error RMS [rad]). Too little process noise shows as NIS/dof rising above 1 (the model
    cannot follow the motion) and eventually as divergence; too much as a noisier track with NIS/dof
    at or below its floor. Choose the smallest scale whose NIS/dof is within a few per cent of its
    plateau. Returns a list of dicts (scale, nis_per_dof, rejected, restarts, attitude_rms_rad).
    """
    from ..validation import errors, rms

    model = DynamicModel.from_params(segment.params, segment.sensors.sensors)
    start = initial_estimate(segment, model, FilterLayout.of(model), segment.t_first)
    rows = []
    for sc in scales:
        run = run_filter(segment, variant, grid_s=grid_s, start=start, noise_scale=sc)
        nis = sum(s.update.nis for s in run.steps)
        dof = sum(s.update.dof for s in run.steps)
        row = {"scale": sc, "nis_per_dof": nis / max(dof, 1), "rejected": int(sum(s.rejected.sum() for s in run.steps)),
               "restarts": int(sum(s.restart for s in run.steps))}
        if truth is not None:
            ang, _ = errors(run.to_dataset(), truth)
            row["attitude_rms_rad"] = rms(ang)
        rows.append(row)
    return rows
