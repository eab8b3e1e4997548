"""The compiled orbit propagation (GOST density and DOP853 in numba) against the numpy/scipy path
it replaces: the same density, the same integration to round-off (no timing here: ``recon.bench``)."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from recon import atmosphere, geopotential, orbit, spaceweather
from recon.epochs import at_seconds, day_of_year, julian_date
from tests.conftest import EPOCH


def test_compiled_density_is_the_numpy_density():
    """density_point, one point at a time, is atmosphere.density: heights across every switch
    height of the tables, F81 across every F0 column, any Kp, dates over a year."""
    rng = np.random.default_rng(3)
    n = 3000
    u = rng.normal(size=(n, 3))
    r = u / np.linalg.norm(u, axis=1, keepdims=True) * (6378137.0 + rng.uniform(125e3, 1470e3, n))[:, None]
    times = EPOCH + (rng.uniform(-200, 200, n) * 86400e9).astype("timedelta64[ns]")
    f107, f81, kp = rng.uniform(60, 260, n), rng.uniform(60, 260, n), rng.uniform(0, 9, n)
    ref = atmosphere.density(r, times, atmosphere.SolarGeomagnetic(f107, f81, kp))
    tab = atmosphere.compiled_tables()
    jd, doy = julian_date(times), day_of_year(times)
    ours = np.array([atmosphere.density_point(*r[i], jd[i], doy[i], f107[i], f81[i], kp[i], *tab) for i in range(n)])
    print(f"compiled GOST density vs numpy: largest relative difference {np.abs(ours / ref - 1).max():.1e}")
    assert np.abs(ours / ref - 1).max() <= 1e-13
    low = atmosphere.density_point(6378137.0 + 110e3, 0.0, 0.0, jd[0], doy[0], 70.0, 70.0, 1.0, *tab)
    assert np.isnan(low)  # outside 120–1500 km: the caller reports it


@pytest.mark.parametrize("override", [None, {"kp": 2.0}])
def test_index_table_gives_the_indices_of_every_time(override):
    """The constant pieces of GostDensity.index_table give gost_indices and the day of the year
    at any time, across the daily steps of both lags and a new year."""
    epoch = np.datetime64("2007-12-29T07:00", "ns")
    dens = orbit.GostDensity(override)
    lo, hi = -3600.0, 5.5 * 86400.0
    breaks, values = dens.index_table(epoch, lo, hi)
    assert breaks[0] == lo and breaks[-1] == hi and np.all(np.diff(breaks) > 0)
    t = np.concatenate([np.linspace(lo, hi, 4001), breaks[1:-1], breaks[1:-1] - 1e-3])
    piece = np.clip(np.searchsorted(breaks, t, side="right") - 1, 0, len(values) - 1)
    times = at_seconds(t, epoch)
    ind = spaceweather.gost_indices(times, override)
    for col, ref in enumerate((ind.f107, ind.f81, ind.kp)):
        assert np.array_equal(values[piece, col], np.broadcast_to(ref, t.shape))
    assert np.abs(values[piece, 3] + t / 86400.0 - day_of_year(times)).max() < 1e-9


def _scipy_arc(r0, v0, duration_s, drag, rtol, atol):
    """The §1a arc by scipy's solve_ivp DOP853 around acceleration_greenwich (the old path)."""
    field = geopotential.egm2008(16)

    def rhs(t, y):
        return np.concatenate([y[3:], orbit.acceleration_greenwich(t, y[:3], y[3:], EPOCH, field, drag)])

    return solve_ivp(rhs, (0.0, duration_s), np.concatenate([r0, v0]), method="DOP853", rtol=rtol, atol=atol,
                     dense_output=True)


@pytest.mark.parametrize("duration_s, with_drag", [(86400.0, False), (-86400.0, False), (6 * 3600.0, True),
                                                   (-6 * 3600.0, True)])
def test_compiled_propagation_is_the_scipy_one(foton_orbit, duration_s, with_drag):
    """propagate (compiled: DOP853 and the GOST density in numba) follows scipy's DOP853 of the
    numpy right-hand side to round-off: the same steps, positions within a millimetre (measured
    0.3 mm after 5 days of the Foton M-3 arc with the arcs' tolerances)."""
    r0, v0 = foton_orbit.state(0.0)
    dens = orbit.gost_density_function(EPOCH, (min(0.0, duration_s), max(0.0, duration_s)))
    drag = orbit.Drag(0.0034, dens) if with_drag else None
    rtol, atol = (1e-9, 1e-3) if with_drag else (1e-11, 1e-4)
    ours = orbit.propagate(r0, v0, EPOCH, duration_s, drag=drag, rtol=rtol, atol=atol)
    ref = _scipy_arc(r0, v0, duration_s, drag, rtol, atol)
    t = np.linspace(0.0, duration_s, 2001)
    r, v = ours.state(t)
    d = np.linalg.norm(r - ref.sol(t)[:3].T, axis=1)
    dv = np.linalg.norm(v - ref.sol(t)[3:].T, axis=1)
    print(f"{duration_s / 3600:+.0f} h, drag {with_drag}: compiled vs scipy max |Δr| {d.max():.1e} m, |Δv| {dv.max():.1e} m/s; "
          f"nfev {ours.nfev} vs {ref.nfev}")
    assert d.max() < 1e-3 and dv.max() < 1e-6
    assert abs(ours.nfev - ref.nfev) <= 0.01 * ref.nfev


def test_compiled_propagation_names_the_height_where_gost_stops():
    r0 = np.array([6378137.0 + 180e3, 0, 0])
    v0 = np.array([0, 7.8e3 * np.cos(1.1), 7.8e3 * np.sin(1.1)]) - np.cross([0, 0, 7.292115e-5], r0)
    dens = orbit.gost_density_function(EPOCH, (0, 86400.0))
    with pytest.raises(RuntimeError, match=r"120–1500 km; got 1\d\d\.\d\d km at t = \d+\.\d s"):
        orbit.propagate(r0, v0, EPOCH, 86400.0, drag=orbit.Drag(50.0, dens))
    with pytest.raises(ValueError, match="nonzero duration"):
        orbit.propagate(r0, v0, EPOCH, 0.0)
