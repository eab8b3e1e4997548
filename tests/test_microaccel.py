"""Quasi-static microaccelerations (recon.microaccel) against independent computations: the
gravity-gradient term against the two-point difference of the point-mass gravitational
acceleration, the rotational term against finite differences of the inertial position of a body
point along a simulated truth motion, the sign of the aerodynamic term; and bad input."""

import numpy as np
import pytest
import xarray as xr
from scipy.spatial.transform import Rotation

from recon import frames, microaccel, simulate
from recon.constants import GM_EARTH
from recon.epochs import at_seconds

ms2 = 1.0  # m/s²
POINTS = np.array([[0.6, 0.4, -0.3], [1.3, 0.0, 1.1], [-0.8, 0.5, 0.2]])


def _scipy_rot(q):
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def test_gravity_gradient_equals_the_two_point_difference_of_gravity():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r = rng.normal(size=(20, 3))
    r *= 6.65e6 / np.linalg.norm(r, axis=1, keepdims=True)
    out = microaccel.terms(q, np.zeros((20, 3)), np.zeros((20, 3)), r, np.zeros((20, 3)), np.zeros(20), POINTS, 0.0)
    rot = _scipy_rot(q)

    def g(x):
        return -GM_EARTH * x / np.linalg.norm(x, axis=-1, keepdims=True) ** 3

    for k, rho in enumerate(POINTS):
        p = r + rot.apply(rho)  # the point in the Greenwich frame
        expect = rot.inv().apply(g(p) - g(r))  # g(P) − g(O) in body axes
        err = np.abs(out["gravity_gradient"][:, k] - expect).max()
        assert err < 1e-6 * np.abs(expect).max(), err  # second order in |ρ|/R ~ 2e-7
        assert np.abs(expect).max() > 1e-6 * ms2  # ~ 3 μ/R³ |ρ|: the size the dissertation quotes


@pytest.fixture(scope="module")
def truth():
    _, _, tr = simulate.simulate("params/foton_m2.yaml", duration_s=1200.0)  # ~1.1 °/s: a large rotational term
    return tr


def test_rotational_term_equals_finite_differences_of_the_truth_motion(truth):
    from recon import dynamics

    t = np.linspace(100.0, 1000.0, 25)
    h = 2.0
    q, w = truth.attitude.state(t)
    wdot = np.array([dynamics.rhs(ti, np.concatenate([qi, wi]), truth.theta, truth.body, truth.environment)[4:7]
                     for ti, qi, wi in zip(t, q, w, strict=True)])
    out = microaccel.terms(q, w, wdot, np.full((len(t), 3), 7e6), np.zeros((len(t), 3)), np.zeros(len(t)), POINTS, 0.0)

    def inertial(ts):  # body → inertial rotation: Greenwich attitude turned by the sidereal angle
        qs, _ = truth.attitude.state(ts)
        g = frames.gmst(at_seconds(ts, truth.epoch))
        return Rotation.from_euler("z", g[:, None]) * _scipy_rot(qs / np.linalg.norm(qs, axis=-1, keepdims=True))

    r0 = inertial(t)
    for k, rho in enumerate(POINTS):
        def second_difference(step, rho=rho):
            return (inertial(t + step).apply(rho) - 2 * r0.apply(rho) + inertial(t - step).apply(rho)) / step**2

        acc = (4 * second_difference(h) - second_difference(2 * h)) / 3  # d²(R ρ)/dt², inertial (Richardson, O(h⁴))
        expect = -r0.inv().apply(acc)  # the point's acceleration relative to O, felt with the opposite sign, body axes
        err = np.abs(out["rotation"][:, k] - expect).max()
        print(f"\nrotational term at {rho}: |b| up to {np.abs(expect).max():.2e} m/s², finite-difference mismatch {err:.1e}")
        # the finite differences resolve ~1e-5 of |b|; the ω̇ × ρ term alone is ~1e-2 of it, so a wrong or missing term fails
        assert err < 1e-5 * np.abs(expect).max()
        assert np.abs(np.cross(wdot, rho)).max() > 100 * err


def test_aerodynamic_term_points_along_the_velocity():
    q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    v = np.array([[7600.0, 0.0, 0.0], [0.0, -7600.0, 0.0], [0.0, 3000.0, 7000.0]])
    out = microaccel.terms(q, np.zeros((3, 3)), np.zeros((3, 3)), np.full((3, 3), 6.65e6), v, np.full(3, 3e-11), POINTS, 0.0034)
    a = out["aerodynamic"][:, 0]
    assert np.all(np.sum(a * v, axis=1) > 0)  # a body at rest in the decelerating capsule drifts forward
    assert np.allclose(np.linalg.norm(a, axis=1), 0.5 * 0.0034 * 3e-11 * np.linalg.norm(v, axis=1) ** 2)


def test_bad_input(tmp_path):
    import yaml

    cfg = yaml.safe_load(open("params/foton_m3.yaml"))
    cfg["experiments"] = {"FAR": [0.0, 7.5, 0.0]}
    p = tmp_path / "far.yaml"
    p.write_text(yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match="FAR .7.5 m"):
        microaccel.points_from_params(p)
    ds = xr.Dataset({"quaternion": (("time", "component"), np.tile([1.0, 0, 0, 0], (3, 1))),
                     "omega": (("time", "axis"), np.zeros((3, 3)))},
                    coords={"time": np.array(["2007-09-14T12:00", "2007-09-14T12:01", "2007-09-14T12:02"], "datetime64[ns]")},
                    attrs={"method": "kf_f2"})
    with pytest.raises(ValueError, match="lacks \\['omega_dot'\\]"):
        microaccel.from_product(ds, "params/foton_m3.yaml", None, None)
    ds["omega_dot"] = (("time", "axis"), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="not covered"):
        microaccel.from_product(ds, "params/foton_m3.yaml", None, None, times=np.array(["2007-09-14T13:00"], "datetime64[ns]"))


def test_sigma_matches_monte_carlo_of_the_terms():
    """microaccel.sigma against the spread of microaccel.terms over 20000 draws of independent
    attitude, ω and ω̇ errors of the given σ (each term's σ separately, so a wrong partial of any
    one of them shows): linear propagation ≈ the sample standard deviation to ~3 %."""
    rng = np.random.default_rng(11)
    q = np.array([[0.8, 0.2, -0.5, 0.26]]) / np.linalg.norm([0.8, 0.2, -0.5, 0.26])
    w = np.array([[0.006, -0.004, 0.007]])
    wd = np.array([[2e-6, -1e-6, 3e-6]])
    r = np.array([[4.1e6, -3.9e6, 3.5e6]])
    v = np.array([[4000.0, 5200.0, -2900.0]])
    rho, c = np.array([2e-11]), 0.0034
    base = microaccel.terms(q, w, wd, r, v, rho, POINTS, c)["total"][0]
    n = 20000
    cases = {"attitude": (np.array([[1e-3, 2e-3, 1.5e-3]]), np.zeros((1, 3)), np.zeros((1, 3))),
             "omega": (np.zeros((1, 3)), np.array([[3e-6, 5e-6, 4e-6]]), np.zeros((1, 3))),
             "omega_dot": (np.zeros((1, 3)), np.zeros((1, 3)), np.array([[2e-8, 1e-8, 3e-8]]))}
    for name, (s_att, s_w, s_wd) in cases.items():
        sig = microaccel.sigma(q, w, s_att, s_w, r, v, rho, POINTS, c, omega_dot_sigma_rad_s2=s_wd)[0]
        d_att = rng.normal(size=(n, 3)) * s_att
        qs = np.array([np.concatenate([[1.0], 0.5 * d]) for d in d_att])
        qs = np.array([_mul(q[0], x / np.linalg.norm(x)) for x in qs])  # q ⊗ δq: a body-frame error
        out = microaccel.terms(qs, w + rng.normal(size=(n, 3)) * s_w, wd + rng.normal(size=(n, 3)) * s_wd,
                               np.repeat(r, n, 0), np.repeat(v, n, 0), np.repeat(rho, n), POINTS, c)["total"]
        spread = np.std(out - base, axis=0)
        assert np.allclose(spread, sig, rtol=0.03, atol=1e-3 * sig.max()), name


def _mul(a, b):
    """Hamilton product (scalar first) without recon, for the test's perturbed attitudes."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
