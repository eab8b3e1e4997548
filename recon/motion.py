"""Characteristics of the rotational motion that the papers quote: the rate about the long axis,
the transverse rate, the angle of the long axis to the orbit normal, the kinetic energy."""

from __future__ import annotations

import numpy as np

from . import frames
from . import quaternion as quat

__all__ = ["long_axis_rate", "transverse_rate", "axis_to_orbit_normal", "summary"]


def long_axis_rate(omega_body):
    """ω1 [rad/s]: the absolute rate about the long axis x1."""
    return np.asarray(omega_body)[..., 0]


def transverse_rate(omega_body):
    """√(ω2² + ω3²) [rad/s]: the rate across the long axis."""
    w = np.asarray(omega_body)
    return np.hypot(w[..., 1], w[..., 2])


def axis_to_orbit_normal(q_body_to_greenwich, r_greenwich_m, v_greenwich_m_s):
    """Angle [rad, 0…π/2] between the line of the long axis x1 and the orbit normal Z2
    (= π/2 − |β|)."""
    z2 = frames.orbital_frame(r_greenwich_m, v_greenwich_m_s)[..., :, 1]
    x1 = quat.to_matrix(q_body_to_greenwich)[..., :, 0]
    return np.arccos(np.clip(np.abs(np.sum(x1 * z2, -1)), 0.0, 1.0))


def summary(t_s, q_body_to_greenwich, omega_body, r_greenwich_m, v_greenwich_m_s, window_s=21600.0):
    """Means over consecutive windows: (window start [s], ω1 [deg/s], transverse [deg/s],
    axis-to-normal angle [deg])."""
    t_s = np.asarray(t_s, float)
    w1 = np.rad2deg(long_axis_rate(omega_body))
    wt = np.rad2deg(transverse_rate(omega_body))
    ang = np.rad2deg(axis_to_orbit_normal(q_body_to_greenwich, r_greenwich_m, v_greenwich_m_s))
    edges = np.arange(t_s[0], t_s[-1], window_s)
    rows = []
    for a in edges:
        m = (t_s >= a) & (t_s < a + window_s)
        if m.any():
            rows.append((a, w1[m].mean(), wt[m].mean(), ang[m].mean()))
    return np.array(rows)
