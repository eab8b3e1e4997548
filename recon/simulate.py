"""Simulated flights with known truth, at higher fidelity than the estimation models.

Truth motion: the orbit with a 30×30 EGM2008 field and drag in NRLMSIS 2.1 (the estimators use
16×16 and GOST), the rotation under all modelled torques — gravity gradient, aerodynamic (with
the NRLMSIS density), gyrostatic, the satellite's own dipole and a constant body torque.
Sensors as on the Foton flights: several three-axis magnetometers, each in its own frame with a
small unknown misalignment, constant biases, white noise, quantisation, a variable 5–10 s
sample step, telemetry gaps, dropouts and spikes; one or two sensors disturbed by onboard
currents (a slowly varying offset that switches on and off); a rate sensor with bias and noise,
continuous or in daily sessions. Deterministic: the same seed gives the same bytes.

The truth is the ``simulation:`` section of a parameter file (:class:`recon.params.Simulation`);
the sensors' nominal mountings and noise are the estimator's keys (``magnetometers``, ``gyro``).

Command line: ``python -m recon.simulate [FLIGHT ...] [--all] [--out DIR] [--missing-only | --force]``
writes ``DIR/<flight>/`` (``DIR`` default ``data``, the embedded data sets; relative to the
repository root); a flight folder that already holds data is refused unless ``--missing-only``
(complete ones are skipped) or ``--force`` (overwritten) is given.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xarray as xr

from . import dynamics, frames, geomagnetic, geopotential, msis, orbit
from . import quaternion as quat
from .environment import Environment
from .epochs import as_datetime64, at_seconds
from .integrate import integrate_attitude
from .io import compression, write_atomic
from .params import ParameterError, SatelliteParams, SimGaps, Simulation, load_params
from .paths import resolve

__all__ = ["FLIGHTS", "TRUTH_STEP_S", "ORBIT_STEP_S", "Truth", "truth_environment", "simulate", "measurements",
           "write_flight", "main"]

FLIGHTS = {"foton_m3": "params/foton_m3.yaml", "foton_m2": "params/foton_m2.yaml", "foton_12": "params/foton_12.yaml",
           "controlled": "params/controlled.yaml"}  # controlled: attitude control, truth by recon.simulate_control
TRUTH_STEP_S = 5.0
ORBIT_STEP_S = 30.0


@dataclass
class Truth:
    """In-memory truth of a simulated flight (the files hold it sampled)."""

    epoch: np.datetime64
    orbit: object
    attitude: object
    theta: np.ndarray
    environment: object = None
    body: object = None

    def field_body(self, t_s):
        """Exact model field in body axes [nT] at times t_s (IGRF at the truth position)."""
        r, _ = self.orbit.state(t_s)
        q, _ = self.attitude.state(t_s)
        return quat.rotate_inverse(q, geomagnetic.igrf_greenwich(r, at_seconds(t_s, self.epoch)))


def _sample_times(rng, duration_s, step, gaps: SimGaps):
    t = np.cumsum(rng.uniform(step[0], step[1], size=int(duration_s / step[0]) + 10))
    t = t[t < duration_s]
    keep = np.ones(len(t), bool)
    n_gaps = rng.poisson(gaps.per_day * duration_s / 86400.0)
    for start in rng.uniform(0, duration_s, n_gaps):
        keep &= ~((t >= start) & (t < start + rng.uniform(*gaps.length_s)))
    return np.round(t[keep], 3)  # telemetry time stamps to the millisecond


def _switching_offset(rng, t, amp_nT, period_s):
    """Offset of a sensor disturbed by onboard currents: on/off states lasting hours, a slow
    drift within each 'on' state, direction fixed per state."""
    out = np.zeros((len(t), 3))
    edges = np.concatenate([[0.0], np.cumsum(rng.exponential(period_s, size=int(t[-1] / period_s * 3) + 5))])
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if rng.random() < 0.6:
            m = (t >= a) & (t < b)
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)
            level = amp_nT * rng.uniform(0.5, 1.5)
            out[m] = u * level * (1.0 + 0.3 * np.sin(2 * np.pi * (t[m] - a) / rng.uniform(3000, 9000)))[:, None]
    return out


def truth_environment(sim: Simulation, epoch, duration_s):
    """The truth orbit (30×30 geopotential, NRLMSIS drag, from the synthetic TLE's state at the
    start) and the environment the truth rotation sees along it, over [0, duration_s + 60].
    ``sim`` is the ``simulation`` section of a parameter file (:class:`recon.params.Simulation`)."""

    def rho_truth(r, times):
        return msis.density(r, times, sim.msis_indices)

    tle = orbit.TLEOrbit(*sim.tle, epoch)
    r0, v0 = tle.state(0.0)
    truth_orbit = orbit.propagate(r0, v0, epoch, duration_s + 120.0, field=geopotential.egm2008(30),
                                  drag=orbit.Drag(sim.ballistic_m2_kg, rho_truth))
    env = Environment.from_orbit(truth_orbit, 0.0, duration_s + 60.0, density=rho_truth, step_s=20.0, margin_s=0.0)
    return truth_orbit, env


def simulate(params, duration_s=None, seed=None, *, noiseless=False):
    """Simulate a flight.

    Parameters
    ----------
    params : str, Path or SatelliteParams
        The parameter file (see :func:`recon.params.load_params`); it needs a ``simulation`` section.
    duration_s : float, optional
        Length [s]; default ``simulation.duration_s``.
    seed : int, optional
        Random seed; default ``simulation.seed``.
    noiseless : bool
        Readings without bias, noise, disturbance, spikes, quantisation or dropouts.

    Returns
    -------
    tel : xarray.Dataset
        Telemetry.
    truth_ds : xarray.Dataset
        The truth, sampled.
    truth : Truth
        The truth in memory.
    """
    params = load_params(params)
    sim = params.simulation
    if sim is None:
        raise ParameterError(params.path or "<dict>", [("simulation", "no simulation section: nothing to simulate")])
    seed = int(sim.seed if seed is None else seed)
    rng = np.random.default_rng(seed)
    epoch = as_datetime64(sim.start)
    duration_s = float(sim.duration_s if duration_s is None else duration_s)

    truth_orbit, env = truth_environment(sim, epoch, duration_s)
    # --- truth rotation
    body = dynamics.RigidBody(sim.inertia_kgm2)
    theta = np.concatenate([sim.p_m3, sim.k_kgm2_s, sim.m_Am2, sim.torque_Nm])
    if sim.control is not None:  # attitude control: the independent integrator of recon.simulate_control
        from .simulate_control import integrate_controlled, truth_variables

        att = integrate_controlled(sim, epoch, env, duration_s + 60.0)
    else:
        q0 = quat.normalize(np.asarray(sim.initial_quaternion, float))
        w0 = np.deg2rad(np.asarray(sim.initial_omega_deg_s, float))
        att = integrate_attitude(body, env, 0.0, q0, w0, theta, duration_s + 60.0, sensitivities=False, epoch=epoch)
    truth = Truth(epoch, truth_orbit, att, theta, env, body)
    tel, truth_ds = measurements(params, truth, duration_s, rng, seed, noiseless=noiseless)
    if sim.control is not None:
        truth_ds = truth_ds.assign(truth_variables(att, np.arange(0.0, duration_s + 1e-9, TRUTH_STEP_S)))
    return tel, truth_ds, truth


def measurements(params: SatelliteParams, truth: Truth, duration_s, rng, seed, *, noiseless=False):
    """The sampled truth and the telemetry of a flight over [0, duration_s] from its truth in
    memory: ``truth.attitude`` is any object with ``state(t) -> (q body → Greenwich, ω body)``
    over the span (:func:`recon.integrate.integrate_attitude`'s solution or
    :class:`recon.simulate_control.ControlledAttitude`); ``rng`` the generator of the noise,
    used here only. Returns (telemetry, truth dataset) as :func:`simulate`."""
    sim = params.simulation
    epoch, truth_orbit, att, theta = truth.epoch, truth.orbit, truth.attitude, truth.theta
    t_truth = np.arange(0.0, duration_s + 1e-9, TRUTH_STEP_S)
    q_t, w_t = att.state(t_truth)
    q_t = quat.make_continuous(quat.normalize(q_t))
    r_t, v_t = truth_orbit.state(t_truth)
    g, d, b = frames.quaternion_to_angles(q_t, r_t, v_t)
    truth_ds = xr.Dataset(
        {"quaternion": (("time", "component"), q_t, {"units": "1", "long_name": "body x relative to Greenwich Y, scalar first"}),
         "omega": (("time", "axis"), w_t, {"units": "rad s-1", "long_name": "absolute angular velocity in body axes"}),
         "position": (("time", "axis"), r_t, {"units": "m", "long_name": "Greenwich position"}),
         "velocity": (("time", "axis"), v_t, {"units": "m s-1", "long_name": "Greenwich velocity"}),
         "gamma": ("time", g, {"units": "rad"}), "delta": ("time", d, {"units": "rad"}), "beta": ("time", b, {"units": "rad"}),
         "theta": ("parameter", theta, {"long_name": "truth torque parameters"})},
        coords={"time": at_seconds(t_truth, epoch), "component": ["q0", "q1", "q2", "q3"], "axis": ["x", "y", "z"],
                "parameter": list(dynamics.PARAM_NAMES)},
        attrs={"satellite": params.satellite, "source": "simulated", "seed": seed, "inertia_kgm2": list(sim.inertia_kgm2)})

    # --- magnetometers
    t_mag = _sample_times(rng, duration_s, sim.mag_step_s, sim.gaps)
    b_body = truth.field_body(t_mag)
    sensors = list(params.magnetometers)
    mag = np.empty((len(t_mag), len(sensors), 3))
    mounts, biases, disturbed = [], [], []
    for k, sid in enumerate(sensors):
        sc = sim.sensors[sid]  # the schema checks every magnetometer has one
        mount_nominal = params.magnetometers[sid].mount()
        mis = quat.to_matrix(quat.from_rotation_vector(np.deg2rad(np.asarray(sc.misalignment_deg, float))))
        mount = mis @ mount_nominal  # v_body = M_true v_sensor
        h = b_body @ mount  # v_sensor = M_trueᵀ v_body, row-wise
        bias = np.asarray(sc.bias_nT, float)
        if not noiseless:
            h = h + bias + rng.normal(0.0, params.magnetometers[sid].noise_nT, h.shape)
            if sc.disturbed:
                h = h + _switching_offset(rng, t_mag, sc.disturbance_nT, sc.disturbance_period_s)
            spikes = rng.random(len(t_mag)) < sim.spike_fraction
            h[spikes, rng.integers(0, 3, spikes.sum())] += (rng.choice([-1, 1], spikes.sum())
                                                            * rng.uniform(3000, 15000, spikes.sum()))
            lsb = sim.quantum_nT
            h = np.round(h / lsb) * lsb
            h[rng.random(len(t_mag)) < sim.dropout_fraction] = np.nan
        mag[:, k] = h
        mounts.append(mount)
        biases.append(bias)
        disturbed.append(bool(sc.disturbed))
    truth_ds["mount_true"] = (("sensor", "row", "col"), np.array(mounts), {"long_name": "true sensor-to-body matrices"})
    truth_ds["mag_bias_true"] = (("sensor", "axis"), np.array(biases), {"units": "nT"})
    truth_ds["disturbed"] = ("sensor", np.array(disturbed, dtype=np.int8), {"long_name": "1 = disturbed by onboard currents"})
    truth_ds = truth_ds.assign_coords(sensor=sensors)

    # --- rate sensor
    gcfg = sim.gyro
    mode = gcfg.mode  # continuous, sessions or none (checked by the schema)
    t_gyro = np.arange(0.0, duration_s, gcfg.step_s)
    if mode == "sessions":  # one session a day (Foton M-2: 83 min, 12 s step)
        t_gyro = t_gyro[((t_gyro - gcfg.session_start_s) % 86400.0) < gcfg.session_s]
    if mode == "sessions" and len(t_gyro) == 0:
        mode = "none"  # a segment shorter than the time to the first session has no rate data
    if mode != "none":
        _, w_g = att.state(t_gyro)
        m_g = params.gyro.mount()
        gyro = w_g @ m_g
        if not noiseless:
            gyro = gyro + np.asarray(gcfg.bias_rad_s, float) + rng.normal(0.0, params.gyro.noise_rad_s, gyro.shape)

    t_orb = np.arange(0.0, duration_s + ORBIT_STEP_S, ORBIT_STEP_S)
    r_o, v_o = truth_orbit.state(t_orb)
    variables = {
        "mag": (("time_mag", "sensor", "axis"), mag,
                {"units": "nT", "long_name": "raw magnetometer readings in each sensor's frame"}),
        "position": (("time_orbit", "axis"), r_o, {"units": "m", "long_name": "Greenwich position (orbit determination)"}),
        "velocity": (("time_orbit", "axis"), v_o, {"units": "m s-1"})}
    coords = {"time_mag": at_seconds(t_mag, epoch), "sensor": sensors, "axis": ["x", "y", "z"],
              "time_orbit": at_seconds(t_orb, epoch)}
    if mode != "none":
        variables["gyro"] = (("time_gyro", "axis"), gyro, {"units": "rad s-1", "long_name": "rate-sensor readings in its frame"})
        coords["time_gyro"] = at_seconds(t_gyro, epoch)
    tel = xr.Dataset(
        variables,
        coords=coords,
        attrs={"satellite": params.satellite, "source": "simulated", "tle_line1": sim.tle[0], "tle_line2": sim.tle[1],
               "tle_note": "synthetic TLE built from the published elements at the flight start",
               "seed": seed, "history": f"recon.simulate from {params.path.name if params.path else '<dict>'}, seed {seed}"})
    return tel, truth_ds


def write_flight(params: str | Path | SatelliteParams, out_dir, duration_s=None, seed=None):
    """Simulate (:func:`simulate`) and write ``telemetry.nc`` and ``truth.nc`` into ``out_dir``."""
    tel, truth_ds, _ = simulate(params, duration_s, seed)
    out_dir = Path(out_dir)
    write_atomic(tel, out_dir / "telemetry.nc", compression(tel, float32=("mag",)))
    write_atomic(truth_ds, out_dir / "truth.nc", compression(truth_ds))
    return out_dir / "telemetry.nc", out_dir / "truth.nc"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("flights", nargs="*", help=f"flight names ({', '.join(FLIGHTS)})")
    ap.add_argument("--all", action="store_true", help="every flight")
    ap.add_argument("--out", default="data", metavar="DIR",
                    help="write DIR/<flight>/telemetry.nc and truth.nc (default: data, the embedded data sets; "
                         "a relative DIR is taken against the repository root)")
    ap.add_argument("--missing-only", action="store_true", help="skip the flights whose folder already holds both files")
    ap.add_argument("--force", action="store_true", help="overwrite the data already in a flight folder")
    ap.add_argument("--duration-s", type=float, default=None)
    a = ap.parse_args(argv)
    names = list(FLIGHTS) if a.all else a.flights
    if not names:
        ap.error(f"name the flights to simulate ({', '.join(FLIGHTS)}) or give --all")
    unknown = [n for n in names if n not in FLIGHTS]
    if unknown:
        ap.error(f"unknown flight(s) {', '.join(unknown)}: known are {', '.join(FLIGHTS)}")
    root = resolve(a.out)
    files = ("telemetry.nc", "truth.nc")
    todo = []
    for name in names:
        p = resolve(FLIGHTS[name])
        if not p.exists():
            print(f"{name}: no parameter file {p}, skipped")
            continue
        out = root / name
        present = [f for f in files if (out / f).exists()]
        if a.missing_only and len(present) == len(files):
            continue
        if present and not (a.missing_only or a.force):
            ap.error(f"{out} already holds {' and '.join(present)}: refusing to overwrite it; give --missing-only to "
                     f"simulate only what is missing, --force to overwrite, or --out DIR to write elsewhere")
        todo.append((name, p, out))
    for name, p, out in todo:
        print(f"simulating {name} → {out} …", flush=True)
        write_flight(p, out, a.duration_s)


if __name__ == "__main__":
    main()
