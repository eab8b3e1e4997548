"""Motion of the centre of mass in the Greenwich frame (METHODS.md §1a).

    r̈ = g(r) − 2 ω_E × ṙ − ω_E × (ω_E × r) − ½ (C_D A / m) ρ |ṙ| ṙ

with g the 16×16 geopotential (:mod:`recon.geopotential`), ρ the GOST R 25645.166-2004
density (or any density function; the simulator uses NRLMSIS) and ṙ, relative to the Greenwich
frame, the velocity relative to the atmosphere rotating with the Earth. The ballistic
coefficient C_D A / m is constant over one propagation, the atmosphere indices are each date's. DOP853
with dense output gives r(t), v(t) anywhere in the span; without drag or with the GOST density
(:class:`GostDensity`) the integration and the right-hand side are compiled (numba).

Every orbit object has ``epoch`` (datetime64, UTC), ``t_span`` (s from the epoch) and
``state(t_s) -> (r_greenwich_m, v_greenwich_m_s)``.

A sequence of two-line element sets (:class:`TLESequence`, the orbit of flight telemetry without
an ephemeris) gives each time the orbit of the set nearest to it: an initial state of the set,
converted to Greenwich and propagated by the model above — the state fitted by least squares to
the set's SGP4 ephemeris around its epoch (:func:`fit_tle_state`), or the set's SGP4 state at its
epoch — or the set through SGP4.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicHermiteSpline

from . import atmosphere, dop853, geopotential
from .atmosphere import density_point
from .constants import OMEGA_EARTH, OMEGA_EARTH_VECTOR
from .epochs import as_datetime64, at_seconds, day_of_year, seconds_since
from .frames import geodetic_from_greenwich, teme_to_greenwich
from .geopotential import _accel

__all__ = ["DensityFunction", "GostDensity", "gost_density_function", "Drag", "acceleration_greenwich", "PropagatedOrbit",
           "propagate", "MAX_NFEV", "Ephemeris", "tle_checksum_ok", "tle_checksum", "TLEOrbit", "MAX_TLE_DISTANCE_DAYS",
           "TLESequence", "TLEArc", "TLE_SEQUENCE_MODELS", "FIT_WINDOW_S", "FIT_STEP_S", "TLEStateFit", "fit_tle_state"]

MAX_TLE_DISTANCE_DAYS = 5.0
"""Farthest a time may lie from the epoch of the TLE that gives its orbit [d]: SGP4's usual
validity for a low orbit, and where a §1a propagation from the set's state has drifted (through
the drag model's error) by kilometres. A sequence with gaps of up to twice this covers any flight."""


DensityFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(r_greenwich_m (..., 3), times datetime64 (...)) -> density kg/m³."""


class GostDensity:
    """GOST density with the indices of the dates (constant per UTC day of the lagged time): a
    :data:`DensityFunction`, ``rho(r_greenwich_m, times)``, which :func:`propagate` also evaluates in
    compiled code at every right-hand side (:func:`recon.atmosphere.density_point`, the same
    arithmetic) with the indices of its span tabulated once (:meth:`index_table`).

    Parameters
    ----------
    override : dict, optional
        Fixed indices replacing the historical ones (:func:`recon.spaceweather.gost_indices`).
    """

    def __init__(self, override: dict | None = None):
        self.override = dict(override) if override else None

    def __call__(self, r, times):
        from . import spaceweather

        return atmosphere.density(r, times, spaceweather.gost_indices(times, self.override))

    def index_table(self, epoch, lo_s, hi_s):
        """The indices over [lo_s, hi_s] (s from ``epoch``) as pieces on which they are constant.

        They change only where the lagged time of F10.7/F81 or of Kp crosses a UTC midnight; the
        day of the year, continuous within a year, restarts at a new year.

        Returns
        -------
        breaks_s : ndarray, shape (m + 1,)
            Piece boundaries [s from ``epoch``], increasing, from ``lo_s`` to ``hi_s``; a time on
            a boundary belongs to the later piece, as a time at midnight to the new day.
        values : ndarray, shape (m, 4)
            F10.7 [sfu], F81 [sfu], Kp and the day of the year less t/86400 s (so that the day of
            the year at t is ``values[i, 3] + t / 86400``), per piece.
        """
        from . import spaceweather

        epoch = as_datetime64(epoch)
        lo_s, hi_s = float(min(lo_s, hi_s)), float(max(lo_s, hi_s))
        lo_t, hi_t = at_seconds(lo_s, epoch), at_seconds(hi_s, epoch)
        one_day = np.timedelta64(1, "D")
        days = np.arange((lo_t - 2 * one_day).astype("datetime64[D]"), hi_t.astype("datetime64[D]") + 2 * one_day,
                         one_day).astype("datetime64[ns]")
        lags = [np.timedelta64(int(lag * 86400e9), "ns") for lag in (spaceweather.F107_LAG_DAYS, spaceweather.KP_LAG_DAYS)]
        years = np.arange(lo_t.astype("datetime64[Y]") + 1, hi_t.astype("datetime64[Y]") + 2).astype("datetime64[ns]")
        inner = np.unique(seconds_since(np.concatenate([days + lags[0], days + lags[1], years]), epoch))
        breaks = np.concatenate([[lo_s], inner[(inner > lo_s) & (inner < hi_s)], [hi_s]])
        mid = 0.5 * (breaks[1:] + breaks[:-1])
        times = at_seconds(mid, epoch)
        ind = spaceweather.gost_indices(times, self.override)
        f107, f81, kp = (np.broadcast_to(np.asarray(x, float), mid.shape) for x in (ind.f107, ind.f81, ind.kp))
        atmosphere.f0_column(f81), atmosphere.kp_factor(kp, 0)  # their range checks (the compiled code has none)
        values = np.stack([f107, f81, kp, day_of_year(times) - mid / 86400.0], axis=-1)
        return breaks, np.ascontiguousarray(values)


def gost_density_function(epoch, t_span_s, override: dict | None = None) -> GostDensity:
    """GOST density with the indices of the dates (constant per UTC day of the lagged time), a
    :class:`GostDensity`; raises at once when the space-weather file does not cover ``t_span_s``
    (s from ``epoch``) and no ``override`` replaces its indices."""
    from . import spaceweather

    spaceweather.gost_indices(at_seconds(np.array(t_span_s, float), epoch), override)  # fail early
    return GostDensity(override)


@dataclass
class Drag:
    """Drag parameters: ballistic coefficient C_D A / m [m²/kg] and a density function (a
    :class:`GostDensity` is evaluated in compiled code by :func:`propagate`)."""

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


# ------------------------------------------------------------------- compiled propagation
_RHO_NONE, _RHO_TABLE, _RHO_GOST = 0, 1, 2  # density of the compiled rhs: none; ρ(t) tabulated; GOST at the position
_J2000 = np.datetime64("2000-01-01T12:00:00", "ns")
# the attitude integrator's DOP853 tableau, step control and compiled helpers (recon.dop853), shared
_B, _C = dop853._B, dop853._C
N_STAGES, N_STAGES_EXTENDED, N_DENSE = dop853.N_STAGES, dop853.N_STAGES_EXTENDED, dop853.N_DENSE
_combine, _rms_scaled, _stage_state = dop853._combine, dop853._rms_scaled, dop853._stage_state
_OUT_OF_RANGE = 4  # status of _dop853_orbit beyond dop853's: the GOST density undefined at a stage's height
MAX_NFEV = 20_000_000
"""Right-hand-side evaluations after which a compiled propagation stops (a 5-day arc with drag takes
≈ 25 000 at rtol 1e-9; the cap only keeps a runaway from running for ever)."""


@numba.njit(cache=True)
def _orbit_rhs(t, y, out, c, s, gm, radius, degrees, ballistic, rho_mode, rho_t0, rho_dt, log_rho, days0, breaks, pieces,
               gost):
    """§1a right-hand side of several Greenwich states stacked in ``y`` (6 each) into ``out``:
    trajectory k with the geopotential to ``degrees[k]`` and drag ``ballistic[k]`` · ρ, where ρ is

    * ``_RHO_NONE``: 0;
    * ``_RHO_TABLE``: a function of time alone, interpolated in log ρ tabulated every ``rho_dt``
      from ``rho_t0`` along a reference path (the state fit: its trajectories stay within
      kilometres of SGP4's, where ρ changes by a few per cent of a small force);
    * ``_RHO_GOST``: GOST at each trajectory's own position (:func:`recon.atmosphere.density_point`),
      the indices and day of the year from the constant pieces ``breaks``, ``pieces``
      (:meth:`GostDensity.index_table`), the Julian date from ``days0``, the days from J2000 to t = 0.

    Returns False when the GOST density is undefined (a height outside 120–1500 km), else True."""
    rho = 0.0
    if rho_mode == _RHO_TABLE:
        x = (t - rho_t0) / rho_dt
        i = min(max(int(np.floor(x)), 0), log_rho.size - 2)
        f = min(max(x - i, 0.0), 1.0)
        rho = np.exp(log_rho[i] + f * (log_rho[i + 1] - log_rho[i]))
    jd = 0.0
    piece = 0
    if rho_mode == _RHO_GOST:
        jd = 2451545.0 + (days0 + t / 86400.0)  # as epochs.julian_date of the time
        piece = min(max(np.searchsorted(breaks, t, side="right") - 1, 0), pieces.shape[0] - 1)
    w = OMEGA_EARTH
    for k in range(y.size // 6):
        r, v = y[6 * k:6 * k + 3], y[6 * k + 3:6 * k + 6]
        a = _accel(r, c, s, gm, radius, degrees[k])
        speed = np.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
        if rho_mode == _RHO_GOST and ballistic[k] != 0.0:
            day = pieces[piece, 3] + t / 86400.0
            rho = density_point(r[0], r[1], r[2], jd, day, pieces[piece, 0], pieces[piece, 1], pieces[piece, 2], gost[0],
                                gost[1], gost[2], gost[3], gost[4], gost[5], gost[6], gost[7])
            if rho != rho:
                return False
        d = 0.5 * ballistic[k] * rho * speed
        out[6 * k:6 * k + 3] = v
        # rotating frame: −2 ω × v − ω × (ω × r) with ω along z
        out[6 * k + 3] = a[0] + 2.0 * w * v[1] + w * w * r[0] - d * v[0]
        out[6 * k + 4] = a[1] - 2.0 * w * v[0] + w * w * r[1] - d * v[1]
        out[6 * k + 5] = a[2] - d * v[2]
    return True


@numba.njit(cache=True)
def _dop853_orbit(t0, t1, y0, rtol, atol, max_step, max_nfev, c, s, gm, radius, degrees, ballistic, rho_mode, rho_t0,
                  rho_dt, log_rho, days0, breaks, pieces, gost):
    """DOP853 of :func:`_orbit_rhs` from (t0, y0) to t1 ≠ t0 (either direction), all compiled: the
    method, step control and dense output of :func:`recon.dop853.integrate` (scipy's DOP853), with
    the orbit's right-hand side in place of the attitude's.

    Returns
    -------
    (status, n_steps, ts, y_old, coeffs, nfev, t_at, y_at)
        As :func:`recon.dop853.integrate` (``status`` one of its codes or ``_OUT_OF_RANGE``), with
        the state ``y_at`` where it stopped (for an undefined density: the stage's time and state).
    """
    n = y0.shape[0]
    direction = 1.0 if t1 > t0 else -1.0
    k = np.empty((N_STAGES_EXTENDED, n))
    ys = np.empty(n)
    y_new = np.empty(n)
    err5 = np.empty(n)
    err3 = np.empty(n)
    scale = np.empty(n)
    cap = 64
    ts = np.empty(cap + 1)
    y_old = np.empty((cap, n))
    coeffs = np.empty((cap, N_DENSE, n))
    t = t0
    y = y0.copy()
    f = np.empty(n)
    ts[0] = t0
    n_steps = 0
    nfev = 1
    if not _orbit_rhs(t, y, f, c, s, gm, radius, degrees, ballistic, rho_mode, rho_t0, rho_dt, log_rho, days0, breaks,
                      pieces, gost):
        return _OUT_OF_RANGE, 0, ts[:1].copy(), y_old[:0].copy(), coeffs[:0].copy(), nfev, t, y.copy()
    if not np.all(np.isfinite(f)):
        return dop853.NON_FINITE, 0, ts[:1].copy(), y_old[:0].copy(), coeffs[:0].copy(), nfev, t, y.copy()

    # initial step: scipy's select_initial_step (Hairer–Nørsett–Wanner II.4)
    interval = abs(t1 - t0)
    for i in range(n):
        scale[i] = atol[i] + abs(y[i]) * rtol
    d0 = _rms_scaled(y, scale)
    d1 = _rms_scaled(f, scale)
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    h0 = min(h0, interval)
    for i in range(n):
        ys[i] = y[i] + h0 * direction * f[i]
    nfev += 1
    if not _orbit_rhs(t + h0 * direction, ys, k[1], c, s, gm, radius, degrees, ballistic, rho_mode, rho_t0, rho_dt,
                      log_rho, days0, breaks, pieces, gost):
        return _OUT_OF_RANGE, 0, ts[:1].copy(), y_old[:0].copy(), coeffs[:0].copy(), nfev, t + h0 * direction, ys.copy()
    for i in range(n):
        scale[i] = (k[1, i] - f[i]) / scale[i]  # reuse: (f1 − f0)/scale
    d2 = np.sqrt(np.sum(scale * scale) / n) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** (1.0 / 8.0)
    h_abs = min(100.0 * h0, h1, interval, max_step)

    status = dop853.OK
    t_fail = t
    while True:
        min_step = 10.0 * abs(np.nextafter(t, direction * np.inf) - t)
        if h_abs > max_step:
            h_abs = max_step
        elif h_abs < min_step:
            h_abs = min_step
        rejected = False
        err_nan = False
        while True:
            if h_abs != h_abs or h_abs < min_step:  # step control gave up (NaN errors drove it there, or stiffness)
                status = dop853.NON_FINITE if (err_nan or h_abs != h_abs) else dop853.TOO_SMALL_STEP
                break
            h = h_abs * direction
            t_new = t + h
            if direction * (t_new - t1) > 0:
                t_new = t1
            h = t_new - t
            h_abs = abs(h)
            k[0] = f
            for st in range(1, N_STAGES + 1):
                if nfev >= max_nfev:
                    status = dop853.NFEV_CAP
                    break
                if st < N_STAGES:
                    _stage_state(y, k, h, st, ys)
                    t_st = t + _C[st] * h
                else:  # stage 12: f at the new point (FSAL)
                    _combine(k, _B, N_STAGES, ys)
                    for i in range(n):
                        ys[i] = y[i] + h * ys[i]
                    y_new[:] = ys
                    t_st = t + h
                nfev += 1
                if not _orbit_rhs(t_st, ys, k[st], c, s, gm, radius, degrees, ballistic, rho_mode, rho_t0, rho_dt,
                                  log_rho, days0, breaks, pieces, gost):
                    status, t_fail = _OUT_OF_RANGE, t_st
                    break
            if status != dop853.OK:
                break
            err = dop853._error_norm(k, y, y_new, atol, rtol, h_abs, err5, err3)
            h_abs *= dop853._step_factor(err, rejected)
            if err < 1.0:
                break
            err_nan = err != err  # a NaN error is a rejection too (its factor MIN_FACTOR)
            rejected = True
        if status != dop853.OK:
            break

        # dense output: three more stages, then the coefficient rows (scipy's _dense_output_impl)
        for st in range(N_STAGES + 1, N_STAGES_EXTENDED):
            _stage_state(y, k, h, st, ys)
            nfev += 1
            if not _orbit_rhs(t + _C[st] * h, ys, k[st], c, s, gm, radius, degrees, ballistic, rho_mode, rho_t0, rho_dt,
                              log_rho, days0, breaks, pieces, gost):
                status, t_fail = _OUT_OF_RANGE, t + _C[st] * h
                break
        if status != dop853.OK:
            break
        ts, y_old, coeffs, cap, finite = dop853._store_dense(n_steps, cap, ts, y_old, coeffs, y, y_new, k, h)
        if not finite:
            status = dop853.NON_FINITE
            break
        n_steps += 1
        ts[n_steps] = t_new
        t = t_new
        y[:] = y_new
        f[:] = k[N_STAGES]
        if direction * (t - t1) >= 0:
            break
    t_at = t
    y_at = y.copy()
    if status == _OUT_OF_RANGE:  # where the density failed: the stage's time and state
        t_at = t_fail
        y_at = ys.copy()
    return status, n_steps, ts[:n_steps + 1].copy(), y_old[:n_steps].copy(), coeffs[:n_steps].copy(), nfev, t_at, y_at


def _integrate_compiled(y0, t0_s, t1_s, *, field, degrees, ballistic_m2_kg, rtol, atol, max_step=np.inf, density=None,
                        epoch=None, rho_table=None):
    """Integrate stacked Greenwich states (6 each) by :func:`_dop853_orbit`.

    Parameters
    ----------
    y0 : ndarray, shape (6 K,)
    t0_s, t1_s : float
        From, to [s from ``epoch``], t1 ≠ t0.
    field : GravityField
    degrees : sequence of int, length K
        Geopotential degree of each trajectory.
    ballistic_m2_kg : sequence of float, length K
        C_D S / m of each trajectory (0: no drag).
    rtol, atol : float
    max_step : float
    density : GostDensity, optional
        The GOST density at each trajectory's position (needs ``epoch``).
    rho_table : (t0_s, dt_s, log_rho), optional
        Instead, ρ(t) interpolated in a table of log ρ every dt_s from t0_s.

    Returns
    -------
    (dop853.DenseSolution, nfev)

    Raises
    ------
    RuntimeError
        When the integration cannot finish (naming the time reached and, for the density, the height).
    """
    y0 = np.ascontiguousarray(y0, dtype=np.float64)
    t0_s, t1_s = float(t0_s), float(t1_s)
    if t1_s == t0_s:
        raise ValueError("a propagation needs a nonzero duration")
    ballistic = np.ascontiguousarray(ballistic_m2_kg, dtype=np.float64)
    log_rho, breaks, pieces, days0, rho_t0, rho_dt = np.zeros(2), np.zeros(2), np.zeros((1, 4)), 0.0, 0.0, 1.0
    mode = _RHO_NONE
    if rho_table is not None and np.any(ballistic != 0.0):
        mode = _RHO_TABLE
        rho_t0, rho_dt, log_rho = float(rho_table[0]), float(rho_table[1]), np.ascontiguousarray(rho_table[2], np.float64)
    elif density is not None and np.any(ballistic != 0.0):
        mode = _RHO_GOST
        breaks, pieces = density.index_table(epoch, t0_s, t1_s)
        days0 = float((as_datetime64(epoch) - _J2000) / np.timedelta64(1, "D"))
    atol_v = np.full(y0.shape, float(atol))
    out = _dop853_orbit(t0_s, t1_s, y0, float(rtol), atol_v, float(max_step), MAX_NFEV, field.c, field.s, field.gm,
                        field.radius, np.ascontiguousarray(degrees, dtype=np.int64), ballistic, mode, rho_t0, rho_dt,
                        log_rho, days0, np.ascontiguousarray(breaks, np.float64), pieces, atmosphere.compiled_tables())
    status, _, ts, y_old, coeffs, nfev, t_at, y_at = out
    if status == _OUT_OF_RANGE:
        h_km = float(geodetic_from_greenwich(y_at[:3])[2]) / 1e3
        raise RuntimeError(f"orbit propagation failed: GOST R 25645.166-2004 is defined for heights "
                           f"{atmosphere.H_MIN_KM:g}–{atmosphere.H_MAX_KM:g} km; got {h_km:.2f} km at t = {t_at:.1f} s")
    if status != dop853.OK:
        why = {dop853.TOO_SMALL_STEP: "required step size is less than spacing between numbers",
               dop853.NFEV_CAP: f"more than {MAX_NFEV} right-hand-side evaluations",
               dop853.NON_FINITE: "non-finite derivatives"}.get(status, f"status {status}")
        raise RuntimeError(f"orbit propagation stopped at t = {t_at:.1f} s of {t0_s:g}…{t1_s:g} s: {why}")
    return dop853.DenseSolution(ts, y_old, coeffs), int(nfev)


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

    Without drag or with the GOST density (:class:`GostDensity`) the whole integration is
    compiled (:func:`_dop853_orbit`: scipy's DOP853, its control and dense output, around the
    same right-hand side in compiled code; ≈ 1 µs per evaluation instead of ≈ 1 ms of numpy for
    the density); any other density function (NRLMSIS, the simulator's truth) is integrated by
    scipy's ``solve_ivp`` DOP853 around :func:`acceleration_greenwich`.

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
    ballistic = float(drag.ballistic_m2_kg) if drag is not None else 0.0
    if not ballistic or isinstance(drag.density, GostDensity):
        sol, nfev = _integrate_compiled(y0, 0.0, float(duration_s), field=field, degrees=[field.degree],
                                        ballistic_m2_kg=[ballistic], rtol=rtol, atol=atol, max_step=max_step,
                                        density=drag.density if ballistic else None, epoch=epoch)
        return PropagatedOrbit(epoch, (0.0, float(duration_s)), sol, nfev)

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
    max_age_days: float = MAX_TLE_DISTANCE_DAYS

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


# --------------------------------------------------------------- fit of a state to a TLE's SGP4
FIT_WINDOW_S = (-12 * 3600.0, 12 * 3600.0)
"""Default window of :func:`fit_tle_state` [s from the set's epoch]: ±12 h, the longest span over
which a set of a catalogue-like sequence (1–3 a day) is the nearest, and 8 revolutions each side,
which average SGP4's short-period errors out."""
FIT_STEP_S = 180.0  #: spacing of the SGP4 positions fitted [s] (30 a revolution)
_FIT_DENSITY_STEP_S = 60.0  # spacing of the fit's density table along the SGP4 ephemeris [s]
_FIT_DELTA = np.array([1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3, 1e-2])  # finite-difference steps: m, m/s, drag scale


@dataclass(frozen=True)
class TLEStateFit:
    """An initial state fitted to a set's SGP4 ephemeris (:func:`fit_tle_state`)."""

    r0_greenwich_m: np.ndarray
    v0_greenwich_m_s: np.ndarray
    drag_scale: float  #: factor on the ballistic coefficient (1 unless fitted)
    window_s: tuple[float, float]  #: fitted span [s from the set's epoch]
    n_points: int  #: SGP4 positions fitted
    rms_m: float  #: RMS of the 3-D position residual (the §1a arc − SGP4) at the solution
    max_m: float  #: largest 3-D residual
    iterations: int
    seconds: float  #: wall time of the fit


def fit_tle_state(tle: TLEOrbit, t0_s, epoch, *, window_s=FIT_WINDOW_S, step_s=FIT_STEP_S, field=None,
                  ballistic_m2_kg=0.0, density: DensityFunction | None = None, fit_drag=False, partials_degree=8,
                  rtol=1e-9, atol=1e-3, max_iter=8) -> TLEStateFit:
    """The §1a initial state at a set's epoch whose arc best matches the set's SGP4 positions.

    A TLE's SGP4 state at one instant carries the mean-element theory's short-period errors
    (hundreds of metres, a few dm/s) that a precise propagator turns into a growing along-track
    drift; the set's ephemeris over a window is far better on average. So the six Greenwich state
    components at the epoch (and, with ``fit_drag``, a factor on ``ballistic_m2_kg``) are fitted by
    Gauss–Newton to the set's SGP4 positions (Greenwich) every ``step_s`` over ``window_s``
    around the epoch, the arc integrated forwards and backwards from it. Only the TLE is used.

    The fit's own propagation is the §1a model with the full ``field`` and, to keep the cost at a
    few density evaluations, the drag's density tabulated in time along the SGP4 ephemeris
    (``_RHO_TABLE`` of :func:`_orbit_rhs`); the partials are finite differences with the
    geopotential to ``partials_degree`` only. The nominal and the perturbed trajectories are
    integrated together (one compiled DOP853, :func:`_dop853_orbit`, for all), so an iteration
    costs about one propagation of the window.

    Parameters
    ----------
    tle : TLEOrbit
        The set; its :meth:`TLEOrbit.state` gives the SGP4 positions.
    t0_s : float
        The set's epoch [s from ``epoch``], where the state is fitted.
    epoch : datetime64
        Origin of the float times.
    window_s : (float, float)
        Fitted span [s from the set's epoch], before ≤ 0 ≤ after.
    step_s : float
        Spacing of the fitted positions [s].
    field : GravityField, optional
        Geopotential of the fit's nominal arc (default 16×16 EGM2008, that of the arcs).
    ballistic_m2_kg : float
        C_D S / m [m²/kg]; 0 = no drag (then ``fit_drag`` is ignored).
    density : DensityFunction, optional
        Needed with drag; evaluated once, along the SGP4 ephemeris.
    fit_drag : bool
        Also fit a factor on the ballistic coefficient.
    partials_degree : int
        Geopotential degree of the finite-difference partials.
    rtol, atol : float
        DOP853 tolerances of the fit's integrations.
    max_iter : int
        Gauss–Newton iterations at most (converged when the step is below 1 mm and 1 µm/s).

    Returns
    -------
    TLEStateFit
    """
    import time

    tic = time.perf_counter()
    lo, hi = float(min(window_s)), float(max(window_s))
    if not lo <= 0.0 <= hi or hi - lo < 2 * step_s:
        raise ValueError(f"fit window {window_s} s must contain the epoch (before ≤ 0 ≤ after) and several steps")
    field = field or geopotential.egm2008(16)
    drag = bool(ballistic_m2_kg)
    if drag and density is None:
        raise ValueError("a fit with drag needs a density function")
    fit_drag = bool(fit_drag and drag)
    t0_s = float(t0_s)
    n_lo, n_hi = int(np.floor(-lo / step_s)), int(np.floor(hi / step_s))
    ages = np.arange(-n_lo, n_hi + 1) * float(step_s)  # includes the epoch itself
    r_obs, _ = tle.state(t0_s + ages)
    r0, v0 = tle.state(t0_s)
    if drag:
        t_rho = np.arange(lo - _FIT_DENSITY_STEP_S, hi + 2 * _FIT_DENSITY_STEP_S, _FIT_DENSITY_STEP_S)
        r_rho, _ = tle.state(t0_s + t_rho)
        log_rho = np.log(np.asarray(density(r_rho, at_seconds(t0_s + t_rho, epoch)), float))
        rho_t0 = float(t_rho[0])
    else:
        log_rho, rho_t0 = np.full(2, -745.0), lo  # ρ = 0 (exp(−745) underflows; −inf would give 0 · inf)
    n_par = 7 if fit_drag else 6
    x = np.concatenate([r0, v0, [1.0]])  # the drag scale rides along, fixed at 1 unless fitted
    deg_full, deg_part = int(field.degree), int(min(partials_degree, field.degree))
    # trajectories: the nominal (full field), the nominal and each perturbed one (partials' field)
    degrees = np.array([deg_full, deg_part] + [deg_part] * n_par, dtype=np.int64)
    fwd, back = ages > 0.0, ages < 0.0

    def positions(x, partials=True):
        """Positions at the fitted times of the nominal arc and, with ``partials``, of the
        partials' nominal and perturbed arcs: (1 or n_par + 2, n_points, 3)."""
        steps = np.zeros((n_par + 2 if partials else 1, 7))
        if partials:
            steps[2:, :n_par] = np.diag(_FIT_DELTA[:n_par])
        states = x + steps
        y0 = states[:, :6].ravel()
        bc = ballistic_m2_kg * states[:, 6]
        out = np.empty((len(states), ages.size, 3))
        out[:, ages == 0.0] = states[:, None, :3]
        for m, t_end in ((fwd, hi), (back, lo)):
            if not m.any() or t_end == 0.0:
                continue
            try:
                sol, _ = _integrate_compiled(y0, 0.0, t_end, field=field, degrees=degrees[:len(states)], ballistic_m2_kg=bc,
                                             rtol=rtol, atol=atol, rho_table=(rho_t0, _FIT_DENSITY_STEP_S, log_rho))
            except RuntimeError as exc:
                raise RuntimeError(f"TLE state fit: {exc}") from exc
            out[:, m] = sol.at(ages[m]).reshape(-1, len(states), 6)[:, :, :3].transpose(1, 0, 2)
        return out

    iterations, cost, best, jac, dx = 0, np.inf, x.copy(), None, None
    while iterations < max_iter:
        iterations += 1
        p = positions(x)
        res = (p[0] - r_obs).ravel()
        if res @ res > cost:  # the step overshot (an arc far from SGP4 is not linear in its state): halve it
            dx *= 0.5
            x = best.copy()
            x[:n_par] += dx
            continue
        cost, best = res @ res, x.copy()
        jac = ((p[2:] - p[1]).reshape(n_par, -1) / _FIT_DELTA[:n_par, None]).T
        dx = np.linalg.lstsq(jac, -res, rcond=None)[0]
        x[:n_par] += dx
        if np.all(np.abs(dx[:3]) < 1e-3) and np.all(np.abs(dx[3:6]) < 1e-6) and (n_par < 7 or abs(dx[6]) < 1e-4):
            break
    d = np.linalg.norm(positions(x, partials=False)[0] - r_obs, axis=1)
    if np.mean(d ** 2) > cost / ages.size:  # the last step (unchecked) made it worse: keep the best
        x = best
        d = np.linalg.norm(positions(x, partials=False)[0] - r_obs, axis=1)
    return TLEStateFit(x[:3].copy(), x[3:6].copy(), float(x[6]), (lo, hi), int(ages.size), float(np.sqrt(np.mean(d ** 2))),
                       float(d.max()), iterations, time.perf_counter() - tic)


# ------------------------------------------------------------------------------ TLE sequence
MIN_EXTENSION_S = 3600.0  #: shortest extension of a TLE set's arc [s]
TLE_SEQUENCE_MODELS = ("fitted", "state", "sgp4")
""":class:`TLESequence` models: the §1a arc of a state fitted to the set's SGP4 ephemeris, the
§1a arc of the set's SGP4 state at its epoch, the set through SGP4."""


class _Arc:
    """One element set's §1a arc: integrated from the set's Greenwich state at ``t0_s`` outwards,
    forwards and backwards, and extended on demand by continuing from the arc's end state (so each
    time is integrated once, whatever the order of the requests)."""

    def __init__(self, r0_greenwich_m, v0_greenwich_m_s, t0_s, epoch, propagate_kw):
        self.t0_s, self.epoch, self.kw = float(t0_s), epoch, propagate_kw
        self.y0 = (np.asarray(r0_greenwich_m, float), np.asarray(v0_greenwich_m_s, float))
        self.fit: TLEStateFit | None = None  # the state's fit to SGP4, if it was fitted
        self.pieces = {+1: [], -1: []}  # direction → [(t_start_s, PropagatedOrbit)], outwards from t0_s
        self.reach = {+1: self.t0_s, -1: self.t0_s}  # the farthest time integrated each way
        self.seconds = 0.0  # wall time spent integrating
        self.nfev = 0

    def cover(self, lo_s, hi_s):
        """Integrate (further) so that the arc covers [lo_s, hi_s]."""
        import time

        for sign, target in ((+1, hi_s), (-1, lo_s)):
            if sign * (target - self.reach[sign]) <= 1e-6:
                continue
            start = self.reach[sign]
            # at least an hour more: requests creeping outwards (interval after interval) cost few restarts
            target = start + sign * max(sign * (target - start), MIN_EXTENSION_S)
            if self.pieces[sign]:
                last = self.pieces[sign][-1][1]
                r0, v0 = last.state(last.t_span[1])
            else:
                r0, v0 = self.y0
            tic = time.perf_counter()
            piece = propagate(r0, v0, at_seconds(start, self.epoch), target - start, **self.kw)
            self.seconds += time.perf_counter() - tic
            self.nfev += piece.nfev
            self.pieces[sign].append((start, piece))
            self.reach[sign] = float(target)

    def state(self, t_s):
        """(r, v) at times ``t_s`` (s from the sequence epoch); the arc is extended to cover them."""
        t = np.asarray(t_s, float)
        flat = t.ravel()
        if flat.size == 0:
            return np.empty(t.shape + (3,)), np.empty(t.shape + (3,))
        self.cover(flat.min(), flat.max())
        r, v = np.full(flat.shape + (3,), np.nan), np.full(flat.shape + (3,), np.nan)
        at_epoch = np.abs(flat - self.t0_s) <= 1e-6  # the set's own state (no piece is needed there)
        r[at_epoch], v[at_epoch] = self.y0
        for sign in (+1, -1):
            side = (flat >= self.t0_s) if sign > 0 else (flat < self.t0_s)
            for start, piece in self.pieces[sign]:
                end = start + piece.t_span[1]
                m = side & (sign * (flat - start) >= -1e-9) & (sign * (end - flat) >= -1e-9)
                if m.any():
                    r[m], v[m] = piece.state(np.clip(flat[m] - start, *sorted(piece.t_span)))
        if np.isnan(r).any():  # cover() integrated over every time asked for: a gap here is a bug
            raise RuntimeError("TLE arc: times not covered by its propagated pieces")
        return r.reshape(t.shape + (3,)), v.reshape(t.shape + (3,))


@dataclass
class TLEArc:
    """The orbit of one element set of a :class:`TLESequence` on its whole validity
    ``t_span`` (its epoch ± the sequence's ``max_distance_days``), seconds from the sequence's
    ``epoch``: one smooth orbit, what an estimation interval sees."""

    epoch: np.datetime64
    t_span: tuple[float, float]
    index: int  #: which set of the sequence
    tle_epoch: np.datetime64
    _source: object = field(repr=False)

    def state(self, t_s):
        t = np.asarray(t_s, float)
        if np.any((t < self.t_span[0] - 1e-6) | (t > self.t_span[1] + 1e-6)):
            raise ValueError(f"time outside the validity {self.t_span[0]:g}…{self.t_span[1]:g} s of TLE set {self.index} "
                             f"(epoch {self.tle_epoch})")
        return self._source.state(t)


class TLESequence:
    """Orbit from a sequence of NORAD element sets: at each time, the set with the nearest epoch
    (the dissertation's "orbit per interval from the nearest TLE").

    ``model="fitted"`` (the default): each set's initial state at its own epoch is fitted to the
    set's SGP4 positions over ``fit_window_s`` around the epoch (:func:`fit_tle_state`; SGP4's
    short-period errors averaged out), then integrated by the §1a motion (:func:`propagate`: the
    geopotential ``field``, 16 × 16 EGM2008 by default, and drag with ``ballistic_m2_kg`` and
    ``density``) forwards and backwards from the epoch, lazily: over the times asked for, each
    time once (one fit and one propagation per set, extended as needed, cached).
    ``model="state"``: the set's SGP4 state at its epoch, TEME → Greenwich, is the initial
    condition instead (the dissertation's procedure; ``"propagated"`` is its old name).
    ``model="sgp4"``: each set through SGP4.

    :meth:`state` is piecewise: a time takes the orbit of the nearest set (the switch half-way
    between two epochs, where the orbit jumps by the two sets' disagreement). :meth:`arc` gives
    the single orbit of the set nearest to an interval's midpoint over the whole interval.
    A time farther than ``max_distance_days`` from every set's epoch is a ``ValueError`` naming
    the time, the nearest set and the sequence's span.

    Parameters
    ----------
    line1, line2 : sequence of str
        The sets' lines (checksums verified), epochs strictly increasing.
    epoch : datetime-like
        The origin of the float times (UTC).
    model : {"fitted", "state", "sgp4"}
    ballistic_m2_kg : float
        C_D S / m [m²/kg] of the drag term; 0 = no drag.
    density : DensityFunction, optional
        ρ(r_greenwich_m, times); needed for drag (e.g. :func:`gost_density_function`).
    field : GravityField, optional
        Default ``geopotential.egm2008(16)``.
    drag_label : str
        Name of the density model in :attr:`description` (e.g. ``"GOST"``).
    rtol, atol : float
        DOP853 tolerances of the arcs (and of the fits): 1e-9 and 1e-3 m stay within 0.03 m of
        rtol 1e-11 over 12 h (far below a TLE's kilometre) for a third fewer right-hand-side
        evaluations.
    fit_window_s : (float, float)
        ``fitted``: the span of each set's SGP4 positions fitted [s from the set's epoch].
    fit_drag : bool
        ``fitted``: also fit a factor on ``ballistic_m2_kg`` per set (its arc then takes it).
    """

    def __init__(self, line1, line2, epoch, *, model="fitted", ballistic_m2_kg=0.0, density=None, field=None,
                 drag_label="drag", max_distance_days=MAX_TLE_DISTANCE_DAYS, rtol=1e-9, atol=1e-3,
                 fit_window_s=FIT_WINDOW_S, fit_drag=False):
        line1, line2 = [str(x) for x in np.atleast_1d(line1)], [str(x) for x in np.atleast_1d(line2)]
        if len(line1) != len(line2) or not line1:
            raise ValueError(f"a TLE sequence needs as many first as second lines (≥ 1), got {len(line1)} and {len(line2)}")
        model = "state" if model == "propagated" else model
        if model not in TLE_SEQUENCE_MODELS:
            raise ValueError(f"TLE sequence model {model!r}: use one of {', '.join(map(repr, TLE_SEQUENCE_MODELS))}")
        if model != "sgp4" and ballistic_m2_kg and density is None:
            raise ValueError("a propagated TLE sequence with drag needs a density function")
        self.epoch = as_datetime64(epoch)
        self.model = model
        self.max_distance_days = float(max_distance_days)
        self._limit_s = self.max_distance_days * 86400.0
        self._sets = [TLEOrbit(a, b, self.epoch, max_age_days=self.max_distance_days) for a, b in zip(line1, line2, strict=True)]
        self.tle_epochs = np.array([s.tle_epoch for s in self._sets], dtype="datetime64[ns]")
        self.tle_t_s = seconds_since(self.tle_epochs, self.epoch)
        if np.any(np.diff(self.tle_t_s) <= 0):
            k = int(np.argmax(np.diff(self.tle_t_s) <= 0)) + 1
            raise ValueError(f"TLE epochs must be strictly increasing: set {k} ({self.tle_epochs[k]}) is not after "
                             f"set {k - 1} ({self.tle_epochs[k - 1]})")
        self._field = field or geopotential.egm2008(16)
        drag = Drag(float(ballistic_m2_kg), density) if ballistic_m2_kg else None
        self._kw = {"field": self._field, "drag": drag, "rtol": rtol, "atol": atol}
        self._fit_kw = {"window_s": tuple(float(x) for x in fit_window_s), "field": self._field, "rtol": rtol,
                        "atol": atol, "ballistic_m2_kg": float(ballistic_m2_kg), "density": density,
                        "fit_drag": bool(fit_drag and drag)}
        self._arcs: dict[int, object] = {}
        self.t_span = (float(self.tle_t_s[0] - self._limit_s), float(self.tle_t_s[-1] + self._limit_s))
        n = len(self._sets)
        sets = f"{n} set{'s' if n > 1 else ''}"
        if model == "sgp4":
            self.description = f"TLE sequence, {sets}, nearest set through SGP4"
        else:
            g = f"EGM2008 {self._field.degree}×{self._field.degree}"
            if model == "state":
                how = "SGP4 state at each epoch"
            else:
                lo, hi = (x / 3600.0 for x in self._fit_kw["window_s"])
                how = (f"states fitted to SGP4 over {lo:+g}…{hi:+g} h" + (" (and a drag factor)" if self._fit_kw["fit_drag"]
                                                                       else ""))
            self.description = f"TLE sequence, {sets}, {how}, propagated: {g}" + (f" + {drag_label} drag" if drag
                                                                               else " (no drag)")

    def __len__(self):
        return len(self._sets)

    def __repr__(self):
        return f"TLESequence({self.description}; {self.tle_epochs[0]} … {self.tle_epochs[-1]})"

    @property
    def propagation_seconds(self) -> float:
        """Wall time spent so far integrating the arcs and fitting their states [s]."""
        return float(sum(getattr(a, "seconds", 0.0) + (a.fit.seconds if getattr(a, "fit", None) else 0.0)
                         for a in self._arcs.values()))

    @property
    def fits(self) -> dict[int, TLEStateFit]:
        """The state fits made so far (``fitted``), by set index."""
        return {k: a.fit for k, a in sorted(self._arcs.items()) if getattr(a, "fit", None) is not None}

    def nearest(self, t_s) -> np.ndarray:
        """Index of the set whose epoch is nearest to each time (ties to the earlier set)."""
        t = np.asarray(t_s, float)
        mid = 0.5 * (self.tle_t_s[1:] + self.tle_t_s[:-1])
        return np.searchsorted(mid, t, side="right")

    def _check(self, t, k):
        far = np.abs(t - self.tle_t_s[k]) > self._limit_s + 1e-6
        if np.any(far):
            j = int(np.flatnonzero(far.ravel())[0])
            tj, kj = float(t.ravel()[j]), int(np.ravel(k)[j])
            when = at_seconds(tj, self.epoch)
            raise ValueError(f"time {when} is {abs(tj - self.tle_t_s[kj]) / 86400:.2f} d from the nearest TLE epoch "
                             f"{self.tle_epochs[kj]} (limit {self.max_distance_days:g} d): the TLE sequence "
                             f"({len(self)} sets, {self.tle_epochs[0]} … {self.tle_epochs[-1]}) does not cover it")

    def _set_orbit(self, k: int):
        """The orbit of set ``k`` (seconds from the sequence epoch), built on first use."""
        if k not in self._arcs:
            s = self._sets[k]
            if self.model == "sgp4":
                self._arcs[k] = s
            elif self.model == "state":
                r0, v0 = s.state(self.tle_t_s[k])
                self._arcs[k] = _Arc(r0, v0, self.tle_t_s[k], self.epoch, self._kw)
            else:
                fit = fit_tle_state(s, self.tle_t_s[k], self.epoch, **self._fit_kw)
                kw = self._kw
                if fit.drag_scale != 1.0:
                    kw = {**kw, "drag": Drag(kw["drag"].ballistic_m2_kg * fit.drag_scale, kw["drag"].density)}
                self._arcs[k] = _Arc(fit.r0_greenwich_m, fit.v0_greenwich_m_s, self.tle_t_s[k], self.epoch, kw)
                self._arcs[k].fit = fit
        return self._arcs[k]

    def state(self, t_s):
        """(r_greenwich_m, v_greenwich_m_s) at ``t_s`` (s from :attr:`epoch`), each from its nearest set."""
        t = np.asarray(t_s, float)
        k = self.nearest(t)
        self._check(t, k)
        flat, kf = t.ravel(), np.ravel(k)
        r, v = np.empty(flat.shape + (3,)), np.empty(flat.shape + (3,))
        for j in np.unique(kf):
            m = kf == j
            r[m], v[m] = self._set_orbit(int(j)).state(flat[m])
        return r.reshape(t.shape + (3,)), v.reshape(t.shape + (3,))

    def arc(self, t0_s, t1_s):
        """The single orbit of the set nearest to the midpoint of [t0, t1] (a :class:`TLEArc`,
        valid over that set's epoch ± ``max_distance_days``), so that one estimation interval
        sees one smooth orbit. When [t0, t1] reaches farther than that from the set's epoch (a
        span longer than the sets' spacing allows), the piecewise sequence itself is returned."""
        lo, hi = float(min(t0_s, t1_s)), float(max(t0_s, t1_s))
        k = int(self.nearest(0.5 * (lo + hi)))
        self._check(np.array([0.5 * (lo + hi)]), np.array([k]))
        e = float(self.tle_t_s[k])
        if lo < e - self._limit_s - 1e-6 or hi > e + self._limit_s + 1e-6:
            self._check(np.array([lo, hi]), self.nearest(np.array([lo, hi])))
            return self
        return TLEArc(self.epoch, (e - self._limit_s, e + self._limit_s), k, self.tle_epochs[k], self._set_orbit(k))
