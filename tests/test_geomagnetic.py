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
    """igrf_greenwich evaluates ppigrf only at knot dates (IGRF epochs and the span ends) and
    interpolates linearly between them. Against ppigrf.igrf_gc called at each exact date, its
    spherical components (Br outward, Bθ southward, Bφ eastward) turned into Greenwich Cartesian
    here: random positions, a 2003 → 2011 span crossing the 2005 and 2010 epochs, dates just
    either side of them, mid-segment dates, and a single-date call."""
    import ppigrf

    def cartesian(br, bt, bp, th, ph):
        e_r = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        e_t = np.array([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th)])  # ∂/∂θ: southward
        e_p = np.array([-np.sin(ph), np.cos(ph), 0.0])  # eastward
        return br * e_r + bt * e_t + bp * e_p

    rng = np.random.default_rng(2005)
    special = np.array(["2003-03-01T06:00", "2004-02-29T12:00", "2004-12-31T23:00", "2005-01-01T00:00", "2005-01-01T01:00",
                        "2006-03-03", "2007-09-20T06:00", "2008-08-08T08:08", "2009-12-31T22:30", "2010-01-01T00:00",
                        "2010-01-01T03:00", "2011-02-10T12:00"], dtype="datetime64[ns]")
    n = 48
    t = np.concatenate([special, np.datetime64("2003-03-01T06:00", "ns")
                        + rng.uniform(0, 7.9 * 365.25 * 86400, n - len(special)).astype("timedelta64[s]")])
    th, ph, rad = np.arccos(rng.uniform(-0.97, 0.97, n)), rng.uniform(-np.pi, np.pi, n), rng.uniform(6.55e6, 7.2e6, n)
    r = rad[:, None] * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    ours = geomagnetic.igrf_greenwich(r, t)
    ref = np.empty_like(ours)
    for i in range(n):
        br, bt, bp = ppigrf.igrf_gc(rad[i] / 1e3, np.degrees(th[i]), np.degrees(ph[i]), t[i].astype("datetime64[us]").item())
        ref[i] = cartesian(br.item(), bt.item(), bp.item(), th[i], ph[i])
    err = np.abs(ours - ref).max(-1)
    single = geomagnetic.igrf_greenwich(r[6], t[6])  # one date: no epoch inside the span
    worst = max(err.max(), np.abs(single - ref[6]).max())
    print(f"\nIGRF time interpolation vs ppigrf at each exact date: max component difference {worst:.2e} nT "
          f"(at {t[err.argmax()]}); |B| {np.linalg.norm(ref, axis=-1).min():.0f}–{np.linalg.norm(ref, axis=-1).max():.0f} nT")
    assert worst <= 1e-3, f"{worst:.3e} nT at {t[err.argmax()]}"


def test_dates_outside_igrf_raise():
    with pytest.raises(ValueError, match="1900–2030"):
        geomagnetic.igrf_greenwich(np.array([7e6, 0, 0]), np.datetime64("2031-01-02"))
    with pytest.raises(ValueError, match="outside the Earth"):
        geomagnetic.igrf_greenwich(np.array([1e6, 0, 0]), np.datetime64("2007-01-02"))
