"""Motion of the centre of mass in the Greenwich frame (METHODS.md §1a).

    r̈ = g(r) − 2 ω_E × ṙ − ω_E × (ω_E × r) − ½ (C_D A / m) ρ |ṙ| ṙ

with g the 16×16 geopotential (:mod:`recon.geopotential`), ρ the GOST R 25645.166-2004
density (or any density function; the simulator uses NRLMSIS) and ṙ, relative to the Greenwich
frame, the velocity relative to the atmosphere rotating with the Earth. The ballistic
coefficient C_D A / m and the atmosphere indices are constant over one propagation. DOP853
with dense output gives r(t), v(t) anywhere in the span.

Every orbit object has ``epoch`` (datetime64, UTC), ``t_span`` (s from the epoch) and
``state(t_s) -> (r_greenwich_m, v_greenwich_m_s)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicHermiteSpline

from . import geopotential
from .constants import OMEGA_EARTH_VECTOR
from .epochs import as_datetime64, at_seconds, seconds_since
from .frames import teme_to_greenwich

__all__ = ["DensityFunction", "gost_density_function", "Drag", "acceleration_greenwich", "PropagatedOrbit", "propagate",
           "Ephemeris", "tle_checksum_ok", "tle_checksum", "TLEOrbit"]


DensityFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(r_greenwich_m (..., 3), times datetime64 (...)) -> density kg/m³."""


def gost_density_function(epoch, t_span_s, override: dict | None = None) -> DensityFunction:
    """GOST density with the indices of the dates (constant per UTC day of the lagged time)."""
    from . import atmosphere, spaceweather

    def rho(r, times):
        return atmosphere.density(r, times, spaceweather.gost_indices(times, override))

    spaceweather.gost_indices(at_seconds(np.array(t_span_s, float), epoch), override)  # fail early
    return rho


@dataclass
class Drag:
    """Drag parameters: ballistic coefficient C_D A / m [m²/kg] and a density function."""

    ballistic_m2_kg: float
    density: DensityFunction


def acceleration_greenwich(t_s, r, v, epoch, field: geopotential.GravityField, drag: Drag | None):
    """Acceleration r̈ in the Greenwich frame [m/s²] (rotating-frame terms included)."""
    a = geopotential._accel(r, field.c, field.s, field.gm, field.radius, field.degree)
    a = a - 2.0 * np.cross(OMEGA_EARTH_VECTOR, v) - np.cross(OMEGA_EARTH_VECTOR, np.cross(OMEGA_EARTH_VECTOR, r))
    if drag is not None and drag.ballistic_m2_kg:
        rho = drag.density(r, at_seconds(t_s, epoch))
        a = a - 0.5 * drag.ballistic_m2_kg * float(rho) * np.linalg.norm(v) * v
    return a


@dataclass
class PropagatedOrbit:
    """Orbit integrated with DOP853; dense output over ``t_span``."""

    epoch: np.datetime64
    t_span: tuple[float, float]
    solution: object = field(repr=False)
    nfev: int = 0

    def state(self, t_s):
        t = np.asarray(t_s, dtype=float)
        lo, hi = min(self.t_span), max(self.t_span)
        if np.any((t < lo - 1e-6) | (t > hi + 1e-6)):
            raise ValueError(f"time outside the propagated span {lo:g}…{hi:g} s")
        y = self.solution(t)
        return np.moveaxis(y[:3], 0, -1), np.moveaxis(y[3:], 0, -1)


def propagate(r0_greenwich_m, v0_greenwich_m_s, epoch, duration_s, *, field=None, drag: Drag | None = None,
              rtol=1e-11, atol=1e-4, max_step=np.inf) -> PropagatedOrbit:
    """Integrate the centre-of-mass motion from a Greenwich state at ``epoch`` for ``duration_s``.

    Raises ``RuntimeError`` (naming the time reached) if the integrator cannot finish, e.g. when
    the orbit decays below the atmosphere model's range.
    """
    epoch = as_datetime64(epoch)
    field = field or geopotential.egm2008(16)
    y0 = np.concatenate([np.asarray(r0_greenwich_m, float), np.asarray(v0_greenwich_m_s, float)])
    if y0.shape != (6,) or not np.all(np.isfinite(y0)):
        raise ValueError(f"initial state must be 6 finite numbers, got {y0}")
    if np.linalg.norm(y0[:3]) < field.radius + 100e3:
        raise ValueError(f"initial radius {np.linalg.norm(y0[:3]):.0f} m is below 100 km altitude")

    def rhs(t, y):
        return np.concatenate([y[3:], acceleration_greenwich(t, y[:3], y[3:], epoch, field, drag)])

    try:
        sol = solve_ivp(rhs, (0.0, float(duration_s)), y0, method="DOP853", rtol=rtol, atol=atol,
                        dense_output=True, max_step=max_step)
    except ValueError as exc:  # e.g. the density model leaving its height range
        raise RuntimeError(f"orbit propagation failed: {exc}") from exc
    if sol.status != 0:
        raise RuntimeError(f"orbit propagation stopped at t = {sol.t[-1]:.1f} s of {duration_s} s: {sol.message}")
    return PropagatedOrbit(epoch, (0.0, float(duration_s)), sol.sol, sol.nfev)


@dataclass
class Ephemeris:
    """Tabulated Greenwich positions/velocities, interpolated by cubic Hermite splines."""

    epoch: np.datetime64
    t_s: np.ndarray
    r_greenwich_m: np.ndarray
    v_greenwich_m_s: np.ndarray

    def __post_init__(self):
        t = np.asarray(self.t_s, float)
        if t.ndim != 1 or len(t) < 2 or np.any(np.diff(t) <= 0):
            raise ValueError("orbit times must be strictly increasing (at least two)")
        if not (np.all(np.isfinite(self.r_greenwich_m)) and np.all(np.isfinite(self.v_greenwich_m_s))):
            raise ValueError("orbit position/velocity contain non-finite values")
        # velocity is the derivative of position; acceleration splines from velocity
        self._r = CubicHermiteSpline(t, self.r_greenwich_m, self.v_greenwich_m_s, axis=0)
        acc = np.array([acceleration_greenwich(0.0, r, v, self.epoch, geopotential.egm2008(8), None)
                        for r, v in zip(self.r_greenwich_m, self.v_greenwich_m_s, strict=True)])
        self._v = CubicHermiteSpline(t, self.v_greenwich_m_s, acc, axis=0)
        self.t_span = (float(t[0]), float(t[-1]))

    def state(self, t_s):
        t = np.asarray(t_s, float)
        if np.any((t < self.t_span[0] - 1e-6) | (t > self.t_span[1] + 1e-6)):
            raise ValueError(f"time outside the orbit ephemeris {self.t_span[0]:g}…{self.t_span[1]:g} s")
        return self._r(t), self._v(t)


# ---------------------------------------------------------------------------------------- TLE
def tle_checksum_ok(line: str) -> bool:
    """NORAD modulo-10 checksum of a TLE line."""
    if len(line) < 69:
        return False
    s = sum(int(c) if c.isdigit() else (1 if c == "-" else 0) for c in line[:68])
    return line[68].isdigit() and s % 10 == int(line[68])


def tle_checksum(line68: str) -> str:
    """The line with its checksum digit appended (for writing synthetic TLEs)."""
    s = sum(int(c) if c.isdigit() else (1 if c == "-" else 0) for c in line68[:68])
    return line68[:68] + str(s % 10)


@dataclass
class TLEOrbit:
    """Orbit from NORAD two-line elements through SGP4, returned in the Greenwich frame."""

    line1: str
    line2: str
    epoch: np.datetime64
    max_age_days: float = 5.0

    def __post_init__(self):
        from sgp4.api import Satrec

        for i, line in enumerate((self.line1, self.line2), 1):
            if not tle_checksum_ok(line):
                raise ValueError(f"TLE line {i} fails its checksum: {line!r}")
        self._sat = Satrec.twoline2rv(self.line1, self.line2)
        jd = self._sat.jdsatepoch + self._sat.jdsatepochF
        self.tle_epoch = np.datetime64("2000-01-01T12:00", "ns") + np.timedelta64(int(round((jd - 2451545.0) * 86400e9)), "ns")
        self.epoch = as_datetime64(self.epoch)
        self.t_span = (-np.inf, np.inf)

    def state(self, t_s):
        t = np.atleast_1d(np.asarray(t_s, float))
        times = at_seconds(t, self.epoch)
        age = np.abs(seconds_since(times, self.tle_epoch)) / 86400.0
        if np.any(age > self.max_age_days):
            raise ValueError(f"TLE epoch {self.tle_epoch} is {age.max():.1f} d from the requested time "
                             f"(limit {self.max_age_days} d): use elements valid for the data span")
        from .epochs import julian_date

        jd = julian_date(times)
        jd_i = np.floor(jd)
        err, r, v = self._sat.sgp4_array(jd_i, jd - jd_i)
        if np.any(err):
            raise RuntimeError(f"SGP4 error codes {np.unique(err[err != 0])}")
        r_g, v_g = teme_to_greenwich(r * 1e3, v * 1e3, times)
        shape = np.shape(t_s)
        return r_g.reshape(shape + (3,)), v_g.reshape(shape + (3,))
