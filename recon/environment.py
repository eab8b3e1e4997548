"""What the attitude equations need along the orbit, as smooth functions of time:
Greenwich position and velocity, atmospheric density and the geomagnetic field.

The orbit's dense output, the density model and IGRF are sampled on a grid (default 20 s) and
re-interpolated by one cubic spline, so that each right-hand-side call costs one spline
evaluation. Interpolation errors at 20 s are ~1 cm in position, < 0.1 nT in the field and
< 1e-4 relative in density — far below the model errors they feed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from .epochs import at_seconds

__all__ = ["Environment"]


@dataclass
class Environment:
    """Splines over [t0, t1] (s from ``epoch``) of r_G [m], v_G [m/s], log ρ and B_G [nT]."""

    epoch: np.datetime64
    t0: float
    t1: float
    _spline: CubicSpline
    has_density: bool
    has_field: bool

    @classmethod
    def from_orbit(cls, orbit, t0, t1, *, density=None, field=True, step_s=20.0, margin_s=60.0):
        """Sample ``orbit.state`` (and ``density(r, times)``, IGRF when ``field``) on [t0, t1]."""
        from .geomagnetic import igrf_greenwich

        lo, hi = float(min(t0, t1)) - margin_s, float(max(t0, t1)) + margin_s
        span = getattr(orbit, "t_span", (-np.inf, np.inf))
        lo, hi = max(lo, span[0]), min(hi, span[1])
        if hi - lo < 1e-9:
            raise ValueError("empty time span for the environment")
        n = max(int(np.ceil((hi - lo) / step_s)), 4) + 1
        t = np.linspace(lo, hi, n)
        r, v = orbit.state(t)
        times = at_seconds(t, orbit.epoch)
        cols = [r, v]
        cols.append(np.log(np.maximum(density(r, times), 1e-300))[:, None] if density is not None else np.zeros((n, 1)))
        cols.append(igrf_greenwich(r, times) if field else np.zeros((n, 3)))
        return cls(orbit.epoch, lo, hi, CubicSpline(t, np.hstack(cols), axis=0), density is not None, bool(field))

    def check_span(self, t_a, t_b):
        if min(t_a, t_b) < self.t0 - 1e-6 or max(t_a, t_b) > self.t1 + 1e-6:
            raise ValueError(f"interval {t_a:g}…{t_b:g} s lies outside the environment {self.t0:g}…{self.t1:g} s")

    def at(self, t_s):
        """(r_G, v_G, ρ, B_G nT) at time(s) ``t_s``."""
        y = self._spline(t_s)
        return y[..., 0:3], y[..., 3:6], np.exp(y[..., 6]) if self.has_density else 0.0 * y[..., 6], y[..., 7:10]
