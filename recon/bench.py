"""Speed benchmarks (``make bench``): each case timed against a baseline in the same process,
printing ratios — never a pass/fail test."""

from __future__ import annotations

import time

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
    with a ``simulation`` section)."""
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

    t0 = _best(lambda: run(False))
    t1 = _best(lambda: run(True))
    print(f"attitude, one 6200-s interval: state only {t0:.3f} s; with variational equations {t1:.3f} s "
          f"= {t1 / t0:.2f} × state only")
    results = {"integration_state_s": t0, "integration_s": t1}
    results.update(_bench_lsq(params, env, run(False), t0))
    ts = _best(lambda: simulate.simulate(params, duration_s=3 * 3600.0), repeat=1)
    print(f"simulator: 3 h of flight in {ts:.2f} s")
    results["simulate_3h_s"] = ts
    results.update(_bench_kalman())
    results["peak_rss_mb"] = _peak_rss_mb()
    _write(results)


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _write(results):
    import json

    from .paths import resolve

    out = resolve("reports") / "bench.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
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


def _bench_lsq(params, env, truth, t_state):
    """One 6200-s interval of batch LSQ: three sensors sampled every 5–10 s (≈ 825 times)."""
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
    return {"lsq_interval_s": tw, "lsq_global_stage_s": tg}


if __name__ == "__main__":
    main()
