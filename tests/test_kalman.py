"""The attitude Kalman filter (f1, f2) and RTS smoother (recon.estimation.kalman) against the truth
of scenarios whose truth model equals the filter model: consistency (NIS, NEES), f1 ≈ f2, the
smoother better than the filter, and bad input — a sensor dropping out, a gap of hours, a
diverging run. The linear case against filterpy is tests/test_information_filter.py."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from recon import dynamics
from recon import quaternion as quat
from recon.estimation import Measurements, SensorModel, Status, kalman
from recon.estimation.lsq_dynamic import DynamicModel
from recon.estimation.segment import Segment
from recon.estimation.sensors import field_in_sensors
from recon.params import SatelliteParams
from tests.conftest import EPOCH
from tests.test_lsq import BIAS, MOUNTS, SIGMA, THETA_TRUE, Scenario, _cfg

deg = np.pi / 180.0
#: process noise far below the data's information: the filter model is then the (noise-free) truth model
QUIET = {"methods": {"kalman": {"process_noise": {k: 1e-12 for k in (
    "attitude_rad_per_sqrt_s", "omega_rad_s_per_sqrt_s", "aero_m3_per_sqrt_s", "gyrostatic_per_sqrt_s", "dipole_Am2_per_sqrt_s",
    "torque_Nm_per_sqrt_s", "bias_nT_per_sqrt_s")}}}}


def _segment(scenario, meas, mounting_sigma_deg=0.0, **cfg_changes):
    params = SatelliteParams.from_dict({**_cfg(mounting_sigma_deg=mounting_sigma_deg), **cfg_changes})
    return Segment(params=params, telemetry=None, epoch=EPOCH, t_first=0.0, t_last=float(scenario.t1),
                   sensors=SensorModel.from_params(params), meas=meas, orbit=None, make_env=lambda a, b: scenario.env)


def _true_state(scenario, layout, t, q_ref):
    """The truth in the filter's coordinates at times t (δφ about q_ref; mounting states 0)."""
    q, w = scenario.truth.state(t)
    dphi = quat.to_rotation_vector(quat.multiply(quat.conjugate(q_ref), quat.normalize(q)))
    x = np.zeros((len(t), layout.dim))
    x[:, layout.attitude], x[:, layout.omega] = dphi, w
    x[:, layout.theta] = THETA_TRUE[layout.theta_index]
    x[:, layout.bias] = np.concatenate([BIAS[s] for s in MOUNTS])
    return x


def _user_prior(scenario, segment, rng, sigma_scale=1.0):
    """A prior drawn from its own covariance around the truth (a consistent user prior), without
    mounting states (the filter adds them with their prior)."""
    model = DynamicModel.from_params(segment.params)
    layout = kalman.FilterLayout.of(model)
    n = layout.mount.start
    sig = np.concatenate([[0.2 * deg] * 3, [2e-5] * 3, np.full(layout.n_theta, 0.0), [100.0] * (3 * layout.n_sensors)])
    th_sig = {0: 0.3, 3: 0.3, 4: 0.3, 5: 0.3, 9: 5e-6}
    sig[layout.theta] = [th_sig.get(int(i), 0.3) for i in layout.theta_index]
    sig *= sigma_scale
    x_true = _true_state(scenario, layout, np.array([0.0]), scenario.q0)[0][:n]
    x0 = x_true + rng.normal(size=n) * sig
    # the prior's attitude is about a reference that is itself wrong: re-express it about its own mean
    q_ref = quat.multiply(scenario.q0, quat.from_rotation_vector(x0[layout.attitude]))
    x0[layout.attitude] = 0.0
    return kalman.Estimate0(0.0, x0, np.diag(sig**2), q_ref, "user prior"), layout


@pytest.fixture(scope="module")
def perfect(foton_orbit):
    return Scenario(foton_orbit, duration_s=3000.0, w0_deg_s=(0.3, 0.1, -0.08), seed=21)


def _nees(scenario, run, smoothed):
    x, cov, q_ref = run.node_states(smoothed)
    xt = np.array([_true_state(scenario, run.afm.layout, np.array([t]), q)[0] for t, q in zip(run.t_nodes, q_ref, strict=True)])
    e = xt - x
    return np.array([ek @ np.linalg.solve(ck, ek) for ek, ck in zip(e, cov, strict=True)])


def test_filter_and_smoother_are_consistent_with_their_covariance(perfect):
    """Truth model = filter model (its parameters constant, so the process noise is made negligible),
    a consistent prior: the NIS of every update and the NEES of the filter (last node) and of the
    smoother (mid-span), over realisations, inside their 95 % χ² bands."""
    rng = np.random.default_rng(7)
    nees_f, nees_s, nis, dof = [], [], 0.0, 0
    n_real = 8
    for _ in range(n_real):
        seg = _segment(perfect, perfect.measurements(rng), **QUIET)
        est, layout = _user_prior(perfect, seg, rng)
        run = kalman.run_filter(seg, "f2", grid_s=500.0, start=est)
        nis += sum(s.update.nis for s in run.steps)
        dof += sum(s.update.dof for s in run.steps)
        nees_f.append(_nees(perfect, run, False)[-1])
        kalman.run_smoother(run)
        ns = _nees(perfect, run, True)
        nees_s.append(ns[len(ns) // 2])  # mid-span, where the smoother differs most from the filter
    n = layout.dim
    lo, hi = chi2.ppf(0.025, n_real * n) / n_real, chi2.ppf(0.975, n_real * n) / n_real
    print(f"\nNIS/dof {nis / dof:.3f} over {dof} components; NEES filter {np.mean(nees_f):.1f}, smoother {np.mean(nees_s):.1f} "
          f"(band {lo:.1f}–{hi:.1f}, dim {n})")
    assert chi2.ppf(0.025, dof) <= nis <= chi2.ppf(0.975, dof)
    assert lo <= np.mean(nees_f) <= hi
    assert lo <= np.mean(nees_s) <= hi


def test_f1_and_f2_agree_and_the_smoother_is_closer_to_the_truth(perfect):
    """Default process noise: both variants within 3σ of the truth (RMS), f1 and f2 close to each
    other (their difference well inside the formal σ), nodes of f1 at the integrator's steps, and
    the smoother closer to the truth than the filter."""
    rng = np.random.default_rng(8)
    seg = _segment(perfect, perfect.measurements(rng))
    est, _ = _user_prior(perfect, seg, rng)
    runs = {v: kalman.run_filter(seg, v, grid_s=200.0, start=est) for v in ("f1", "f2")}
    f1_steps = np.diff(runs["f1"].t_nodes)
    assert np.all(f1_steps[:-1] >= kalman.F1_MIN_STEP_S - 1e-6) and np.all(f1_steps <= kalman.F1_MAX_STEP_S + 1e-6)
    err, sig, q_at = {}, {}, {}
    t_common = runs["f2"].t_nodes
    for v, run in runs.items():
        assert all(s.status == Status.OK for s in run.steps)
        _, cov, q_ref = run.node_states()
        qt, _ = perfect.truth.state(run.t_nodes)
        err[v] = quat.angle_between(q_ref, quat.normalize(qt))
        sig[v] = np.sqrt(np.trace(cov[:, :3, :3], axis1=1, axis2=2))
        ds_t = np.isin(np.round(run.t_nodes, 6), np.round(t_common, 6))
        q_at[v] = q_ref[ds_t]
        # one realisation, errors correlated from node to node (the gyrostatic k, known to ~0.3 kg m²/s,
        # moves the attitude by ~0.5° per step): the RMS normalised error, not a per-node bound
        assert np.sqrt(np.mean((err[v][1:] / sig[v][1:]) ** 2)) < 3.0, (v, err[v] / sig[v])
    diff = quat.angle_between(q_at["f1"], q_at["f2"]) if len(q_at["f1"]) == len(q_at["f2"]) else None
    run = kalman.run_smoother(runs["f2"])
    x_s, _, q_ref = run.node_states(True)
    q_s = quat.multiply(q_ref, quat.from_rotation_vector(x_s[:, :3]))
    qt, _ = perfect.truth.state(run.t_nodes)
    err_s = quat.angle_between(q_s, quat.normalize(qt))
    rms = {k: np.rad2deg(np.sqrt(np.mean(v[1:] ** 2))) for k, v in (*err.items(), ("rts", err_s))}
    print(f"\nattitude error RMS at the nodes: {', '.join(f'{k} {v:.4f}°' for k, v in rms.items())}; "
          f"f1 − f2 at common nodes {np.rad2deg(np.sqrt(np.mean(diff ** 2))) if diff is not None else float('nan'):.4f}°, "
          f"formal σ (f2) {np.rad2deg(np.sqrt(np.mean(sig['f2'][1:] ** 2))):.4f}°")
    if diff is not None:
        assert np.sqrt(np.mean(diff**2)) < np.sqrt(np.mean(sig["f2"][1:] ** 2))
    assert rms["rts"] < rms["f2"]


def test_a_sensor_dropping_out_and_a_gap_of_an_hour(foton_orbit):
    sc = Scenario(foton_orbit, duration_s=8000.0, w0_deg_s=(0.3, 0.1, -0.08), seed=22)
    rng = np.random.default_rng(9)
    meas = sc.measurements(rng)
    h = meas.h_nT.copy()
    h[meas.t_s > 2000.0, 1] = np.nan  # sensor B dead from 2000 s on
    h[(meas.t_s > 2500.0) & (meas.t_s < 6100.0)] = np.nan  # no data at all for an hour
    seg = _segment(sc, Measurements(meas.t_s, h))
    est, _ = _user_prior(sc, seg, rng)
    run = kalman.run_filter(seg, "f2", grid_s=200.0, start=est)
    empty = [s for s in run.steps if s.update.dof == 0]
    assert len(empty) >= 17  # the gap: predictions only
    assert all(s.status == Status.OK for s in run.steps) and not any(s.restart for s in run.steps)
    _, cov, q_ref = run.node_states()
    qt, _ = sc.truth.state(run.t_nodes)
    err = quat.angle_between(q_ref, quat.normalize(qt))
    sig = np.sqrt(np.trace(cov[:, :3, :3], axis1=1, axis2=2))
    i_gap = int(np.searchsorted(run.t_nodes, 6000.0))
    assert sig[i_gap] > sig[int(np.searchsorted(run.t_nodes, 2400.0))]  # the covariance grew over the gap
    assert np.all(err[1:] < 4 * sig[1:])  # the truth stays inside the formal bounds, gap included
    assert sig[-1] < sig[i_gap] and err[-1] < 3 * sig[-1]  # data again: the filter recovers
    print(f"\nattitude σ before the gap {np.rad2deg(sig[int(np.searchsorted(run.t_nodes, 2400.0))]):.3f}°, at its end "
          f"{np.rad2deg(sig[i_gap]):.3f}°, at the end {np.rad2deg(sig[-1]):.3f}° (error {np.rad2deg(err[-1]):.3f}°)")


def test_a_diverging_run_is_flagged_and_restarted(foton_orbit):
    """An impulse the model does not know (Δω = 0.05 °/s at 1500 s) with tiny process noise: the
    filter loses the track, the windowed test flags it and it restarts from a batch solution."""
    sc = Scenario(foton_orbit, duration_s=9000.0, w0_deg_s=(0.3, 0.1, -0.08), seed=23)
    from recon import integrate

    q1, w1 = sc.truth.state(1500.0)
    kicked = integrate.integrate_attitude(sc.body, sc.env, 1500.0, q1, w1 + np.array([0.0, 0.05, 0.0]) * deg, THETA_TRUE, sc.t1,
                                          sensitivities=False)
    rng = np.random.default_rng(10)
    meas = sc.measurements(rng)
    late = sc.t > 1500.0
    q, _ = kicked.state(sc.t[late])
    b = quat.rotate_inverse(q, sc.env.at(sc.t[late])[3])
    meas.h_nT[late] = np.stack([b @ MOUNTS[s] + BIAS[s] for s in MOUNTS], axis=1) + (meas.h_nT[late] - sc.clean[late])
    quiet = {"methods": {"kalman": {"process_noise": {"attitude_rad_per_sqrt_s": 1e-9, "omega_rad_s_per_sqrt_s": 1e-11}},
                         "lsq": {"interval_s": 3000.0, "overlap_s": 500.0}}}
    seg = _segment(sc, meas, **quiet)
    est, _ = _user_prior(sc, seg, rng)
    run = kalman.run_filter(seg, "f2", grid_s=200.0, start=est)
    flagged = [s for s in run.steps if s.status == Status.DIVERGED]
    assert flagged and all(s.t1 > 1500.0 for s in flagged), [(s.t1, s.status) for s in run.steps]
    assert any(s.restart for s in run.steps)
    _, _, q_ref = run.node_states()
    qt, _ = kicked.state(run.t_nodes[-3:])
    assert np.rad2deg(quat.angle_between(q_ref[-3:], quat.normalize(qt))).max() < 0.2  # back on the track
    assert any("restarted" in m for m in run.messages)


def test_chart_helpers_are_the_quaternion_module():
    """The filter's plain-float rotation-vector chart (its hot path) computes recon.quaternion's
    formulas: exp about a reference, log about a reference, normalisation, the right Jacobians and
    the rotation matrix of a rotation vector, also at δφ = 0 and in the small-angle branches."""
    rng = np.random.default_rng(4)
    for k in range(400):
        q_ref, q = quat.normalize(rng.normal(size=4)), quat.normalize(rng.normal(size=4))
        phi = rng.normal(size=3) * 10.0 ** rng.uniform(-10.0, 0.4) if k % 10 else np.zeros(3)
        np.testing.assert_allclose(kalman._exp_about(q_ref, phi),
                                   quat.normalize(quat.multiply(q_ref, quat.from_rotation_vector(phi))), rtol=0, atol=1e-15)
        np.testing.assert_allclose(kalman._log_about(q_ref, q), quat.to_rotation_vector(quat.multiply(quat.conjugate(q_ref), q)),
                                   rtol=0, atol=4e-15)
        np.testing.assert_allclose(kalman._normalized(3.0 * q), quat.normalize(3.0 * q), rtol=0, atol=1e-15)
        np.testing.assert_allclose(kalman._right_jacobian(phi), quat.right_jacobian(phi), rtol=0, atol=1e-15)
        np.testing.assert_allclose(kalman._rotation_matrix(phi), quat.to_matrix(quat.from_rotation_vector(phi)), rtol=0,
                                   atol=1e-15)
        np.testing.assert_allclose(kalman._right_jacobian_inverse(phi), quat.right_jacobian_inverse(phi), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="normalise"):
        kalman._normalized(np.zeros(4))


def test_chi2_quantile_is_scipys():
    for dof in (1, 7, 150, 4500, 12345):
        assert kalman._chi2_quantile(0.999, dof) == pytest.approx(chi2.ppf(0.999, dof), rel=1e-14)


@pytest.mark.parametrize("mounting", [False, True], ids=["nominal", "mounting_states"])
def test_filter_model_jacobians_against_finite_differences(perfect, mounting):
    """F_n (``transition``) and G̃_n = G_n ∘ F_n (``composed``, the samples of the step and the state at
    its end from one integration) against 4th-order central differences, at a state off its reference
    (δφ ≠ 0, so the right Jacobians enter at both ends) and, with mounting states, off δ = 0 (the exact
    rotation M_sᵀ R(δ_s)ᵀ b and its right Jacobian: the model equals the sensors turned by R(δ_s), as
    Scenario.measurements turns them); ``composed`` equals G_n and F_n evaluated apart, and a solution
    carrying all 18 z columns gives the same ∂(q, ω)/∂x."""
    rng = np.random.default_rng(11)
    seg = _segment(perfect, perfect.measurements(rng), mounting_sigma_deg=0.1 if mounting else 0.0)
    est, layout = _user_prior(perfect, seg, rng)
    est = kalman._with_mounting(est, layout, seg.sensors)
    assert layout.mounting == mounting and len(est.x) == layout.dim
    afm = kalman.AttitudeFilterModel(DynamicModel.from_params(seg.params), perfect.env, layout, rtol=1e-12)
    x = est.x.copy()
    x[layout.attitude] = [2e-3, -1e-3, 3e-3]
    x[layout.mount] = 1e-3 * rng.normal(size=layout.mount.stop - layout.mount.start)
    t_a, t_b = 400.0, 600.0
    samples = afm.step_samples(seg.meas.t_s, kalman._step_data(seg, t_a, t_b)[0])
    q_out = kalman._normalized(afm.integrate(x, est.q_ref, t_a, t_b, sensitivities=False).state(t_b)[0])
    q_out = kalman._exp_about(q_out, [1e-3, 2e-3, -1e-3])  # the end reference a little off the motion's end
    g, u, fx, a = afm.composed(x, est.q_ref, t_a, t_b, samples, q_out)
    g1, u1, sol = afm.measurement_model(x, est.q_ref, t_a, t_b, samples)
    fx1, a1 = afm.transition(x, est.q_ref, t_a, t_b, q_out, sol=sol)
    for ours, apart in ((g, g1), (u, u1), (fx, fx1), (a, a1)):
        np.testing.assert_allclose(ours, apart, rtol=1e-13, atol=1e-13 * np.abs(apart).max())
    # the model reading is the field in the sensors mounted by R(δ_s) M_s, plus the bias
    q_s, _ = sol.state(samples.t)
    turned = replace(seg.sensors, mounts=afm.sensor_mounts(x))
    h = (field_in_sensors(turned, q_s, samples.field_nT)[samples.at, samples.sensor]
         + x[layout.bias].reshape(-1, 3)[samples.sensor])
    np.testing.assert_allclose(g1, h.reshape(-1), rtol=0, atol=1e-9 * np.abs(h).max())
    if mounting:
        r = quat.to_matrix(quat.from_rotation_vector(x[layout.mount].reshape(-1, 3)))
        np.testing.assert_allclose(turned.mounts, r @ seg.sensors.mounts, rtol=0, atol=1e-15)

    def value(xx):
        gg, _, ff, _ = afm.composed(xx, est.q_ref, t_a, t_b, samples, q_out)
        return np.concatenate([gg, ff])

    jac = np.vstack([u, a])
    # θ steps of 1 %: the aerodynamic torque is so small that a smaller step sees the integration noise
    steps = np.concatenate([[1e-4] * 3, [1e-6] * 3, 1e-2 * np.maximum(np.abs(x[layout.theta]), 1e-2),
                            [1.0] * (3 * layout.n_sensors), [1e-4] * (layout.mount.stop - layout.mount.start)])
    worst = 0.0
    for j, h in enumerate(steps):
        e = np.zeros(layout.dim)
        e[j] = h
        fd = (8 * (value(x + e) - value(x - e)) - (value(x + 2 * e) - value(x - 2 * e))) / (12 * h)
        worst = max(worst, np.abs(fd - jac[:, j]).max() / np.abs(jac[:, j]).max())
    print(f"\nfilter model Jacobians vs finite differences: worst relative error {worst:.1e}")
    assert worst <= 1e-6
    from recon import integrate

    full = integrate.integrate_attitude(afm.model.body, perfect.env, t_a, afm.start(x, est.q_ref), x[layout.omega],
                                        afm.theta_full(x), t_b, rtol=1e-12)
    ts = samples.t
    s_full, s_ours = afm._state_columns(full, ts, x), afm._state_columns(sol, ts, x)
    assert np.abs(s_full - s_ours).max() <= 1e-8 * np.abs(s_ours).max()


def _nees_attitude_omega(scenario, run, smoothed, k):
    """NEES of (δφ, ω) at node k against the truth (e = estimate − truth, in the node's chart)."""
    x, cov, q_ref = run.node_states(smoothed)
    k = k % len(x)
    e = (x[k] - _true_state(scenario, run.afm.layout, run.t_nodes[k:k + 1], q_ref[k])[0])[:6]
    return e @ np.linalg.solve(cov[k, :6, :6], e)


@pytest.fixture(scope="module")
def mounted(foton_orbit):
    return Scenario(foton_orbit, duration_s=6000.0, w0_deg_s=(0.3, 0.1, -0.08), seed=21)


def test_mounting_states_make_the_filter_and_smoother_consistent(mounted):
    """Sensors really mounted by R(δ_s) M_s, δ_s ~ N(0, (0.1°)²) per axis, drawn anew in each of 20
    realisations (truth model = filter model otherwise, negligible process noise, a consistent
    prior): with ``mounting_sigma_deg`` 0.1 the filter carries δ_s as states and the mean NEES of
    (δφ, ω) — filter at the last node, smoother mid-span — is inside the 95 % χ² band; without
    them (``mounting_sigma_deg`` 0, the same data) it is far above it (measured 124 and 167: the
    attitude follows the sensors' mean mounting error, which its σ does not hold)."""
    n_real, dim = 20, 6
    lo, hi = chi2.ppf(0.025, n_real * dim) / n_real, chi2.ppf(0.975, n_real * dim) / n_real
    mean = {}
    for sigma_deg in (0.1, 0.0):
        rng = np.random.default_rng(31)
        nees_f, nees_s = [], []
        for _ in range(n_real):
            seg = _segment(mounted, mounted.measurements(rng, 0.1 * deg), mounting_sigma_deg=sigma_deg, **QUIET)
            est, layout = _user_prior(mounted, seg, rng)
            run = kalman.run_filter(seg, "f2", grid_s=200.0, start=est)
            assert layout.mounting == (sigma_deg > 0) and run.afm.layout.dim == len(est.x) + 6 * layout.mounting
            nees_f.append(_nees_attitude_omega(mounted, run, False, -1))
            kalman.run_smoother(run)
            nees_s.append(_nees_attitude_omega(mounted, run, True, len(run.t_nodes) // 2))
        mean[sigma_deg] = (np.mean(nees_f), np.mean(nees_s))
        if sigma_deg > 0:  # the product's names of the new states
            assert run.afm.layout.names()[-6:] == [f"mounting_{s}_{a}" for s in MOUNTS for a in "xyz"]
    print(f"\nmean NEES of (δφ, ω) with mounting states: filter {mean[0.1][0]:.2f}, smoother {mean[0.1][1]:.2f}; "
          f"without: {mean[0.0][0]:.1f}, {mean[0.0][1]:.1f} (band {lo:.2f}–{hi:.2f})")
    assert lo <= mean[0.1][0] <= hi and lo <= mean[0.1][1] <= hi
    assert mean[0.0][0] > hi and mean[0.0][1] > hi


def test_the_batch_start_correlates_the_estimate_with_the_mounting_states(mounted):
    """The start from the batch fit (``initial_estimate``, not inflated) against the truth over 20
    realisations with sensors really mounted by R(δ_s) M_s, δ_s ~ N(0, (0.1°)²) drawn here: the mean
    NEES of (z, δ) jointly — δ̂ = 0, the cross covariance −D P_δ with D = ∂ẑ/∂δ_true — is inside its
    95 % χ² band (measured 17.3; with the sign of the cross term reversed 1150. Leaving the cross term
    out gives 17.9 here: this mean sees its sign, not its presence)."""
    cfg = {"methods": {"lsq": {"interval_s": float(mounted.t1)}}}
    seg0 = _segment(mounted, mounted.measurements(np.random.default_rng(0)), mounting_sigma_deg=0.1, **cfg)
    model = DynamicModel.from_params(seg0.params)
    layout = kalman.FilterLayout.of(model)
    n_z = layout.theta.stop
    idx = np.r_[0:n_z, layout.mount]
    q, _ = mounted.truth.state(mounted.t)
    body = quat.rotate_inverse(q, mounted.env.at(mounted.t)[3])
    rng = np.random.default_rng(5)
    nees = []
    for _ in range(20):
        delta = rng.normal(0.0, 0.1 * deg, (len(MOUNTS), 3))
        noise = np.stack([rng.normal(0.0, SIGMA[s], (len(mounted.t), 3)) for s in MOUNTS], axis=1)
        h = np.stack([body @ (quat.to_matrix(quat.from_rotation_vector(d)) @ MOUNTS[s]) + BIAS[s]
                      for d, s in zip(delta, MOUNTS, strict=True)], axis=1) + noise
        seg = replace(seg0, meas=Measurements(mounted.t.copy(), h))
        est = kalman.initial_estimate(seg, model, layout, 0.0, prior_inflation=1.0)
        assert est is not None
        e = np.zeros(layout.dim)
        e[layout.attitude] = quat.to_rotation_vector(quat.multiply(quat.conjugate(mounted.q0), est.q_ref))
        e[layout.omega] = est.x[layout.omega] - mounted.w0
        e[layout.theta] = est.x[layout.theta] - THETA_TRUE[layout.theta_index]
        e[layout.mount] = est.x[layout.mount] - delta.ravel()
        nees.append(e[idx] @ np.linalg.solve(est.cov[np.ix_(idx, idx)], e[idx]))
    n = len(idx)
    lo, hi = chi2.ppf(0.025, 20 * n) / 20, chi2.ppf(0.975, 20 * n) / 20
    print(f"\nmean NEES of the batch start (z, δ), {n} components: {np.mean(nees):.2f} (band {lo:.2f}–{hi:.2f})")
    assert lo <= np.mean(nees) <= hi


def test_omega_dot_sigma_is_the_motion_equations_jacobian_against_finite_differences(perfect):
    """omega_dot_series with a rank-one node covariance u uᵀ is |∂ω̇/∂x · u|: compare with the central
    difference of ω̇ along the step's curves re-integrated from x ± u (each state component in turn;
    the biases and mounting states do not move ω̇); and the density-model term is the aerodynamic
    torque's part of ω̇ on the same curve."""
    from recon.estimation.kalman_products import omega_dot_series

    def motion_wdot(q, w, theta):  # ω̇ of the motion equations, one dynamics.rhs per time
        return np.array([dynamics.rhs(ti, np.concatenate([qi, wi]), theta, afm.model.body, afm.env)[4:7]
                         for ti, qi, wi in zip(t, q, w, strict=True)])

    rng = np.random.default_rng(12)
    seg = _segment(perfect, perfect.measurements(rng), mounting_sigma_deg=0.1)
    est, layout = _user_prior(perfect, seg, rng)
    est = kalman._with_mounting(est, layout, seg.sensors)
    afm = kalman.AttitudeFilterModel(DynamicModel.from_params(seg.params), perfect.env, layout, rtol=1e-12)
    x = est.x.copy()
    x[layout.attitude] = [2e-3, -1e-3, 3e-3]
    t_a, t_b = 400.0, 600.0
    t = np.linspace(t_a + 5.0, t_b, 9)

    def curve(xx):  # the step's curve as the product integrates it: back from the node t_b
        return afm._motion(afm.integrate(xx, est.q_ref, t_b, t_a), t, xx)

    def wdot(xx):
        q, w, _ = curve(xx)
        return motion_wdot(q, w, afm.theta_full(xx))

    motion = curve(x)
    scale = {"dphi": 1e-5, "omega": 1e-7, "aero": 1e-3, "gyro": 1e-3, "torque": 1e-7, "bias": 1.0, "mounting": 1e-4}
    for j, name in enumerate(layout.names()):
        u = np.zeros(layout.dim)
        u[j] = next(v for k, v in scale.items() if name.startswith(k))
        _, sig = omega_dot_series(afm, t, motion, x, np.outer(u, u))
        fd = (wdot(x + u) - wdot(x - u)) / 2.0
        assert np.max(np.abs(np.abs(fd) - sig)) <= 1e-4 * np.max(np.abs(fd)) + 1e-16, name
        if name.startswith(("bias", "mounting")):
            assert np.all(sig == 0.0), name
    # the density-model term alone (zero covariance, ε_D = 1) is |ω̇ − ω̇ without the aerodynamic torque|
    q, w, _ = motion
    theta = afm.theta_full(x)
    no_aero = np.where(np.arange(12) < 3, 0.0, theta)
    aero = np.abs(motion_wdot(q, w, theta) - motion_wdot(q, w, no_aero))
    _, sig = omega_dot_series(afm, t, motion, x, np.zeros((layout.dim, layout.dim)), drag_relative_sigma=1.0)
    np.testing.assert_allclose(sig, aero, rtol=1e-9, atol=1e-18)
    assert aero.max() > 0
