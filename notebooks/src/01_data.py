# %% [markdown]
# # 01 — The simulated flight: what the telemetry and the truth look like
# Raw magnetometer components per sensor, the rate-sensor data, and the truth angles γ, δ, β and
# ω — the picture to look at before reconstructing anything.
# %% tags=["parameters"]
telemetry = "data/foton_m3/telemetry.nc"
params = "params/foton_m3.yaml"
out_dir = "reports"
start = None
duration_s = None
# %%
import matplotlib.pyplot as plt
import numpy as np
import xarray as xr

from recon import io, plots
from recon.paths import resolve

lock = io.output_lock(out_dir)  # one run per out_dir at a time: held until the kernel exits
plots.use_style()
cfg, tel, t0, t1 = io.load_run(telemetry, params, start, duration_s)
print(f"{cfg.satellite}: keys filled from the schema's defaults:", ", ".join(cfg.defaulted) or "none")
has_gyro = "gyro" in tel
hours = lambda t: (t - t0) / np.timedelta64(1, "h")
truth_path = resolve(telemetry).with_name("truth.nc")
truth = xr.open_dataset(truth_path).sel(time=slice(t0, t1)) if truth_path.exists() else None
print(tel.sizes, "sensors:", list(tel.sensor.values))
# %%
n = tel.sizes["sensor"]
fig, ax = plt.subplots(n, 1, figsize=(plots.PAGE_IN, 1.4 * n), sharex=True)
for k, s in enumerate(tel.sensor.values):
    for i, c in enumerate("xyz"):
        ax[k].plot(hours(tel.time_mag.values), tel.mag.values[:, k, i] / 1e3, ".", ms=0.5, label=c)
    ax[k].set(ylabel=f"{s} [µT]")
ax[0].legend(ncol=3, markerscale=10)
ax[-1].set(xlabel=f"hours from {str(t0)[:19]} UTC")
plots.save(fig, out_dir, "01_magnetometers_raw")
# %%
if has_gyro:
    fig, ax = plt.subplots(figsize=(plots.PAGE_IN, 2.2))
    for i in range(3):
        ax.plot(hours(tel.time_gyro.values), np.rad2deg(tel.gyro.values[:, i]), ".", ms=0.5, label=f"axis {i+1}")
    ax.set(xlabel=f"hours from {str(t0)[:19]} UTC", ylabel="rate sensor [deg/s]")
    ax.legend(ncol=3, markerscale=10)
    plots.save(fig, out_dir, "01_rate_sensor")
else:
    print("no rate-sensor data in this telemetry")
# %%
if truth is not None:
    th = hours(truth.time.values)
    fig, ax = plt.subplots(2, 1, figsize=(plots.PAGE_IN, 4.0), sharex=True)
    for v in ("gamma", "delta", "beta"):
        ax[0].plot(th, np.rad2deg(truth[v].values), ".", ms=0.3, label={"gamma": "γ", "delta": "δ", "beta": "β"}[v])
    ax[0].set(ylabel="truth angle [deg]"); ax[0].legend(ncol=3, markerscale=10)
    w = np.rad2deg(truth.omega.values)
    ax[1].plot(th, w[:, 0], label="$ω_1$ (long axis)")
    ax[1].plot(th, np.hypot(w[:, 1], w[:, 2]), label="transverse $\\sqrt{ω_2^2+ω_3^2}$")
    ax[1].set(xlabel=f"hours from {str(t0)[:19]} UTC", ylabel="truth ω [deg/s]"); ax[1].legend()
    plots.save(fig, out_dir, "01_truth_motion")
    print(f"long-axis rate {w[0,0]:.3f} → {w[-1,0]:.3f} deg/s; transverse {np.hypot(*w[-1,1:]):.3f} deg/s at the end")
