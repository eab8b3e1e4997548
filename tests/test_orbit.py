"""Geopotential, orbit propagation in the Greenwich frame, drag, TLE handling."""

import dataclasses

import numpy as np
import pytest

from recon import frames, geopotential, orbit
from recon.constants import OMEGA_EARTH
from tests.conftest import EPOCH


def test_geopotential_matches_brahe():
    """Our V/W recursion vs brahe's own spherical-harmonic evaluation (same EGM2008 16×16)."""
    import brahe

    model = brahe.GravityModel.from_model_type(brahe.GravityModelType.EGM2008_120)
    rng = np.random.default_rng(0)
    for _ in range(20):
        u = rng.normal(size=3)
        r = u / np.linalg.norm(u) * rng.uniform(6.5e6, 7.5e6)
        ours = geopotential.acceleration(r)
        ref = model.compute_spherical_harmonics(r, 16, 16)
        assert np.linalg.norm(ours - ref) <= 1e-12 * np.linalg.norm(ref)


def test_acceleration_is_gradient_of_potential():
    r = np.array([4.1e6, -3.3e6, 4.4e6])
    h = 10.0  # balances round-off of U (~6e7 m²/s²) against O(h²) truncation
    grad = [(geopotential.potential(r + h * e) - geopotential.potential(r - h * e)) / (2 * h) for e in np.eye(3)]
    assert np.allclose(grad, geopotential.acceleration(r), rtol=0, atol=1e-8)


def _jacobi(r, v, field):
    return 0.5 * v @ v - geopotential.potential(r, field) - 0.5 * OMEGA_EARTH**2 * (r[0] ** 2 + r[1] ** 2)


def test_jacobi_integral_and_drag_work(foton_orbit):
    """Without drag the Jacobi integral of the rotating frame is conserved; with drag it
    decreases by exactly the work of drag, ∫ ½ (C_D A/m) ρ |v|³ dt."""
    field = geopotential.egm2008(16)
    r0, v0 = foton_orbit.state(0.0)
    free = orbit.propagate(r0, v0, EPOCH, 6 * 3600.0)
    t = np.linspace(0, 6 * 3600.0, 200)
    r, v = free.state(t)
    c = np.array([_jacobi(a, b, field) for a, b in zip(r, v, strict=True)])
    drift = np.abs(c - c[0]).max() / abs(c[0])
    print(f"Jacobi integral, drag-free, 6 h: relative drift {drift:.1e}")
    assert drift < 1e-10  # integrator tolerance rtol = 1e-11 over ~240 steps

    bal = 0.01
    dens = orbit.gost_density_function(EPOCH, (0, 6 * 3600.0))
    dragged = orbit.propagate(r0, v0, EPOCH, 6 * 3600.0, drag=orbit.Drag(bal, dens))
    t = np.linspace(0, 6 * 3600.0, 4001)
    r, v = dragged.state(t)
    from recon.epochs import at_seconds

    rho = dens(r, at_seconds(t, EPOCH))
    work = np.trapezoid(0.5 * bal * rho * np.linalg.norm(v, axis=1) ** 3, t)
    loss = _jacobi(r[0], v[0], field) - _jacobi(r[-1], v[-1], field)
    print(f"drag: Jacobi loss {loss:.3f} J/kg vs drag work {work:.3f} J/kg")
    assert work > 0 and abs(loss - work) <= 1e-3 * work


def _elements(r, v, mu):
    h = np.cross(r, v)
    n = np.cross([0, 0, 1.0], h)
    e_vec = np.cross(v, h) / mu - r / np.linalg.norm(r, axis=-1, keepdims=True)
    e = np.linalg.norm(e_vec, axis=-1)
    inc = np.arccos(h[:, 2] / np.linalg.norm(h, axis=-1))
    raan = np.unwrap(np.arctan2(n[:, 1], n[:, 0]))
    argp = np.unwrap(np.arctan2(np.einsum("ij,ij->i", np.cross(n, e_vec), h) / np.linalg.norm(h, axis=-1),
                                np.einsum("ij,ij->i", n, e_vec)))
    a = 1.0 / (2.0 / np.linalg.norm(r, axis=-1) - np.einsum("ij,ij->i", v, v) / mu)
    return a, e, inc, raan, argp


def test_j2_nodal_and_apsidal_rates():
    """Only C20: secular rates of Ω and ω within 1 % of first-order theory."""
    full = geopotential.egm2008(2)
    c = np.zeros_like(full.c)
    c[0, 0], c[2, 0] = 1.0, full.c[2, 0]
    field = dataclasses.replace(full, c=c, s=np.zeros_like(full.s), name="J2 only")
    mu, re, j2 = field.gm, field.radius, -full.c[2, 0]
    a0, e0, i0 = 7.0e6, 0.02, np.deg2rad(45.0)
    rp = a0 * (1 - e0)
    vp = np.sqrt(mu * (1 + e0) / rp)
    r_in = np.array([rp, 0, 0.0])
    v_in = vp * np.array([0, np.cos(i0), np.sin(i0)])
    sidereal0_rad = frames.gmst(EPOCH)
    r_g, v_g = frames.inertial_to_greenwich(r_in, v_in, sidereal0_rad)
    days = 3.0
    sol = orbit.propagate(r_g, v_g, EPOCH, days * 86400, field=field)
    t = np.linspace(0, days * 86400, 6000)
    r, v = sol.state(t)
    ri, vi = frames.greenwich_to_inertial(r, v, sidereal0_rad + OMEGA_EARTH * t)
    a, e, inc, raan, argp = _elements(ri, vi, mu)
    n = np.sqrt(mu / a.mean() ** 3)
    p = a.mean() * (1 - e.mean() ** 2)
    k = n * j2 * (re / p) ** 2
    raan_rate, argp_rate = np.polyfit(t, raan, 1)[0], np.polyfit(t, argp, 1)[0]
    raan_theory = -1.5 * k * np.cos(inc.mean())
    argp_theory = 0.75 * k * (5 * np.cos(inc.mean()) ** 2 - 1)
    print(f"J2: dΩ/dt {np.rad2deg(raan_rate) * 86400:.4f} vs {np.rad2deg(raan_theory) * 86400:.4f} °/d; "
          f"dω/dt {np.rad2deg(argp_rate) * 86400:.4f} vs {np.rad2deg(argp_theory) * 86400:.4f} °/d")
    assert abs(raan_rate / raan_theory - 1) < 0.01
    assert abs(argp_rate / argp_theory - 1) < 0.01


def test_against_sgp4_one_day(foton_tle):
    """16×16 propagation from the SGP4 state vs SGP4 itself over one day (no drag in either)."""
    l1 = foton_tle[0][:53] + " 00000-0" + foton_tle[0][61:68]
    l1 = orbit.tle_checksum(l1[:33] + " .00000000" + l1[43:68])
    tle = orbit.TLEOrbit(l1, foton_tle[1], EPOCH)
    r0, v0 = tle.state(0.0)
    sol = orbit.propagate(r0, v0, EPOCH, 86400.0)
    t = np.linspace(0, 86400, 289)
    r, v = sol.state(t)
    rs, vs = tle.state(t)
    along = np.einsum("ij,ij->i", r - rs, vs / np.linalg.norm(vs, axis=1, keepdims=True))
    print(f"16x16 vs SGP4, 1 day: along-track max {np.abs(along).max() / 1e3:.2f} km, "
          f"total max {np.linalg.norm(r - rs, axis=1).max() / 1e3:.2f} km")
    assert np.linalg.norm(r - rs, axis=1).max() < 10e3


def test_tle_checks(foton_tle):
    bad = foton_tle[0][:68] + str((int(foton_tle[0][68]) + 1) % 10)
    with pytest.raises(ValueError, match="checksum"):
        orbit.TLEOrbit(bad, foton_tle[1], EPOCH)
    far = orbit.TLEOrbit(*foton_tle, EPOCH)
    with pytest.raises(ValueError, match="TLE epoch"):
        far.state(30 * 86400.0)


def test_propagation_bad_input_and_decay():
    with pytest.raises(ValueError, match="finite"):
        orbit.propagate([np.nan, 0, 0], [0, 0, 0], EPOCH, 100.0)
    with pytest.raises(ValueError, match="below 100 km"):
        orbit.propagate([6.40e6, 0, 0], [0, 7.9e3, 0], EPOCH, 100.0)
    # a ballistic coefficient far too large makes the orbit fall out of the density model's range
    r0 = np.array([6378137.0 + 180e3, 0, 0])
    v0 = np.array([0, 7.8e3 * np.cos(1.1), 7.8e3 * np.sin(1.1)]) - np.cross([0, 0, OMEGA_EARTH], r0)
    dens = orbit.gost_density_function(EPOCH, (0, 86400.0))
    with pytest.raises(RuntimeError, match="120–1500 km|stopped"):
        orbit.propagate(r0, v0, EPOCH, 86400.0, drag=orbit.Drag(50.0, dens))


def test_ephemeris_interpolation(foton_orbit):
    t = np.arange(0, 3601, 60.0)
    r, v = foton_orbit.state(t)
    eph = orbit.Ephemeris(EPOCH, t, r, v)
    tt = np.linspace(0, 3600, 777)
    re, ve = eph.state(tt)
    rr, vr = foton_orbit.state(tt)
    assert np.abs(re - rr).max() < 1.0 and np.abs(ve - vr).max() < 0.01
    with pytest.raises(ValueError, match="outside"):
        eph.state(4000.0)
    with pytest.raises(ValueError, match="increasing"):
        orbit.Ephemeris(EPOCH, t[::-1], r, v)
