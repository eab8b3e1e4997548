# %% [markdown]
# # 00 — The motion model on the Foton M-3 orbit
# Orbit (EGM2008 16×16 + GOST R 25645.166-2004 drag, Greenwich frame), IGRF-14 along it, the
# density (GOST, with NRLMSIS 2.1 for comparison) and a free rotation under the four torques
# (gravity gradient, aerodynamic, gyrostatic, own dipole, plus the constant body torque).
# The demo orbit and initial state come from the parameter file's `simulation` section (and the
# telemetry's TLE); for a file without one, the telemetry's first sample, TLE (or ephemeris), the
# file's initial torque guesses and an identity attitude stand in, and the output says so.
# %% tags=["parameters"]
telemetry = "data/foton_m3/telemetry.nc"
params = "params/foton_m3.yaml"
out_dir = "reports"
start = None
duration_s = 16200.0
# %%
import matplotlib.pyplot as plt
import numpy as np
import xarray as xr

from recon import dynamics, environment, frames, geomagnetic, integrate, io, load_params, msis, orbit, plots
from recon import quaternion as quat
from recon.epochs import as_datetime64, at_seconds
from recon.estimation.segment import telemetry_orbit
from recon.paths import resolve

lock = io.output_lock(out_dir)  # one run per out_dir at a time: held until the kernel exits
plots.use_style()
cfg = load_params(resolve(params))
print(f"{cfg.satellite}: keys filled from the schema's defaults:", ", ".join(cfg.defaulted) or "none")
sim = cfg.simulation  # None when the file has no simulation section: stand-ins below, each stated
stand_ins = []
tle = sim.tle if sim is not None else None
tel_path = resolve(telemetry)
first_sample = None
if tel_path.exists():
    with xr.open_dataset(tel_path) as ds:
        if "tle_line1" in ds.attrs and "tle_line2" in ds.attrs:
            tle = (str(ds.attrs["tle_line1"]), str(ds.attrs["tle_line2"]))
        first_sample = ds.time_mag.values[0]
if start:
    epoch = as_datetime64(start)
elif sim is not None:
    epoch = as_datetime64(sim.start)
elif first_sample is not None:
    epoch = as_datetime64(first_sample)
    stand_ins.append(f"epoch: the first magnetometer sample of {telemetry} ({str(epoch)[:19]} UTC)")
else:
    raise ValueError(f"no epoch: pass `start`, or a telemetry file ({telemetry} does not exist) or a simulation section")
duration_s = float(duration_s or 16200.0)
if tle is not None:
    r0, v0 = orbit.TLEOrbit(*tle, epoch).state(0.0)
    if sim is None:
        stand_ins.append(f"initial orbit state: the TLE of {telemetry} at the epoch")
elif first_sample is not None:  # no TLE anywhere: the telemetry's Greenwich ephemeris
    r0, v0 = telemetry_orbit(io.read_telemetry(tel_path), epoch).state(0.0)
    stand_ins.append(f"initial orbit state: the ephemeris (position, velocity) of {telemetry} at the epoch")
else:
    raise ValueError(f"no orbit: {telemetry} does not exist and {params} has no simulation section")
if stand_ins:
    print(f"{params} has no simulation section; this notebook uses instead:\n  " + "\n  ".join(stand_ins))
rho_fn = orbit.gost_density_function(epoch, (0, duration_s), cfg.atmosphere.indices)
orb = orbit.propagate(r0, v0, epoch, duration_s, drag=orbit.Drag(cfg.aerodynamics.ballistic_m2_kg, rho_fn))
t = np.arange(0.0, duration_s + 1, 20.0)
r, v = orb.state(t)
times = at_seconds(t, epoch)
lat, lon, h = frames.geodetic_from_greenwich(r)
print(f"epoch {epoch}, height {h.min()/1e3:.1f}…{h.max()/1e3:.1f} km, {orb.nfev} RHS evaluations")
# %%
fig, ax = plt.subplots(figsize=(plots.PAGE_IN, 3.0))
ax.plot(np.rad2deg(lon), np.rad2deg(lat), ".", ms=1)
ax.set(xlabel="longitude [deg]", ylabel="geodetic latitude [deg]", xlim=(-180, 180), ylim=(-90, 90),
       title=f"Ground track, {duration_s/3600:.1f} h from {str(epoch)[:19]} UTC")
plots.save(fig, out_dir, "00_ground_track")
# %%
b = geomagnetic.igrf_greenwich(r, times)
fig, ax = plt.subplots(2, 1, figsize=(plots.COLUMN_IN * 1.6, 4.0), sharex=True)
ax[0].plot(t / 3600, np.linalg.norm(b, axis=1) / 1e3, "k")
ax[0].set(ylabel="|B| [µT]")
for i, c in enumerate("123"):
    ax[1].plot(t / 3600, b[:, i] / 1e3, label=f"$B_{{Y{c}}}$")
ax[1].set(xlabel="time from epoch [h]", ylabel="B, Greenwich [µT]")
ax[1].legend(ncol=3)
plots.save(fig, out_dir, "00_igrf_along_orbit")
# %%
rho_gost = rho_fn(r, times)
rho_msis = msis.density(r, times)
fig, ax = plt.subplots(figsize=(plots.COLUMN_IN * 1.6, 2.6))
ax.semilogy(t / 3600, rho_gost, label="GOST R 25645.166-2004 (estimator)")
ax.semilogy(t / 3600, rho_msis, label="NRLMSIS 2.1 (simulator truth)")
ax.set(xlabel="time from epoch [h]", ylabel="density [kg m$^{-3}$]")
ax.legend()
plots.save(fig, out_dir, "00_density_along_orbit")
print(f"GOST/MSIS density ratio: median {np.median(rho_gost/rho_msis):.2f}")
# %%
body = dynamics.RigidBody(cfg.inertia())
if sim is not None:  # the truth of the simulated flight
    theta = np.concatenate([sim.p_m3, sim.k_kgm2_s, sim.m_Am2, sim.torque_Nm])
    q0 = quat.normalize(sim.initial_quaternion)
else:  # neutral stand-ins: the estimator's initial guesses (zero unless the file gives them), identity attitude
    theta = cfg.theta_prior()
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    print(f"{params} has no simulation section; the free rotation uses instead:\n"
          f"  torque parameters (p, k, m, M0): the file's initial guesses {np.round(theta, 6).tolist()}\n"
          "  initial attitude: the identity quaternion [1, 0, 0, 0] (body axes along the Greenwich axes)")
env = environment.Environment.from_orbit(orb, 0.0, duration_s, density=rho_fn, margin_s=0.0)
w0 = np.deg2rad([0.3, 0.1, -0.05])
sol = integrate.integrate_attitude(body, env, 0.0, q0, w0, theta, duration_s, sensitivities=False)
q, w = sol.state(t)
g, d, be = frames.quaternion_to_angles(q, r, v)
fig, ax = plt.subplots(2, 1, figsize=(plots.COLUMN_IN * 1.6, 4.2), sharex=True)
for a, lab in zip((g, d, be), ("γ", "δ", "β")):
    ax[0].plot(t / 3600, np.rad2deg(a), ".", ms=1, label=lab)
ax[0].set(ylabel="angle [deg]"); ax[0].legend(ncol=3)
for i in range(3):
    ax[1].plot(t / 3600, np.rad2deg(w[:, i]), label=f"$ω_{i+1}$")
ax[1].set(xlabel="time from epoch [h]", ylabel="ω [deg/s]"); ax[1].legend(ncol=3)
plots.save(fig, out_dir, "00_free_rotation")
E = dynamics.kinetic_energy(w, body.inertia_kgm2)
print(f"kinetic energy {E[0]:.4e} → {E[-1]:.4e} J over {duration_s/3600:.1f} h under the torques")
