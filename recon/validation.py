"""Accuracy of a reconstruction product against the truth of a simulated flight (any method)."""

from __future__ import annotations

import numpy as np
import xarray as xr

from . import quaternion as quat
from .epochs import seconds_since

__all__ = ["truth_at", "errors", "rms", "per_interval", "difference", "truth_omega_dot"]


def truth_at(truth: xr.Dataset, times):
    """Truth (q, ω) at product times, interpolated from the 5-s truth series.

    q by cubic Hermite interpolation with the kinematic derivative q̇ = ½ q ⊗ (0, ω − Gᵀ ω_E)
    (the truth carries ω), then renormalised; ω by a cubic spline. At 5 s and 1.2 °/s this is
    accurate to ~1e-7 rad (linear interpolation of the components would give 1e-3 rad).
    """
    from scipy.interpolate import CubicHermiteSpline, CubicSpline

    from .constants import OMEGA_EARTH

    t_truth = seconds_since(truth["time"].values, truth["time"].values[0])
    t = seconds_since(times, truth["time"].values[0])
    if t.min() < t_truth[0] - 1e-6 or t.max() > t_truth[-1] + 1e-6:
        raise ValueError("product times outside the truth span")
    i0 = max(np.searchsorted(t_truth, t.min()) - 3, 0)
    i1 = min(np.searchsorted(t_truth, t.max()) + 3, len(t_truth))
    tt = t_truth[i0:i1]
    qt = quat.make_continuous(truth["quaternion"].values[i0:i1])
    wt = truth["omega"].values[i0:i1]
    w_rel = wt - quat.rotate_inverse(qt, np.array([0.0, 0.0, OMEGA_EARTH]))
    qdot = 0.5 * quat.multiply(qt, np.concatenate([np.zeros((len(tt), 1)), w_rel], axis=1))
    q = CubicHermiteSpline(tt, qt, qdot, axis=0)(t)
    w = CubicSpline(tt, wt, axis=0)(t)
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


def difference(a: xr.Dataset, b: xr.Dataset):
    """RMS attitude angle [rad] and RMS |Δω| [rad/s] between two reconstruction products on the
    times of ``a`` inside the span of ``b`` (``b`` interpolated as :func:`truth_at` does)."""
    t = a["time"].values
    tb = b["time"].values
    sel = (t >= tb[0]) & (t <= tb[-1])
    ok_b = np.all(np.isfinite(b["quaternion"].values), axis=1)
    if not sel.any() or not ok_b.all():
        b = b.isel(time=np.flatnonzero(ok_b))
    ang, dw = errors(a.isel(time=np.flatnonzero(sel)), b)
    return rms(ang), rms(dw)


def truth_omega_dot(truth: xr.Dataset, times):
    """ω̇ [rad/s²] of the truth at ``times``: the derivative of the cubic spline through the 5-s ω
    (independent of any motion equations)."""
    from scipy.interpolate import CubicSpline

    t_truth = seconds_since(truth["time"].values, truth["time"].values[0])
    t = seconds_since(times, truth["time"].values[0])
    i0 = max(np.searchsorted(t_truth, t.min()) - 3, 0)
    i1 = min(np.searchsorted(t_truth, t.max()) + 3, len(t_truth))
    return CubicSpline(t_truth[i0:i1], truth["omega"].values[i0:i1], axis=0)(t, 1)
