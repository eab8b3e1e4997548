"""Chapter 2 kinematic Kalman filter (recon.estimation.kf_kinematic): the scheme's F Jacobian and
the measurement Jacobian against finite differences, the backward path of the update against the
forward scheme, an empty measurement step, the rate interpolation, the process noise; the embedded
Foton M-2 (first rate session, and the same session cut in two by a rate gap) and Foton M-3
(6200 s of continuous rate, slow): filter and smoother against the truth, the rate-sensor bias
within 3 σ, NIS per degree of freedom near 1."""

from dataclasses import replace

import numpy as np
import pytest
import xarray as xr

from recon import load_params, validation
from recon import quaternion as quat
from recon.estimation import RateMeasurements, RateSensor, SensorModel, prepare
from recon.estimation import kf_kinematic as kk
from recon.paths import resolve
from tests.conftest import need_flight

M2 = resolve("data/foton_m2")
M3 = resolve("data/foton_m3")
M2_SENSORS = ["M1", "M3", "M4", "M6"]
M2_START, M2_SPAN = "2005-06-08T09:59:00", 5100.0  # the first rate session: 10:00 UTC, 83 min


# ------------------------------------------------------------------------------ the step models

def _rot(v):
    return quat.to_matrix(quat.from_rotation_vector(np.asarray(v, float)))


@pytest.fixture(scope="module")
def model():
    """Two magnetometers, a rate sensor mounted off the body axes, 5 magnetometer samples in a 12-s step."""
    sensors = SensorModel(("A", "B"), np.array([_rot([0.1, -0.2, 0.3]), _rot([1.0, 0.5, -0.4])]), np.array([200.0, 150.0]))
    rate = RateSensor(_rot([0.2, 0.1, -0.3]), 1e-5)
    rng = np.random.default_rng(11)
    t_mag = np.array([1.0, 3.5, 7.0, 9.9, 12.0])
    h_green = rng.normal(0.0, 25000.0, (5, 3))
    return kk.KinematicFilterModel(kk.KinematicLayout(sensors.sensors), sensors, rate, t_mag, h_green, substeps=4)


STEP = np.linspace(0.0, 12.0, 5)
S_MID = np.array([[0.0190, 0.0021, -0.0018], [0.0189, 0.0023, -0.0016], [0.0188, 0.0025, -0.0013], [0.0186, 0.0027, -0.0011]])
Q_REF_A = quat.normalize(np.array([0.52, -0.17, -0.69, -0.48]))


def _state(model):
    x = np.zeros(model.layout.dim)
    x[model.layout.attitude] = [0.02, -0.01, 0.015]
    x[model.layout.gyro_bias] = [1.5e-5, 1e-5, -2e-5]
    x[model.layout.mag_bias] = np.linspace(-900.0, 1400.0, 6)
    return x


def _scales(model):
    lay = model.layout
    h = np.empty(lay.dim)
    h[lay.attitude], h[lay.gyro_bias], h[lay.mag_bias] = 1e-6, 1e-8, 1e-2
    return h


def test_transition_jacobian_matches_finite_differences(model):
    """A_n of F_n (the scheme's variational form with the chart's right Jacobians) against central
    differences of F_n itself, the end attitude about a reference 3° off."""
    x = _state(model)
    q_out = quat.multiply(model.end_attitude(x, Q_REF_A, STEP, S_MID), quat.from_rotation_vector([0.03, -0.04, 0.02]))
    _, a = model.transition(x, Q_REF_A, STEP, S_MID, q_out)
    h = _scales(model)
    fd = np.empty_like(a)
    for i in range(len(x)):
        dx = np.zeros(len(x))
        dx[i] = h[i]
        fd[:, i] = (model.transition(x + dx, Q_REF_A, STEP, S_MID, q_out)[0]
                    - model.transition(x - dx, Q_REF_A, STEP, S_MID, q_out)[0]) / (2 * h[i])
    err = np.abs(fd - a).max(axis=0) / np.maximum(np.abs(a).max(axis=0), 1e-12)
    print(f"\nrelative error of A_n by column: {err.max():.1e}; dphi/dbias {a[0:3, 3:6].round(3).tolist()}")
    assert err.max() < 1e-6
    # a rate-sensor bias turns the attitude by −M_g Δt (rotated along the step): singular values Δt; the biases carry over
    assert np.allclose(np.linalg.svd(a[0:3, 3:6])[1], 12.0, rtol=0.01)
    assert np.array_equal(a[3:, 3:], np.eye(len(x) - 3))


def test_measurement_jacobian_matches_finite_differences(model):
    x = _state(model)
    pairs = (np.array([0, 1, 1, 3, 4]), np.array([0, 0, 1, 1, 0]))
    _, b = model.measurement_model(x, Q_REF_A, STEP, S_MID, pairs)
    h = _scales(model)
    fd = np.empty_like(b)
    for i in range(len(x)):
        dx = np.zeros(len(x))
        dx[i] = h[i]
        fd[:, i] = (model.measurement_model(x + dx, Q_REF_A, STEP, S_MID, pairs)[0]
                    - model.measurement_model(x - dx, Q_REF_A, STEP, S_MID, pairs)[0]) / (2 * h[i])
    assert np.abs(fd - b).max() < 1e-5 * np.abs(b).max()


def test_update_path_is_the_forward_scheme(model):
    """The path G_n uses, ending at x_n = F_n(x_{n-1}), is the scheme's forward path from x_{n-1}:
    first-order quaternion interpolation between the substep nodes, the same q(t) either way."""
    x = _state(model)
    q_b = model.end_attitude(x, Q_REF_A, STEP, S_MID)
    x_b, _ = model.transition(x, Q_REF_A, STEP, S_MID, q_b)
    t = np.array([0.0, 1.0, 3.5, 6.0, 11.9, 12.0])
    fwd = model.forward_path(x, Q_REF_A, STEP, S_MID).at(t)
    bwd = model.backward_path(x_b, q_b, STEP, S_MID).at(t)
    assert quat.angle_between(fwd, bwd).max() < 1e-12
    assert abs(np.linalg.norm(bwd, axis=1) - 1).max() < 1e-14


def test_empty_measurement_step_keeps_the_prediction(model):
    """No magnetometer sample in the step: x̂_n = x'_n, P_n = P'_n, the reference is the prediction."""
    lay = model.layout
    x = _state(model)
    x[lay.attitude] = 0.0
    cov = np.diag(np.r_[np.full(3, 1e-4), np.full(3, 1e-11), np.full(6, 1e4)])
    info = np.linalg.inv(cov)
    none = (np.zeros(0, int), np.zeros(0, int))
    L = np.full(lay.dim, 1e-9)
    up, q_new = kk.filter_step(model, x, info, Q_REF_A, STEP, S_MID, none, np.zeros(0), np.zeros(0), L)
    assert up.status == "no_measurements" and up.dof == 0
    assert np.allclose(up.x, up.prediction.x, rtol=0, atol=1e-15)
    assert np.allclose(up.info, up.prediction.info, rtol=1e-12)
    assert quat.angle_between(q_new, model.end_attitude(x, Q_REF_A, STEP, S_MID)) < 1e-15
    assert np.allclose(up.x[3:], x[3:])
    # P'_n = A P Aᵀ + L
    a = up.prediction.A
    assert np.allclose(up.state.covariance(), a @ cov @ a.T + np.diag(L), rtol=1e-8)


def test_a_measurement_step_reduces_the_attitude_covariance(model):
    lay = model.layout
    x = _state(model)
    x[lay.attitude] = 0.0
    info = np.linalg.inv(np.diag(np.r_[np.full(3, 1e-4), np.full(3, 1e-11), np.full(6, 1e4)]))
    pairs = (np.array([0, 1, 1, 3, 4]), np.array([0, 0, 1, 1, 0]))
    g, _ = model.measurement_model(x, model.end_attitude(x, Q_REF_A, STEP, S_MID), STEP, S_MID, pairs)
    kvar = np.repeat(model.sensors.sigma_nT[pairs[1]] ** 2, 3)
    up, _ = kk.filter_step(model, x, info, Q_REF_A, STEP, S_MID, pairs, g + 50.0, kvar, np.full(lay.dim, 1e-9))
    assert up.dof == 15 and up.converged
    assert np.trace(up.state.covariance()[:3, :3]) < 0.1 * np.trace(up.prediction.state.covariance()[:3, :3])
    assert np.all(up.x[lay.attitude] == 0.0)  # re-centred


def test_rate_interpolation():
    """Cubic: exact for a cubic in t (also at unequal spacing and at the session's ends); linear: exact for a line."""
    t = np.array([0.0, 12.0, 24.0, 36.0, 60.0, 72.0])

    def f(t):
        t = np.asarray(t, float)
        return np.stack([1e-3 * t**3 - 0.02 * t**2 + t, 0.5 - t, 2.0 + 0.0 * t], -1)

    ses = kk.RateSession(t, f(t), np.arange(len(t)))
    tq = np.array([0.0, 5.0, 30.0, 47.0, 66.0, 72.0])
    assert np.allclose(ses.value(tq), f(tq), rtol=1e-12, atol=1e-10)
    lin = kk.RateSession(t, f(t) * [0, 1, 1], np.arange(len(t)), "linear")
    assert np.allclose(lin.value(tq), f(tq) * [0, 1, 1])
    nodes, mid = ses.step_input(4, 4)
    assert np.allclose(nodes, [36, 42, 48, 54, 60]) and np.allclose(mid, f([39, 45, 51, 57]))


def test_process_noise():
    """Attitude: the rate noise integrated over a step of one sample interval, (σ_g Δt)²."""
    params = load_params(resolve("params/foton_m2.yaml"))
    lay = kk.KinematicLayout(("M1", "M3"))
    rs = RateSensor.from_params(params)
    L = kk.process_noise(lay, rs, 12.0, params.methods.kalman, 12.0)
    assert np.allclose(L[:3], (rs.sigma_rad_s * 12.0) ** 2)
    assert np.allclose(L[3:6], kk.GYRO_BIAS_RW**2 * 12.0)
    assert np.allclose(L[6:], params.methods.kalman.process_noise.bias_nT_per_sqrt_s**2 * 12.0)
    assert np.all(kk.process_noise(lay, rs, 12.0, params.methods.kalman, 12.0, fix_gyro_bias=True)[3:6] > 0)


# ------------------------------------------------------------------------------ embedded flights

def _need(folder):
    need_flight(folder)


def _filtered(ds):
    """The forward filter's series of a smoothed product, as a product."""
    return ds.assign(quaternion=ds.filter_quaternion, omega=ds.filter_omega)


def _check(ds, truth, params, label, mask=None):
    """Attitude and ω of filter and smoother against the truth, the bias within 3 σ (the filter's
    at its last node, the smoother's at its first), NIS/dof."""
    b_true = np.asarray(params.simulation.gyro.bias_rad_s)
    out = {}
    for name, prod, node in (("filter", _filtered(ds), -1), ("smoother", ds, 0)):
        ang, dw = validation.errors(prod, truth)
        if mask is not None:
            ang, dw = ang[mask], dw[mask]
        bias = prod.filter_gyro_bias if name == "filter" else prod.gyro_bias
        sig = prod.filter_gyro_bias_sigma if name == "filter" else prod.gyro_bias_sigma
        z = (bias.values[node] - b_true) / sig.values[node]
        out[name] = (np.rad2deg(validation.rms(ang)), np.rad2deg(np.nanmax(ang)), validation.rms(dw), z)
        print(f"\n{label} {name}: attitude RMS {out[name][0]:.3f} deg (max {out[name][1]:.3f}), omega RMS {out[name][2]:.2e} "
              f"rad/s, bias error/sigma {np.round(z, 2).tolist()}, NIS/dof {ds.attrs['nis_per_dof']:.3f}", end="")
        assert out[name][0] <= 0.3
        assert out[name][2] <= 1e-4
        assert np.all(np.abs(z) <= 3.0)
    assert out["smoother"][0] < out["filter"][0]
    assert 0.85 <= ds.attrs["nis_per_dof"] <= 1.2
    return out


@pytest.fixture(scope="module")
def m2():
    _need(M2)
    params = load_params(resolve("params/foton_m2.yaml"))
    seg = prepare(M2 / "telemetry.nc", params, sensors=M2_SENSORS, start=M2_START, duration_s=M2_SPAN)
    run = kk.run_smoother(kk.run_kinematic_filter(seg))
    return seg, run, run.to_dataset(), xr.open_dataset(M2 / "truth.nc").load(), params


def test_foton_m2_first_session(m2, tmp_path):
    from recon import io

    seg, run, ds, truth, params = m2
    _check(ds, truth, params, "Foton M-2 first session")
    assert run.n_restarts == 0 and len(run.sessions) == 1
    assert ds.attrs["smoothed"] == 1 and ds.attrs["sensors_used"] == " ".join(M2_SENSORS)
    assert ds.sizes["node"] == len(seg.gyro.t_s) and (ds.rate_flag.values == 0).all()
    assert np.allclose(np.diff(run.t_nodes), 12.0)
    for name in ("quaternion", "omega", "omega_dot", "gamma", "delta", "beta", "attitude_sigma", "omega_sigma", "gyro_bias",
                 "gyro_bias_sigma", "mag_bias", "residual", "rejected", "nis", "nis_dof", "status", "restart", "node_state",
                 "filter_quaternion"):
        assert name in ds, name
    assert ds.gyro_bias.dims == ("node", "axis") and ds.gyro_bias.attrs["units"] == "rad s-1"
    assert (ds.status.values == "ok").all()
    # the smoother's bias is one value over the session (its random walk is tiny); its σ is the filter's last
    assert np.ptp(ds.gyro_bias.values, axis=0).max() < 0.1 * ds.gyro_bias_sigma.values[0].min()
    assert np.allclose(ds.gyro_bias_sigma.values[-1], ds.filter_gyro_bias_sigma.values[-1])
    # the smoother is at least as certain as the filter everywhere
    assert np.all(ds.attitude_sigma.values <= ds.filter_attitude_sigma.values * (1 + 1e-6))
    # rejected samples are flagged and counted; the samples outside the nodes' span are marked unused
    used = ds.rejected.sel(sensor=M2_SENSORS)
    out = (ds.time_mag.values <= ds.node_time.values[0]) | (ds.time_mag.values > ds.node_time.values[-1])
    assert out.sum() > 0 and (used.values[out] == 1).all() and int(ds.n_rejected.sum()) == int(used.values[~out].sum())
    assert int(ds.n_rejected.sum()) <= 0.01 * used.size
    res = ds.residual.sel(sensor=M2_SENSORS).values[~out]
    rms = np.sqrt(np.nanmean(res**2, axis=(0, 2)))
    assert np.all(rms < 1.5 * seg.sensors.sigma_nT), rms
    path = io.write_product(ds, tmp_path, "kf_kinematic", params=params)
    with xr.open_dataset(path) as back:
        assert back.attrs["method"] == "kf_kinematic" and back.sizes["node"] == ds.sizes["node"]
    # ω̇, a difference of two readings across the 12-s step, lies within its √2 σ_g / Δt (3σ) of the truth's
    from recon import validation

    ok = np.all(np.isfinite(ds.omega_dot.values), axis=1)
    t_ok = ds.time.values[ok]
    z = (ds.omega_dot.values[ok] - validation.truth_omega_dot(truth, t_ok)) / ds.omega_dot_sigma.values[ok]
    assert 0.7 <= np.sqrt(np.mean(z**2)) <= 1.3, np.sqrt(np.mean(z**2))
    assert np.mean(np.all(np.abs(z) <= 3.0, axis=1)) >= 0.98


def test_foton_m2_rate_gaps_restart_and_smooth_piecewise(m2):
    """Two 2-min rate gaps, at 10:25 and 10:50: three sessions. The first (60–1560 s) holds a
    magnetometer gap and too few samples for the batch start: skipped with its reason. The second
    starts from its batch solution, the third restarts from its own, flagged; no series inside the
    gap; the smoother works piecewise; both pieces accurate."""
    seg, _, _, truth, params = m2
    g = seg.gyro
    t1, t2 = (seg.seconds(np.datetime64(f"2005-06-08T10:{m}:00")) for m in (25, 50))
    keep = ~((g.t_s > t1) & (g.t_s <= t1 + 120.0)) & ~((g.t_s > t2) & (g.t_s <= t2 + 120.0))
    cut = replace(seg, gyro=RateMeasurements(g.t_s[keep], g.omega_sensor_rad_s[keep]))
    run = kk.run_smoother(kk.run_kinematic_filter(cut))
    ds = run.to_dataset()
    assert len(run.sessions) == 3 and [str(s[2]) for s in run.session_status] == ["no_data", "ok", "ok"]
    assert "too_few_samples" in run.session_status[0][3] and "skipped" in run.messages[0]
    assert run.t_nodes[0] == run.sessions[1].t[0] and run.n_restarts == 1
    assert list(ds.session_status.values) == ["no_data", "ok", "ok"]
    assert (ds.rate_flag.values[run.sessions[0].index] == 3).all() and (ds.rate_flag.values[run.sessions[1].index] == 0).all()
    k = int(np.flatnonzero(ds.restart.values)[0])
    assert ds.session_index.values[k] == 2 and ds.session_index.values[k - 1] == 1
    gap = (ds.time.values > ds.node_time.values[k - 1]) & (ds.time.values < ds.node_time.values[k])
    assert gap.sum() >= 10 and np.isnan(ds.quaternion.values[gap]).all() and (ds.step_index.values[gap] == -1).all()
    assert np.isfinite(ds.quaternion.values[~gap]).all()
    mags = (ds.time_mag.values > ds.node_time.values[k - 1]) & (ds.time_mag.values <= ds.node_time.values[k])
    assert mags.any() and (ds.rejected.sel(sensor=M2_SENSORS).values[mags] == 1).all()
    _check(ds, truth, params, "Foton M-2 session cut by rate gaps", mask=~gap)


def test_divergence_restarts_from_a_batch_solution(m2):
    """A start 20° off with a tiny covariance: the innovations are rejected, the windowed test flags
    the node diverged and the filter restarts from a batch solution there, then follows the truth."""
    from recon.estimation.kalman import Estimate0

    seg, _, _, truth, _ = m2
    g = seg.gyro
    keep = g.t_s >= 3000.0
    cut = replace(seg, gyro=RateMeasurements(g.t_s[keep], g.omega_sensor_rad_s[keep]))
    t_start = float(g.t_s[keep][0])
    q_true, _ = validation.truth_at(truth, seg.times(np.array([t_start])))
    lay = kk.KinematicLayout(tuple(M2_SENSORS))
    cov = np.diag(np.r_[np.full(3, 1e-8), np.full(3, 1e-14), np.full(3 * lay.n_sensors, 1.0)])
    bad = Estimate0(t_start, np.zeros(lay.dim), cov, quat.multiply(q_true[0], quat.from_rotation_vector([0.35, 0.0, 0.0])))
    run = kk.run_smoother(kk.run_kinematic_filter(cut, start=bad))
    ds = run.to_dataset()
    k = np.flatnonzero(ds.restart.values)
    assert len(k) == 1 and ds.status.values[k[0]] == "diverged" and k[0] <= 3 * seg.params.methods.kalman.nis_window
    assert any("diverged" in m and "restarted" in m for m in run.messages)
    ang, _ = validation.errors(_filtered(ds), truth)
    after = ds.step_index.values >= k[0]
    assert np.rad2deg(validation.rms(ang[after])) < 0.3 and np.rad2deg(validation.rms(ang[~after])) > 5.0


def test_without_rate_data_is_refused(m2):
    seg = m2[0]
    with pytest.raises(ValueError, match="no rate-sensor data"):
        kk.run_kinematic_filter(replace(seg, gyro=None))


@pytest.mark.slow
def test_foton_m3_continuous_rate_6200_s():
    _need(M3)
    params = load_params(resolve("params/foton_m3.yaml"))
    seg = prepare(M3 / "telemetry.nc", params, sensors=["M1", "M3", "M4"], duration_s=6200.0)
    run = kk.run_smoother(kk.run_kinematic_filter(seg))
    ds = run.to_dataset()
    assert run.n_restarts == 0 and len(run.steps) == len(seg.gyro.t_s) - 1
    _check(ds, xr.open_dataset(M3 / "truth.nc").load(), params, "Foton M-3 6200 s")

