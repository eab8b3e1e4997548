"""The controlled flight (recon.simulate_control, params/controlled.yaml): its independent truth
integrator against recon.integrate.integrate_attitude with the control off (each checks the
other), the Sun ephemeris, the pointing and the slews, and what the estimators make of it — the
free-body dynamic method fails visibly (its model has no control torque), the kinematic method,
which needs no torque model, holds."""

import numpy as np
import pytest
import xarray as xr
import yaml

from recon import dynamics, frames, load_params, simulate, validation
from recon import quaternion as quat
from recon import simulate_control as sc
from recon.constants import OMEGA_EARTH_VECTOR
from recon.epochs import as_datetime64, at_seconds, julian_date
from recon.estimation import Status, lsq_dynamic, lsq_kinematic, segment
from recon.integrate import integrate_attitude
from recon.io import read_telemetry
from recon.params import ParameterError, SatelliteParams
from recon.paths import resolve

PARAMS = resolve("params/controlled.yaml")
DATA = resolve("data/controlled")
SENSORS = ["M1", "M3", "M4"]  # M2 is disturbed by onboard currents, as on Foton M-3
SLEW_SETTLE_S = 1800.0  # a slew and its settling are over within this time of the command


def _dict():
    with open(PARAMS) as f:
        return yaml.safe_load(f)


# ------------------------------------------------------------------------------ the two integrators
@pytest.fixture(scope="module")
def one_orbit():
    sim = load_params(PARAMS).simulation
    epoch = as_datetime64(sim.start)
    orbit, env = simulate.truth_environment(sim, epoch, 5400.0)
    return sim, epoch, env


@pytest.mark.parametrize("torques", ["gravity_gradient", "all"])
def test_independent_integrator_agrees_with_integrate_attitude(one_orbit, torques):
    """Control off, one orbit (5400 s) of free rotation at ~0.3 °/s: the attitude of the
    independent integrator (inertial q, total angular momentum in inertial axes) and of
    integrate_attitude (Greenwich q, body ω, recon.dynamics.rhs) agree to < 1e-6 rad and ω to
    < 1e-9 rad/s — under the gravity gradient only, and under every torque (gravity gradient,
    aerodynamic, gyrostatic k, own dipole, constant M0) with the truth parameters."""
    sim, epoch, env = one_orbit
    inertia = np.array(sim.inertia_kgm2)
    q0 = quat.normalize(np.array([0.3, -0.5, 0.2, 0.7]))
    w0 = np.deg2rad([0.3, -0.1, 0.05])
    if torques == "all":
        theta = np.concatenate([sim.p_m3, sim.k_kgm2_s, sim.m_Am2, sim.torque_Nm])
        body, kw = dynamics.RigidBody(inertia), {}
    else:
        theta = np.zeros(12)
        body = dynamics.RigidBody(inertia, dynamics.Torques(gravity_gradient=True, aerodynamic=False, gyrostatic=False,
                                                            magnetic=False, constant=False))
        kw = {"aerodynamic": False, "magnetic": False}
    ref = integrate_attitude(body, env, 0.0, q0, w0, theta, 5400.0, sensitivities=False, epoch=epoch)
    ind = sc.integrate_truth(inertia, env, epoch, 0.0, q0, w0, 5400.0, theta=theta, **kw)
    t = np.linspace(0.0, 5400.0, 1081)
    qa, wa = ref.state(t)
    qb, wb = ind.state(t)
    ang = quat.angle_between(quat.normalize(qa), qb)
    dw = np.linalg.norm(wa - wb, axis=1)
    turned = np.rad2deg(quat.angle_between(qa[0], qa[-1]))
    print(f"\n{torques}: attitude difference max {ang.max():.2e} rad, ω difference max {dw.max():.2e} rad/s "
          f"(the body turned {turned:.0f}° relative to Greenwich; {ref.nfev} and {ind.nfev} evaluations)")
    assert ang.max() < 1e-6
    assert dw.max() < 1e-9
    # and the environment torques do matter at this accuracy: switching the gravity gradient off changes ω by far more
    free = sc.integrate_truth(inertia, env, epoch, 0.0, q0, w0, 5400.0, theta=theta, gravity_gradient=False, **kw)
    assert np.linalg.norm(free.state(t)[1] - wa, axis=1).max() > 1e3 * max(dw.max(), 1e-12)


def test_sun_direction_is_the_almanac_formula_of_frames():
    epoch = np.datetime64("2007-09-14T11:00:00", "ns")
    jd0 = float(julian_date(np.asarray(epoch)))
    t = np.linspace(0.0, 30 * 86400.0, 97)
    u, _, _ = frames.sun_direction_inertial(at_seconds(t, epoch))
    assert np.abs(sc.sun_direction(t, jd0) - u).max() < 1e-9
    # 9 days before the September equinox the Sun is ≈ 3.5° north of the equator
    assert np.rad2deg(np.arcsin(u[0, 2])) == pytest.approx(3.5, abs=0.2)


def test_control_keys_are_checked():
    d = _dict()
    d["simulation"]["control"]["slews"] = [{"at_s": 5000.0, "sun_offset_deg": 90.0}, {"at_s": 4000.0, "sun_offset_deg": 0.0}]
    d["simulation"]["control"]["max_torque"] = 0.05
    with pytest.raises(ParameterError) as e:
        SatelliteParams.from_dict(d)
    text = str(e.value)
    assert "simulation.control.slews" in text and "increase" in text
    assert "simulation.control.max_torque: unknown key (did you mean 'max_torque_Nm'?)" in text
    p = load_params(PARAMS)
    assert p.simulation.control.max_torque_Nm == 0.05 and len(p.simulation.control.slews) == 2
    assert load_params(resolve("params/foton_m3.yaml")).simulation.control is None


def test_initial_attitude_is_the_target():
    p = load_params(PARAMS)
    law = sc.ControlLaw.from_params(p.simulation.control)
    q_t = sc.target_quaternion(law, as_datetime64(p.simulation.start), 0.0)
    assert quat.angle_between(q_t, np.array(p.simulation.initial_quaternion)) < 1e-5


# ------------------------------------------------------------------------------ a short controlled flight
def _short_params():
    """The controlled flight, 3 h, slews at 40 min (90° off the Sun) and 2 h 10 min (back)."""
    d = _dict()
    d["simulation"]["duration_s"] = 10800.0
    d["simulation"]["control"]["slews"] = [{"at_s": 2400.0, "sun_offset_deg": 90.0}, {"at_s": 7800.0, "sun_offset_deg": 0.0}]
    return SatelliteParams.from_dict(d)


@pytest.fixture(scope="module")
def short_flight():
    params = _short_params()
    tel, truth_ds, truth = simulate.simulate(params)
    return params, tel, truth_ds, truth


def _pointing_checks(truth_ds, slews, label):
    """x1 on the Sun (or on its commanded offset) outside the slews; each slew done within SLEW_SETTLE_S."""
    t = (truth_ds.time.values - truth_ds.time.values[0]) / np.timedelta64(1, "s")
    sun = np.rad2deg(truth_ds.sun_angle.values)
    err = np.rad2deg(truth_ds.pointing_error.values)
    command = np.rad2deg(truth_ds.sun_offset_command.values)
    settling = np.zeros(len(t), bool)
    for at, _ in slews:
        settling |= (t >= at) & (t < at + SLEW_SETTLE_S)
    steady = ~settling
    on_sun = steady & (command == 0.0)
    assert on_sun.any()
    print(f"\n{label}: x1 to the Sun outside the slews: max {sun[on_sun].max():.3f}°, RMS {validation.rms(sun[on_sun]):.3f}°; "
          f"pointing error outside the slews max {err[steady].max():.3f}°")
    assert sun[on_sun].max() < 2.0  # "within a few degrees"; the law holds ~0.3°
    assert err[steady].max() < 2.0
    for at, off in slews:
        before = sun[(t >= at - 300.0) & (t < at)]
        window = np.flatnonzero((t >= at) & (t < at + SLEW_SETTLE_S))
        away = window[np.abs(sun[window] - np.rad2deg(off)) > 1.0]
        ends = t[away[-1]] - at if len(away) else 0.0  # the last time x1 is more than 1° from the command
        after = sun[(t >= at + SLEW_SETTLE_S) & (t < at + SLEW_SETTLE_S + 600.0)]
        rate = np.rad2deg(np.linalg.norm(truth_ds.omega.values[window], axis=1)).max()
        print(f"  slew at {at:.0f} s to {np.rad2deg(off):.0f}° off the Sun: from {before.mean():.2f}° to {after.mean():.2f}°, "
              f"within 1° of the command {ends:.0f} s after it, peak |ω| {rate:.3f} °/s")
        assert abs(before.mean() - np.rad2deg(off)) > 80.0  # a large slew
        assert abs(after.mean() - np.rad2deg(off)) < 1.0
        assert 300.0 < ends < 0.9 * SLEW_SETTLE_S
        assert rate < 0.25  # the slew-rate limit (0.2 °/s) with the roll
    tau = np.abs(truth_ds.control_torque.values)
    h = np.linalg.norm(truth_ds.wheel_momentum.values, axis=1)
    print(f"  wheel torque max {tau.max():.4f} N m (limit 0.05), wheel momentum max {h.max():.1f} N m s")
    assert tau.max() <= 0.05 and tau.max() > 0.04  # the slews use the wheels to their limit
    assert h.max() < 50.0


def test_controlled_flight_points_and_slews(short_flight):
    params, tel, truth_ds, truth = short_flight
    slews = sc.ControlLaw.from_params(params.simulation.control).slews
    _pointing_checks(truth_ds, slews, "short controlled flight")
    # the roll about x1 at the commanded 0.1 °/s
    t = (truth_ds.time.values - truth_ds.time.values[0]) / np.timedelta64(1, "s")
    w = np.rad2deg(truth_ds.omega.values)
    steady = (t < 2400.0) | ((t > 2400.0 + SLEW_SETTLE_S) & (t < 7800.0))
    assert np.abs(w[steady, 0] - 0.1).max() < 0.003
    # telemetry like the other flights': continuous 12-s rate sensor, magnetometers of the file
    assert list(tel.sensor.values) == list(params.magnetometers)
    dt = np.diff(tel.time_gyro.values) / np.timedelta64(1, "s")
    assert np.all(dt == 12.0) and len(tel.time_gyro) == 900
    assert tel.gyro.attrs["units"] == "rad s-1"
    # the truth quaternion (body → Greenwich) is sign-continuous and its derivative is the Greenwich
    # kinematics of the truth ω: 2 q* ⊗ q̇ = (0, ω − R(q)ᵀ ω_E e3), q̇ by central differences (±0.05 s)
    q = truth_ds.quaternion.values
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)
    tm = t[1:-1] + 2.5  # between the samples, away from the slew commands
    qa, wa = truth.attitude.state(tm)
    qdot = (truth.attitude.state(tm + 0.05)[0] - truth.attitude.state(tm - 0.05)[0]) / 0.1
    w_rel = 2.0 * quat.multiply(quat.conjugate(qa), qdot)[:, 1:]
    expect = wa - quat.rotate_inverse(qa, OMEGA_EARTH_VECTOR)
    assert np.abs(w_rel - expect).max() < 1e-9  # rad/s; ω_E = 7.3e-5 rad/s, |ω| ≈ 1.7e-3 rad/s


def test_controlled_flight_is_deterministic(short_flight):
    params, tel, truth_ds, _ = short_flight
    tel_a, truth_a, _ = simulate.simulate(params, duration_s=1200.0)
    tel_b, truth_b, _ = simulate.simulate(params, duration_s=1200.0)
    assert np.array_equal(truth_a.quaternion.values, truth_b.quaternion.values)
    assert np.array_equal(tel_a.mag.values, tel_b.mag.values, equal_nan=True)
    assert np.array_equal(tel_a.gyro.values, tel_b.gyro.values)
    # a shorter run is the same flight to integration accuracy
    n = truth_a.sizes["time"]
    assert quat.angle_between(truth_a.quaternion.values, truth_ds.quaternion.values[:n]).max() < 1e-8


def test_dynamic_fit_fails_visibly_kinematic_holds_over_a_slew(short_flight):
    """40 min holding the 90° slew (2100–4500 s; the slew takes ~20 min of it). The dynamic
    method's interval fit (:func:`recon.estimation.lsq_dynamic.fit_interval`, the LM + GN with
    rejection of ``reconstruct``), started at the exact truth state, cannot follow the motion — its
    model has no control torque —: its status is not ok and its weighted RMS ≫ 1, reported, not
    raised. The kinematic method on the same span stays within 0.3° of the truth. (The whole
    method on 2 h: the slow test below. Shorter windows are not decisive: with its free constant
    torque M0 and gyrostatic k the model absorbs much of a slew — 1800 s from 1800 s fit ``ok`` at a
    weighted RMS of 1.4.)"""
    params, tel, truth_ds, truth = short_flight
    start = at_seconds(2100.0, as_datetime64(params.simulation.start))
    seg = segment.prepare(tel, params, start=start, duration_s=2400.0, sensors=SENSORS)
    model = lsq_dynamic.DynamicModel.from_params(params, SENSORS)
    a, b = seg.t_first, seg.t_last
    q, w = truth.attitude.state(2100.0 + a)
    fit = lsq_dynamic.fit_interval(model, seg.make_env(a, b), seg.meas.window(a, b),
                                   lsq_dynamic.InitialState(a, q, w, model.theta_prior.copy()), b, params.methods.lsq)
    wrms = float(np.sqrt(fit.sigma2))
    print(f"\nlsq_dynamic interval fit over the slew, from the truth: {fit.status}, weighted RMS {wrms:.2f} {fit.message}")
    assert not fit.ok and fit.status in (Status.BAD_FIT, Status.NOT_CONVERGED)
    assert wrms > 3.0
    kin = lsq_kinematic.reconstruct(seg)
    ang, _ = validation.errors(kin.to_dataset(), truth_ds)
    print(f"lsq_kinematic over the slew: {[str(f.status) for f in kin.fits]}, "
          f"attitude RMS {np.rad2deg(validation.rms(ang)):.3f}°")
    assert all(f.ok for f in kin.fits)
    assert np.rad2deg(validation.rms(ang)) <= 0.3


# ------------------------------------------------------------------------------ the embedded flight, 2 h with the slew
def _readable(path):
    try:
        with xr.open_dataset(path):
            return True
    except Exception:
        return False


@pytest.fixture(scope="module")
def embedded():
    """data/controlled (python -m recon.simulate controlled), or the first 11.5 h of it simulated here."""
    params = load_params(PARAMS)
    if _readable(DATA / "telemetry.nc") and _readable(DATA / "truth.nc"):
        return params, read_telemetry(DATA / "telemetry.nc", params), xr.open_dataset(DATA / "truth.nc")
    tel, truth_ds, _ = simulate.simulate(params, duration_s=41400.0)
    return params, tel, truth_ds


@pytest.mark.slow
def test_embedded_flight_points_and_slews(embedded):
    params, _, truth_ds = embedded
    t = (truth_ds.time.values - truth_ds.time.values[0]) / np.timedelta64(1, "s")
    slews = [s for s in sc.ControlLaw.from_params(params.simulation.control).slews if s[0] + 2 * SLEW_SETTLE_S < t[-1]]
    _pointing_checks(truth_ds, slews, "embedded controlled flight")


@pytest.mark.slow
def test_two_hours_with_the_slew_dynamic_fails_kinematic_holds(embedded):
    """2 h from 9.5 h (the 90° slew at 10 h, then the hold off the Sun): lsq_dynamic on its
    default intervals (6200 s, overlap 800 s: two, both holding the slew) fails visibly — no
    interval ok, each either with weighted RMS ≫ 1 or with no solution at all (the global stage
    found no candidate that fits: NaN RMS and a message saying so); lsq_kinematic holds (attitude
    RMS ≤ 0.3° against the truth)."""
    params, tel, truth_ds = embedded
    start = at_seconds(34200.0, as_datetime64(params.simulation.start))
    chain = lsq_dynamic.reconstruct(tel, params, sensors=SENSORS, start=start, duration_s=7200.0)
    wrms = [float(np.sqrt(f.sigma2)) for f in chain.fits]
    print(f"\nlsq_dynamic, 2 h with the slew: {[str(f.status) for f in chain.fits]}, weighted RMS {np.round(wrms, 2).tolist()}")
    assert not any(f.ok for f in chain.fits)
    for f, r in zip(chain.fits, wrms, strict=True):
        assert r > 3.0 or (np.isnan(r) and "no candidate" in f.message), (str(f.status), r, f.message)
    assert any(r > 3.0 for r in wrms)  # at least one interval shows the misfit itself
    prod = chain.to_dataset()
    assert np.isnan(prod.quaternion.values).all() or len(prod.status) == len(chain.fits)
    kin = lsq_kinematic.reconstruct(tel, params, sensors=SENSORS, start=start, duration_s=7200.0)
    ang, dw = validation.errors(kin.to_dataset(), truth_ds)
    print(f"lsq_kinematic, same span: {[str(f.status) for f in kin.fits]}, attitude RMS {np.rad2deg(validation.rms(ang)):.3f}° "
          f"(max {np.rad2deg(np.nanmax(ang)):.3f}°), ω RMS {validation.rms(dw):.2e} rad/s")
    assert all(f.ok for f in kin.fits)
    assert np.rad2deg(validation.rms(ang)) <= 0.3
    assert validation.rms(dw) <= 1e-4


@pytest.mark.slow
def test_kinematic_methods_across_both_slews(embedded):
    """4 h from 9.5 h, both slews (10 h and 12 h): the batch kinematic method and the kinematic
    Kalman filter and smoother within 0.3° and 1e-4 rad/s of the truth, and the rate-sensor bias
    within 3 σ of the truth — σ with the magnetometers' mounting errors as consider parameters
    (without them 2 of 4 intervals were 3.4–3.6 σ off)."""
    from recon.estimation import kf_kinematic as kk

    params, tel, truth_ds = embedded
    if truth_ds.time.size * 5.0 < 48600.0:
        pytest.skip("needs the embedded controlled flight (13.5 h)")
    start = at_seconds(34200.0, as_datetime64(params.simulation.start))
    seg = segment.prepare(tel, params, start=start, duration_s=4 * 3600.0)
    b_true = np.asarray(params.simulation.gyro.bias_rad_s)
    kin = lsq_kinematic.reconstruct(seg)
    ds = kin.to_dataset()
    ang, dw = validation.errors(ds, truth_ds)
    z = (ds.gyro_bias.values - b_true) / ds.gyro_bias_sigma.values
    print(f"\nlsq_kinematic across both slews: attitude RMS {np.rad2deg(validation.rms(ang)):.3f}°, ω RMS "
          f"{validation.rms(dw):.2e} rad/s, bias error/σ {np.round(z, 2).tolist()}")
    assert all(f.ok for f in kin.fits)
    assert np.rad2deg(validation.rms(ang)) <= 0.3 and validation.rms(dw) <= 1e-4
    assert np.all(np.abs(z) <= 3.0)
    run = kk.run_smoother(kk.run_kinematic_filter(seg))
    kds = run.to_dataset()
    for name, prod, bias, sig, node in (
            ("filter", kds.assign(quaternion=kds.filter_quaternion, omega=kds.filter_omega), kds.filter_gyro_bias,
             kds.filter_gyro_bias_sigma, -1),
            ("smoother", kds, kds.gyro_bias, kds.gyro_bias_sigma, 0)):
        ang, dw = validation.errors(prod, truth_ds)
        z = (bias.values[node] - b_true) / sig.values[node]
        print(f"kf_kinematic {name}: attitude RMS {np.rad2deg(validation.rms(ang)):.3f}°, ω RMS {validation.rms(dw):.2e} "
              f"rad/s, bias error/σ {np.round(z, 2).tolist()}, restarts {run.n_restarts}")
        assert np.rad2deg(validation.rms(ang)) <= 0.3 and validation.rms(dw) <= 1e-4
        assert np.all(np.abs(z) <= 3.0)
