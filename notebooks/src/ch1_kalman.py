# %% [markdown]
# # Chapter 1 — Nonlinear Kalman filter (information form, f1 and f2) and the nonlinear RTS smoother
# METHODS.md §1c. The state at node t_n is the attitude increment about a reference quaternion, ω,
# the torque parameters the parameter file estimates and the biases of the used magnetometers; y_n
# is every magnetometer sample in (t_{n−1}, t_n]. Variant f1 updates at the ends of the integrator's
# own steps (50–100 s), f2 on a uniform grid (200 s and 500 s), expressing the update at t_{n−1};
# the smoother runs backwards after the f2 (200 s) pass. All start from no prior knowledge: the batch
# method's global first stage on the first interval.
# Reproduces Fig. 2 (f1: γ, δ, β | Δγ | ω | residuals), f2 against f1, Fig. 3 (filtered, smoothed and
# truth; ω̇ before and after smoothing) and a table of the methods' mutual agreement.
# %% tags=["parameters"]
telemetry = "data/foton_m3/telemetry.nc"
params = "params/foton_m3.yaml"
out_dir = "reports"
start = None
duration_s = 60200.0     # the Fig. 1 span (16.7 h); None: all the data
sensors = None           # None: <out_dir>/magnetometer_pair.nc's choice if made from this telemetry, else screened here
grid_s = None            # None: methods.kalman.grid_s_f2 of the parameter file (two grids)
tuning_span_s = 12400.0  # span of the process-noise tuning runs (0: skip them)
# %%
import time

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import xarray as xr

from recon import io, plots, validation
from recon.estimation import kalman, prepare
from recon.paths import resolve

lock = io.output_lock(out_dir)  # one run per out_dir at a time: held until the kernel exits
plots.use_style()
cfg, tel, _, _ = io.load_run(telemetry, params)
pair_product = resolve(out_dir) / "magnetometer_pair.nc"
if isinstance(sensors, str):
    sensors = sensors.replace(",", " ").split()
seg = prepare(tel, cfg, start=start, duration_s=duration_s, sensors=sensors, pair_product=pair_product)
print("sensors:", " ".join(seg.sensors.sensors), "—", seg.sensor_selection)
grids = tuple(grid_s) if grid_s else tuple(cfg.methods.kalman.grid_s_f2)
runs, products, wall = {}, {}, {}
for name, variant, grid in (("kf_f1", "f1", None), ("kf_f2", "f2", grids[0]), ("kf_f2_500", "f2", grids[1])):
    tic = time.time()
    runs[name] = kalman.run_filter(seg, variant, grid_s=grid, progress=True)
    products[name] = runs[name].to_dataset()
    wall[name] = time.time() - tic
tic = time.time()
kalman.run_smoother(runs["kf_f2"])  # the forward pass at the first grid step (200 s)
products["rts"] = runs["kf_f2"].to_dataset()
wall["rts"] = time.time() - tic
products["kf_f2"] = products["kf_f2"]  # the filtered product was built before smoothing
for name, ds in products.items():
    ds.attrs["grid_s"] = "integrator steps (50-100 s)" if name == "kf_f1" else f"{grids[0] if name in ('kf_f2', 'rts') else grids[1]:g}"
    path = io.write_product(ds, resolve(out_dir), name, params=cfg, input_path=resolve(telemetry))
    nis = np.nansum(ds.nis.values) / max(int(ds.nis_dof.sum()), 1)
    print(f"{name}: {ds.sizes['node'] - 1} steps in {wall[name]:.0f} s, NIS/dof {nis:.3f}, rejected {int(ds.n_rejected.sum())}, "
          f"restarts {int(ds.restart.sum())} → {path}")
    for m in ds.attrs["messages"].splitlines():
        print("    ", m)
truth_path = resolve(telemetry).with_name("truth.nc")
truth = xr.open_dataset(truth_path) if truth_path.exists() else None
lsq_path = resolve(out_dir) / "lsq_dynamic.nc"
lsq = xr.open_dataset(lsq_path) if lsq_path.exists() else None
# %% [markdown]
# ## Fig. 2 — variant f1: γ, δ, β; Δγ (γ less its least-squares linear trend); ω; residuals
# %%
f1 = products["kf_f1"]
t0 = f1.time.values[0]
h = (f1.time.values - t0) / np.timedelta64(1, "h")
fig, ax = plt.subplots(4, 1, figsize=(plots.PAGE_IN, 7.5), sharex=True)
for name, lab in (("gamma", "γ"), ("delta", "δ"), ("beta", "β")):
    ax[0].plot(h, plots.break_wraps(np.rad2deg(f1[name].values)), label=lab)
ax[0].set(ylabel="angle [deg]", ylim=(-180, 180))
gam = np.unwrap(f1.gamma.values)
ok = np.isfinite(gam)
c1, c0 = np.polyfit(h[ok], gam[ok], 1)
ax[1].plot(h, np.rad2deg(gam - (c0 + c1 * h)), "C0")
ax[1].set(ylabel="Δγ [deg]")
for i in range(3):
    ax[2].plot(h, np.rad2deg(f1.omega.values[:, i]), label=f"ω{i + 1}")
ax[2].set(ylabel="ω [deg/s]")
plots.residual_panel(ax[3], f1, t0, unit="h", lw=0.3)
for a in (ax[0], ax[2], ax[3]):
    a.legend(ncol=4, loc="upper right", fontsize=6)
ax[0].set_title(f"{cfg.satellite}: Kalman filter f1 (nodes at the integrator's steps)")
plots.save(fig, out_dir, "ch1_fig2_kf_f1")
# %% [markdown]
# ## f2 (200 s and 500 s) against f1
# %%
fig, ax = plt.subplots(2, 1, figsize=(plots.COLUMN_IN, 3.6), sharex=True)
for name, c in (("kf_f2", "C0"), ("kf_f2_500", "C1")):
    ds = products[name]
    sel = (ds.time.values >= f1.time.values[0]) & (ds.time.values <= f1.time.values[-1])
    ang, dw = validation.errors(ds.isel(time=np.flatnonzero(sel)), f1)
    hh = (ds.time.values[sel] - t0) / np.timedelta64(1, "h")
    ax[0].plot(hh, np.rad2deg(ang), c, lw=0.5, label=f"{name} − f1")
    ax[1].semilogy(hh, dw, c, lw=0.5)
ax[0].set(ylabel="attitude difference [deg]")
ax[1].set(ylabel="|Δω| [rad/s]", xlabel="hours")
ax[0].legend()
plots.save(fig, out_dir, "ch1_kf_f2_vs_f1")
# %% [markdown]
# ## Fig. 3 — smoothing (f2 forward pass at 200 s): filtered, smoothed and the truth; ω̇ before and after
# %%
f2, rts = products["kf_f2"], products["rts"]
h2 = (f2.time.values - t0) / np.timedelta64(1, "h")
fig, ax = plt.subplots(3, 1, figsize=(plots.PAGE_IN, 6.0), sharex=True)
for i in range(3):
    ax[0].plot(h2, np.rad2deg(f2.omega.values[:, i]), f"C{i}-", lw=0.6, label=f"ω{i + 1} filtered")
    ax[0].plot(h2, np.rad2deg(rts.omega.values[:, i]), f"C{i}--", lw=0.6, label=f"ω{i + 1} smoothed")
ax[0].set(ylabel="ω [deg/s]")
if truth is not None:
    for name, ds, c in (("filtered (f2)", f2, "C0"), ("smoothed (RTS)", rts, "C3")):
        ang, _ = validation.errors(ds, truth)
        ax[1].plot(h2, np.rad2deg(ang), c, lw=0.5, label=name)
    ax[1].plot(h2, 3 * np.rad2deg(np.linalg.norm(rts.attitude_sigma.values, axis=1)), "k:", lw=0.5, label="3σ smoothed")
    ax[1].set(ylabel="error vs truth [deg]")
for ds, style, lab in ((f2, "C0-", "filtered"), (rts, "C3-", "smoothed")):
    ax[2].plot(h2, np.linalg.norm(ds.omega_dot.values, axis=1), style, lw=0.5, label=lab)
ax[2].set(ylabel="|ω̇| [rad/s²]", xlabel="hours", yscale="log")
for a in ax:
    a.legend(ncol=3, fontsize=6, loc="upper right")
plots.save(fig, out_dir, "ch1_fig3_rts")


jf, js = f2.node_jump_omega_dot.values[1:-1], rts.node_jump_omega_dot.values[1:-1]
wdot_med = np.median(np.linalg.norm(rts.omega_dot.values, axis=1))
print(f"ω̇ jumps at the nodes (its discontinuity): filtered median {np.nanmedian(jf):.2e}, max {np.nanmax(jf):.2e}; "
      f"smoothed median {np.nanmedian(js):.2e}, max {np.nanmax(js):.2e} rad/s² (|ω̇| median {wdot_med:.2e}); "
      f"attitude jumps: filtered median {np.rad2deg(np.nanmedian(f2.node_jump_angle.values)):.4f}°, "
      f"smoothed {np.rad2deg(np.nanmedian(rts.node_jump_angle.values)):.5f}°")
# %% [markdown]
# ## Agreement of the methods (RMS differences over the common span)
# %%
names = list(products) + (["lsq_dynamic"] if lsq is not None else [])
allp = {**products, **({"lsq_dynamic": lsq} if lsq is not None else {})}
att = pd.DataFrame(index=names, columns=names + (["truth"] if truth is not None else []), dtype=float)
omg = att.copy()
for a in names:
    for b in names:
        if a != b:
            att.loc[a, b], omg.loc[a, b] = validation.difference(allp[a], allp[b])
    if truth is not None:
        ang, dw = validation.errors(allp[a].sel(time=slice(f1.time.values[0], f1.time.values[-1])), truth)
        att.loc[a, "truth"], omg.loc[a, "truth"] = validation.rms(ang), validation.rms(dw)
print("attitude RMS difference [deg]")
print(np.rad2deg(att).round(3).to_string())
print("ω RMS difference [rad/s]")
print(omg.map(lambda v: f"{v:.1e}").to_string())
io.write_csv(np.rad2deg(att), resolve(out_dir) / "ch1_kalman_agreement_deg.csv")
# %% [markdown]
# ## Process-noise tuning (NIS-based, `recon.estimation.kalman.tune_process_noise`)
# Every density of `methods.kalman.process_noise` scaled by 0.1, 1 and 10 on the first `tuning_span_s`:
# too little process noise shows as NIS/dof above its plateau (the model cannot follow), too much as
# a noisier track; the parameter file's values are the smallest scale on the plateau.
# %%
if tuning_span_s:
    seg_t = prepare(tel, cfg, start=start, duration_s=tuning_span_s, sensors=list(seg.sensors.sensors))
    rows = kalman.tune_process_noise(seg_t, (0.1, 1.0, 10.0), grid_s=grids[0], truth=truth)
    tuning = pd.DataFrame(rows)
    if "attitude_rms_rad" in tuning:
        tuning["attitude RMS [deg]"] = np.rad2deg(tuning.pop("attitude_rms_rad")).round(3)
    print(tuning.round(4).to_string(index=False))
