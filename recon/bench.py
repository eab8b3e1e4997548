"""Speed benchmarks (``make bench``): each case timed against a baseline in the same process,
printing ratios — never a pass/fail test."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

__all__ = ["main"]


def _best(fn, repeat=3):
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return min(out)


def main(params="params/foton_m3.yaml"):
    """Run the benchmarks on the flight of ``params`` (a path or a :class:`recon.params.SatelliteParams`
    with a ``simulation`` section).

    Keys of ``reports/bench.json`` (seconds, best of several runs unless said): ``integration_state_s``
    and ``integration_s`` — one 6200-s attitude integration without and with the variational
    equations (compiled DOP853, :mod:`recon.dop853`); ``solve_ivp_integration_s`` — the latter by
    scipy's ``solve_ivp`` DOP853 over the same compiled right-hand side (``method="scipy"``);
    ``lsq_interval_s`` — one 6200-s ``lsq_dynamic`` interval from the previous solution;
    ``lsq_global_stage_s``; ``naive_interval_s`` — the same interval fitted the plain way (scipy
    ``least_squares`` with a finite-difference Jacobian over ``solve_ivp`` DOP853 of a numpy
    right-hand side; one run), stopped after ``NAIVE_CAP_S`` = 600 s, in which case
    ``naive_interval_capped`` is true and the figure a lower bound; ``simulate_3h_s``,
    ``kf_rts_16h_s``, ``kf_rts_flight_s`` (``BENCH_FLIGHT=1``); ``flight_s_1_worker`` and
    ``flight_s_2_workers`` — the whole embedded M-3 flight's batch LSQ on a local dask cluster of 1
    and 2 workers (:func:`_bench_flight`), with ``flight_parallel_efficiency`` = t1 / (2 t2),
    ``flight_prepare_s`` (the serial set-up before it) and ``flight_peak_rss_worker_mb``; and
    ``peak_rss_mb`` (this process).
    """
    from . import dynamics, environment, geopotential, integrate, orbit, simulate
    from . import quaternion as quat
    from .params import load_params

    params = load_params(params)
    sim = params.simulation
    epoch = np.datetime64(sim.start, "ns")
    tle = orbit.TLEOrbit(*sim.tle, epoch)
    r = tle.state(0.0)[0]
    f = geopotential.egm2008(16)
    geopotential._accel(r, f.c, f.s, f.gm, f.radius, 16)
    base = _best(lambda: [geopotential._accel(r, f.c, f.s, f.gm, f.radius, 2) for _ in range(10000)]) / 1e4
    g16 = _best(lambda: [geopotential._accel(r, f.c, f.s, f.gm, f.radius, 16) for _ in range(10000)]) / 1e4
    print(f"geopotential 16x16: {g16 * 1e6:.2f} µs/call = {g16 / base:.2f} × the 2x2 baseline")
    env = environment.Environment.from_orbit(tle, 0.0, 6200.0, density=orbit.gost_density_function(epoch, (0, 6200.0)))
    body = dynamics.RigidBody(params.inertia())
    theta = np.concatenate([sim.p_m3, sim.k_kgm2_s, sim.m_Am2, sim.torque_Nm])
    q0, w0 = quat.normalize(sim.initial_quaternion), np.deg2rad([0.3, 0.1, -0.05])

    def run(sens):
        return integrate.integrate_attitude(body, env, 0.0, q0, w0, theta, 6200.0, sensitivities=sens)

    t0 = _best(lambda: run(False), repeat=5)
    t1 = _best(lambda: run(True), repeat=5)
    # the same problem by scipy's solve_ivp DOP853 over the same compiled right-hand side
    ts = _best(lambda: integrate.integrate_attitude(body, env, 0.0, q0, w0, theta, 6200.0, method="scipy"))
    print(f"attitude, one 6200-s interval: state only {t0 * 1e3:.1f} ms; with variational equations {t1 * 1e3:.1f} ms "
          f"= {t1 / t0:.2f} × state only; scipy solve_ivp DOP853 (same rhs) {ts * 1e3:.0f} ms = {ts / t1:.0f} × ours")
    results = {"integration_state_s": t0, "integration_s": t1, "solve_ivp_integration_s": ts}
    results.update(_bench_lsq(params, env, run(False), t0))
    ts = _best(lambda: simulate.simulate(params, duration_s=3 * 3600.0), repeat=1)
    print(f"simulator: 3 h of flight in {ts:.2f} s")
    results["simulate_3h_s"] = ts
    results.update(_bench_kalman())
    results.update(_bench_flight())
    results["peak_rss_mb"] = _peak_rss_mb()
    _write(results)


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _write(results):
    import json

    from .io import atomic_path
    from .paths import resolve

    out = resolve("reports") / "bench.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:  # an interrupted bench never leaves half a file
        Path(tmp).write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    print(f"→ {out}")


def _bench_kalman():
    """f2 (200 s) filter + RTS smoother over the Fig. 1 span (16.7 h) of the embedded Foton M-3 flight,
    from no prior knowledge; with BENCH_FLIGHT=1 also over the whole flight (≈ 20 min)."""
    import os

    from .estimation import kalman, prepare
    from .paths import resolve

    tel = resolve("data/foton_m3/telemetry.nc")
    if not tel.exists():
        print("Kalman filter: no embedded data (make data), skipped")
        return {}
    out = {}
    # numba compiles (or loads from its cache) the filter path's kernels at their first call in a
    # process — seconds, once, not the filter's cost: a short run first
    warm = prepare(tel, "params/foton_m3.yaml", sensors=["M1", "M3", "M4"], duration_s=7200.0)
    kalman.run_smoother(kalman.run_filter(warm, "f2", grid_s=200.0))
    spans = [("kf_rts_16h_s", 60200.0)] + ([("kf_rts_flight_s", None)] if os.environ.get("BENCH_FLIGHT") else [])
    for key, dur in spans:
        seg = prepare(tel, "params/foton_m3.yaml", sensors=["M1", "M3", "M4"], duration_s=dur)
        tic = time.perf_counter()
        run = kalman.run_filter(seg, "f2", grid_s=200.0)
        t_f = time.perf_counter() - tic
        kalman.run_smoother(run)
        out[key] = time.perf_counter() - tic
        print(f"Kalman f2 (200 s) + RTS over {seg.t_last - seg.t_first:.0f} s: {out[key]:.1f} s "
              f"(filter {t_f:.1f} s incl. the batch start, smoother {out[key] - t_f:.1f} s; {len(run.steps)} steps; "
              f"peak RSS so far {_peak_rss_mb():.0f} MB)")
    return out


def _bench_flight():
    """The whole embedded Foton M-3 flight's batch LSQ (``lsq_dynamic.reconstruct``, sensors M1, M3,
    M4, ≈ 190 intervals in segments of ``methods.lsq.segment_intervals``) on a local dask cluster of
    1, then 2 worker processes (:mod:`recon.estimation.parallel`): the TLE arcs and the segments,
    from the prepared telemetry (``prepare`` timed apart: serial, the same for both), the workers
    started and loaded first (as they are while a notebook prepares). One run each."""
    from .estimation import lsq_dynamic, parallel, prepare
    from .paths import resolve

    tel = resolve("data/foton_m3/telemetry.nc")
    if not tel.exists():
        print("whole flight: no embedded data (make data), skipped")
        return {}
    from distributed import wait

    out, rss = {}, []
    for n, key in ((1, "flight_s_1_worker"), (2, "flight_s_2_workers")):
        tic = time.perf_counter()
        seg = prepare(tel, "params/foton_m3.yaml", sensors=["M1", "M3", "M4"])  # afresh: no arc built yet
        out.setdefault("flight_prepare_s", time.perf_counter() - tic)  # the first: the file not yet cached
        client = parallel.client(n_workers=n)
        try:
            wait(parallel.preload(client))
            tic = time.perf_counter()
            chain = lsq_dynamic.reconstruct(seg, client=client)
            out[key] = time.perf_counter() - tic
            rss += list(client.run(_peak_rss_mb).values())
        finally:
            client.close()
        print(f"whole M-3 flight, batch LSQ on {n} worker{'s' if n > 1 else ''}: {out[key]:.1f} s "
              f"({len(chain.fits)} intervals in {len(chain.segments)} segments, {sum(not f.ok for f in chain.fits)} failed; "
              f"prepare {out['flight_prepare_s']:.1f} s before it)")
    out["flight_parallel_efficiency"] = out["flight_s_1_worker"] / (2.0 * out["flight_s_2_workers"])
    out["flight_peak_rss_worker_mb"] = max(rss)
    print(f"parallel efficiency t1 / (2 t2) = {out['flight_parallel_efficiency']:.2f} (target ≥ 0.8); "
          f"2 workers = {out['flight_s_1_worker'] / out['flight_s_2_workers']:.2f} × 1 worker; "
          f"peak RSS of a worker {out['flight_peak_rss_worker_mb']:.0f} MB")
    return out


def _bench_lsq(params, env, truth, t_state):
    """One 6200-s interval of batch LSQ: three sensors sampled every 5–10 s (≈ 825 times); ours, then
    the naive baseline (:func:`_naive_interval`) on the same data and start."""
    from . import quaternion as quat
    from .estimation import Measurements
    from .estimation.lsq_dynamic import DynamicModel, InitialState, fit_interval, global_first_stage

    rng = np.random.default_rng(1)
    model = DynamicModel.from_params(params, ["M1", "M3", "M4"])
    settings = params.methods.lsq
    t = np.cumsum(rng.uniform(5.0, 10.0, 1300))
    t = t[t < 6199.0]
    q, _ = truth.state(t)
    b = quat.rotate_inverse(q, env.at(t)[3])
    h = np.einsum("sji,nj->nsi", model.sensors.mounts, b) + rng.normal(0.0, 200.0, (len(t), 3, 3))
    meas = Measurements(t, h)
    q0, w0 = truth.state(0.0)
    warm = InitialState(0.0, quat.multiply(q0, quat.from_rotation_vector(np.deg2rad([0.3, -0.2, 0.2]))), w0 + 2e-5,
                        model.theta_prior.copy())
    tw = _best(lambda: fit_interval(model, env, meas, warm, 6200.0, settings))
    tg = _best(lambda: global_first_stage(model, env, meas, 0.0, 6200.0, settings), repeat=1)
    print(f"batch LSQ, one 6200-s interval (3 sensors, {len(t)} samples): {tw:.2f} s from the previous interval's "
          f"solution = {tw / t_state:.1f} × one state integration (target ≤ 1 s); global stage from nothing {tg:.2f} s")
    out = {"lsq_interval_s": tw, "lsq_global_stage_s": tg}
    tn, capped, n_res, fit = _naive_interval(model, env, meas, warm, 6200.0, settings.rtol)
    ours = fit_interval(model, env, meas, warm, 6200.0, settings)
    d_att = np.rad2deg(quat.angle_between(fit(t), ours.solution.state(t)[0]).max())
    print(f"naive baseline (scipy least_squares, finite-difference Jacobian, solve_ivp DOP853 over a numpy rhs), same "
          f"interval: {'≥ ' if capped else ''}{tn:.1f} s ({n_res} residual evaluations"
          f"{', stopped at the time cap: a lower bound' if capped else ''}) = "
          f"{'≥ ' if capped else ''}{tn / tw:.0f} × lsq_interval_s; its attitude differs from ours by ≤ {d_att:.1e}°")
    out.update({"naive_interval_s": tn, "naive_interval_capped": capped})
    return out


#: Wall-time cap [s] of the naive baseline; beyond it the fit stops and its time is a lower bound.
NAIVE_CAP_S = 600.0


def _numpy_rhs(t, y, theta, inertia, gm, env):
    """The attitude equations of :mod:`recon.dynamics` (every torque on) in plain numpy: the
    right-hand side a user would write, without numba."""
    from .constants import OMEGA_EARTH_VECTOR
    from .dynamics import NORM_GAIN, to_body, xi

    r_g, v_g, rho, b_g = env.at(t)
    q, w = y[:4], y[4:7]
    rb, vb, bb = to_body(q, r_g), to_body(q, v_g), to_body(q, b_g * 1e-9)
    torque = (3.0 * gm / np.linalg.norm(r_g) ** 5 * np.cross(rb, inertia * rb)
              + rho * np.linalg.norm(v_g) * np.cross(vb, theta[0:3]) + np.cross(theta[6:9], bb) + theta[9:12])
    wdot = (torque - np.cross(w, inertia * w + theta[3:6])) / inertia
    qdot = 0.5 * xi(q) @ (w - to_body(q, OMEGA_EARTH_VECTOR)) + NORM_GAIN * (1.0 - q @ q) * q
    return np.concatenate([qdot, wdot])


def _naive_interval(model, env, meas, guess, t1, rtol):
    """Φ (2) on one interval the plain way: scipy ``least_squares`` (trf, 2-point finite-difference
    Jacobian) of the bias-centred residuals over z_free, each residual one ``solve_ivp`` DOP853
    (dense output at the samples, same tolerances as ours) of :func:`_numpy_rhs`. Stops after
    ``NAIVE_CAP_S`` seconds (then the time returned is a lower bound). Returns (seconds, capped,
    residual evaluations, q(t) of the result)."""
    from scipy.integrate import solve_ivp
    from scipy.optimize import least_squares

    from .estimation.sensors import centred_residuals, field_in_sensors
    from .integrate import N_Z

    inertia, gm = model.body.inertia_kgm2, model.body.gm
    atol = np.array([1e-13] * 4 + [1e-15] * 3)
    b_g = env.at(meas.t_s)[3]
    tic = time.perf_counter()
    count = [0]

    class _Cap(Exception):
        pass

    def motion(zf):
        z = np.zeros(N_Z)
        z[model.free] = zf
        p = guess.updated(z)
        sol = solve_ivp(_numpy_rhs, (p.t0, t1), np.concatenate([p.q0, p.w0]), method="DOP853", rtol=rtol, atol=atol,
                        dense_output=True, args=(p.theta, inertia, gm, env))
        return lambda t: sol.sol(t)[0:4].T

    def residual(zf):
        if time.perf_counter() - tic > NAIVE_CAP_S:
            raise _Cap
        count[0] += 1
        h = field_in_sensors(model.sensors, motion(zf)(meas.t_s), b_g)
        return centred_residuals(model.sensors, meas, h)[0]

    best = [np.zeros(int(model.free.sum()))]
    try:
        best[0] = least_squares(residual, best[0], x_scale="jac").x
        capped = False
    except _Cap:
        capped = True
    return time.perf_counter() - tic, capped, count[0], motion(best[0])


if __name__ == "__main__":
    main()
