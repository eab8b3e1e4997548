# %% [markdown]
# # Agreement of all methods (the dissertation's result 5)
# Every reconstruction found in `out_dir` (batch LSQ, Kalman f1 and f2, RTS smoother, and the
# kinematic methods when present) on their common span: pairwise RMS differences of attitude, ω and
# the quasi-static microacceleration at the experiment points, and each against the truth of a
# simulated flight — one table and one figure.
# %% tags=["parameters"]
telemetry = "data/foton_m3/telemetry.nc"
params = "params/foton_m3.yaml"
out_dir = "reports"
start = None
duration_s = None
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
METHODS = ("lsq_dynamic", "kf_f1", "kf_f2", "kf_f2_500", "rts", "lsq_kinematic", "kf_kinematic")
products = {}
for m in METHODS:
    p = resolve(out_dir) / f"{m}.nc"
    if p.exists():
        ds = xr.open_dataset(p).load()
        if ds.attrs.get("input_sha256") not in (None, tel.attrs.get("input_sha256")):
            print(f"{p} skipped: made from other telemetry")
            continue
        products[m] = ds
if len(products) < 2:
    raise RuntimeError(f"fewer than two reconstruction products in {resolve(out_dir)}: run the chapter notebooks first")
lo = max(ds.time.values[0] for ds in products.values())
hi = min(ds.time.values[-1] for ds in products.values())
lo, hi = max(lo, t0), min(hi, t1)
if not hi > lo:
    raise RuntimeError("the products have no common span")
products = {m: ds.sel(time=slice(lo, hi)) for m, ds in products.items()}
print(f"common span {lo} … {hi} ({(hi - lo) / np.timedelta64(1, 'h'):.1f} h): {', '.join(products)}")
truth_path = resolve(telemetry).with_name("truth.nc")
truth = xr.open_dataset(truth_path).load() if truth_path.exists() else None
# %%
epoch = products[next(iter(products))].time.values[0]
orbit = telemetry_orbit(tel, epoch)
density = density_function(cfg, epoch, (-60.0, float(seconds_since(hi, epoch)) + 60.0))  # the estimator's atmosphere
names, pts = microaccel.points_from_params(cfg) if cfg.experiments else (["1 m on x1"], np.array([[1.0, 0.0, 0.0]]))
accel = {}
for m, ds in products.items():
    if "omega_dot" in ds:
        accel[m] = microaccel.from_product(ds, cfg, orbit, density, points=(names, pts))
if truth is not None:
    tt = products[next(iter(products))].time.values
    qt, wt = validation.truth_at(truth, tt)
    ts, ts_t = seconds_since(tt, truth.time.values[0]), seconds_since(truth.time.values, truth.time.values[0])
    r_t = np.stack([np.interp(ts, ts_t, truth.position.values[:, i]) for i in range(3)], axis=1)
    v_t = np.stack([np.interp(ts, ts_t, truth.velocity.values[:, i]) for i in range(3)], axis=1)
    c_true = cfg.simulation.ballistic_m2_kg if cfg.simulation is not None else cfg.aerodynamics.ballistic_m2_kg
    t_terms = microaccel.terms(qt, wt, validation.truth_omega_dot(truth, tt), r_t, v_t, msis.density(r_t, tt), pts, c_true)
    truth_accel = xr.DataArray(t_terms["total"], dims=("time", "point", "axis"), coords={"time": tt})
    truth_gr = xr.DataArray(t_terms["gravity_gradient"] + t_terms["rotation"], dims=("time", "point", "axis"), coords={"time": tt})


def accel_rms(a, b):
    """RMS over times and points of |Δb|, b interpolated linearly onto the times of a (the
    products' grids need not share their phase), on their common span."""
    lo, hi = max(a.time.values[0], b.time.values[0]), min(a.time.values[-1], b.time.values[-1])
    if not hi > lo:
        return np.nan
    a = a.sel(time=slice(lo, hi))
    d = a.values - b.interp(time=a.time.values).values
    return validation.rms(np.linalg.norm(d, axis=-1).ravel())


cols = list(products) + (["truth"] if truth is not None else [])
att = pd.DataFrame(index=list(products), columns=cols, dtype=float)
omg, acc = att.copy(), att.copy()
for a in products:
    for b in products:
        if a != b:
            att.loc[a, b], omg.loc[a, b] = validation.difference(products[a], products[b])
            if a in accel and b in accel:
                acc.loc[a, b] = accel_rms(accel[a].microacceleration, accel[b].microacceleration)
    if truth is not None:
        ang, dw = validation.errors(products[a], truth)
        att.loc[a, "truth"], omg.loc[a, "truth"] = validation.rms(ang), validation.rms(dw)
        if a in accel:
            acc.loc[a, "truth"] = accel_rms(accel[a].microacceleration, truth_accel)
table = pd.concat({"attitude [deg]": np.rad2deg(att), "omega [rad/s]": omg, "microacceleration [m/s2]": acc}, axis=0)
print(table.map(lambda v: "" if not np.isfinite(v) else (f"{v:.3f}" if abs(v) > 1e-3 else f"{v:.2e}")).to_string())
io.write_csv(table, resolve(out_dir) / "agreement.csv")
# %% [markdown]
# Each method's microaccelerations against the truth: the gravity-gradient + rotational part (what
# the reconstruction determines), and how often the total lies within its own 3σ on all three axes
# (`microacceleration_sigma`, with what it holds; a perfect Gaussian σ gives 99.2 %).
# %%
if truth is not None:
    rows = []
    for m, ma in accel.items():
        gr = (ma.accel_gravity_gradient + ma.accel_rotation)
        t_m = ma.time.values
        err = ma.microacceleration.values - truth_accel.interp(time=t_m).values
        known = np.all(np.isfinite(err), axis=(1, 2))  # the truth's grid may not reach every time of the method
        inside = np.all(np.abs(err[known]) <= 3 * ma.microacceleration_sigma.values[known], axis=-1)
        rows.append({"method": m, "GG+rot error RMS [m/s2]": f"{accel_rms(gr, truth_gr):.2e}",
                     "total within its 3σ": f"{np.mean(inside):.1%}" if np.isfinite(ma.microacceleration_sigma.values).any()
                     else "no σ", "σ holds": ma.attrs.get("sigma_terms", "")})
    vs_truth = pd.DataFrame(rows)
    print(vs_truth.to_string(index=False))
    io.write_csv(vs_truth, resolve(out_dir) / "agreement_microaccel_vs_truth.csv", index=False)
# %%
fig, ax = plt.subplots(1, 3, figsize=(plots.PAGE_IN, 2.6))
for k, (lab, df, scale) in enumerate((("attitude RMS difference [deg]", np.rad2deg(att), 1.0),
                                      ("ω RMS difference [µrad/s]", omg, 1e6),
                                      ("microacceleration RMS difference [µm/s²]", acc, 1e6))):
    im = ax[k].imshow(df.values.astype(float) * scale, cmap="viridis")
    ax[k].set_xticks(range(len(df.columns)), df.columns, rotation=60, fontsize=6)
    ax[k].set_yticks(range(len(df.index)), df.index, fontsize=6)
    for i in range(df.shape[0]):
        for j in range(df.shape[1]):
            v = float(df.values[i, j]) * scale
            if np.isfinite(v):
                ax[k].text(j, i, f"{v:.2g}", ha="center", va="center", fontsize=5, color="w")
    ax[k].set_title(lab, fontsize=7)
    plt.colorbar(im, ax=ax[k], shrink=0.7)
fig.tight_layout()
plots.save(fig, out_dir, "agreement")
