"""Physical constants used throughout (SI units)."""

import numpy as np

__all__ = ["OMEGA_EARTH", "OMEGA_EARTH_VECTOR", "GM_EARTH", "R_EARTH_GRAVITY", "WGS84_A", "WGS84_F", "R_EARTH_IGRF", "DAY_S"]

#: Earth rotation rate about Y3 of the Greenwich frame [rad/s] (CONVENTIONS).
OMEGA_EARTH = 7.2921158553e-5
#: ω_E e3, the Earth rotation vector in the Greenwich frame [rad/s] — the one copy every module uses.
OMEGA_EARTH_VECTOR = np.array([0.0, 0.0, OMEGA_EARTH])
OMEGA_EARTH_VECTOR.setflags(write=False)
#: Gravitational parameter of the Earth, EGM2008 [m^3/s^2].
GM_EARTH = 3.986004415e14
#: Reference radius of EGM2008 [m].
R_EARTH_GRAVITY = 6378136.3
#: WGS-84 ellipsoid (geodetic heights for the atmosphere and IGRF).
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
#: IGRF reference radius [m].
R_EARTH_IGRF = 6371200.0
#: Seconds per day.
DAY_S = 86400.0
