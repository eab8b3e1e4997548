"""The ``kf_f1``, ``kf_f2`` and ``rts`` products (CONVENTIONS) of a :class:`~recon.estimation.kalman.FilterRun`.

Between nodes the series is the motion integrated back from the node estimate x_n over
(t_{n-1}, t_n] — the model curve the update fitted (f1 integrates back from x̂_n; for f2,
x̂_n = F_n(x*_{n-1}), so it is the forward curve from x*_{n-1}); for the smoother, from x̃_n. Its
formal σ is the node covariance propagated along the curve through the variational equations;
ω̇ comes from the motion equations along the curve, its σ from the node covariance through their
Jacobians and the density model's error of the aerodynamic torque (:func:`omega_dot_series`).
The series jumps at the nodes by what the next update (or the process noise) moved: the angular
acceleration of a filter is discontinuous in time (METHODS.md §1c). With the filter's mounting
states the residuals are those of the sensors turned by each node's estimate R(δ_s) M_s.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .. import dynamics
from .. import quaternion as quat
from ..epochs import at_seconds
from .products import attitude_series, sample_residuals, sensor_mountings
from .sensors import field_in_sensors
from .status import Status, flag_attributes

__all__ = ["filter_product", "node_segments", "omega_dot_series"]


def node_segments(run, smoothed=False):
    """One dense solution per step: the motion from node n back to node n−1 (with sensitivities)."""
    x, _, q_ref = run.node_states(smoothed)
    out = []
    for k, st in enumerate(run.steps):
        out.append(run.afm.integrate(x[k + 1], q_ref[k + 1], st.t1, st.t0))
    return out


def _state_sigma(q, s, cov_node):
    """1-σ of the attitude (body small angles) and ω along a step's curve from the node covariance:
    q (…, 4) and ∂(q, ω)/∂x_node (…, 7, dim) there; δϑ = 2 Ξ(q)ᵀ δq, P_y = S P Sᵀ."""
    xi_t = np.swapaxes(dynamics.xi(q), -1, -2)
    sa = 2.0 * np.einsum("...ij,...jk->...ik", xi_t, s[..., 0:4, :])
    sw = s[..., 4:7, :]
    pa = np.einsum("...ik,kl,...jl->...ij", sa, cov_node, sa)
    pw = np.einsum("...ik,kl,...jl->...ij", sw, cov_node, sw)
    return np.sqrt(np.diagonal(pa, axis1=-2, axis2=-1)), np.sqrt(np.diagonal(pw, axis1=-2, axis2=-1))


def omega_dot_series(afm, t, motion, x_node, cov_node, drag_relative_sigma=0.0):
    """ω̇ (n, 3) [rad/s²] along a step's curve at times t, and its 1-σ (n, 3) (docs/METHODS.md §1c);
    ``motion`` = (q, ω, ∂(q, ω)/∂x_node) there, :meth:`AttitudeFilterModel._motion` of the curve
    integrated from the node state x_node: the node covariance through the motion equations and the
    density model's error of the aerodynamic torque, as the batch method's
    (:func:`recon.dynamics.omega_dot_and_sigma`)."""
    lay = afm.layout
    q, w, s = motion
    theta_of_x = np.full(lay.dim, -1)
    theta_of_x[lay.theta] = lay.theta_index
    return dynamics.omega_dot_and_sigma(afm.model.body, afm.env, t, q, w, afm.theta_full(x_node), s, cov_node, theta_of_x,
                                        drag_relative_sigma)


def filter_product(run, *, step_s=10.0):
    """The product Dataset of a filter run (the smoother's when it has been smoothed)."""
    import xarray as xr

    smoothed = run.smoothed is not None
    seg, lay = run.segment, run.afm.layout
    epoch = seg.epoch
    x, cov, q_ref = run.node_states(smoothed)
    sols = node_segments(run, smoothed)
    t_nodes = run.t_nodes
    t_a, t_b = t_nodes[0], t_nodes[-1]
    t = np.arange(t_a, t_b + 1e-9, step_s)
    own = np.clip(np.searchsorted(t_nodes, t, side="left") - 1, 0, len(run.steps) - 1)
    q = np.full((len(t), 4), np.nan)
    w = np.full((len(t), 3), np.nan)
    sa = np.full((len(t), 3), np.nan)
    sw = np.full((len(t), 3), np.nan)
    wdot = np.full((len(t), 3), np.nan)
    swdot = np.full((len(t), 3), np.nan)
    body, env = run.afm.model.body, run.afm.env
    drag_sigma = float(seg.params.aerodynamics.drag_relative_sigma)
    for k, sol in enumerate(sols):
        m = own == k
        if not m.any():
            continue
        tk = np.clip(t[m], run.steps[k].t0, run.steps[k].t1)
        # one evaluation of the dense output: q, ω and ∂(q, ω)/∂x_n
        motion = run.afm._motion(sol, tk, x[k + 1])
        q[m], w[m] = motion[0], motion[1]
        sa[m], sw[m] = _state_sigma(motion[0], motion[2], cov[k + 1])
        # ω̇ from the motion equations along the step's curve, with the node's torque parameters
        wdot[m], swdot[m] = omega_dot_series(run.afm, tk, motion, x[k + 1], cov[k + 1], drag_sigma)
    data = attitude_series(t, q / np.linalg.norm(q, axis=1, keepdims=True), w, sa, sw, seg.orbit, label=run.method)
    data["omega_dot"] = (("time", "axis"), wdot, {"units": "rad s-2", "long_name": "absolute angular acceleration in body axes, "
                                                                              "from the motion equations along the series"})
    data["omega_dot_sigma"] = (("time", "axis"), swdot,
                               {"units": "rad s-2", "long_name": "1-sigma of omega_dot: the node covariance through the "
                                "motion equations, and the aerodynamic torque's density-model error (drag_relative_sigma)"})
    data["step_index"] = ("time", own.astype(np.int32), {"long_name": "filter step (t_{n-1}, t_n] whose curve gives the series"})

    class _Fit:  # what the residual builder needs of each step
        def __init__(self, k):
            st = run.steps[k]
            self.t0, self.t1, self.ok = st.t0, st.t1, True
            self.bias_nT = x[k + 1][lay.bias].reshape(lay.n_sensors, 3)
            n_t = len(seg.meas.t_s)
            self.rejected = np.zeros((n_t, lay.n_sensors), bool)
            self.rejected[st.pairs[0], st.pairs[1]] = st.rejected

    fits = [_Fit(k) for k in range(len(run.steps))]
    for f in fits:  # the rejection masks are on all samples of the segment: map by time over the whole span
        f.t0, f.t1 = -np.inf, np.inf

    def owner(ts):
        return np.clip(np.searchsorted(t_nodes, ts, side="left") - 1, 0, len(run.steps) - 1)

    def model_field(k, ts):
        st = run.steps[k]
        tk = np.clip(ts, st.t0, st.t1)
        qk, _ = sols[k].state(tk)
        # with mounting states, each sensor turned by the node's estimate R(δ_s) M_s
        sensors = replace(seg.sensors, mounts=run.afm.sensor_mounts(x[k + 1])) if lay.mounting else seg.sensors
        return field_in_sensors(sensors, qk, run.afm.env.at(tk)[3])

    res, in_seg = sample_residuals(seg.telemetry, epoch, t_a, t_b, seg.sensors.sensors, owner, fits, model_field, seg.meas.t_s)
    data.update(res)
    names = lay.names()
    sig = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
    n_nodes = len(t_nodes)
    nis = np.full(n_nodes, np.nan)
    dof = np.zeros(n_nodes, np.int32)
    n_rej = np.zeros(n_nodes, np.int32)
    iters = np.zeros(n_nodes, np.int32)
    restart = np.zeros(n_nodes, np.int8)
    status = np.full(n_nodes, Status.OK.value, dtype=object)
    for k, st in enumerate(run.steps):
        up = st.update
        nis[k + 1] = up.nis if up.dof else np.nan
        dof[k + 1], n_rej[k + 1], iters[k + 1] = up.dof, int(st.rejected.sum()), up.iterations
        restart[k + 1], status[k + 1] = int(st.restart), str(st.status)
    # what the series does at each inner node: the curve of step n ends there, that of step n+1 starts
    jump_angle = np.full(n_nodes, np.nan)
    jump_omega = np.full(n_nodes, np.nan)
    jump_wdot = np.full(n_nodes, np.nan)
    for k in range(len(sols) - 1):
        tn = run.steps[k].t1
        (ql, wl), (qr, wr) = sols[k].state(tn), sols[k + 1].state(tn)
        th_l, th_r = run.afm.theta_full(x[k + 1]), run.afm.theta_full(x[k + 2])
        dl = dynamics.rhs(tn, np.concatenate([ql, wl]), th_l, body, env)[4:7]
        dr = dynamics.rhs(tn, np.concatenate([qr, wr]), th_r, body, env)[4:7]
        jump_angle[k + 1] = quat.angle_between(quat.normalize(ql), quat.normalize(qr))
        jump_omega[k + 1] = np.linalg.norm(wr - wl)
        jump_wdot[k + 1] = np.linalg.norm(dr - dl)
    bias = x[:, lay.bias].reshape(n_nodes, lay.n_sensors, 3)
    bias_sig = sig[:, lay.bias].reshape(n_nodes, lay.n_sensors, 3)
    data.update({
        "node_time": ("node", at_seconds(t_nodes, epoch), {"long_name": "filter nodes t_n"}),
        "node_quaternion": (("node", "component"), q_ref,
                            {"units": "1", "long_name": "attitude at the node (reference, dphi = 0)"}),
        "node_state": (("node", "state"), x, {"long_name": "state x_n: dphi, omega, estimated theta, biases"
                                                            + (", mounting rotations" if lay.mounting else "")}),
        "node_state_sigma": (("node", "state"), sig, {"long_name": "formal 1-sigma of x_n"}),
        "mag_bias": (("node", "sensor_used", "axis"), bias, {"units": "nT", "long_name": "estimated magnetometer bias"}),
        "mag_bias_sigma": (("node", "sensor_used", "axis"), bias_sig, {"units": "nT"}),
        "nis": ("node", nis, {"long_name": "normalised innovation squared of the step ending at the node"}),
        "nis_dof": ("node", dof, {"long_name": "degrees of freedom of the NIS (measurement components used)"}),
        "n_rejected": ("node", n_rej, {"long_name": "samples rejected by the innovation test in the step"}),
        "gn_iterations": ("node", iters),
        "node_jump_angle": ("node", jump_angle, {"units": "rad", "long_name": "attitude jump of the series at the node"}),
        "node_jump_omega": ("node", jump_omega, {"units": "rad s-1", "long_name": "|omega| jump of the series at the node"}),
        "node_jump_omega_dot": ("node", jump_wdot,
                                {"units": "rad s-2",
                                 "long_name": "jump of the angular acceleration at the node (its discontinuity)"}),
        "restart": ("node", restart, {"long_name": "1 = the filter restarted from a batch solution here",
                                      "flag_values": [0, 1], "flag_meanings": "continued restarted"}),
        "status": ("node", status.astype(str), {"allowed_values": " ".join(s.value for s in Status)}),
    })
    data.update(sensor_mountings(seg.sensors.sensors, seg.sensors.mounts))
    data["state_units"] = ("state", np.array(lay.units()), {"long_name": "units of each state component"})
    data["status_code"] = ("node", np.array([list(Status).index(Status(v)) for v in status], np.int8), flag_attributes())
    ds = xr.Dataset(data, coords={"time": at_seconds(t, epoch), "component": ["q0", "q1", "q2", "q3"], "axis": ["x", "y", "z"],
                                  "row": ["x", "y", "z"], "col": ["x", "y", "z"],
                                  "time_mag": seg.telemetry["time_mag"].values,
                                  "sensor": [str(s) for s in seg.telemetry["sensor"].values],
                                  "sensor_used": list(seg.sensors.sensors), "node": np.arange(n_nodes), "state": names},
                    attrs={"epoch": np.datetime_as_string(epoch), "sensors_used": " ".join(seg.sensors.sensors),
                           "sensor_selection": seg.sensor_selection, "orbit_source": seg.orbit_source,
                           "variant": run.variant, "smoothed": int(smoothed), "messages": "\n".join(run.messages)})
    ds["state"].attrs["units"] = " ".join(lay.units())
    return ds.isel(time_mag=np.flatnonzero(in_seg))
