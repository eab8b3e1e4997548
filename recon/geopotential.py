"""Earth's gravity field: spherical-harmonic acceleration in the Greenwich frame.

Coefficients are EGM2008 (fully normalised, tide-free) as shipped with the ``brahe`` package,
truncated to degree and order 16 by default; the acceleration uses the V/W recursion of
Montenbruck & Gill (2000, §3.2.5) on de-normalised coefficients, compiled with numba because it
is evaluated at every integrator stage.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from math import factorial, sqrt

import numba
import numpy as np

__all__ = ["GravityField", "egm2008", "potential", "acceleration"]


@dataclass(frozen=True)
class GravityField:
    """Un-normalised coefficients C[n, m], S[n, m] (n ≤ degree), GM [m³/s²], radius [m]."""

    c: np.ndarray
    s: np.ndarray
    gm: float
    radius: float
    degree: int
    name: str


@lru_cache(maxsize=4)
def egm2008(degree: int = 16) -> GravityField:
    """EGM2008 to ``degree`` × ``degree`` from the installed brahe package (offline)."""
    import brahe

    if not 2 <= degree <= 120:
        raise ValueError(f"degree must lie in 2…120, got {degree}")
    model = brahe.GravityModel.from_model_type(brahe.GravityModelType.EGM2008_120)
    c = np.zeros((degree + 1, degree + 1))
    s = np.zeros_like(c)
    for n in range(degree + 1):
        for m in range(n + 1):
            cb, sb = model.get(n, m)
            norm = sqrt((2 - (m == 0)) * (2 * n + 1) * factorial(n - m) / factorial(n + m))
            c[n, m], s[n, m] = cb * norm, sb * norm
    c[0, 0] = 1.0
    return GravityField(c, s, float(model.gm), float(model.radius), degree, f"EGM2008 {degree}x{degree}")


@numba.njit(cache=True)
def _vw(r, radius, n1):
    """V/W recursion (Montenbruck & Gill eq. 3.29-3.31) up to degree n1 − 1."""
    x, y, z = r[0], r[1], r[2]
    r2 = x * x + y * y + z * z
    rho = radius * radius / r2
    x0, y0, z0 = x * radius / r2, y * radius / r2, z * radius / r2
    v = np.zeros((n1, n1))
    w = np.zeros((n1, n1))
    v[0, 0] = radius / sqrt(r2)
    for m in range(n1):
        if m > 0:
            v[m, m] = (2 * m - 1) * (x0 * v[m - 1, m - 1] - y0 * w[m - 1, m - 1])
            w[m, m] = (2 * m - 1) * (x0 * w[m - 1, m - 1] + y0 * v[m - 1, m - 1])
        if m + 1 < n1:
            v[m + 1, m] = (2 * m + 1) * z0 * v[m, m]
            w[m + 1, m] = (2 * m + 1) * z0 * w[m, m]
        for n in range(m + 2, n1):
            v[n, m] = ((2 * n - 1) * z0 * v[n - 1, m] - (n + m - 1) * rho * v[n - 2, m]) / (n - m)
            w[n, m] = ((2 * n - 1) * z0 * w[n - 1, m] - (n + m - 1) * rho * w[n - 2, m]) / (n - m)
    return v, w


@numba.njit(cache=True)
def _accel(r, c, s, gm, radius, nmax):
    v, w = _vw(r, radius, nmax + 2)
    ax = ay = az = 0.0
    for m in range(nmax + 1):
        for n in range(m, nmax + 1):
            cnm, snm = c[n, m], s[n, m]
            if m == 0:
                ax -= cnm * v[n + 1, 1]
                ay -= cnm * w[n + 1, 1]
                az += (n + 1) * (-cnm * v[n + 1, 0])
            else:
                fac = 0.5 * (n - m + 1) * (n - m + 2)
                ax += 0.5 * (-cnm * v[n + 1, m + 1] - snm * w[n + 1, m + 1]) + fac * (
                    cnm * v[n + 1, m - 1] + snm * w[n + 1, m - 1])
                ay += 0.5 * (-cnm * w[n + 1, m + 1] + snm * v[n + 1, m + 1]) + fac * (
                    -cnm * w[n + 1, m - 1] + snm * v[n + 1, m - 1])
                az += (n - m + 1) * (-cnm * v[n + 1, m] - snm * w[n + 1, m])
    k = gm / (radius * radius)
    return np.array([k * ax, k * ay, k * az])


@numba.njit(cache=True)
def _potential(r, c, s, gm, radius, nmax):
    n1 = nmax + 1
    v, w = _vw(r, radius, n1)
    u = 0.0
    for n in range(n1):
        for m in range(n + 1):
            u += c[n, m] * v[n, m] + s[n, m] * w[n, m]
    return gm / radius * u


def potential(r_greenwich_m, field: GravityField | None = None) -> float:
    """Gravitational potential U [m²/s²] (positive, U = GM/r for the central term) at one point."""
    field = field or egm2008(16)
    return _potential(np.asarray(r_greenwich_m, float), field.c, field.s, field.gm, field.radius, field.degree)


def acceleration(r_greenwich_m, field: GravityField | None = None) -> np.ndarray:
    """Gravitational acceleration [m/s²] at Greenwich position(s) ``r`` [m], shape (..., 3)."""
    field = field or egm2008(16)
    r = np.asarray(r_greenwich_m, dtype=float)
    if r.shape[-1] != 3 or not np.all(np.isfinite(r)):
        raise ValueError("position must be finite with 3 components")
    if np.any(np.linalg.norm(r, axis=-1) < 0.9 * field.radius):
        raise ValueError("position is inside the Earth: the geopotential series diverges there")
    flat = r.reshape(-1, 3)
    out = np.empty_like(flat)
    for i in range(len(flat)):
        out[i] = _accel(flat[i], field.c, field.s, field.gm, field.radius, field.degree)
    return out.reshape(r.shape)
