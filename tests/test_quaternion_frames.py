"""Quaternions, frames and the angles γ, δ, β (property-based where it fits)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon import frames
from recon import quaternion as quat

unit = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1)
angle = st.floats(-np.pi + 1e-6, np.pi - 1e-6)


@given(unit, unit)
def test_product_composes_matrices(a, b):
    p, q = quat.normalize(np.array(a)), quat.normalize(np.array(b))
    assert np.allclose(quat.to_matrix(quat.multiply(p, q)), quat.to_matrix(p) @ quat.to_matrix(q), atol=1e-12)


@given(unit)
def test_matrix_round_trip_and_scipy(a):
    q = quat.normalize(np.array(a))
    m = quat.to_matrix(q)
    assert np.allclose(m @ m.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(m), 1.0)
    assert quat.angle_between(quat.from_matrix(m), q) < 1e-7
    assert np.allclose(quat.to_scipy(q).as_matrix(), m, atol=1e-12)
    assert quat.angle_between(quat.from_scipy(Rotation.from_matrix(m)), q) < 1e-7


@given(st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_rotation_vector_round_trip(v):
    v = np.array(v)
    if np.linalg.norm(v) >= np.pi:
        v = v / np.linalg.norm(v) * 3.0
    q = quat.from_rotation_vector(v)
    assert np.isclose(np.linalg.norm(q), 1.0)
    assert np.allclose(quat.to_rotation_vector(q), v, atol=1e-9)
    assert np.allclose(quat.to_matrix(q), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


def test_make_continuous_and_bad_input():
    smooth = quat.from_rotation_vector(np.linspace(0, 6, 50)[:, None] * np.array([0.3, 0.5, 0.8]))
    flipped = smooth * np.where(np.arange(50) % 3 == 0, -1, 1)[:, None]
    c = quat.make_continuous(flipped)
    assert np.all(np.sum(c[1:] * c[:-1], axis=1) >= 0)
    assert np.allclose(c, smooth) or np.allclose(c, -smooth)
    with pytest.raises(ValueError):
        quat.normalize(np.zeros(4))
    with pytest.raises(ValueError):
        quat.multiply(np.ones(3), np.ones(4))


@settings(max_examples=300)
@given(angle, angle, st.floats(-np.pi / 2 + 1e-4, np.pi / 2 - 1e-4))
def test_angles_round_trip(g, d, b):
    a = frames.angles_to_matrix(g, d, b)
    g2, d2, b2 = frames.matrix_to_angles(a)
    assert np.allclose(frames.angles_to_matrix(g2, d2, b2), a, atol=1e-9)
    assert np.isclose(b2, b, atol=1e-9)
    assert abs(np.angle(np.exp(1j * (g2 - g)))) < 1e-7 and abs(np.angle(np.exp(1j * (d2 - d)))) < 1e-7


@given(angle, angle, st.sampled_from([np.pi / 2, -np.pi / 2]))
def test_angles_at_singularity(g, d, b):
    """β = ±90°: the matrix is still reproduced exactly (δ set to 0)."""
    a = frames.angles_to_matrix(g, d, b)
    g2, d2, b2 = frames.matrix_to_angles(a)
    assert d2 == 0.0
    assert np.allclose(frames.angles_to_matrix(g2, d2, b2), a, atol=1e-7)


def test_orbital_frame_axes(foton_orbit):
    t = np.linspace(0, 5400, 50)
    r, v = foton_orbit.state(t)
    z = frames.orbital_frame(r, v)
    assert np.allclose(np.swapaxes(z, 1, 2) @ z, np.eye(3), atol=1e-12)
    assert np.allclose(z[:, 2, 2], 0.0, atol=1e-12)  # Z3 in the equator
    # Z3 points to the ascending node: the satellite crosses the equator northwards near Z3
    vin = frames.inertial_velocity_greenwich(r, v)
    up = np.where((r[:-1, 2] < 0) & (r[1:, 2] >= 0))[0]
    for i in up:
        assert np.dot(r[i] / np.linalg.norm(r[i]), z[i, :, 2]) > 0.999
    assert np.all(np.einsum("ij,ij->i", np.cross(r, vin), z[:, :, 1]) > 0)


def test_angles_quaternion_round_trip_along_orbit(foton_orbit):
    r, v = foton_orbit.state(np.linspace(0, 3000, 20))
    rng = np.random.default_rng(3)
    g, d, b = rng.uniform(-3, 3, 20), rng.uniform(-3, 3, 20), rng.uniform(-1.5, 1.5, 20)
    q = frames.angles_to_quaternion(g, d, b, r, v)
    g2, d2, b2 = frames.quaternion_to_angles(q, r, v)
    assert np.allclose(b2, b, atol=1e-9) and np.allclose(np.cos(g2 - g), 1) and np.allclose(np.cos(d2 - d), 1)


def test_gmst_matches_sgp4():
    from sgp4.propagation import gstime

    times = np.datetime64("2007-09-14T11:00") + np.arange(0, 12 * 86400, 7777).astype("timedelta64[s]")
    jd = 2451545.0 + (times - np.datetime64("2000-01-01T12:00")) / np.timedelta64(1, "D")
    ours = frames.gmst(times)
    ref = np.array([gstime(j) for j in jd])
    assert np.max(np.abs(np.angle(np.exp(1j * (ours - ref))))) < 1e-9


def test_teme_to_greenwich_matches_skyfield(foton_tle):
    """Against skyfield's TEME → ITRS (which applies UT1 and polar motion): ≤ 300 m."""
    from sgp4.api import Satrec
    from skyfield.api import EarthSatellite, load
    from skyfield.framelib import itrs

    from recon.epochs import at_seconds, julian_date

    ts = load.timescale(builtin=True)
    sat_sf = EarthSatellite(*foton_tle, ts=ts)
    sat = Satrec.twoline2rv(*foton_tle)
    times = at_seconds(np.linspace(0, 86400, 25), np.datetime64("2007-09-14T12:00"))
    jd = julian_date(times)
    _, r, v = sat.sgp4_array(np.floor(jd), jd - np.floor(jd))
    r_g, _ = frames.teme_to_greenwich(r * 1e3, v * 1e3, times)
    t_sf = ts.utc(2007, 9, 14, 12, 0, np.linspace(0, 86400, 25))
    r_sf = sat_sf.at(t_sf).frame_xyz(itrs).m.T
    diff = np.linalg.norm(r_g - r_sf, axis=1)
    print(f"TEME→Greenwich vs skyfield ITRS: max {diff.max():.1f} m")
    assert diff.max() < 300.0


def test_geodetic_height():
    lat, lon, h = frames.geodetic_from_greenwich(np.array([[6378137.0 + 1000, 0, 0], [0, 0, 6356752.314 + 500]]))
    assert np.allclose(h, [1000, 500], atol=1e-3) and np.allclose(lat, [0, np.pi / 2])


def test_equatorial_orbit_raises():
    with pytest.raises(ValueError, match="equatorial"):
        frames.orbital_frame(np.array([7e6, 0, 0]), np.array([0, 7.5e3, 0]) - np.cross([0, 0, 7.29e-5], [7e6, 0, 0]))
