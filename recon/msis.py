"""NRLMSIS 2.1 density (via ``pymsis``) with the actual indices of the dates — the truth
atmosphere of the simulator, deliberately a different model from the estimator's GOST."""

from __future__ import annotations

import numpy as np

from . import spaceweather
from .frames import geodetic_from_greenwich

__all__ = ["density"]


def density(r_greenwich_m, times, indices: dict | None = None) -> np.ndarray:
    """Total mass density [kg/m³]; indices from the CelesTrak file unless ``indices`` gives
    constants ``{"f107": …, "f107a": …, "ap": …}``."""
    import pymsis

    r = np.atleast_2d(np.asarray(r_greenwich_m, float))
    t = np.broadcast_to(np.asarray(times, dtype="datetime64[ns]"), r.shape[:-1]).ravel()
    lat, lon, height_m = geodetic_from_greenwich(r.reshape(-1, 3))
    if indices is None:
        day = t - np.timedelta64(1, "D")
        f107 = spaceweather.daily_indices(day)[0]
        f107a = _centered_81(t)
        ap = spaceweather.daily_indices(t)[2]
    else:
        f107 = np.full(len(t), indices["f107"])
        f107a = np.full(len(t), indices["f107a"])
        ap = np.full(len(t), indices["ap"])
    aps = np.repeat(ap[:, None], 7, axis=1)
    out = pymsis.calculate(t, np.rad2deg(lon), np.rad2deg(lat), height_m / 1e3, f107, f107a, aps, version=2.1)
    rho = np.asarray(out)[..., 0].reshape(np.shape(r)[:-1])
    return rho.reshape(np.shape(r_greenwich_m)[:-1]) if np.ndim(r_greenwich_m) > 1 else rho[0]


def _centered_81(t):
    days, f107, _, _ = spaceweather._daily()
    i = spaceweather._day_index(days, t)
    return np.array([np.mean(f107[k - 40:k + 41]) for k in i])
