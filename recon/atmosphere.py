"""Upper-atmosphere density by GOST R 25645.166-2004 (120–1500 km), the estimator's model.

ρ = ρ_n(h) · K0 · (1 + K1 + K2 + K3 + K4), with the night density
ρ_n = ρ0 exp(a0 + a1 h + … + a6 h⁶) and the factors

* K0 = 1 + K0'(h) (F81 − F0)/F0                              (solar-activity level),
* K1 = K1'(h) cos^{n(h)}(φ/2), cos(φ/2) = √((1 + cos φ)/2)     (diurnal bulge),
* K2 = K2'(h) A(d)                                            (semi-annual effect),
* K3 = K3'(h) (F10.7 − F81)/(F81 + |F10.7 − F81|)             (daily flux deviation),
* K4 = K4'(h) K4''(Kp)                                        (geomagnetic activity),

where each primed factor is a 4th-degree polynomial in h [km] whose coefficients depend on the
height range and on the tabulated F0 nearest to F81 (Tables 2–3 of the standard, stored in
``recon/data``). φ is the angle between the point and the density-bulge apex, which lags the
Sun by φ1 in right ascension. Heights are geodetic (WGS-84) in km.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numba
import numpy as np

from . import frames
from .frames import geodetic_from_greenwich, gmst, sun_direction_inertial

# frames' formulas, compiled for the one-point density (the same lines as the array versions use)
_geodetic_latitude_height = numba.njit(cache=True)(frames.geodetic_latitude_height)
_sun_right_ascension_declination = numba.njit(cache=True)(frames.sun_right_ascension_declination)
_gmst_of_julian_date = numba.njit(cache=True)(frames.gmst_of_julian_date)

__all__ = ["H_MIN_KM", "H_MAX_KM", "tables", "f0_column", "night_density", "factor_polynomial", "kp_factor", "semiannual",
           "SolarGeomagnetic", "density", "compiled_tables", "density_point"]

H_MIN_KM, H_MAX_KM = 120.0, 1500.0


@lru_cache(maxsize=1)
def tables() -> dict:
    """Coefficient tables of the standard (as stored in ``recon/data``)."""
    with resources.files("recon").joinpath("data/gost_r_25645_166_2004.json").open() as f:
        doc = json.load(f)
    low, high, common = doc["low"], doc["high"], doc["common"]
    out = {"rho0": doc["rho0_kg_m3"], "F0": np.array(doc["F0"], float)}
    for name in "abcdel":
        lo = np.array(low[name])
        hi = np.array(high.get(name, low[name]))
        h_switch = np.array(high.get(f"{name}_h", [H_MAX_KM] * 7), float)
        out[name] = (lo, hi, h_switch)
    out["n"] = np.array(common["n"])
    out["phi1"] = np.array(common["phi1"])
    out["e5_8"] = np.array(common["e5_8"])
    out["A"] = np.array(common["A"])
    return out


def _check_height(h_km):
    h = np.asarray(h_km, dtype=float)
    bad = ~np.isfinite(h) | (h < H_MIN_KM) | (h > H_MAX_KM)
    if np.any(bad):
        raise ValueError(
            f"GOST R 25645.166-2004 is defined for heights {H_MIN_KM:g}–{H_MAX_KM:g} km; "
            f"got {np.asarray(h)[bad].ravel()[:3]} km"
        )
    return h


def f0_column(f81) -> np.ndarray:
    """Index of the tabulated F0 (75…250) nearest to F81."""
    f0 = tables()["F0"]
    f81 = np.asarray(f81, dtype=float)
    if np.any(~np.isfinite(f81) | (f81 <= 0)):
        raise ValueError(f"F81 must be a positive solar flux in sfu, got {f81}")
    return np.argmin(np.abs(f81[..., None] - f0), axis=-1)


def _poly(name, h, col):
    lo, hi, h_switch = tables()[name]
    coef = np.where((h > h_switch[col])[..., None], hi[:, col].T, lo[:, col].T)
    return np.polynomial.polynomial.polyval(h, coef.T, tensor=False) if coef.ndim > 1 else np.polyval(coef[::-1], h)


def night_density(h_km, col) -> np.ndarray:
    """ρ_n [kg/m³] at geodetic height h [km] for F0 column ``col`` (Table 4 checks it)."""
    h = _check_height(h_km)
    col = np.broadcast_to(col, h.shape)
    return tables()["rho0"] * np.exp(_poly("a", h, col))


def factor_polynomial(which: str, h_km, col) -> np.ndarray:
    """The height factors K0'…K4' (``which`` = "K0"…"K4"; Tables 5–9 check them)."""
    name = {"K0": "l", "K1": "c", "K2": "d", "K3": "b", "K4": "e"}[which]
    h = _check_height(h_km)
    return _poly(name, h, np.broadcast_to(col, h.shape))


def kp_factor(kp, col) -> np.ndarray:
    """K4''(Kp) = e5 + e6 Kp + e7 Kp² + e8 Kp³ for daily-mean Kp (Table 10 checks it)."""
    kp = np.asarray(kp, dtype=float)
    if np.any(~np.isfinite(kp) | (kp < 0) | (kp > 9)):
        raise ValueError(f"Kp must lie in 0…9, got {kp}")
    e = tables()["e5_8"][:, np.broadcast_to(col, kp.shape)]
    return e[0] + kp * (e[1] + kp * (e[2] + kp * e[3]))


def semiannual(day_of_year) -> np.ndarray:
    """A(d), the semi-annual variation polynomial of Table 1 in the day of the year."""
    return np.polynomial.polynomial.polyval(np.asarray(day_of_year, float), tables()["A"])


@dataclass(frozen=True)
class SolarGeomagnetic:
    """Indices for one density evaluation: F10.7 and F81 [sfu], daily-mean Kp."""

    f107: float | np.ndarray
    f81: float | np.ndarray
    kp: float | np.ndarray


def density(r_greenwich_m, times, indices: SolarGeomagnetic) -> np.ndarray:
    """Density [kg/m³] at Greenwich positions (m) and UTC datetime64 times.

    Parameters
    ----------
    r_greenwich_m : (..., 3) array
    times : datetime64 array broadcastable to r[..., 0]
    indices : SolarGeomagnetic
        The solar and geomagnetic indices (already lagged as the standard prescribes; see
        :func:`recon.spaceweather.gost_indices`).
    """
    from .epochs import day_of_year

    r = np.asarray(r_greenwich_m, dtype=float)
    _, _, h_m = geodetic_from_greenwich(r)
    h = _check_height(h_m / 1000.0)
    t = tables()
    f81 = np.broadcast_to(np.asarray(indices.f81, float), h.shape)
    f107 = np.broadcast_to(np.asarray(indices.f107, float), h.shape)
    col = f0_column(f81)
    f0 = t["F0"][col]
    k0 = 1.0 + factor_polynomial("K0", h, col) * (f81 - f0) / f0

    _, alpha_s, delta_s = sun_direction_inertial(times)
    beta = alpha_s - gmst(times) + t["phi1"][col]
    rn = np.linalg.norm(r, axis=-1)
    cos_phi = (r[..., 2] * np.sin(delta_s) + np.cos(delta_s) * (r[..., 0] * np.cos(beta) + r[..., 1] * np.sin(beta))) / rn
    n_exp = t["n"][0] + h * (t["n"][1] + h * t["n"][2])
    half = np.sqrt(np.clip((1.0 + cos_phi) / 2.0, 0.0, 1.0))
    k1 = factor_polynomial("K1", h, col) * half**n_exp
    k2 = factor_polynomial("K2", h, col) * semiannual(day_of_year(times))
    k3 = factor_polynomial("K3", h, col) * (f107 - f81) / (f81 + np.abs(f107 - f81))
    k4 = factor_polynomial("K4", h, col) * kp_factor(np.broadcast_to(indices.kp, h.shape), col)
    return night_density(h, col) * k0 * (1.0 + k1 + k2 + k3 + k4)


# ------------------------------------------------------------------------ compiled, one point
_POLY_ORDER = "alcdbe"  # ρ_n's exponent, then K0'…K4': the first axis of the packed polynomials


@lru_cache(maxsize=1)
def compiled_tables() -> tuple:
    """The tables of :func:`tables` packed as arrays for :func:`density_point`.

    Returns
    -------
    (poly, h_switch, f0, rho0, n, phi1, e5_8, a_semiannual)
        ``poly`` (2, 6, 7, 7): [below/above the switch height, polynomial ("a", "l", "c", "d",
        "b", "e": ρ_n's exponent and K0'…K4'), coefficient (ascending, zero-padded), F0 column];
        ``h_switch`` (6, 7) [km]; the rest as in :func:`tables`.
    """
    t = tables()
    poly = np.zeros((2, len(_POLY_ORDER), 7, len(t["F0"])))
    switch = np.empty((len(_POLY_ORDER), len(t["F0"])))
    for k, name in enumerate(_POLY_ORDER):
        lo, hi, h_switch = t[name]
        poly[0, k, :len(lo)], poly[1, k, :len(hi)], switch[k] = lo, hi, h_switch
    return (poly, switch, np.ascontiguousarray(t["F0"], float), float(t["rho0"]), np.asarray(t["n"], float),
            np.asarray(t["phi1"], float), np.ascontiguousarray(t["e5_8"], float), np.asarray(t["A"], float))


@numba.njit(cache=True)
def _poly_point(poly, switch, k, h, col):
    """Polynomial ``k`` of the packed tables at height h [km] (Horner, as ``_poly``)."""
    side = 1 if h > switch[k, col] else 0
    acc = 0.0
    for i in range(poly.shape[2] - 1, -1, -1):
        acc = acc * h + poly[side, k, i, col]
    return acc


@numba.njit(cache=True)
def density_point(x, y, z, jd, day_of_year, f107, f81, kp, poly, switch, f0s, rho0, n_coef, phi1, e5_8, a_semi):
    """GOST density [kg/m³] at one Greenwich position (x, y, z) [m], compiled: the arithmetic of
    :func:`density` (and of the frames' geodetic height, Sun and GMST it calls) for one point, so
    that a compiled orbit right-hand side can evaluate it at every stage.

    Parameters
    ----------
    x, y, z : float
        Greenwich position [m].
    jd : float
        Julian date (UTC) of the time.
    day_of_year : float
        Fractional day of the year of the time (:func:`recon.epochs.day_of_year`).
    f107, f81, kp : float
        The indices (already lagged, :func:`recon.spaceweather.gost_indices`).
    poly, switch, f0s, rho0, n_coef, phi1, e5_8, a_semi
        :func:`compiled_tables`.

    Returns
    -------
    float
        ρ, or NaN outside the standard's heights (the caller says so; :func:`density` raises).
    """
    h = _geodetic_latitude_height(x, y, z)[1] / 1000.0
    if not (h >= 120.0 and h <= 1500.0):  # H_MIN_KM, H_MAX_KM (also NaN)
        return np.nan
    col = 0
    for j in range(1, f0s.shape[0]):  # the F0 nearest to F81, the first on a tie (np.argmin)
        if abs(f81 - f0s[j]) < abs(f81 - f0s[col]):
            col = j
    f0 = f0s[col]
    k0 = 1.0 + _poly_point(poly, switch, 1, h, col) * (f81 - f0) / f0
    alpha_s, delta_s = _sun_right_ascension_declination(jd - 2451545.0)
    beta = alpha_s - _gmst_of_julian_date(jd) + phi1[col]
    rn = np.sqrt(x * x + y * y + z * z)
    cos_phi = (z * np.sin(delta_s) + np.cos(delta_s) * (x * np.cos(beta) + y * np.sin(beta))) / rn
    n_exp = n_coef[0] + h * (n_coef[1] + h * n_coef[2])
    half = np.sqrt(min(max((1.0 + cos_phi) / 2.0, 0.0), 1.0))
    k1 = _poly_point(poly, switch, 2, h, col) * half**n_exp
    semi = 0.0
    for i in range(a_semi.shape[0] - 1, -1, -1):
        semi = semi * day_of_year + a_semi[i]
    k2 = _poly_point(poly, switch, 3, h, col) * semi
    k3 = _poly_point(poly, switch, 4, h, col) * (f107 - f81) / (f81 + abs(f107 - f81))
    k4 = _poly_point(poly, switch, 5, h, col) * (e5_8[0, col] + kp * (e5_8[1, col] + kp * (e5_8[2, col] + kp * e5_8[3, col])))
    return rho0 * np.exp(_poly_point(poly, switch, 0, h, col)) * k0 * (1.0 + k1 + k2 + k3 + k4)
