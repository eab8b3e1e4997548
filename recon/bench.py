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


def main():
    import yaml

    from . import dynamics, environment, geopotential, integrate, orbit, simulate
    from . import quaternion as quat
    from .paths import resolve

    cfg = yaml.safe_load(resolve("params/foton_m3.yaml").read_text())
    sim = cfg["simulation"]
    epoch = np.datetime64(sim["start"], "ns")
    tle = orbit.TLEOrbit(*sim["tle"], epoch)
    r = tle.state(0.0)[0]
    f = geopotential.egm2008(16)
    geopotential._accel(r, f.c, f.s, f.gm, f.radius, 16)
    base = _best(lambda: [geopotential._accel(r, f.c, f.s, f.gm, f.radius, 2) for _ in range(10000)]) / 1e4
    g16 = _best(lambda: [geopotential._accel(r, f.c, f.s, f.gm, f.radius, 16) for _ in range(10000)]) / 1e4
    print(f"geopotential 16x16: {g16 * 1e6:.2f} µs/call = {g16 / base:.2f} × the 2x2 baseline")
    env = environment.Environment.from_orbit(tle, 0.0, 6200.0, density=orbit.gost_density_function(epoch, (0, 6200.0)))
    body = dynamics.RigidBody(cfg["inertia_kgm2"])
    theta = np.concatenate([sim["p_m3"], sim["k_kgm2_s"], sim["m_Am2"], sim["torque_Nm"]])
    q0, w0 = quat.normalize(sim["initial_quaternion"]), np.deg2rad([0.3, 0.1, -0.05])

    def run(sens):
        return integrate.integrate_attitude(body, env, 0.0, q0, w0, theta, 6200.0, sensitivities=sens)

    t0 = _best(lambda: run(False))
    t1 = _best(lambda: run(True))
    print(f"attitude, one 6200-s interval: state only {t0:.3f} s; with variational equations {t1:.3f} s = {t1 / t0:.2f} × state only")
    _bench_lsq(cfg, env, run(False), t0)
    ts = _best(lambda: simulate.simulate(resolve("params/foton_m3.yaml"), duration_s=3 * 3600.0), repeat=1)
    print(f"simulator: 3 h of flight in {ts:.2f} s")


def _bench_lsq(cfg, env, truth, t_state):
    """One 6200-s interval of batch LSQ: three sensors sampled every 5–10 s (≈ 825 times)."""
    from . import lsq
    from . import quaternion as quat

    rng = np.random.default_rng(1)
    model = lsq.Model.from_params(cfg, ["M1", "M3", "M4"])
    t = np.cumsum(rng.uniform(5.0, 10.0, 1300))
    t = t[t < 6199.0]
    q, _ = truth.state(t)
    b = quat.rotate_inverse(q, env.at(t)[3])
    h = np.einsum("sji,nj->nsi", model.mounts, b) + rng.normal(0.0, 200.0, (len(t), 3, 3))
    meas = lsq.Measurements(t, h)
    q0, w0 = truth.state(0.0)
    warm = lsq.Guess(0.0, quat.multiply(q0, quat.from_rotation_vector(np.deg2rad([0.3, -0.2, 0.2]))), w0 + 2e-5, model.theta_prior.copy())
    tw = _best(lambda: lsq.fit_interval(model, env, meas, warm, 6200.0))
    tg = _best(lambda: lsq.first_guess(model, env, meas, 0.0, 6200.0), repeat=1)
    print(f"batch LSQ, one 6200-s interval (3 sensors, {len(t)} samples): {tw:.2f} s from the previous interval's "
          f"solution = {tw / t_state:.1f} × one state integration (target ≤ 1 s); global stage from nothing {tg:.2f} s")


if __name__ == "__main__":
    main()
