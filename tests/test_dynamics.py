"""Attitude dynamics and the variational integrator: invariants, closed forms, finite differences."""

import numpy as np
import pytest

from recon import dynamics, frames, integrate
from recon import quaternion as quat
from recon.constants import GM_EARTH, OMEGA_EARTH
from recon.environment import Environment
from tests.conftest import EPOCH

FREE = dynamics.Torques(False, False, False, False, False)
Q0 = quat.normalize(np.array([0.3, 0.5, -0.2, 0.7]))


def test_torque_free_energy_and_momentum_one_day():
    body = dynamics.RigidBody([600.0, 2400.0, 2500.0], FREE)
    w0 = np.deg2rad([0.5, 0.15, -0.1])
    sol = integrate.integrate_attitude(body, None, 0.0, Q0, w0, np.zeros(dynamics.N_PARAM), 86400.0, sensitivities=False,
                                       rtol=1e-12, atol_q=1e-14, atol_w=1e-16, epoch=EPOCH)
    t = np.linspace(0, 86400, 500)
    q, w = sol.state(t)
    e = dynamics.kinetic_energy(w, body.inertia_kgm2)
    h_body = dynamics.angular_momentum_body(w, body.inertia_kgm2)
    # angular momentum is constant in inertial space: Greenwich components rotate at −ω_E
    h_inertial = np.einsum("nij,nj->ni", frames.rot3(OMEGA_EARTH * t), quat.rotate(q, h_body))
    de = np.abs(e / e[0] - 1).max()
    dh = np.abs(np.linalg.norm(h_body, axis=1) / np.linalg.norm(h_body[0]) - 1).max()
    dhi = np.linalg.norm(h_inertial - h_inertial[0], axis=1).max() / np.linalg.norm(h_body[0])
    print(f"torque-free 1 day: energy {de:.1e}, |H| {dh:.1e}, inertial H vector {dhi:.1e}")
    assert de <= 1e-10 and dh <= 1e-10 and dhi <= 1e-8


def test_symmetric_top_closed_form():
    a, c = 2000.0, 700.0
    body = dynamics.RigidBody([a, a, c], FREE)
    w0 = np.array([2e-3, -1e-3, 1.5e-2])
    sol = integrate.integrate_attitude(body, None, 0.0, Q0, w0, np.zeros(dynamics.N_PARAM), 20000.0, sensitivities=False,
                                       rtol=1e-12, atol_q=1e-14, atol_w=1e-16, epoch=EPOCH)
    t = np.linspace(0, 20000, 300)
    _, w = sol.state(t)
    lam = (c - a) / a * w0[2]
    expect = (w0[0] + 1j * w0[1]) * np.exp(1j * lam * t)
    assert np.abs(w[:, 0] + 1j * w[:, 1] - expect).max() < 1e-11
    assert np.abs(w[:, 2] - w0[2]).max() < 1e-15


class CircularOrbit:
    """Keplerian circular orbit (inertial), served in the Greenwich frame."""

    def __init__(self, radius, inclination, epoch):
        self.radius, self.inc, self.epoch = radius, inclination, epoch
        self.n = np.sqrt(GM_EARTH / radius**3)
        self.sidereal0_rad = frames.gmst(epoch)
        self.t_span = (-np.inf, np.inf)

    def inertial(self, t):
        u = self.n * np.asarray(t, float)
        r = self.radius * np.stack([np.cos(u), np.sin(u) * np.cos(self.inc), np.sin(u) * np.sin(self.inc)], -1)
        v = self.radius * self.n * np.stack([-np.sin(u), np.cos(u) * np.cos(self.inc), np.cos(u) * np.sin(self.inc)], -1)
        return r, v

    def state(self, t):
        r, v = self.inertial(t)
        return frames.inertial_to_greenwich(r, v, self.sidereal0_rad + OMEGA_EARTH * np.asarray(t, float))


def test_gravity_gradient_jacobi_integral():
    """Gravity gradient only, circular Keplerian orbit: the Jacobi integral
    ½ ω_rᵀ I ω_r + (3/2) n² γ_rᵀ I γ_r − ½ n² γ_nᵀ I γ_n is conserved (ω_r = ω − n γ_n)."""
    orb = CircularOrbit(6.65e6, np.deg2rad(63.0), EPOCH)
    t1 = 3 * 5400.0
    env = Environment.from_orbit(orb, 0.0, t1, field=False, step_s=5.0)
    body = dynamics.RigidBody([600.0, 2400.0, 2500.0], dynamics.Torques(True, False, False, False, False))
    w0 = np.deg2rad([0.2, 0.05, 0.07])
    sol = integrate.integrate_attitude(body, env, 0.0, Q0, w0, np.zeros(dynamics.N_PARAM), t1, sensitivities=False,
                                       rtol=1e-12, atol_q=1e-14, atol_w=1e-16)
    t = np.linspace(0, t1, 400)
    q, w = sol.state(t)
    r_g, v_g = orb.state(t)
    gamma_r = quat.rotate_inverse(q, r_g / np.linalg.norm(r_g, axis=1, keepdims=True))
    h = np.cross(r_g, frames.inertial_velocity_greenwich(r_g, v_g))
    gamma_n = quat.rotate_inverse(q, h / np.linalg.norm(h, axis=1, keepdims=True))
    inertia, n = body.inertia_kgm2, orb.n
    wr = w - n * gamma_n
    jac = (0.5 * np.sum(inertia * wr**2, 1) + 1.5 * n**2 * np.sum(inertia * gamma_r**2, 1)
           - 0.5 * n**2 * np.sum(inertia * gamma_n**2, 1))
    scale = 0.5 * np.sum(inertia * w0**2)
    drift = np.abs(jac - jac[0]).max() / scale
    print(f"gravity-gradient Jacobi integral over 3 orbits: drift {drift:.1e} of the kinetic energy")
    assert drift < 1e-8


@pytest.fixture(scope="module")
def full_env(foton_orbit):
    from recon.orbit import gost_density_function

    return Environment.from_orbit(foton_orbit, 0.0, 3000.0, density=gost_density_function(EPOCH, (0, 3000.0)))


THETA = np.array([0.3, 0.02, -0.01, 0.5, -0.3, 0.2, 5.0, -3.0, 2.0, 3e-5, 2e-6, -1e-6])
W0 = np.deg2rad([0.3, 0.05, -0.08])
BODY = dynamics.RigidBody([600.0, 2400.0, 2500.0])


def test_jacobians_against_finite_differences(full_env):
    y = np.concatenate([Q0, W0])
    f, a, b = dynamics.rhs(100.0, y, THETA, BODY, full_env, jacobian=True)
    for j in range(7):
        e = np.zeros(7)
        e[j] = 1e-6 * (1 if j < 4 else 1e-2)
        fd = (dynamics.rhs(100.0, y + e, THETA, BODY, full_env) - dynamics.rhs(100.0, y - e, THETA, BODY, full_env)) / (2 * e[j])
        assert np.allclose(fd, a[:, j], rtol=1e-6, atol=1e-12 * np.abs(a).max())
    for j in range(9):
        e = np.zeros(dynamics.N_PARAM)
        e[j] = 1e-3
        fd = (dynamics.rhs(100.0, y, THETA + e, BODY, full_env) - dynamics.rhs(100.0, y, THETA - e, BODY, full_env)) / 2e-3
        assert np.allclose(fd, b[:, j], rtol=1e-6, atol=1e-14)


def test_variational_equations_against_finite_differences(full_env):
    """Sensitivities to all 18 estimated quantities vs 4th-order central differences: ≤ 1e-6 relative."""
    tight = dict(rtol=1e-12, atol_q=1e-14, atol_w=1e-16)
    t1 = 3000.0
    sol = integrate.integrate_attitude(BODY, full_env, 0.0, Q0, W0, THETA, t1, atol_s=1e-12, **tight)
    ts = np.linspace(0, t1, 6)
    s = sol.sensitivity(ts)

    def run(z):
        q = quat.multiply(Q0, quat.from_rotation_vector(z[:3]))
        out = integrate.integrate_attitude(BODY, full_env, 0.0, q, W0 + z[3:6], THETA + z[6:], t1, sensitivities=False, **tight)
        return np.concatenate(out.state(ts), axis=1)

    # large enough that integration noise (~1e-10 after 3000 s) stays small, O(h⁴) truncation negligible
    steps = [1e-3] * 3 + [1e-5] * 3 + [1e-2] * 6 + [1e-1] * 3 + [1e-6] * 3
    worst = 0.0
    for j in range(integrate.N_Z):
        e = np.zeros(integrate.N_Z)
        e[j] = steps[j]
        fd = (8 * (run(e) - run(-e)) - (run(2 * e) - run(-2 * e))) / (12 * steps[j])
        worst = max(worst, np.abs(fd - s[:, :, j]).max() / np.abs(s[:, :, j]).max())
    print(f"variational equations vs finite differences: worst relative error {worst:.1e}")
    assert worst <= 1e-6


def test_dense_output_and_norm_drift(full_env, foton_orbit):
    sol = integrate.integrate_attitude(BODY, full_env, 0.0, Q0, W0, THETA, 3000.0)
    worst = 0.0
    for tk in [137.3, 1234.5, 2999.0]:
        direct = integrate.integrate_attitude(BODY, full_env, 0.0, Q0, W0, THETA, tk)
        yd = np.concatenate(direct.state(tk))
        yo = np.concatenate(sol.state(tk))
        worst = max(worst, np.abs(yd - yo).max() / np.abs(yd).max())
        sd, so = direct.sensitivity(tk), sol.sensitivity(tk)
        worst = max(worst, np.abs(sd - so).max() / np.abs(sd).max())
    print(f"dense output vs integration to the sample time: {worst:.1e} relative")
    assert worst <= 1e-9
    # one orbit with the default tolerances: quaternion norm drift
    from recon.orbit import gost_density_function

    env = Environment.from_orbit(foton_orbit, 0.0, 5400.0, density=gost_density_function(EPOCH, (0, 5400.0)))
    sol = integrate.integrate_attitude(BODY, env, 0.0, Q0, W0, THETA, 5400.0, sensitivities=False)
    q, _ = sol.state(np.linspace(0, 5400, 1000))
    drift = np.abs(np.linalg.norm(q, axis=1) - 1).max()
    print(f"quaternion norm drift over one orbit: {drift:.1e}")
    assert drift <= 1e-10


def test_bad_input():
    with pytest.raises(ValueError, match="positive principal"):
        dynamics.RigidBody([1.0, -2.0, 3.0])
    with pytest.raises(ValueError, match="triangle"):
        dynamics.RigidBody([1.0, 1.0, 5.0])
    body = dynamics.RigidBody([600.0, 2400.0, 2500.0], FREE)
    with pytest.raises(ValueError, match="non-finite"):
        integrate.integrate_attitude(body, None, 0.0, Q0, [np.nan, 0, 0], np.zeros(dynamics.N_PARAM), 10.0)
    with pytest.raises(ValueError, match="components"):
        integrate.integrate_attitude(body, None, 0.0, Q0, [0, 0], np.zeros(dynamics.N_PARAM), 10.0)
    env_short = Environment.from_orbit(CircularOrbit(6.7e6, 1.0, EPOCH), 0.0, 100.0, field=False, margin_s=0)
    with pytest.raises(ValueError, match="outside the environment"):
        integrate.integrate_attitude(dynamics.RigidBody([600.0, 2400.0, 2500.0]), env_short, 0.0, Q0, W0,
                                     np.zeros(dynamics.N_PARAM), 500.0)
