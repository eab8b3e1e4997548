"""Quasi-static microaccelerations at points of the body from a reconstructed rotation
(METHODS.md, "Quasi-static microaccelerations").

The microacceleration at a body point P, radius vector ρ from the centre of mass O (body axes),
is b = g(P) − w(P): the gravitational acceleration there less the absolute acceleration of P.
With w(P) = w(O) + ω̇ × ρ + ω × (ω × ρ) and w(O) = g(O) + F/m (F the aerodynamic force, the only
non-gravitational force that matters at these heights), to first order in |ρ|/R:

    b = (μ/R³) [3 (e·ρ) e − ρ]  −  ω̇ × ρ − ω × (ω × ρ)  −  F/m                    (microaccel)
        gravity gradient          rotation                  aerodynamic

e the unit geocentric radius vector in body axes. The drag of the capsule's model is
F/m = −½ c ρ_a |v| v (c = C_D S/m, ``aerodynamics.ballistic_m2_kg``; v the velocity relative to
the atmosphere, which co-rotates with the Earth: the Greenwich velocity), so −F/m = +½ c ρ_a |v| v:
a free body in the decelerating capsule drifts forward. ω̇ is the absolute angular acceleration in
body axes (the same in the inertial and body frames, since ω × ω = 0).

Uncertainty (``microacceleration_sigma``): linear propagation of the reconstruction's 1-σ of the
attitude, ω and ω̇ (``attitude_sigma``, ``omega_sigma``, ``omega_dot_sigma``; their components
taken as independent, since the products carry no joint covariance) through ∂b/∂δθ (gravity
gradient and aerodynamic terms turn with the attitude), ∂b/∂ω and ∂b/∂ω̇ = [ρ×], and the model
error of the drag acceleration (``aerodynamics.drag_relative_sigma``, 25 % by default: the density
model and C_D S/m). A product without ``omega_dot_sigma`` (the kinematic filter's, whose ω̇ is a
difference of rates) gives a σ without the ω̇ part, and its attribute ``sigma_terms`` says so.
"""

from __future__ import annotations

import numpy as np

from . import quaternion as quat
from .constants import GM_EARTH

__all__ = ["MAX_POINT_DISTANCE_M", "terms", "sigma", "points_from_params", "from_product"]

#: a point farther than this from the centre of mass is outside any plausible capsule
MAX_POINT_DISTANCE_M = 5.0


def terms(q, omega, omega_dot, r_greenwich_m, v_greenwich_m_s, density_kg_m3, points_body_m, ballistic_m2_kg, gm=GM_EARTH):
    """The three terms of (microaccel) at times (n) and points (p): dict of (n, p, 3) arrays [m/s²]
    ``gravity_gradient``, ``rotation``, ``aerodynamic`` and their sum ``total``."""
    rho_pt = np.asarray(points_body_m, float)  # (p, 3)
    r_b = quat.rotate_inverse(q, r_greenwich_m)  # (n, 3)
    rn = np.linalg.norm(r_b, axis=-1, keepdims=True)
    e = r_b / rn
    er = e @ rho_pt.T  # (n, p)
    # (μ/R³) [3 (e·ρ) e − ρ]
    gg = (gm / rn**3)[:, None] * (3.0 * er[..., None] * e[:, None, :] - rho_pt[None])
    # −ω̇ × ρ − ω × (ω × ρ)
    w = np.asarray(omega, float)[:, None, :]
    rot = -np.cross(np.asarray(omega_dot, float)[:, None, :], rho_pt[None]) - np.cross(w, np.cross(w, rho_pt[None]))
    # −F/m = +½ c ρ_a |v| v, in body axes, the same at every point
    v_b = quat.rotate_inverse(q, v_greenwich_m_s)
    aero = 0.5 * ballistic_m2_kg * np.asarray(density_kg_m3, float)[:, None] * np.linalg.norm(v_b, axis=-1, keepdims=True) * v_b
    aero = np.broadcast_to(aero[:, None, :], gg.shape).copy()
    return {"gravity_gradient": gg, "rotation": rot, "aerodynamic": aero, "total": gg + rot + aero}


def sigma(q, omega, attitude_sigma_rad, omega_sigma_rad_s, r_greenwich_m, v_greenwich_m_s, density_kg_m3, points_body_m,
          ballistic_m2_kg, gm=GM_EARTH, drag_relative_sigma=0.0, omega_dot_sigma_rad_s2=None):
    """1-σ (n, p, 3) [m/s²] of the total from the attitude, ω and (when given) ω̇ σ (independent
    components) and the relative error ``drag_relative_sigma`` of the drag acceleration (density
    model, C_D S/m)."""
    rho_pt = np.asarray(points_body_m, float)
    r_b = quat.rotate_inverse(q, r_greenwich_m)
    rn = np.linalg.norm(r_b, axis=-1)
    e = r_b / rn[:, None]
    v_b = quat.rotate_inverse(q, v_greenwich_m_s)
    a_b = 0.5 * ballistic_m2_kg * np.asarray(density_kg_m3, float)[:, None] * np.linalg.norm(v_b, axis=-1, keepdims=True) * v_b
    # a body-frame rotation δθ of the attitude turns a body vector u into u − δθ × u = u + [u]× δθ
    ex, ax = quat.skew(e), quat.skew(a_b)
    er = e @ rho_pt.T
    c = (gm / rn**3)[:, None, None, None]
    # ∂gg/∂e = (μ/R³) 3 [(e·ρ) I + e ρᵀ]
    dgg_de = c * 3.0 * (er[..., None, None] * np.eye(3) + e[:, None, :, None] * rho_pt[None, :, None, :])
    j_att = dgg_de @ ex[:, None] + ax[:, None]  # (n, p, 3, 3)
    w = np.asarray(omega, float)
    # ∂[−ω × (ω × ρ)]/∂ω = −(ω ρᵀ + (ω·ρ) I − 2 ρ ωᵀ)
    wr = w @ rho_pt.T
    j_w = -(w[:, None, :, None] * rho_pt[None, :, None, :] + wr[..., None, None] * np.eye(3)
            - 2.0 * rho_pt[None, :, :, None] * w[:, None, None, :])
    var = (np.einsum("npij,nj->npi", j_att**2, np.asarray(attitude_sigma_rad, float) ** 2)
           + np.einsum("npij,nj->npi", j_w**2, np.asarray(omega_sigma_rad_s, float) ** 2)
           + (drag_relative_sigma * a_b[:, None, :]) ** 2)
    if omega_dot_sigma_rad_s2 is not None:
        # −ω̇ × ρ = ρ × ω̇ = [ρ×] ω̇
        var = var + np.einsum("pij,nj->npi", quat.skew(rho_pt) ** 2, np.asarray(omega_dot_sigma_rad_s2, float) ** 2)
    return np.sqrt(var)


def points_from_params(params):
    """(names, (p, 3) [m]) of the experiments of a parameter file; clear errors for none or implausible ones."""
    from .params import load_params

    params = load_params(params)
    exp = dict(params.experiments or {})
    if not exp:
        raise ValueError("the parameter file has no `experiments: {NAME: [x, y, z]}`: no point to compute microaccelerations at")
    names = list(exp)
    pts = np.array([exp[n] for n in names], float).reshape(len(names), 3)
    far = [f"{n} ({np.linalg.norm(p):.1f} m)" for n, p in zip(names, pts, strict=True)
           if np.linalg.norm(p) > MAX_POINT_DISTANCE_M]
    if far:
        raise ValueError(f"experiment points farther than {MAX_POINT_DISTANCE_M:g} m from the centre of mass, outside any "
                         f"plausible capsule: {', '.join(far)}")
    return names, pts


def from_product(product, params, orbit, density, *, points=None, times=None, drag_relative_sigma=None):
    """The ``microacceleration`` product from a reconstruction product (an xarray Dataset with
    ``quaternion``, ``omega`` and ``omega_dot`` (rad s-2) on ``time``).

    ``orbit`` has ``state(t_s) -> (r, v)`` (Greenwich, s from ``orbit.epoch``), ``density(r, times)``
    gives ρ_a [kg/m³]; ``points`` = (names, (p, 3)) default :func:`points_from_params`;
    ``times`` restricts to a sub-span (datetime64 array); ``drag_relative_sigma`` overrides the
    parameter file's (0: the σ of the reconstruction alone). Clear errors for a product without
    the state it needs or a span it does not cover.
    """
    import xarray as xr

    from .epochs import seconds_since
    from .params import load_params

    params = load_params(params)
    missing = [v for v in ("quaternion", "omega", "omega_dot") if v not in product]
    if missing:
        raise ValueError(f"the source product ({product.attrs.get('method', '?')}) lacks {missing}: microaccelerations need the "
                         "attitude, ω and ω̇ of a reconstruction")
    names, pts = points if points is not None else points_from_params(params)
    pts = np.asarray(pts, float).reshape(-1, 3)
    if times is not None:
        times = np.asarray(times, dtype="datetime64[ns]")
        t_p = product["time"].values
        if times.min() < t_p[0] or times.max() > t_p[-1]:
            raise ValueError(f"the span {times.min()} … {times.max()} is not covered by the source product "
                             f"({t_p[0]} … {t_p[-1]})")
        product = product.sel(time=times)
    ok = np.all(np.isfinite(product["quaternion"].values), axis=1) & np.all(np.isfinite(product["omega_dot"].values), axis=1)
    prod = product.isel(time=np.flatnonzero(ok))
    t = seconds_since(prod["time"].values, orbit.epoch)
    r, v = orbit.state(t)
    rho = density(r, prod["time"].values)
    q = quat.normalize(prod["quaternion"].values)
    c = float(params.aerodynamics.ballistic_m2_kg)
    out = terms(q, prod["omega"].values, prod["omega_dot"].values, r, v, rho, pts, c)
    eps_d = float(params.aerodynamics.drag_relative_sigma if drag_relative_sigma is None else drag_relative_sigma)
    sig = np.full(out["total"].shape, np.nan)
    sig_terms = "none: the source product has no attitude_sigma and omega_sigma"
    if "attitude_sigma" in prod and "omega_sigma" in prod:
        wd_sig = prod["omega_dot_sigma"].values if "omega_dot_sigma" in prod else None
        sig = sigma(q, prod["omega"].values, prod["attitude_sigma"].values, prod["omega_sigma"].values, r, v, rho, pts, c,
                    drag_relative_sigma=eps_d, omega_dot_sigma_rad_s2=wd_sig)
        sig_terms = "attitude, omega, " + ("omega_dot, " if wd_sig is not None else "") + f"drag model ({eps_d:g})"
        if wd_sig is None:
            sig_terms += " (the source has no omega_dot_sigma: its omega_dot error is not included)"
    dims = ("time", "point", "axis")
    unit = {"units": "m s-2"}
    ds = xr.Dataset(
        {"microacceleration": (dims, out["total"],
                               {**unit, "long_name": "quasi-static microacceleration b = g(P) - w(P), body axes"}),
         "accel_gravity_gradient": (dims, out["gravity_gradient"], {**unit, "long_name": "(mu/R^3) [3 (e.rho) e - rho]"}),
         "accel_rotation": (dims, out["rotation"], {**unit, "long_name": "-omega_dot x rho - omega x (omega x rho)"}),
         "accel_aerodynamic": (dims, out["aerodynamic"], {**unit, "long_name": "-F_aero/m = +1/2 c rho_a |v| v"}),
         "microacceleration_sigma": (dims, sig, {**unit, "long_name": "1-sigma from the source's sigma and the drag model "
                                                 "error (independent components)", "sigma_terms": sig_terms}),
         "point_location": (("point", "axis"), pts, {"units": "m", "long_name": "point in body axes from the centre of mass"})},
        coords={"time": prod["time"].values, "point": names, "axis": ["x", "y", "z"]},
        attrs={"source_method": str(product.attrs.get("method", "")), "ballistic_m2_kg": c, "sigma_terms": sig_terms})
    return ds
