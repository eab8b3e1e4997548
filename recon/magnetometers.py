"""Consistency of two magnetometers (METHODS.md Chapter 3) and sensor screening.

Two sensors on a common time grid measure the same field, h in sensor 1's frame and H in
sensor 2's:  h(n) = Δ + B H(n)  (4), B ∈ SO(3) from frame 2 to frame 1, Δ the difference of the
biases in frame 1 (Δ = b1 − B b2). For fixed B the least-squares Δ is h̄ − B H̄, so B solves the
bias-free (Wahba/Kabsch) problem on centred data: with M = Σ h̃ H̃ᵀ = U S Vᵀ,
B = U diag(1, 1, det U Vᵀ) Vᵀ (det B = +1 enforced). Samples beyond k·σ are rejected
iteratively (spikes) and counted.

Observability: B needs the field direction to turn in at least a plane; if the second singular
value of the centred sensor-2 data (its RMS spread) is below ``min_singular_ratio`` of the RMS
field magnitude, the motion has not turned the field enough and the fit is reported
``unobservable`` with NaN estimates.

``residual_rms`` is the RMS of the residual vector norm √(mean |h − Δ − B H|²) [nT].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import quaternion as quat
from .estimation.first_stage import attitude_independent_bias, wahba_rotation
from .estimation.status import Status

__all__ = ["PairFit", "align", "fit_pair", "resample", "rotation_angle_deg", "intervals", "attitude_independent_bias", "screen",
           "analyse_all_pairs"]


@dataclass
class PairFit:
    rotation: np.ndarray            # B, 3×3, sensor 2 → sensor 1
    bias_difference_nT: np.ndarray  # Δ in sensor 1's frame
    residual_rms_nT: float
    rotation_sigma_rad: float       # 1-σ of the rotation angle (largest axis)
    bias_sigma_nT: np.ndarray       # 1-σ per axis
    singular_values_nT: np.ndarray  # of the centred sensor-2 data (√N-scaled RMS spread)
    n_used: int
    n_rejected: int
    status: Status                  # OK | UNOBSERVABLE | TOO_FEW_SAMPLES | NO_DATA


def _nan_fit(status, sv=None, n_used=0, n_rej=0):
    sv = np.full(3, np.nan) if sv is None else sv
    return PairFit(np.full((3, 3), np.nan), np.full(3, np.nan), np.nan, np.nan, np.full(3, np.nan), sv, n_used, n_rej, status)


def align(h, big_h, with_bias=True):
    """B, Δ minimising Σ |h − Δ − B H|² (no rejection); h, H shape (N, 3).

    ``with_bias=False`` is the classical bias-free solution (Δ = 0, no centring).
    """
    hm, gm = (h.mean(0), big_h.mean(0)) if with_bias else (np.zeros(3), np.zeros(3))
    b, _ = wahba_rotation((h - hm).T @ (big_h - gm))
    return b, hm - b @ gm


def fit_pair(h, big_h, *, reject_sigma=4.0, min_samples=30, min_singular_ratio=0.1, max_iter=10) -> PairFit:
    """Fit (4) to paired samples; NaN rows are ignored, outliers rejected iteratively."""
    h = np.asarray(h, float)
    big_h = np.asarray(big_h, float)
    if h.shape != big_h.shape or h.ndim != 2 or h.shape[1] != 3:
        raise ValueError(f"paired samples must both have shape (N, 3), got {h.shape} and {big_h.shape}")
    ok = np.all(np.isfinite(h), 1) & np.all(np.isfinite(big_h), 1)
    n_valid = int(ok.sum())
    if n_valid < min_samples:
        return _nan_fit(Status.TOO_FEW_SAMPLES, n_used=n_valid)
    use = ok.copy()
    for _ in range(max_iter):
        b, delta = align(h[use], big_h[use])
        e = h - delta - big_h @ b.T
        en = np.linalg.norm(e, axis=1)
        sigma_axis = np.sqrt(np.mean(en[use] ** 2) / 3.0)
        new = ok & (en <= reject_sigma * sigma_axis * np.sqrt(3.0))
        if np.array_equal(new, use) or new.sum() < min_samples:
            break
        use = new
    gc = big_h[use] - big_h[use].mean(0)
    sv = np.linalg.svd(gc, compute_uv=False) / np.sqrt(use.sum())
    n = int(use.sum())
    if sv[1] < min_singular_ratio * np.sqrt(np.mean(np.sum(big_h[use] ** 2, 1))):
        return _nan_fit(Status.UNOBSERVABLE, sv, n, n_valid - n)
    b, delta = align(h[use], big_h[use])
    e = h[use] - delta - big_h[use] @ b.T
    s2 = np.sum(e**2) / max(3 * n - 6, 1)
    y = (big_h[use] - big_h[use].mean(0)) @ b.T
    normal = np.sum(y**2) * np.eye(3) - y.T @ y
    cov_phi = s2 * np.linalg.inv(normal)
    ym = b @ big_h[use].mean(0)
    sk = np.array([[0, -ym[2], ym[1]], [ym[2], 0, -ym[0]], [-ym[1], ym[0], 0]])
    cov_delta = s2 / n * np.eye(3) + sk @ cov_phi @ sk.T
    return PairFit(b, delta, float(np.sqrt(np.mean(np.sum(e**2, 1)))), float(np.sqrt(np.linalg.eigvalsh(cov_phi).max())),
                   np.sqrt(np.diag(cov_delta)), sv, n, n_valid - n, Status.OK)


def resample(t_from, values, t_to, max_gap_s=30.0):
    """Linear interpolation of (N, 3) samples onto other times; NaN where the bracketing samples
    are further apart than ``max_gap_s`` or missing (documented choice for differing grids)."""
    t_from, t_to = np.asarray(t_from, float), np.asarray(t_to, float)
    out = np.full((len(t_to), 3), np.nan)
    k = np.clip(np.searchsorted(t_from, t_to) - 1, 0, len(t_from) - 2)
    w = (t_to - t_from[k]) / (t_from[k + 1] - t_from[k])
    good = (w >= 0) & (w <= 1) & (t_from[k + 1] - t_from[k] <= max_gap_s)
    out[good] = (1 - w[good, None]) * values[k[good]] + w[good, None] * values[k[good] + 1]
    return out


def rotation_angle_deg(b1, b2):
    """Angle [deg] of the rotation b1 b2ᵀ."""
    return float(np.rad2deg(quat.angle_between(quat.from_matrix(b1), quat.from_matrix(b2))))


def intervals(t_s, window_s, *, kind="thirds"):
    """Interval bounds over the samples: "thirds" — start, middle and end of the span (each of
    ``window_s``); "sliding" — consecutive windows of ``window_s``."""
    t0, t1 = float(np.min(t_s)), float(np.max(t_s))
    w = min(window_s, t1 - t0)
    if kind == "thirds":
        mid = 0.5 * (t0 + t1)
        return [(t0, t0 + w), (mid - w / 2, mid + w / 2), (t1 - w, t1)]
    edges = np.arange(t0, t1, window_s)
    return [(a, min(a + window_s, t1)) for a in edges if min(a + window_s, t1) - a > 0.5 * window_s]


def screen(pair_rms, pairs, sensors, noise_nT, magnitude_rms=None, *, model_error_nT=150.0, factor=1.5):
    """Flag sensors inconsistent with the others.

    A pair is inconsistent when its residual RMS exceeds ``factor`` × what the sensors' white
    noise alone gives, √(3(σ1² + σ2²)). A sensor is flagged when it is inconsistent with at least
    half of the others. Second opinion: the attitude-independent magnitude fit against IGRF,
    flagged beyond ``factor`` × √(σ² + model_error²). Returns (flags dict, reasons dict).
    """
    bad_with = {s: 0 for s in sensors}
    for (a, b), rms in zip(pairs, pair_rms, strict=True):
        expect = np.sqrt(3 * (noise_nT[a] ** 2 + noise_nT[b] ** 2))
        if not np.isfinite(rms) or rms > factor * expect:
            bad_with[a] += 1
            bad_with[b] += 1
    flags, reasons = {}, {}
    for s in sensors:
        inconsistent = bad_with[s] >= max(1, (len(sensors) - 1) / 2)
        mag_bad = False
        if magnitude_rms is not None:
            mag_bad = magnitude_rms[s] > factor * np.sqrt(noise_nT[s] ** 2 + model_error_nT**2)
        flags[s] = bool(inconsistent or mag_bad)
        reasons[s] = ", ".join(r for r, on in [(f"inconsistent with {bad_with[s]} of {len(sensors) - 1} others", inconsistent),
                                               ("disagrees with the IGRF magnitude", mag_bad)] if on) or "consistent"
    return flags, reasons


def analyse_all_pairs(tel, params, *, window_s=None, sliding=False, magnitude_check=True):
    """All pairs of the telemetry's sensors: whole-span and interval-wise fits, and screening.

    ``params`` is the parameter file (path or :class:`recon.params.SatelliteParams`). Returns the
    ``magnetometer_pair`` product (xarray Dataset, CONVENTIONS names).
    """
    import itertools

    import xarray as xr

    from .epochs import seconds_since
    from .params import load_params

    params = load_params(params)
    settings = params.methods.magnetometer_pair
    window_s = float(window_s or settings.window_s)
    min_ratio = float(settings.min_singular_ratio)
    sensors = [str(s) for s in tel["sensor"].values]
    if len(sensors) < 2:
        raise ValueError("the magnetometer check needs at least two sensors")
    epoch = tel["time_mag"].values[0]
    t = seconds_since(tel["time_mag"].values, epoch)
    mag = tel["mag"].values
    pairs = list(itertools.combinations(range(len(sensors)), 2))
    names = [f"{sensors[a]}-{sensors[b]}" for a, b in pairs]
    bounds = intervals(t, window_s, kind="sliding" if sliding else "thirds")
    n_p, n_i = len(pairs), len(bounds)
    rot = np.full((n_p, 3, 3), np.nan)
    dlt = np.full((n_p, 3), np.nan)
    rms = np.full(n_p, np.nan)
    rot_i = np.full((n_p, n_i, 3, 3), np.nan)
    dlt_i = np.full((n_p, n_i, 3), np.nan)
    rms_i = np.full((n_p, n_i), np.nan)
    sig_i = np.full((n_p, n_i), np.nan)
    dsig_i = np.full((n_p, n_i, 3), np.nan)
    sv_i = np.full((n_p, n_i, 3), np.nan)
    rej_i = np.zeros((n_p, n_i), int)
    status_i = np.full((n_p, n_i), "", dtype=object)
    for k, (a, b) in enumerate(pairs):
        for j, (lo, hi) in enumerate(bounds):
            m = (t >= lo) & (t <= hi)
            f = fit_pair(mag[m, a], mag[m, b], min_singular_ratio=min_ratio)
            rot_i[k, j], dlt_i[k, j], rms_i[k, j], sig_i[k, j] = f.rotation, f.bias_difference_nT, f.residual_rms_nT, f.rotation_sigma_rad
            dsig_i[k, j], sv_i[k, j], rej_i[k, j], status_i[k, j] = f.bias_sigma_nT, f.singular_values_nT, f.n_rejected, str(f.status)
        # whole-span estimate: the median-RMS interval's fit is not enough for a drifting sensor;
        # fit all samples of the analysed intervals together
        m = np.zeros(len(t), bool)
        for lo, hi in bounds:
            m |= (t >= lo) & (t <= hi)
        f = fit_pair(mag[m, a], mag[m, b], min_singular_ratio=min_ratio)
        rot[k], dlt[k], rms[k] = f.rotation, f.bias_difference_nT, f.residual_rms_nT
    noise = {s: float(params.magnetometers[s].noise_nT) for s in sensors}
    mag_rms = None
    mag_bias = np.full((len(sensors), 3), np.nan)
    if magnitude_check and "position" in tel:
        from .geomagnetic import igrf_greenwich
        from .orbit import Ephemeris

        eph = Ephemeris(epoch, seconds_since(tel["time_orbit"].values, epoch), tel["position"].values, tel["velocity"].values)
        r, _ = eph.state(t)
        bmag = np.linalg.norm(igrf_greenwich(r, tel["time_mag"].values), axis=1)
        mag_rms = {}
        for s, name in enumerate(sensors):
            fits = [attitude_independent_bias(mag[m, s], bmag[m]) for m in ((t >= lo) & (t <= hi) for lo, hi in bounds)]
            mag_bias[s] = np.median([f[0] for f in fits], axis=0)
            mag_rms[name] = float(np.nanmax([f[1] for f in fits]))
    pair_ids = [(sensors[a], sensors[b]) for a, b in pairs]
    # screening on the worst interval of each pair: a sensor whose offset switches on in any
    # interval is not to be trusted (spikes are already rejected inside each fit)
    flags, reasons = screen(np.nanmax(rms_i, axis=1), pair_ids, sensors, noise, mag_rms)
    ds = xr.Dataset(
        {"rotation": (("pair", "row", "col"), rot, {"long_name": "B: sensor 2 frame → sensor 1 frame"}),
         "bias_difference": (("pair", "axis"), dlt, {"units": "nT", "long_name": "Δ = b1 − B b2 in sensor 1's frame"}),
         "residual_rms": ("pair", rms, {"units": "nT", "long_name": "RMS of |h − Δ − B H|"}),
         "rotation_interval": (("pair", "interval", "row", "col"), rot_i),
         "bias_difference_interval": (("pair", "interval", "axis"), dlt_i, {"units": "nT"}),
         "bias_difference_sigma": (("pair", "interval", "axis"), dsig_i, {"units": "nT"}),
         "residual_rms_interval": (("pair", "interval"), rms_i, {"units": "nT"}),
         "rotation_sigma": (("pair", "interval"), sig_i, {"units": "rad", "long_name": "1-σ rotation angle of B"}),
         "singular_values": (("pair", "interval", "sv"), sv_i, {"units": "nT", "long_name": "RMS spread of centred sensor-2 data"}),
         "rejected": (("pair", "interval"), rej_i, {"long_name": "samples rejected as outliers"}),
         "status": (("pair", "interval"), status_i.astype(str)),
         "interval_start": ("interval", np.array([epoch + np.timedelta64(int(lo * 1e9), "ns") for lo, _ in bounds])),
         "interval_end": ("interval", np.array([epoch + np.timedelta64(int(hi * 1e9), "ns") for _, hi in bounds])),
         "sensor_flag": ("sensor", np.array([flags[s] for s in sensors], dtype=np.int8), {"long_name": "1 = do not use"}),
         "screening_reason": ("sensor", np.array([reasons[s] for s in sensors])),
         "magnitude_residual_rms": ("sensor", np.array([np.nan if mag_rms is None else mag_rms[s] for s in sensors]), {"units": "nT"}),
         "magnitude_fit_bias": (("sensor", "axis"), mag_bias, {"units": "nT", "long_name": "median over intervals of the attitude-independent bias fit"})},
        coords={"pair": names, "sensor": sensors, "axis": ["x", "y", "z"], "interval": np.arange(n_i)},
        attrs={"recommended_sensors": " ".join(s for s in sensors if not flags[s])})
    return ds
