"""Chains of overlapping intervals and their stitching (METHODS.md §1b, "whole-flight coverage"),
for any interval method whose fits have ``t0``, ``t1``, ``ok``, ``state(t)`` and
``state_sigma(t)`` (:class:`recon.estimation.engine.IntervalFit`).

Adjacent solutions are compared on their overlap (the accuracy control of the dissertation); the
stitched series switches from one interval to the next at the middle of their overlap.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import quaternion as quat

__all__ = ["Chain", "interval_bounds", "overlap_mismatch", "owners", "stitched_state"]


def interval_bounds(t_first, t_last, interval_s, overlap_s):
    """Chain of intervals of ``interval_s`` overlapping by ``overlap_s`` over [t_first, t_last];
    the last one ends at t_last (its overlap with the previous one may be longer)."""
    if not (interval_s > 0 and 0 <= overlap_s < interval_s):
        raise ValueError(f"need interval_s > overlap_s ≥ 0, got {interval_s}, {overlap_s}")
    span = t_last - t_first
    if span <= interval_s * (1 + 1e-9):
        return [(t_first, t_last)]
    step = interval_s - overlap_s
    n = int(np.ceil((span - interval_s) / step - 1e-9)) + 1
    out = [(t_first + k * step, t_first + k * step + interval_s) for k in range(n)]
    out[-1] = (t_last - interval_s, t_last)  # full length; it starts after its predecessor (n is minimal)
    return out


@dataclass
class Chain:
    """Fits of a chain of intervals (seconds from ``segment.epoch``), with the segment they came from."""

    segment: object  # recon.estimation.segment.Segment
    model: object
    fits: list
    bounds: list
    envs: list = field(repr=False, default=None)  # the environment of each interval
    method: str = ""
    builder: object = field(repr=False, default=None)  # (chain, **kw) -> xarray.Dataset, the method's product

    def to_dataset(self, **kw):
        """The method's product (an xarray Dataset, CONVENTIONS names)."""
        if self.builder is None:
            raise ValueError("this chain has no product builder")
        return self.builder(self, **kw)

    @property
    def epoch(self):
        return self.segment.epoch

    @property
    def orbit(self):
        return self.segment.orbit

    @property
    def meas(self):
        return self.segment.meas


def overlap_mismatch(fa, fb, step_s=10.0):
    """Attitude angle (max and RMS, rad) and ω difference (RMS of the norm, rad/s) between two
    neighbouring solutions on their overlap."""
    lo, hi = max(fa.t0, fb.t0), min(fa.t1, fb.t1)
    if not (fa.ok and fb.ok) or hi <= lo:
        return np.nan, np.nan, np.nan
    t = np.linspace(lo, hi, max(int((hi - lo) / step_s), 2) + 1)
    qa, wa = fa.state(t)
    qb, wb = fb.state(t)
    ang = quat.angle_between(quat.normalize(qa), quat.normalize(qb))
    return float(ang.max()), float(np.sqrt(np.mean(ang**2))), float(np.sqrt(np.mean(np.sum((wa - wb) ** 2, -1))))


def owners(bounds, t_s):
    """Index of the interval whose solution the stitched series uses at each time: the switch
    from one interval to the next is at the middle of their overlap."""
    switch = [0.5 * (bounds[k + 1][0] + bounds[k][1]) for k in range(len(bounds) - 1)]
    return np.searchsorted(np.asarray(switch), t_s, side="right")


def stitched_state(fits, bounds, t_s):
    """(q, ω, attitude σ, ω σ, owner) of the stitched series at t_s; NaN where the owning
    interval has no ``ok`` solution."""
    t_s = np.asarray(t_s, float)
    own = owners(bounds, t_s)
    q = np.full((len(t_s), 4), np.nan)
    w = np.full((len(t_s), 3), np.nan)
    sa = np.full((len(t_s), 3), np.nan)
    sw = np.full((len(t_s), 3), np.nan)
    for k, fit in enumerate(fits):
        m = own == k
        if not m.any() or not fit.ok:
            continue
        tk = np.clip(t_s[m], fit.t0, fit.t1)
        q[m], w[m] = fit.state(tk)
        sa[m], sw[m] = fit.state_sigma(tk)
    q[np.isfinite(q[:, 0])] = quat.normalize(q[np.isfinite(q[:, 0])])
    return q, w, sa, sw, own
