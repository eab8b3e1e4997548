# %% [markdown]
# # Chapter 2 — batch kinematic method from the rate sensor and the magnetometers
# No dynamic equations: the rate-sensor data of each session (Foton M-2: 83 min at a 12-s step), or
# of consecutive overlapping intervals when they are continuous, are smoothed by trigonometric
# polynomials (the order by generalised cross-validation); the smooth rate, less ω_E in body axes,
# drives the quaternion kinematics by a second-order norm-preserving scheme; the initial quaternion
# and the rate-sensor bias are fitted to the session's magnetometer samples by minimising Φ (2),
# the magnetometer biases eliminated (METHODS.md, Chapter 2). Reproduces Fig. 4 (angles | the rate
# data with their smooth fit | residuals) and compares the kinematic with the dynamic
# reconstruction (`lsq_dynamic.nc` in `out_dir`) on the same sessions.
# Then the kinematic Kalman filter and RTS smoother (`kf_kinematic`) on the same segment, and
# Fig. 5 (filter and smoother on the session of Fig. 4).
# %% tags=["parameters"]
telemetry = "data/foton_m3/telemetry.nc"
params = "params/foton_m3.yaml"
out_dir = "reports"
start = None
duration_s = 60200.0     # the Fig. 1 span; None: all the data
sensors = None           # None: <out_dir>/magnetometer_pair.nc's choice if made from this telemetry, else screened here
# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import xarray as xr

from recon import io, plots, validation
from recon.estimation import kf_kinematic, lsq_kinematic
from recon.paths import resolve

lock = io.output_lock(out_dir)  # one run per out_dir at a time: held until the kernel exits
plots.use_style()
cfg, tel, _, _ = io.load_run(telemetry, params)
if isinstance(sensors, str):
    sensors = sensors.replace(",", " ").split()
prod = None
if "gyro" not in tel:
    print(f"{telemetry} has no rate-sensor data: the kinematic methods need them; nothing to do")
else:
    chain = lsq_kinematic.reconstruct(tel, cfg, start=start, duration_s=duration_s, sensors=sensors,
                                      pair_product=resolve(out_dir) / "magnetometer_pair.nc", progress=True)
    prod = chain.to_dataset()
    path = io.write_product(prod, resolve(out_dir), "lsq_kinematic", params=cfg, input_path=resolve(telemetry))
    print("sensors:", " ".join(chain.model.sensors.sensors), "—", chain.segment.sensor_selection)
    print(f"{len(chain.fits)} intervals → {path}; status:", dict(zip(*np.unique(prod.status.values, return_counts=True), strict=True)))
truth_path = resolve(telemetry).with_name("truth.nc")
truth = xr.open_dataset(truth_path).load() if truth_path.exists() else None
# %%
if prod is None:
    raise SystemExit  # papermill: stops here without an error when there is nothing to do
table = pd.DataFrame({
    "start UTC": [str(t)[:19] for t in prod.interval_start.values],
    "status": prod.status.values,
    "weighted RMS": prod.weighted_rms.values.round(3),
    "rate order K": [" ".join(str(int(k)) for k in row) for row in prod.rate_order.values],
    "gyro bias [µrad/s]": [" ".join(f"{1e6 * b:.1f}" for b in row) for row in prod.gyro_bias.values],
    "σ [µrad/s]": [" ".join(f"{1e6 * b:.1f}" for b in row) for row in prod.gyro_bias_sigma.values],
})
if truth is not None:
    ang, dw = validation.errors(prod, truth)
    own = np.searchsorted(prod.interval_start.values, prod.time.values, side="right") - 1
    table["att err RMS [deg]"] = [np.rad2deg(validation.rms(ang[own == k])).round(3) for k in range(len(table))]
    table["ω err RMS [rad/s]"] = [f"{validation.rms(dw[own == k]):.1e}" for k in range(len(table))]
    if cfg.simulation is not None and cfg.simulation.gyro is not None and cfg.simulation.gyro.bias_rad_s is not None:
        b_true = np.asarray(cfg.simulation.gyro.bias_rad_s)
        table["bias err / σ"] = [" ".join(f"{e:.1f}" for e in (row - b_true) / s) for row, s in
                                 zip(prod.gyro_bias.values, prod.gyro_bias_sigma.values, strict=True)]
print(table.to_string())
io.write_csv(table, resolve(out_dir) / "ch2_kinematic_intervals.csv", index_label="interval")
# %% [markdown]
# ## Fig. 4 — one session: γ, δ, β | the rate data and their smooth trigonometric fit | residuals
# %%
k = int(np.flatnonzero(prod.status.values == "ok")[0])
t_a, t_b = prod.interval_start.values[k], prod.interval_end.values[k]
sel = (prod.time.values >= t_a) & (prod.time.values <= t_b)
h = (prod.time.values[sel] - t_a) / np.timedelta64(1, "m")
fig, ax = plt.subplots(3, 1, figsize=(plots.PAGE_IN, 6.0), sharex=True)
for name, lab in (("gamma", "γ"), ("delta", "δ"), ("beta", "β")):
    ax[0].plot(h, plots.break_wraps(np.rad2deg(prod[name].values[sel])), label=lab)
ax[0].set(ylabel="angle [deg]", ylim=(-180, 180))
gsel = (tel.time_gyro.values >= t_a) & (tel.time_gyro.values <= t_b)
hg = (tel.time_gyro.values[gsel] - t_a) / np.timedelta64(1, "m")
for i in range(3):
    ax[1].plot(hg, np.rad2deg(tel.gyro.values[gsel, i]), f"C{i}.", ms=1.5, label=f"rate {'xyz'[i]} (sensor)")
    ax[1].plot(h, np.rad2deg(prod.gyro_smooth.values[sel, i]), f"C{i}-", lw=0.6)
ax[1].set(ylabel="rate [deg/s]")
plots.residual_panel(ax[2], prod, t_a, t_b)
for a in ax:
    a.legend(ncol=3, fontsize=6, loc="upper right")
ax[0].set_title(f"{cfg.satellite}: batch kinematic method, interval {k} (lines: smooth fit, K = {prod.rate_order.values[k]})")
plots.save(fig, out_dir, "ch2_fig4_lsq_kinematic")
# %% [markdown]
# ## Kinematic against dynamic on the same sessions (the check of the dynamic models)
# %%
dyn_path = resolve(out_dir) / "lsq_dynamic.nc"
if dyn_path.exists():
    dyn = xr.open_dataset(dyn_path).load()
    rows = []
    for k in np.flatnonzero(prod.status.values == "ok"):
        a, b = prod.interval_start.values[k], prod.interval_end.values[k]
        pk = prod.sel(time=slice(a, b))
        if dyn.time.values[0] > a or dyn.time.values[-1] < b:
            continue
        ang, dw = validation.errors(pk, dyn)
        comb_att = np.sqrt(np.sum(pk.attitude_sigma.values**2, axis=1) + np.sum(dyn.attitude_sigma.interp(time=pk.time).values**2, axis=1))
        rows.append({"interval": int(k), "start UTC": str(a)[:19], "attitude diff RMS [deg]": np.rad2deg(validation.rms(ang)).round(3),
                     "combined σ RMS [deg]": np.rad2deg(validation.rms(comb_att)).round(3),
                     "ω diff RMS [rad/s]": f"{validation.rms(dw):.1e}",
                     "within 3σ": f"{np.mean(ang <= 3 * comb_att):.0%}"})
    if rows:
        print(pd.DataFrame(rows).to_string(index=False))
    else:
        print("no session inside the span of lsq_dynamic.nc")
else:
    print(f"{dyn_path} not found: run ch1_lsq first for the comparison")
# %% [markdown]
# ## Kinematic Kalman filter and RTS smoother (`kf_kinematic`, the dissertation's result 3)
# The same data, sequentially (METHODS.md, Chapter 2): the rate readings, nodes on their 12-s
# grid, drive the second-order quaternion scheme between nodes (the rate less its bias, less ω_E;
# cubic interpolation between the samples, 4 substeps); the magnetometer samples of each step
# update the attitude, the rate-sensor bias and the magnetometer biases by the information-form
# f1 update, with first-order quaternion interpolation to the sample times; the nonlinear RTS
# smoother runs back over each session. Each rate session starts from its own batch kinematic
# solution (no prior knowledge; covariance inflated ×100): across a gap between sessions there is
# no rate to propagate with, so the filter restarts there (`restart`) and is smoothed piecewise.
# %%

run = kf_kinematic.run_smoother(kf_kinematic.run_kinematic_filter(chain.segment, progress=True))
kf = run.to_dataset()  # the smoother's series, the forward filter's as filter_*
kf_path = io.write_product(kf, resolve(out_dir), "kf_kinematic", params=cfg, input_path=resolve(telemetry))
print(f"{len(run.steps)} filter steps over {len(run.sessions)} rate sessions, {run.n_restarts} restarts, "
      f"NIS/dof {run.nis_per_dof():.3f}, {int(kf.n_rejected.sum())} magnetometer samples rejected → {kf_path}")
for m in run.messages:
    if "skipped" in m or "diverged" in m:
        print(m)
kf_filter = kf.assign(quaternion=kf.filter_quaternion, omega=kf.filter_omega)
if truth is not None:
    b_true = None
    if cfg.simulation is not None and cfg.simulation.gyro is not None and cfg.simulation.gyro.bias_rad_s is not None:
        b_true = np.asarray(cfg.simulation.gyro.bias_rad_s)
    errs = {name: validation.errors(ds, truth) for name, ds in (("filter", kf_filter), ("smoother", kf))}
    rows = []
    for s in np.unique(kf.session_index.values):
        nodes = np.flatnonzero(kf.session_index.values == s)
        m = np.isin(kf.step_index.values, nodes - 1) & (kf.step_index.values >= 0)
        row = {"session start UTC": str(kf.node_time.values[nodes[0]])[:19], "nodes": len(nodes)}
        for name, (ang, dw) in errs.items():
            row[f"{name} att RMS [deg]"] = np.rad2deg(validation.rms(ang[m])).round(3)
            row[f"{name} att max [deg]"] = np.rad2deg(np.nanmax(ang[m])).round(3)
            row[f"{name} ω RMS [rad/s]"] = f"{validation.rms(dw[m]):.1e}"
        if b_true is not None:
            last = nodes[-1]  # the filter's bias at the end of the session (= the smoother's there)
            z = (kf.filter_gyro_bias.values[last] - b_true) / kf.filter_gyro_bias_sigma.values[last]
            row["bias err / σ"] = " ".join(f"{v:.1f}" for v in z)
        row["NIS/dof"] = round(float(np.nansum(kf.nis.values[nodes]) / max(kf.nis_dof.values[nodes].sum(), 1)), 3)
        rows.append(row)
    print(pd.DataFrame(rows).to_string(index=False))
    for name, (ang, dw) in errs.items():
        print(f"{name}: attitude error RMS {np.rad2deg(validation.rms(ang)):.3f}° (max {np.rad2deg(np.nanmax(ang)):.3f}°), "
              f"ω error RMS {validation.rms(dw):.1e} rad/s")
# %% [markdown]
# ## Fig. 5 — kinematic filter and smoother on the session of Fig. 4: the raw rate data | γ, δ, β | residuals
# %%
sel = (kf.time.values >= t_a) & (kf.time.values <= t_b)
h = (kf.time.values[sel] - t_a) / np.timedelta64(1, "m")
fig, ax = plt.subplots(3, 1, figsize=(plots.PAGE_IN, 6.0), sharex=True)
for i in range(3):
    ax[0].plot(hg, np.rad2deg(tel.gyro.values[gsel, i]), f"C{i}.", ms=1.5, label=f"rate {'xyz'[i]} (sensor, raw)")
ax[0].set(ylabel="rate [deg/s]")
for i, (name, lab) in enumerate((("gamma", "γ"), ("delta", "δ"), ("beta", "β"))):
    ax[1].plot(h, plots.break_wraps(np.rad2deg(kf[name].values[sel])), f"C{i}-", label=f"{lab} smoother")
    ax[1].plot(h, plots.break_wraps(np.rad2deg(kf[f"filter_{name}"].values[sel])), f"C{i}--", lw=0.5, label=f"{lab} filter")
ax[1].set(ylabel="angle [deg]", ylim=(-180, 180))
plots.residual_panel(ax[2], kf, t_a, t_b)
for a in ax:
    a.legend(ncol=3, fontsize=6, loc="upper right")
ax[0].set_title(f"{cfg.satellite}: kinematic Kalman filter (dashed) and RTS smoother, NIS/dof {run.nis_per_dof():.2f}")
plots.save(fig, out_dir, "ch2_fig5_kf_kinematic")
