"""Geomagnetic field: IGRF-14 along the orbit, Cartesian components in the Greenwich frame [nT].

Uses ``ppigrf`` (pure Python, ships IGRF-14). IGRF coefficients are linear in time between its
5-year epochs, so the field at a point is linear in time too: we evaluate each point at the two
ends of each epoch segment that the data span touches and interpolate linearly — exact, and it
avoids ppigrf's outer product over dates. Dates outside 1900–2030 raise (ppigrf only prints).
"""

from __future__ import annotations

import contextlib
import io

import numpy as np

from .constants import R_EARTH_IGRF
from .epochs import decimal_year

__all__ = ["IGRF_FIRST_YEAR", "IGRF_LAST_YEAR", "igrf_greenwich"]

IGRF_FIRST_YEAR, IGRF_LAST_YEAR = 1900.0, 2030.0


def _spherical_to_greenwich(br, bt, bp, theta, phi):
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    return np.stack([br * st * cp + bt * ct * cp - bp * sp, br * st * sp + bt * ct * sp + bp * cp, br * ct - bt * st], -1)


def _check_dates(years):
    if np.any(~np.isfinite(years)) or np.any(years < IGRF_FIRST_YEAR) or np.any(years > IGRF_LAST_YEAR):
        raise ValueError(f"IGRF-14 covers {IGRF_FIRST_YEAR:.0f}–{IGRF_LAST_YEAR:.0f}; "
                         f"got dates {np.nanmin(years):.3f}…{np.nanmax(years):.3f}")


def _datetime(year):
    import datetime as dt

    y = int(np.floor(year))
    start, end = dt.datetime(y, 1, 1), dt.datetime(y + 1, 1, 1)
    return start + (end - start) * (year - y)


def igrf_greenwich(r_greenwich_m, times, max_degree: int = 13) -> np.ndarray:
    """IGRF-14 field [nT] at Greenwich positions (..., 3) [m] and UTC datetime64 times (...).

    Returns Cartesian components B_Y in the Greenwich frame, shape (..., 3).
    """
    import ppigrf

    r = np.asarray(r_greenwich_m, dtype=float)
    years = np.broadcast_to(decimal_year(times), r.shape[:-1]).ravel()
    _check_dates(years)
    flat = r.reshape(-1, 3)
    rad = np.linalg.norm(flat, axis=-1)
    if np.any(rad < 0.9 * R_EARTH_IGRF) or not np.all(np.isfinite(rad)):
        raise ValueError("positions must be finite and outside the Earth")
    theta = np.arccos(np.clip(flat[:, 2] / rad, -1, 1))
    phi = np.arctan2(flat[:, 1], flat[:, 0])
    # IGRF epochs are every 5 years: split the span at them, evaluate at segment ends
    y0, y1 = years.min(), years.max()
    knots = np.unique(np.concatenate([[y0, y1], np.arange(np.ceil(y0 / 5) * 5, y1, 5.0)]))
    if len(knots) == 1:
        knots = np.array([y0, y0 + 1e-3])
    dates = [_datetime(k) for k in knots]
    with contextlib.redirect_stdout(io.StringIO()):
        br, bt, bp = ppigrf.igrf_gc(rad / 1e3, np.degrees(theta), np.degrees(phi), dates, max_degree=max_degree)
    b_knots = _spherical_to_greenwich(br, bt, bp, theta, phi)  # (n_knots, n_points, 3)
    seg = np.clip(np.searchsorted(knots, years, side="right") - 1, 0, len(knots) - 2)
    # ppigrf interpolates linearly in time (not in decimal year, which is not linear in time across
    # years of different length): weights from the datetimes themselves
    t_ns = np.broadcast_to(np.asarray(times, dtype="datetime64[ns]"), r.shape[:-1]).ravel().astype(np.int64).astype(float)
    k_ns = np.array([np.datetime64(d, "ns") for d in dates]).astype(np.int64).astype(float)
    w = ((t_ns - k_ns[seg]) / (k_ns[seg + 1] - k_ns[seg]))[:, None]
    idx = np.arange(len(flat))
    b = (1 - w) * b_knots[seg, idx] + w * b_knots[seg + 1, idx]
    return b.reshape(r.shape)
