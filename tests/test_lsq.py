"""Batch least squares (recon.estimation.lsq_dynamic on the shared engine): Jacobians, honest
covariance (NEES), the global stage, outlier rejection, bad input, and the chain."""

import numpy as np
import pytest
from scipy.stats import chi2

from recon import dynamics, integrate
from recon import quaternion as quat
from recon.environment import Environment
from recon.estimation import Measurements, Status, interval_bounds
from recon.estimation.lsq_dynamic import DynamicModel, DynamicProblem, InitialState, fit_interval, global_first_stage
from recon.estimation.segment import environment_factory
from recon.orbit import gost_density_function
from recon.params import LsqSettings, SatelliteParams
from tests.conftest import EPOCH

MOUNTS = {"A": np.eye(3), "B": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])}
SIGMA = {"A": 200.0, "B": 150.0}
BIAS = {"A": np.array([800.0, -1200.0, 400.0]), "B": np.array([-450.0, 300.0, 1500.0])}
INERTIA = [3740.0, 7980.0, 7690.0]
THETA_TRUE = np.array([1.0, 0.0, 0.0, 0.6, -0.25, 0.15, 0.0, 0.0, 0.0, 3e-5, 0.0, 0.0])


def _cfg(estimate_p=(True, False, False), estimate_k=(True, True, True), estimate_m=(False, False, False),
         estimate_m0=(True, False, False), mounting_sigma_deg=0.0):
    # mounting_sigma_deg 0: the scenarios' magnetometers are mounted exactly as the file says
    return {"satellite": "test", "inertia_kgm2": INERTIA, "gyro": {"sensor_to_body": np.eye(3).tolist()},
            "magnetometers": {s: {"sensor_to_body": MOUNTS[s].tolist(), "use": True, "noise_nT": SIGMA[s],
                                  "mounting_sigma_deg": mounting_sigma_deg} for s in MOUNTS},
            "aerodynamics": {"p_m3": [1.0, 0.0, 0.0], "estimate": list(estimate_p)},
            "gyrostatic": {"k_kgm2_s": [0.0, 0.0, 0.0], "estimate": list(estimate_k)},
            "dipole": {"m_Am2": [0.0, 0.0, 0.0], "estimate": list(estimate_m)},
            "constant_torque": {"M0_Nm": [0.0, 0.0, 0.0], "estimate": list(estimate_m0)}}


def _model(**estimate):
    return DynamicModel.from_params(SatelliteParams.from_dict(_cfg(**estimate)))


def _mean_nees(scenario, model, rng, n_real, mounting_sigma_rad):
    nees = []
    for _ in range(n_real):
        meas = scenario.measurements(rng, mounting_sigma_rad)
        fit = fit_interval(model, scenario.env, meas, _near_truth(scenario, model, rng), scenario.t1)
        assert fit.ok, fit.message
        e = scenario.z_true_free(model, fit.point)
        nees.append(e @ np.linalg.solve(fit.covariance, e))
    return float(np.mean(nees))


class Scenario:
    """An interval whose truth model *is* the estimation model: same orbit, GOST, IGRF, torques."""

    def __init__(self, orbit, duration_s=1800.0, w0_deg_s=(0.3, 0.1, -0.08), seed=1):
        rng = np.random.default_rng(seed)
        self.t1 = duration_s
        self.env = Environment.from_orbit(orbit, 0.0, duration_s, density=gost_density_function(EPOCH, (-100, duration_s + 100)))
        self.body = dynamics.RigidBody(INERTIA)
        self.q0 = quat.normalize(np.array([0.5, 0.5, -0.5, 0.5]))
        self.w0 = np.deg2rad(np.asarray(w0_deg_s, float))
        self.truth = integrate.integrate_attitude(self.body, self.env, 0.0, self.q0, self.w0, THETA_TRUE, duration_s,
                                                  sensitivities=False)
        t = np.cumsum(rng.uniform(5.0, 10.0, int(duration_s / 5) + 5))
        self.t = t[t < duration_s - 1.0]
        q, _ = self.truth.state(self.t)
        b = quat.rotate_inverse(q, self.env.at(self.t)[3])
        self.clean = np.stack([b @ MOUNTS[s] + BIAS[s] for s in MOUNTS], axis=1)  # v_sensor = Mᵀ v_body

    def measurements(self, rng, mounting_sigma_rad=0.0):
        """Noisy readings; with ``mounting_sigma_rad`` each sensor is really mounted by R(δ_s) M_s,
        δ_s ~ N(0, σ² I) drawn anew (the readings of the truth body field, v_sensor = (R(δ) M)ᵀ v_body)."""
        noise = np.stack([rng.normal(0.0, SIGMA[s], (len(self.t), 3)) for s in MOUNTS], axis=1)
        if mounting_sigma_rad == 0.0:
            return Measurements(self.t.copy(), self.clean + noise)
        q, _ = self.truth.state(self.t)
        b = quat.rotate_inverse(q, self.env.at(self.t)[3])
        turned = []
        for s in MOUNTS:
            r_delta = quat.to_matrix(quat.from_rotation_vector(rng.normal(0.0, mounting_sigma_rad, 3)))
            turned.append(b @ (r_delta @ MOUNTS[s]) + BIAS[s])
        return Measurements(self.t.copy(), np.stack(turned, axis=1) + noise)

    def z_true_free(self, model, guess):
        """Truth z relative to the estimate's reference attitude (δφ in the body frame)."""
        dq = quat.multiply(quat.conjugate(guess.q0), self.q0)
        z = np.concatenate([quat.to_rotation_vector(dq), self.w0, THETA_TRUE])
        est = np.concatenate([np.zeros(3), guess.w0, guess.theta])
        return (z - est)[model.free]


@pytest.fixture(scope="module")
def scenario(foton_orbit):
    return Scenario(foton_orbit)


def _near_truth(sc, model, rng, angle_deg=2.0, rate_deg_s=0.01):
    q = quat.multiply(sc.q0, quat.from_rotation_vector(np.deg2rad(angle_deg) * rng.normal(size=3) / np.sqrt(3)))
    return InitialState(0.0, q, sc.w0 + np.deg2rad(rate_deg_s) * rng.normal(size=3), model.theta_prior.copy())


def test_vectorised_rotation_and_jacobian_equal_the_compiled_kernels():
    """The array forms used by the measurement model equal the compiled ones of the dynamics."""
    rng = np.random.default_rng(0)
    q, u = rng.normal(size=(5, 4)), rng.normal(size=(5, 3))
    body, jac, xi = dynamics.to_body(q, u), dynamics.to_body_jacobian(q, u), dynamics.xi(q)
    assert body.shape == (5, 3) and jac.shape == (5, 3, 4) and xi.shape == (5, 4, 3)
    for i in range(5):
        assert np.allclose(body[i], dynamics._to_body(q[i], u[i]), atol=1e-12)
        assert np.allclose(jac[i], dynamics._to_body_jacobian(q[i], u[i]), atol=1e-12)
        assert np.allclose(xi[i] @ u[i], quat.multiply(q[i], np.concatenate([[0.0], u[i]])), atol=1e-12)
        assert np.allclose(dynamics.skew(u[i]) @ q[i, 1:], np.cross(u[i], q[i, 1:]), atol=1e-12)


def test_selected_sensitivity_columns_equal_the_full_ones(scenario):
    free = _model().free
    full = integrate.integrate_attitude(scenario.body, scenario.env, 0.0, scenario.q0, scenario.w0, THETA_TRUE, 900.0)
    part = integrate.integrate_attitude(scenario.body, scenario.env, 0.0, scenario.q0, scenario.w0, THETA_TRUE, 900.0,
                                        columns=free)
    t = np.linspace(0.0, 900.0, 7)
    assert np.allclose(part.sensitivity(t)[..., free], full.sensitivity(t)[..., free], rtol=1e-6, atol=1e-9)
    assert np.all(part.sensitivity(t)[..., ~free] == 0.0)


def test_centred_residual_jacobian_against_finite_differences(scenario):
    """J of Φ's centred residuals (bias eliminated) against central differences in z."""
    model = _model()
    meas = scenario.measurements(np.random.default_rng(3)).window(0.0, 900.0)
    guess = _near_truth(scenario, model, np.random.default_rng(4))
    problem = DynamicProblem(model, scenario.env, 0.0, 900.0, rtol=1e-11)
    ev = problem.evaluate(guess, meas, model.free)
    jr = ev.jac
    scale = np.array([1e-5] * 3 + [1e-7] * 3 + [1e-3] * 3 + [1e-3] * 3 + [1e-2] * 3 + [1e-7] * 3)[model.free]
    for j in range(int(model.free.sum())):
        dz = np.zeros(int(model.free.sum()))
        dz[j] = scale[j]
        dz_full = np.zeros(integrate.N_Z)
        dz_full[model.free] = dz
        rp = problem.evaluate(guess.updated(dz_full), meas, model.free).r
        rm = problem.evaluate(guess.updated(-dz_full), meas, model.free).r
        fd = (rp - rm) / (2 * scale[j])
        assert np.max(np.abs(fd - jr[:, j])) <= 1e-4 * np.max(np.abs(jr[:, j])), integrate.Z_NAMES[np.flatnonzero(model.free)[j]]


def test_omega_dot_sigma_is_the_motion_equations_jacobian_against_finite_differences(scenario):
    """omega_dot_sigma with a rank-one covariance u uᵀ is |∂ω̇/∂z · u|: compare with the central
    difference of ω̇ along solutions re-integrated from z ± ε u (every free component in turn); and
    the density-model term is the aerodynamic torque's part of ω̇."""
    import dataclasses

    from recon.estimation.lsq_dynamic import omega_dot, omega_dot_and_sigma

    def omega_dot_sigma(*args, **kw):  # the σ of omega_dot_and_sigma
        return omega_dot_and_sigma(*args, **kw)[1]

    model = _model()
    guess = _near_truth(scenario, model, np.random.default_rng(4))
    t = np.linspace(50.0, 850.0, 9)

    def solved(point):
        return integrate.integrate_attitude(model.body, scenario.env, 0.0, point.q0, point.w0, point.theta, 900.0,
                                            sensitivities=True, rtol=1e-11)

    class _Fit:  # what omega_dot and omega_dot_and_sigma read of a fit
        def __init__(self, point, cov=None):
            self.point, self.solution, self.free, self.covariance = point, solved(point), model.free, cov

        def state(self, ts):
            return self.solution.state(ts)

    n = int(model.free.sum())
    scale = np.array([1e-5] * 3 + [1e-7] * 3 + [1e-3] * 3 + [1e-3] * 3 + [1e-2] * 3 + [1e-7] * 3)[model.free]
    for j in range(n):
        u = np.zeros(n)
        u[j] = scale[j]
        dz = np.zeros(integrate.N_Z)
        dz[model.free] = u
        sig = omega_dot_sigma(model, _Fit(guess, np.outer(u, u)), scenario.env, t)
        fd = (omega_dot(model, _Fit(guess.updated(dz)), scenario.env, t)
              - omega_dot(model, _Fit(guess.updated(-dz)), scenario.env, t)) / 2.0
        name = integrate.Z_NAMES[np.flatnonzero(model.free)[j]]
        assert np.max(np.abs(np.abs(fd) - sig)) <= 1e-4 * np.max(np.abs(fd)) + 1e-16, name
    # the density-model term alone (zero covariance, ε_D = 1) is |ω̇ − ω̇ without the aerodynamic torque|
    fit = _Fit(guess, np.zeros((n, n)))
    no_aero = _Fit(dataclasses.replace(guess, theta=np.where(np.arange(12) < 3, 0.0, guess.theta)))
    no_aero.solution = fit.solution  # the same curve, ω̇ without M_a
    aero = np.abs(omega_dot(model, fit, scenario.env, t) - omega_dot(model, no_aero, scenario.env, t))
    assert np.allclose(omega_dot_sigma(model, fit, scenario.env, t, drag_relative_sigma=1.0), aero, rtol=1e-9, atol=1e-18)
    assert aero.max() > 0


def test_bias_is_the_residual_mean_and_recovered(scenario):
    model = _model()
    meas = scenario.measurements(np.random.default_rng(5))
    fit = fit_interval(model, scenario.env, meas, _near_truth(scenario, model, np.random.default_rng(6)), scenario.t1)
    assert fit.ok, fit.message
    for k, s in enumerate(MOUNTS):
        assert np.all(np.abs(fit.bias_nT[k] - BIAS[s]) < 5.0 * SIGMA[s] / np.sqrt(len(scenario.t)) + 20.0)
    # residuals are centred per sensor axis: what (2) eliminates
    assert abs(np.sqrt(fit.sigma2) - 1.0) < 0.05


@pytest.fixture(scope="module")
def long_scenario(foton_orbit):
    return Scenario(foton_orbit, duration_s=6200.0)


def test_nees_is_consistent_with_the_formal_covariance(long_scenario):
    """≥ 20 noise realisations on a default-length (6200 s) interval, truth model = estimation
    model: mean NEES inside the 95 % χ² bounds. (On 1800 s, where p1 is known to only ~70 %,
    the linearised covariance is too small: mean NEES ≈ 18–21 for 11 parameters.)"""
    model = _model()
    n = int(model.free.sum())
    nees = _mean_nees(long_scenario, model, np.random.default_rng(2024), 20, 0.0)
    lo, hi = chi2.ppf(0.025, 20 * n) / 20, chi2.ppf(0.975, 20 * n) / 20
    assert lo <= nees <= hi, (nees, lo, hi)


def test_mounting_errors_are_covered_by_the_consider_covariance(long_scenario):
    """Sensors really mounted by R(δ_s) M_s, δ_s ~ N(0, (0.1°)²) per axis, drawn anew in each of 20
    realisations: with ``mounting_sigma_deg`` 0.1 the covariance (formal + mounting consider,
    lsq_dynamic.with_mounting_consider) gives a mean NEES inside the 95 % χ² bounds; the formal
    covariance alone (``mounting_sigma_deg`` 0) is too small (mean NEES above the bound)."""
    sig = np.deg2rad(0.1)
    considered = DynamicModel.from_params(SatelliteParams.from_dict(_cfg(mounting_sigma_deg=0.1)))
    n = int(considered.free.sum())
    lo, hi = chi2.ppf(0.025, 20 * n) / 20, chi2.ppf(0.975, 20 * n) / 20
    nees = _mean_nees(long_scenario, considered, np.random.default_rng(7), 20, sig)
    assert lo <= nees <= hi, (nees, lo, hi)
    nees_formal = _mean_nees(long_scenario, _model(), np.random.default_rng(7), 20, sig)
    assert nees_formal > hi, (nees_formal, hi)


def test_global_stage_needs_no_prior_knowledge(foton_orbit):
    """From data alone (no initial attitude or rate given) the global stage lands in the basin
    of the true solution, for a slow and a fast rotation."""
    for w0, seed in (((0.05, 0.03, -0.02), 11), ((1.1, 0.08, -0.07), 12)):
        sc = Scenario(foton_orbit, duration_s=3000.0, w0_deg_s=w0, seed=seed)
        model = _model()
        meas = sc.measurements(np.random.default_rng(seed))
        guess, msg = global_first_stage(model, sc.env, meas, 0.0, sc.t1)
        assert guess is not None, msg
        fit = fit_interval(model, sc.env, meas, guess, sc.t1)
        assert fit.ok, fit.message
        q, w = fit.solution.state(sc.t)
        qt, wt = sc.truth.state(sc.t)
        assert np.rad2deg(quat.angle_between(quat.normalize(q), qt)).max() < 0.2
        assert np.abs(w - wt).max() < 2e-5


def test_outliers_are_rejected_and_counted(scenario):
    model = _model()
    rng = np.random.default_rng(8)
    meas = scenario.measurements(rng)
    spikes = rng.choice(len(meas.t_s), 6, replace=False)
    meas.h_nT[spikes, 0, 1] += 8000.0
    fit = fit_interval(model, scenario.env, meas, _near_truth(scenario, model, rng), scenario.t1)
    assert fit.ok
    assert np.all(fit.rejected[spikes, 0])
    assert 6 <= fit.n_rejected <= 12  # the spikes, and at most a few 4-σ noise samples
    assert abs(np.sqrt(fit.sigma2) - 1.0) < 0.05


def test_bad_intervals_get_a_status_not_an_answer(scenario, foton_orbit):
    model = _model()
    rng = np.random.default_rng(9)
    meas = scenario.measurements(rng)
    guess = _near_truth(scenario, model, rng)
    # a gap over most of the interval
    gappy = Measurements(meas.t_s.copy(), meas.h_nT.copy())
    gappy.h_nT[(meas.t_s > 120.0)] = np.nan
    assert fit_interval(model, scenario.env, gappy, guess, scenario.t1).status == Status.TOO_FEW_SAMPLES
    # wrong model: a sensor whose mounting is 90° off cannot be fitted
    cfg = _cfg()
    cfg["magnetometers"]["B"]["sensor_to_body"] = np.eye(3).tolist()
    fit = fit_interval(DynamicModel.from_params(SatelliteParams.from_dict(cfg)), scenario.env, meas, guess, scenario.t1)
    assert fit.status in (Status.BAD_FIT, Status.NOT_CONVERGED)
    # no rotation, no orbit motion to speak of: all torque parameters from 2 minutes of data
    still = Scenario(foton_orbit, duration_s=240.0, w0_deg_s=(0.0, 0.0, 0.0), seed=3)
    cfg = _cfg(estimate_p=(True, True, True), estimate_m=(True, True, True), estimate_m0=(True, True, True))
    m2 = DynamicModel.from_params(SatelliteParams.from_dict(cfg))
    fit = fit_interval(m2, still.env, still.measurements(rng), InitialState(0.0, still.q0, still.w0, m2.theta_prior.copy()),
                       still.t1, LsqSettings(min_samples=20))
    assert fit.status == Status.UNOBSERVABLE, (fit.status, fit.condition)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="not in the parameter file"):
        DynamicModel.from_params(SatelliteParams.from_dict(_cfg()), ["Z9"])
    with pytest.raises(ValueError, match="overlap"):
        interval_bounds(0.0, 1e4, 800.0, 800.0)


def test_interval_chain_covers_the_span():
    b = interval_bounds(0.0, 60200.0, 6200.0, 800.0)
    assert len(b) == 11 and b[0] == (0.0, 6200.0) and b[-1][1] == 60200.0
    assert all(abs((b[k][1] - b[k + 1][0]) - 800.0) < 1e-9 for k in range(10))
    b = interval_bounds(0.0, 20000.0, 6200.0, 800.0)
    assert b[-1] == (13800.0, 20000.0) and all(hi - lo == 6200.0 for lo, hi in b)


def test_estimator_atmosphere_choice(foton_orbit):
    t_span = (0.0, 600.0)
    envs = {}
    for name in ("GOST R 25645.166-2004", "NRLMSIS 2.1"):
        params = SatelliteParams.from_dict({**_cfg(), "atmosphere": {"model": name}})
        envs[name] = environment_factory(params, foton_orbit, EPOCH, t_span)(0.0, 600.0)
    rho_g, rho_m = (envs[n].at(300.0)[2] for n in envs)
    assert 1e-12 < rho_g < 1e-10 and 1e-12 < rho_m < 1e-10 and rho_g != rho_m
    with pytest.raises(ValueError, match="atmosphere.model"):
        environment_factory(SatelliteParams.from_dict({**_cfg(), "atmosphere": {"model": "Jacchia"}}), foton_orbit, EPOCH, t_span)


def test_short_intervals_converge_on_clean_data():
    """Issue 10: every interval length a user may choose converges. On 1800-s intervals of the
    slow M-3 start the torque parameters are undetermined (condition 1e10 without their prior, σ(m)
    ≈ 200 A m²): the fits crawled along that valley and every interval ended ``not_converged``.
    With the prior on θ (``…_sigma…`` keys) and the stall rule of the engine they converge, and the
    attitude they give lies within its (large, ~1°) formal σ of the truth — simulated by
    recon.simulate, not by the estimator's scenario code."""
    from recon import load_params, simulate, validation
    from recon.estimation import lsq_dynamic
    from recon.paths import resolve

    params = load_params(resolve("params/foton_m3.yaml"))
    tel, truth, _ = simulate.simulate(params, duration_s=4000.0)
    chain = lsq_dynamic.reconstruct(tel, params, sensors=["M1", "M3", "M4"], interval_s=1800.0, overlap_s=450.0)
    assert [str(f.status) for f in chain.fits] == ["ok"] * len(chain.fits), [f.message for f in chain.fits]
    ds = chain.to_dataset()
    ang, _ = validation.errors(ds, truth)
    sig = np.linalg.norm(ds.attitude_sigma.values, axis=1)
    assert np.all(np.isfinite(ang)) and np.all(ang <= 3.0 * sig + np.deg2rad(0.1))


def test_theta_prior_rows_and_no_prior():
    """The prior's pseudo-residuals (θ − θ_p)/σ of the free θ only; σ = inf (``null``) adds none."""
    free = np.zeros(18, bool)
    free[[0, 1, 2, 3, 4, 5, 6, 15]] = True  # δφ, ω0, p1 and M0_1
    sig = np.full(12, np.inf)
    sig[0], sig[9] = 2.0, 1e-3
    model = DynamicModel(None, None, np.zeros(12), free, sig)
    theta = np.zeros(12)
    theta[0], theta[9], theta[1] = 1.0, 2e-3, 7.0
    r, j = model.prior_rows(theta, free)
    assert np.allclose(r, [0.5, 2.0])
    assert j.shape == (2, 8) and j[0, 6] == 0.5 and j[1, 7] == 1e3 and np.count_nonzero(j) == 2
    r0, j0 = DynamicModel(None, None, np.zeros(12), free, None).prior_rows(theta, free)
    assert r0.shape == (0,) and j0.shape == (0, 8)
