# %% [markdown]
# # Chapter 3 — Consistency of two magnetometers, for all pairs, and sensor screening
# h(n) = Δ + B H(n): B ∈ SO(3) from sensor 2's frame to sensor 1's and the bias difference Δ by
# least squares (SVD of the centred 3×3 cross matrix). Reproduces Fig. 6: three intervals
# (start, middle, end of the flight), sensor 1 and sensor 2 mapped into sensor 1's frame.
# %% tags=["parameters"]
telemetry = "data/foton_m3/telemetry.nc"
params = "params/foton_m3.yaml"
out_dir = "reports"
start = None
duration_s = None
window_s = 10800.0
pair = "M3-M4"
# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from recon import io, plots
from recon import magnetometers as mm
from recon.paths import resolve

lock = io.output_lock(out_dir)  # one run per out_dir at a time: held until the kernel exits
plots.use_style()
cfg, tel, _, _ = io.load_run(telemetry, params, start, duration_s)
print(f"{cfg.satellite}: keys filled from the schema's defaults:", ", ".join(cfg.defaulted) or "none")
window_s = min(float(window_s), float((tel.time_mag.values[-1] - tel.time_mag.values[0]) / np.timedelta64(1, "s")) / 3)
prod = mm.analyse_all_pairs(tel, cfg, window_s=window_s)
io.write_product(prod, resolve(out_dir), "magnetometer_pair", params=cfg, input_path=resolve(telemetry))
# %%
table = pd.DataFrame({
    "RMS, worst interval [nT]": prod.residual_rms_interval.max("interval").values.round(0),
    "RMS whole [nT]": prod.residual_rms.values.round(0),
    "angle of B from nominal [deg]": [
        mm.rotation_angle_deg(prod.rotation.sel(pair=p).values,
                              cfg.magnetometers[p.split("-")[0]].mount().T @ cfg.magnetometers[p.split("-")[1]].mount())
        if np.isfinite(prod.rotation.sel(pair=p).values).all() else np.nan for p in prod.pair.values],
    "|Δ| [nT]": np.linalg.norm(prod.bias_difference.values, axis=1).round(0),
}, index=prod.pair.values)
print(table.to_string())
print()
for s, f, why in zip(prod.sensor.values, prod.sensor_flag.values, prod.screening_reason.values):
    print(f"{s}: {'DO NOT USE' if f else 'use'} — {why}")
print("recommended:", prod.attrs["recommended_sensors"])
# %%
a, b = pair.split("-")
ia, ib = list(tel.sensor.values).index(a), list(tel.sensor.values).index(b)
tsec = (tel.time_mag.values - tel.time_mag.values[0]) / np.timedelta64(1, "s")
fig, ax = plt.subplots(3, 3, figsize=(plots.PAGE_IN, 5.0), sharey="row")
for j in range(prod.sizes["interval"]):
    lo = (prod.interval_start.values[j] - tel.time_mag.values[0]) / np.timedelta64(1, "s")
    hi = (prod.interval_end.values[j] - tel.time_mag.values[0]) / np.timedelta64(1, "s")
    m = (tsec >= lo) & (tsec <= hi)
    B = prod.rotation_interval.sel(pair=pair).values[j]
    D = prod.bias_difference_interval.sel(pair=pair).values[j]
    mapped = D + tel.mag.values[m, ib] @ B.T
    th = (tsec[m] - tsec[m][0]) / 3600
    for i, c in enumerate("xyz"):
        ax[i, j].plot(th, tel.mag.values[m, ia, i] / 1e3, "k-", lw=0.6, label=f"{a}")
        ax[i, j].plot(th, mapped[:, i] / 1e3, "r--", lw=0.6, label=f"{b} mapped by (4)")
        ax[i, 0].set_ylabel(f"$h_{c}$ [µT]")
    ax[0, j].set_title(f"{str(prod.interval_start.values[j])[:16]} UTC\nRMS {prod.residual_rms_interval.sel(pair=pair).values[j]:.0f} nT")
    ax[2, j].set_xlabel("hours")
ax[0, 0].legend(fontsize=6)
plots.save(fig, out_dir, "ch3_fig6_pair")
