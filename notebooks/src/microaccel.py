# %% [markdown]
# # Quasi-static microaccelerations at the experiments
# b = (μ/R³)[3(e·ρ)e − ρ] − ω̇ × ρ − ω × (ω × ρ) − F/m (METHODS.md, microaccelerations) at the points
# `experiments` of the parameter file, from the reconstruction `source` (`lsq_dynamic`, `rts`, …)
# found in `out_dir`: magnitude and components at each point, against the truth on a simulated
# flight, and the spectrum showing that the terms lie in the quasi-static band (< 0.01 Hz).
# %% tags=["parameters"]
telemetry = "data/foton_m3/telemetry.nc"
params = "params/foton_m3.yaml"
out_dir = "reports"
start = None
duration_s = None
source = "lsq_dynamic"   # the reconstruction product <out_dir>/<source>.nc
# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import xarray as xr

from recon import io, microaccel, msis, plots, validation
from recon.epochs import seconds_since
from recon.estimation.segment import density_function, telemetry_orbit
from recon.paths import resolve

lock = io.output_lock(out_dir)  # one run per out_dir at a time: held until the kernel exits
plots.use_style()
cfg, tel, t0, t1 = io.load_run(telemetry, params, start, duration_s)
src_path = resolve(out_dir) / f"{source}.nc"
if not src_path.exists():
    raise FileNotFoundError(f"{src_path} does not exist: run the notebook that writes the {source} product first")
src = xr.open_dataset(src_path).load()
sel = (src.time.values >= t0) & (src.time.values <= t1)
src = src.isel(time=np.flatnonzero(sel))
epoch = src.time.values[0]
orbit = telemetry_orbit(tel, epoch)
t_span = (-60.0, float(seconds_since(src.time.values[-1], epoch)) + 60.0)
density = density_function(cfg, epoch, t_span)  # the estimator's atmosphere (atmosphere.model)
names, pts = microaccel.points_from_params(cfg)
ma = microaccel.from_product(src, cfg, orbit, density, points=(names, pts))
# the σ of the reconstruction alone (no drag-model term): the test of the gravity-gradient + rotation part
sig_rec = microaccel.from_product(src, cfg, orbit, density, points=(names, pts), drag_relative_sigma=0.0)["microacceleration_sigma"]
path = io.write_product(ma, resolve(out_dir), "microacceleration", params=cfg, input_path=resolve(telemetry))
print(f"{len(names)} points × {ma.sizes['time']} times from {source} → {path}")
truth_path = resolve(telemetry).with_name("truth.nc")
truth = xr.open_dataset(truth_path).load() if truth_path.exists() else None
if truth is not None:
    # the truth's own microaccelerations: its attitude, ω, ω̇ (spline derivative) and orbit, NRLMSIS density
    tt = ma.time.values
    qt, wt = validation.truth_at(truth, tt)
    wdt = validation.truth_omega_dot(truth, tt)
    ts = seconds_since(tt, truth.time.values[0])
    ts_truth = seconds_since(truth.time.values, truth.time.values[0])
    r_t = np.stack([np.interp(ts, ts_truth, truth.position.values[:, i]) for i in range(3)], axis=1)
    v_t = np.stack([np.interp(ts, ts_truth, truth.velocity.values[:, i]) for i in range(3)], axis=1)
    rho_t = msis.density(r_t, tt)
    c_true = cfg.simulation.ballistic_m2_kg if cfg.simulation is not None else cfg.aerodynamics.ballistic_m2_kg
    true = microaccel.terms(qt, wt, wdt, r_t, v_t, rho_t, pts, c_true)
# %% [markdown]
# ## Magnitude and components at each point
# %%
hours = (ma.time.values - ma.time.values[0]) / np.timedelta64(1, "h")
fig, ax = plt.subplots(len(names), 2, figsize=(plots.PAGE_IN, 1.6 * len(names) + 0.6), sharex=True, squeeze=False)
for k, n in enumerate(names):
    b = ma.microacceleration.values[:, k]
    ax[k, 0].semilogy(hours, np.linalg.norm(b, axis=1), "C0", lw=0.5, label=f"|b| ({source})")
    for term, c in (("accel_gravity_gradient", "C1"), ("accel_rotation", "C2"), ("accel_aerodynamic", "C3")):
        ax[k, 0].semilogy(hours, np.linalg.norm(ma[term].values[:, k], axis=1), c, lw=0.4, label=term.split("_", 1)[1])
    for i in range(3):
        ax[k, 1].plot(hours, b[:, i] * 1e6, f"C{i}", lw=0.4, label=f"b{i + 1}")
        if truth is not None:
            ax[k, 1].plot(hours, true["total"][:, k, i] * 1e6, "k:", lw=0.3)
    ax[k, 0].set(ylabel=f"{n} [m/s²]")
    ax[k, 1].set(ylabel="[µm/s²]")
ax[0, 0].legend(fontsize=5, ncol=2)
ax[0, 1].legend(fontsize=5, ncol=3)
ax[-1, 0].set(xlabel="hours")
ax[-1, 1].set(xlabel="hours (dotted: truth)")
plots.save(fig, out_dir, "microaccel_points")
# %% [markdown]
# ## Against the truth (simulated flights)
# %%
if truth is not None:
    rows = []
    for k, n in enumerate(names):
        gr = ma.accel_gravity_gradient.values[:, k] + ma.accel_rotation.values[:, k]
        gr_t = true["gravity_gradient"][:, k] + true["rotation"][:, k]
        err = np.linalg.norm(gr - gr_t, axis=1)
        tot = ma.microacceleration.values[:, k] - true["total"][:, k]
        inside = np.all(np.abs(tot) <= 3 * ma.microacceleration_sigma.values[:, k], axis=1)
        inside_gr = np.all(np.abs(gr - gr_t) <= 3 * sig_rec.values[:, k], axis=1)
        rows.append({"point": n, "|ρ| [m]": np.linalg.norm(pts[k]).round(2), "GG+rot error RMS [m/s²]": f"{validation.rms(err):.2e}",
                     "total error RMS [m/s²]": f"{validation.rms(np.linalg.norm(tot, axis=1)):.2e}",
                     "aero error RMS [m/s²]": f"{validation.rms(np.linalg.norm(ma.accel_aerodynamic.values[:, k] - true['aerodynamic'][:, k], axis=1)):.2e}",
                     "total within 3σ": f"{inside.mean():.1%}",
                     "GG+rot within its 3σ (no drag term)": f"{inside_gr.mean():.1%}"})
    table = pd.DataFrame(rows)
    print(table.to_string(index=False))
    io.write_csv(table, resolve(out_dir) / f"microaccel_vs_truth_{source}.csv", index=False)
    fig, ax = plt.subplots(1, 1, figsize=(plots.COLUMN_IN, 2.4))
    for k, n in enumerate(names):
        ax.semilogy(hours, np.linalg.norm(ma.microacceleration.values[:, k] - true["total"][:, k], axis=1), lw=0.4, label=n)
    ax.set(xlabel="hours", ylabel="|b − b_true| [m/s²]")
    ax.legend(fontsize=5)
    plots.save(fig, out_dir, "microaccel_error")
# %% [markdown]
# ## Spectrum: the terms are quasi-static (below 0.01 Hz)
# %%
dt = float(np.median(np.diff(seconds_since(ma.time.values, ma.time.values[0]))))
fig, ax = plt.subplots(1, 1, figsize=(plots.COLUMN_IN, 2.4))
for k, n in enumerate(names):
    b = ma.microacceleration.values[:, k] - ma.microacceleration.values[:, k].mean(axis=0)
    f = np.fft.rfftfreq(len(b), dt)
    amp = np.sqrt(np.sum(np.abs(np.fft.rfft(b * np.hanning(len(b))[:, None], axis=0)) ** 2, axis=1)) * 2 / len(b)
    ax.loglog(f[1:], amp[1:], lw=0.4, label=n)
ax.axvline(0.01, color="k", ls=":", lw=0.6)
ax.set(xlabel="frequency [Hz]", ylabel="amplitude [m/s²]", title="dotted: 0.01 Hz")
ax.legend(fontsize=5)
plots.save(fig, out_dir, "microaccel_spectrum")
