"""Speed benchmarks (``make bench``): each case timed against a baseline in the same process,
printing ratios — never a pass/fail test."""

from __future__ import annotations

import time

import numpy as np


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
    _bench_lsq(params, env, run(False), t0)
    ts = _best(lambda: simulate.simulate(params, duration_s=3 * 3600.0), repeat=1)
    print(f"simulator: 3 h of flight in {ts:.2f} s")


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


if __name__ == "__main__":
    main()
