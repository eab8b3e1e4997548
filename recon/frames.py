"""Frames: inertial ↔ Greenwich, TEME → Greenwich, geodetic coordinates, the orbital frame Z
and the dissertation's angles γ, δ, β (METHODS.md "Frames and angles").

Greenwich frame Y: Earth-fixed, Y3 to the North pole, rotating about Y3 at ω_E; its angle to
the inertial (true-of-date-like) frame is the Greenwich mean sidereal time (IAU 1982) of the UTC
epoch. Polar motion, precession/nutation over a flight and UT1 − UTC are neglected; the
resulting error in Greenwich positions is a few hundred metres at most (see tests).
"""

from __future__ import annotations

import numpy as np

from . import quaternion as quat
from .constants import OMEGA_EARTH_VECTOR, WGS84_A, WGS84_F
from .epochs import julian_date

__all__ = ["rot1", "rot2", "rot3", "gmst", "inertial_to_greenwich", "greenwich_to_inertial", "teme_to_greenwich",
           "inertial_velocity_greenwich", "geodetic_from_greenwich", "sun_direction_inertial", "orbital_frame",
           "angles_to_matrix", "matrix_to_angles", "quaternion_to_angles", "angles_to_quaternion"]

_E3 = np.array([0.0, 0.0, 1.0])


def rot1(a):
    """Active rotation by angle a about axis 1, shape (..., 3, 3)."""
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot2(a):
    """Active rotation by angle a about axis 2."""
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot3(a):
    """Active rotation by angle a about axis 3."""
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def gmst(times) -> np.ndarray:
    """Greenwich mean sidereal time [rad, 0…2π] of UTC datetime64 times (IAU 1982, UT1≈UTC)."""
    return gmst_of_julian_date(julian_date(times))


# The next three take floats or arrays and only numpy functions numba knows, so that the compiled
# GOST density (recon.atmosphere.density_point) runs these same lines, compiled.

def gmst_of_julian_date(jd):
    """GMST [rad, 0…2π] of Julian dates (UTC): the IAU 1982 polynomial of :func:`gmst`."""
    tu = (jd - 2451545.0) / 36525.0
    sec = 67310.54841 + (876600.0 * 3600.0 + 8640184.812866) * tu + 0.093104 * tu**2 - 6.2e-6 * tu**3
    return np.mod(sec * (2.0 * np.pi / 86400.0), 2.0 * np.pi)


def sun_right_ascension_declination(days_j2000):
    """(α, δ) [rad] of the Sun, ``days_j2000`` days from J2000 (JD 2451545.0): the Astronomical
    Almanac's low-precision solar coordinates of :func:`sun_direction_inertial`."""
    n = days_j2000
    L = np.deg2rad(280.460 + 0.9856474 * n)
    g = np.deg2rad(357.528 + 0.9856003 * n)
    lam = L + np.deg2rad(1.915) * np.sin(g) + np.deg2rad(0.020) * np.sin(2 * g)
    eps = np.deg2rad(23.439 - 4e-7 * n)
    alpha = np.mod(np.arctan2(np.cos(eps) * np.sin(lam), np.cos(lam)), 2 * np.pi)
    delta = np.arcsin(np.sin(eps) * np.sin(lam))
    return alpha, delta


def geodetic_latitude_height(x, y, z):
    """(geodetic latitude rad, height m) above the WGS-84 ellipsoid of Greenwich coordinates
    (Bowring iteration) — :func:`geodetic_from_greenwich` without the longitude."""
    e2 = WGS84_F * (2.0 - WGS84_F)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - e2))
    for _ in range(5):
        n = WGS84_A / np.sqrt(1.0 - e2 * np.sin(lat) ** 2)
        lat = np.arctan2(z + e2 * n * np.sin(lat), p)
    # this form of the height stays regular at the poles
    return lat, p * np.cos(lat) + z * np.sin(lat) - WGS84_A * np.sqrt(1.0 - e2 * np.sin(lat) ** 2)


def inertial_to_greenwich(r_inertial, v_inertial, sidereal_angle_rad):
    """Position/velocity in the Greenwich frame from an inertial frame at sidereal angle S."""
    rt = np.swapaxes(rot3(np.asarray(sidereal_angle_rad, dtype=float)), -1, -2)
    r_g = np.einsum("...ij,...j->...i", rt, r_inertial)
    v_g = np.einsum("...ij,...j->...i", rt, v_inertial) - np.cross(OMEGA_EARTH_VECTOR, r_g)
    return r_g, v_g


def greenwich_to_inertial(r_greenwich, v_greenwich, sidereal_angle_rad):
    """Inverse of :func:`inertial_to_greenwich`."""
    r3 = rot3(np.asarray(sidereal_angle_rad, dtype=float))
    v_in_g = v_greenwich + np.cross(OMEGA_EARTH_VECTOR, r_greenwich)
    return np.einsum("...ij,...j->...i", r3, r_greenwich), np.einsum("...ij,...j->...i", r3, v_in_g)


def teme_to_greenwich(r_teme, v_teme, times):
    """SGP4's TEME position/velocity (m, m/s) to the Greenwich frame (m, m/s).

    TEME → pseudo-Earth-fixed by the GMST rotation (Vallado et al. 2006); polar motion neglected.
    """
    return inertial_to_greenwich(np.asarray(r_teme, float), np.asarray(v_teme, float), gmst(times))


def inertial_velocity_greenwich(r_greenwich, v_greenwich):
    """Inertial velocity with components in the Greenwich frame: v + ω_E × r."""
    return np.asarray(v_greenwich) + np.cross(OMEGA_EARTH_VECTOR, r_greenwich)


def geodetic_from_greenwich(r_greenwich):
    """(latitude rad, longitude rad, height m) above the WGS-84 ellipsoid (Bowring iteration)."""
    r = np.asarray(r_greenwich, dtype=float)
    x, y, z = np.moveaxis(r, -1, 0)
    lat, height_m = geodetic_latitude_height(x, y, z)
    return lat, np.arctan2(y, x), height_m


def sun_direction_inertial(times):
    """Unit vector to the Sun in the inertial equatorial frame of date, and (α, δ) [rad].

    Low-precision solar coordinates of the Astronomical Almanac (≈0.01°), ample for the
    diurnal bulge of the density model.
    """
    alpha, delta = sun_right_ascension_declination(julian_date(times) - 2451545.0)
    u = np.stack([np.cos(delta) * np.cos(alpha), np.cos(delta) * np.sin(alpha), np.sin(delta)], -1)
    return u, alpha, delta


def orbital_frame(r_greenwich, v_greenwich):
    """Axes Z1, Z2, Z3 of the orbital frame as columns of a matrix in Greenwich components.

    Z2 along the orbital angular momentum of the osculating (inertial) orbit, Z3 in the
    equatorial plane towards the ascending node, Z1 = Z2 × Z3 (METHODS.md).
    """
    r = np.asarray(r_greenwich, dtype=float)
    h = np.cross(r, inertial_velocity_greenwich(r, v_greenwich))
    z2 = h / np.linalg.norm(h, axis=-1, keepdims=True)
    node = np.cross(_E3, z2)
    nn = np.linalg.norm(node, axis=-1, keepdims=True)
    if np.any(nn < 1e-12):
        raise ValueError("equatorial orbit: the ascending node (axis Z3) is undefined")
    z3 = node / nn
    z1 = np.cross(z2, z3)
    return np.stack([z1, z2, z3], axis=-1)


def angles_to_matrix(gamma, delta, beta):
    """Matrix from body x to orbital Z: A = R2(δ + π/2) R3(β) R1(γ)."""
    return rot2(np.asarray(delta) + np.pi / 2) @ rot3(np.asarray(beta)) @ rot1(np.asarray(gamma))


def matrix_to_angles(a_body_to_orbital):
    """γ, δ, β [rad] of a matrix from x to Z (inverse of :func:`angles_to_matrix`).

    β ∈ [−π/2, π/2] is the angle of x1 out of the orbital plane; δ, γ ∈ (−π, π]. At β = ±π/2
    only γ ∓ δ is defined: δ is set to 0 there and γ carries the whole rotation.
    """
    a = np.asarray(a_body_to_orbital, dtype=float)
    beta = np.arcsin(np.clip(a[..., 1, 0], -1.0, 1.0))
    cb = np.cos(beta)
    singular = cb < 1e-9
    delta = np.where(singular, 0.0, np.arctan2(-a[..., 0, 0], -a[..., 2, 0]))
    # peel off δ and β, what is left is R1(γ); this also covers the singular case
    m = np.swapaxes(rot3(beta), -1, -2) @ np.swapaxes(rot2(delta + np.pi / 2), -1, -2) @ a
    gamma = np.arctan2(m[..., 2, 1], m[..., 1, 1])
    return gamma, delta, beta


def quaternion_to_angles(q_body_to_greenwich, r_greenwich, v_greenwich):
    """γ, δ, β from the body→Greenwich quaternion and the orbit state at the same times."""
    z = orbital_frame(r_greenwich, v_greenwich)
    a = np.swapaxes(z, -1, -2) @ quat.to_matrix(q_body_to_greenwich)
    return matrix_to_angles(a)


def angles_to_quaternion(gamma, delta, beta, r_greenwich, v_greenwich):
    """Body→Greenwich quaternion from γ, δ, β and the orbit state."""
    g = orbital_frame(r_greenwich, v_greenwich) @ angles_to_matrix(gamma, delta, beta)
    return quat.from_matrix(g)
