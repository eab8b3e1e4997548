"""IGRF-14 in the Greenwich frame: against an independent synthesis of the same coefficients,
against ppigrf's geodetic output, and the field's expected geometry."""

import datetime as dt
import math

import numpy as np
import pytest
from scipy.special import lpmv

from recon import geomagnetic
from recon.constants import R_EARTH_IGRF


def _own_synthesis(r_m, theta, phi, when):
    """Schmidt semi-normalised spherical-harmonic sum, written here from the textbook formulas."""
    from ppigrf.ppigrf import read_shc

    g, h = read_shc()
    # IGRF coefficients are linear in time between epochs
    t = np.datetime64(when)
    idx = g.index.values.astype("datetime64[ns]")
    k = np.searchsorted(idx, t) - 1
    w = (t - idx[k]) / (idx[k + 1] - idx[k])
    gc = (1 - w) * g.iloc[k].values + w * g.iloc[k + 1].values
    hc = (1 - w) * h.iloc[k].values + w * h.iloc[k + 1].values
    nm = list(g.columns)
    a = R_EARTH_IGRF / 1e3
    r = r_m / 1e3
    x = np.cos(theta)
    br = bt = bp = 0.0
    d = 1e-7
    for (n, m), gnm, hnm in zip(nm, gc, hc, strict=True):
        norm = 1.0 if m == 0 else np.sqrt(2.0 * math.factorial(n - m) / math.factorial(n + m))
        # lpmv includes the Condon–Shortley phase (−1)^m, which Schmidt functions omit
        p = norm * (-1) ** m * lpmv(m, n, x)
        dp = norm * (-1) ** m * (lpmv(m, n, np.cos(theta + d)) - lpmv(m, n, np.cos(theta - d))) / (2 * d)
        cs = gnm * np.cos(m * phi) + hnm * np.sin(m * phi)
        br += (n + 1) * (a / r) ** (n + 2) * p * cs
        bt += -((a / r) ** (n + 2)) * dp * cs
        bp += (a / r) ** (n + 2) * m * p * (gnm * np.sin(m * phi) - hnm * np.cos(m * phi)) / np.sin(theta)
    return br, bt, bp


def test_against_independent_synthesis():
    rng = np.random.default_rng(5)
    when = "2007-09-20T06:00"
    worst = 0.0
    for _ in range(6):
        theta, phi, rad = rng.uniform(0.2, 2.9), rng.uniform(-np.pi, np.pi), rng.uniform(6.55e6, 6.8e6)
        r = rad * np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
        ours = geomagnetic.igrf_greenwich(r, np.datetime64(when))
        br, bt, bp = _own_synthesis(rad, theta, phi, when)
        ref = geomagnetic._spherical_to_greenwich(br, bt, bp, theta, phi)
        worst = max(worst, np.abs(ours - ref).max())
    print(f"IGRF vs own Schmidt synthesis: max component difference {worst:.2e} nT")
    assert worst <= 1.0


def test_magnitude_matches_ppigrf_geodetic_and_points_north_down():
    import ppigrf

    from recon.frames import geodetic_from_greenwich

    lat, lon, h = np.deg2rad(50.0), np.deg2rad(30.0), 300e3
    # geodetic → Greenwich (WGS-84)
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    n = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    r = np.array([(n + h) * np.cos(lat) * np.cos(lon), (n + h) * np.cos(lat) * np.sin(lon), (n * (1 - e2) + h) * np.sin(lat)])
    assert np.isclose(geodetic_from_greenwich(r)[2], h, atol=1e-3)
    b = geomagnetic.igrf_greenwich(r, np.datetime64("2007-09-20"))
    be, bn, bu = ppigrf.igrf(np.rad2deg(lon), np.rad2deg(lat), h / 1e3, dt.datetime(2007, 9, 20))
    assert abs(np.linalg.norm(b) - np.sqrt(be**2 + bn**2 + bu**2).item()) < 1e-6 * np.linalg.norm(b)
    north = np.array([-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)])
    up = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    assert b @ north > 0 and b @ up < 0  # north-and-down
    assert abs(b @ north - bn.item()) < 1.0 and abs(b @ up - bu.item()) < 1.0


def test_time_interpolation_is_exact():
    r = np.array([[6.7e6, 1e5, 2e5]] * 3)
    t = np.array(["2007-09-14", "2007-09-20", "2007-09-26"], dtype="datetime64[ns]")
    b_joint = geomagnetic.igrf_greenwich(r, t)
    b_single = np.array([geomagnetic.igrf_greenwich(r[i], t[i]) for i in range(3)])
    assert np.abs(b_joint - b_single).max() < 1e-6


def test_dates_outside_igrf_raise():
    with pytest.raises(ValueError, match="1900–2030"):
        geomagnetic.igrf_greenwich(np.array([7e6, 0, 0]), np.datetime64("2031-01-02"))
    with pytest.raises(ValueError, match="outside the Earth"):
        geomagnetic.igrf_greenwich(np.array([1e6, 0, 0]), np.datetime64("2007-01-02"))
