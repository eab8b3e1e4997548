"""Chains of overlapping intervals and their stitching (METHODS.md §1b, "whole-flight coverage"),
for any interval method whose fits have ``t0``, ``t1``, ``ok``, ``state(t)`` and
``state_sigma(t)`` (:class:`recon.estimation.engine.IntervalFit`).

Adjacent solutions are compared on their overlap (the accuracy control of the dissertation). The
stitched series (:func:`stitched_state`) switches from one interval to the next at the middle of
their overlap; the blended series (:func:`blended_state`) passes from one to the next across the
whole overlap with the weight w(s) = 3s² − 2s³ (s from 0 to 1 over the overlap), whose derivative
vanishes at both ends, so that ω, ω̇ = (1 − w) ω̇_a + w ω̇_b + ẇ (ω_b − ω_a) and the attitude are
continuous through every joint — what microaccelerations need (METHODS.md, microaccelerations).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import quaternion as quat

__all__ = ["Chain", "interval_bounds", "overlap_mismatch", "owners", "stitched_state", "blended_state", "blend_weight"]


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


def blend_weight(t_s, lo, hi):
    """w = 3s² − 2s³ and dw/dt on an overlap [lo, hi] (s = (t − lo)/(hi − lo)): C¹, flat at both ends."""
    s = np.clip((np.asarray(t_s, float) - lo) / (hi - lo), 0.0, 1.0)
    return 3 * s**2 - 2 * s**3, (6 * s - 6 * s**2) / (hi - lo)


def blended_state(fits, bounds, t_s, omega_dot_of):
    """(q, ω, ω̇, attitude σ, ω σ, ω̇ σ) of the blended series at t_s: one interval's solution outside
    the overlaps, across an overlap a C¹ blend of the two (the attitude by a partial rotation from
    one to the other, ω and ω̇ linearly with the weight's derivative term); ``omega_dot_of(k, t)``
    gives (ω̇, its 1-σ) of interval k's solution. The σ are blended with the same weight (the two
    solutions' errors taken as fully correlated: an upper bound of the blend's σ). NaN where no ``ok`` solution covers a time."""
    q, w, sa, sw, own = stitched_state(fits, bounds, t_s)
    t_s = np.asarray(t_s, float)
    wd = np.full((len(t_s), 3), np.nan)
    swd = np.full((len(t_s), 3), np.nan)
    for k, fit in enumerate(fits):
        m = own == k
        if m.any() and fit.ok:
            wd[m], swd[m] = omega_dot_of(k, np.clip(t_s[m], fit.t0, fit.t1))
    for k in range(len(fits) - 1):
        fa, fb = fits[k], fits[k + 1]
        lo, hi = bounds[k + 1][0], bounds[k][1]
        m = (t_s >= lo) & (t_s <= hi)
        if not (m.any() and fa.ok and fb.ok and hi > lo):
            continue
        tm = t_s[m]
        wgt, dwgt = blend_weight(tm, lo, hi)
        qa, wa = fa.state(tm)
        qb, wb = fb.state(tm)
        qa, qb = quat.normalize(qa), quat.normalize(qb)
        rel = quat.to_rotation_vector(quat.multiply(quat.conjugate(qa), qb))
        q[m] = quat.multiply(qa, quat.from_rotation_vector(wgt[:, None] * rel))
        w[m] = (1 - wgt)[:, None] * wa + wgt[:, None] * wb
        # ω̇ = (1 − w) ω̇_a + w ω̇_b + ẇ (ω_b − ω_a)
        (wda, swda), (wdb, swdb) = omega_dot_of(k, tm), omega_dot_of(k + 1, tm)
        wd[m] = (1 - wgt)[:, None] * wda + wgt[:, None] * wdb + dwgt[:, None] * (wb - wa)
        saa, swa = fa.state_sigma(tm)
        sab, swb = fb.state_sigma(tm)
        sa[m] = (1 - wgt)[:, None] * saa + wgt[:, None] * sab
        sw[m] = (1 - wgt)[:, None] * swa + wgt[:, None] * swb
        swd[m] = (1 - wgt)[:, None] * swda + wgt[:, None] * swdb
    return q, w, wd, sa, sw, swd
