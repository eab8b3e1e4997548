"""Accuracy of a reconstruction product against the truth of a simulated flight (any method)."""

from __future__ import annotations

import numpy as np
import xarray as xr

from . import quaternion as quat
from .epochs import seconds_since


def truth_at(truth: xr.Dataset, times):
    """Truth (q, ω) at product times, by interpolation of the 5-s truth series (quaternions
    are interpolated component-wise and renormalised: at 5 s the error is < 1e-6 rad)."""
    t_truth = seconds_since(truth["time"].values, truth["time"].values[0])
    t = seconds_since(times, truth["time"].values[0])
    if t.min() < t_truth[0] - 1e-6 or t.max() > t_truth[-1] + 1e-6:
        raise ValueError("product times outside the truth span")
    q = np.stack([np.interp(t, t_truth, truth["quaternion"].values[:, i]) for i in range(4)], -1)
    w = np.stack([np.interp(t, t_truth, truth["omega"].values[:, i]) for i in range(3)], -1)
    return quat.normalize(q), w


def errors(product: xr.Dataset, truth: xr.Dataset):
    """Attitude error angle [rad] and |ω − ω_true| [rad/s] at the product times (NaN where the
    product has no solution)."""
    q, w = product["quaternion"].values, product["omega"].values
    ok = np.all(np.isfinite(q), axis=1)
    qt, wt = truth_at(truth, product["time"].values)
    ang = np.full(len(q), np.nan)
    ang[ok] = quat.angle_between(quat.normalize(q[ok]), qt[ok])
    dw = np.linalg.norm(w - wt, axis=1)
    return ang, dw


def rms(x):
    x = np.asarray(x)[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if len(x) else np.nan


def per_interval(product: xr.Dataset, truth: xr.Dataset):
    """Per-interval RMS attitude error [rad] and ω error [rad/s] of the stitched series, using
    the interval that owns each time (``interval_index``)."""
    ang, dw = errors(product, truth)
    own = product["interval_index"].values
    n = product.sizes["interval"]
    a = np.array([rms(ang[own == k]) for k in range(n)])
    w = np.array([rms(dw[own == k]) for k in range(n)])
    return a, w
