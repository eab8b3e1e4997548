"""The compiled DOP853 (recon.dop853) against scipy's solve_ivp DOP853 on the same problem and
tolerances: states, sensitivities, step counts, dense output, the environment splines and the
right-hand side kernel, and the guards of integrate_attitude."""

import copy
import itertools

import numpy as np
import pytest

from recon import dop853, dynamics, integrate
from recon import quaternion as quat
from recon.environment import Environment
from tests.conftest import EPOCH

Q0 = quat.normalize(np.array([0.3, 0.5, -0.2, 0.7]))
THETA = np.array([0.3, 0.02, -0.01, 0.5, -0.3, 0.2, 5.0, -3.0, 2.0, 3e-5, 2e-6, -1e-6])
BODY = dynamics.RigidBody([600.0, 2400.0, 2500.0])
T1 = 6200.0


@pytest.fixture(scope="module")
def env(foton_orbit):
    from recon.orbit import gost_density_function

    return Environment.from_orbit(foton_orbit, 0.0, T1, density=gost_density_function(EPOCH, (0, T1)))


def _both(env, w0, t1=T1, **kw):
    ours = integrate.integrate_attitude(BODY, env, 0.0, Q0, w0, THETA, t1, **kw)
    ref = integrate.integrate_attitude(BODY, env, 0.0, Q0, w0, THETA, t1, method="scipy", **kw)
    return ours, ref


def _differences(ours, ref, t):
    dy = np.abs(np.concatenate(ours.state(t), -1) - np.concatenate(ref.state(t), -1)).max()
    if not ours.with_sensitivity:
        return dy, np.nan
    s_ref = ref.sensitivity(t)
    return dy, np.abs(ours.sensitivity(t) - s_ref).max() / np.abs(s_ref).max()


def test_spline_evaluation_is_scipys_to_the_last_bit(env):
    x, c, has_density = dop853.spline_arrays(env)
    assert has_density
    t = np.concatenate([np.random.default_rng(0).uniform(env.t0 - 5.0, env.t1 + 5.0, 500), x[:3], x[-3:]])
    out = np.empty(c.shape[2])
    mine = np.empty((len(t), c.shape[2]))
    for i, ti in enumerate(t):
        dop853.spline_eval(ti, x, c, out)
        mine[i] = out
    assert np.array_equal(mine, env._spline(t))


def test_compiled_rhs_equals_the_dynamics_kernel(env):
    """f, ∂f/∂y, ∂f/∂θ of the allocation-free kernel vs recon.dynamics.rhs, every torque combination."""
    rng = np.random.default_rng(5)
    x, c, has_density = dop853.spline_arrays(env)
    ws, a, b, f = np.zeros(65), np.zeros((7, 7)), np.zeros((7, 12)), np.zeros(7)
    worst = 0.0
    for switches in itertools.product([True, False], repeat=5):
        body = dynamics.RigidBody(BODY.inertia_kgm2, dynamics.Torques(*switches))
        flags = dop853.rhs_flags(body, True, has_density)
        for _ in range(3):
            t = rng.uniform(0.0, T1)
            y = np.concatenate([rng.normal(size=4) * 0.6, rng.normal(size=3) * 1e-2])  # q not unit on purpose
            theta = THETA * rng.uniform(0.5, 2.0, 12)
            f0, a0, b0 = dynamics.rhs(t, y, theta, body, env, jacobian=True)
            dop853._rhs_state(t, y, f, theta, body.inertia_kgm2, body.gm, flags, x, c, ws, a, b, True)
            worst = max(worst, np.abs(f - f0).max() / np.abs(f0).max(), np.abs(a - a0).max() / np.abs(a0).max(),
                        np.abs(b - b0).max() / max(np.abs(b0).max(), 1e-300))  # b0 = 0 with no θ torque
    assert worst < 1e-14


def test_agrees_with_scipy_over_6200_s(env):
    """Slow rotation (0.3 °/s), state and all 18 sensitivities: the same steps, differences at the
    level of the tolerances (measured: |Δy| 4e-14, |ΔS|/max|S| 5e-14, the same 106 steps; on the
    bench's problem 2e-12 and 3e-12, 112 steps each)."""
    w0 = np.deg2rad([0.3, 0.05, -0.08])
    ours, ref = _both(env, w0)
    t = np.linspace(0.0, T1, 2001)
    dy, ds = _differences(ours, ref, t)
    print(f"6200 s, 0.3 °/s: |Δy| {dy:.1e}, |ΔS|/max|S| {ds:.1e}; steps {ours.n_steps} vs {ref.n_steps}, "
          f"nfev {ours.nfev} vs {ref.nfev}")
    assert dy < 1e-9 and ds < 1e-8
    assert abs(ours.n_steps - ref.n_steps) <= max(3, 0.05 * ref.n_steps)
    assert abs(ours.nfev - ref.nfev) <= 0.05 * ref.nfev
    # the step boundaries are those scipy's OdeSolution exposes (the Kalman f1 nodes read them)
    assert ours.solution.ts[0] == 0.0 and ours.solution.ts[-1] == T1 and len(ours.solution.ts) == ours.n_steps + 1
    # state only
    ours, ref = _both(env, w0, sensitivities=False)
    dy, _ = _differences(ours, ref, t)
    print(f"6200 s, 0.3 °/s, state only: |Δy| {dy:.1e}; steps {ours.n_steps} vs {ref.n_steps}")
    assert dy < 1e-9 and abs(ours.n_steps - ref.n_steps) <= max(3, 0.05 * ref.n_steps)


def test_agrees_with_scipy_in_fast_rotation(env):
    """1 °/s about a transverse axis (≈ 3× more steps): measured |Δy| 2e-13, |ΔS|/max|S| 6e-13, 284 steps each."""
    w0 = np.deg2rad([0.2, 1.0, -0.1])
    ours, ref = _both(env, w0)
    dy, ds = _differences(ours, ref, np.linspace(0.0, T1, 4001))
    print(f"6200 s, 1 °/s: |Δy| {dy:.1e}, |ΔS|/max|S| {ds:.1e}; steps {ours.n_steps} vs {ref.n_steps}, "
          f"nfev {ours.nfev} vs {ref.nfev}")
    assert dy < 1e-8 and ds < 1e-7
    assert abs(ours.n_steps - ref.n_steps) <= max(3, 0.05 * ref.n_steps)


def test_dense_output_between_steps_matches_scipys(env):
    """At the midpoints and quarter points of every step the two interpolants agree, and at the
    step ends ours reproduces the step's solution exactly (the same 7th-order polynomial)."""
    w0 = np.deg2rad([0.3, 0.05, -0.08])
    ours, ref = _both(env, w0, t1=3000.0)
    ts = ours.solution.ts
    t_in = np.concatenate([ts[:-1] + f * np.diff(ts) for f in (0.25, 0.5, 0.75)])
    dy, ds = _differences(ours, ref, t_in)
    print(f"dense output inside the steps: |Δy| {dy:.1e}, |ΔS|/max|S| {ds:.1e}")
    assert dy < 1e-9 and ds < 1e-8
    # at a step end the polynomial of the step before returns y_new to rounding
    y_end = ours.solution.at(ts[1:])
    y_start = np.vstack([ours.solution.y_old[1:], y_end[-1:]])
    assert np.abs(y_end - y_start).max() <= 1e-12 * np.abs(y_start).max()
    # scipy's calling convention: (n,) for a scalar, (n, m) for an array
    assert ours.solution(100.0).shape == (7 + 7 * 18,) and ours.solution(t_in[:5]).shape == (7 + 7 * 18, 5)
    assert ours.state(np.zeros((2, 3)))[0].shape == (2, 3, 4)


def test_backward_subset_of_columns_and_no_environment(env):
    w0 = np.deg2rad([0.3, 0.05, -0.08])
    free = np.zeros(integrate.N_Z, bool)
    free[[0, 1, 2, 3, 4, 5, 7, 9, 15]] = True
    # backward in time, a subset of the columns
    ours = integrate.integrate_attitude(BODY, env, 3000.0, Q0, w0, THETA, 100.0, columns=free)
    ref = integrate.integrate_attitude(BODY, env, 3000.0, Q0, w0, THETA, 100.0, columns=free, method="scipy")
    t = np.linspace(100.0, 3000.0, 501)
    dy, ds = _differences(ours, ref, t)
    assert dy < 1e-9 and ds < 1e-8
    assert np.all(ours.sensitivity(t)[..., ~free] == 0.0)
    full = integrate.integrate_attitude(BODY, env, 3000.0, Q0, w0, THETA, 100.0)
    assert np.abs(full.sensitivity(t)[..., free] - ours.sensitivity(t)[..., free]).max() < 1e-8 * np.abs(
        full.sensitivity(t)).max()
    # torque-free, no environment at all
    body = dynamics.RigidBody([600.0, 2400.0, 2500.0], dynamics.Torques(False, False, True, False, True))
    a = integrate.integrate_attitude(body, None, 0.0, Q0, w0, THETA, 2000.0)
    b = integrate.integrate_attitude(body, None, 0.0, Q0, w0, THETA, 2000.0, method="scipy")
    dy, ds = _differences(a, b, np.linspace(0.0, 2000.0, 201))
    assert dy < 1e-9 and ds < 1e-8


def test_state_sensitivity_is_state_and_the_carried_columns(env):
    """One dense evaluation for the estimators: q, ω and only the integrated columns of S, in order."""
    w0 = np.deg2rad([0.3, 0.05, -0.08])
    free = np.zeros(integrate.N_Z, bool)
    free[[0, 1, 2, 3, 4, 5, 7, 9, 15]] = True
    t = np.linspace(100.0, 3000.0, 7)
    for cols in (free, None):
        sol = integrate.integrate_attitude(BODY, env, 100.0, Q0, w0, THETA, 3000.0, columns=cols)
        q, w, s = sol.state_sensitivity(t)
        q_ref, w_ref = sol.state(t)
        np.testing.assert_array_equal(q, q_ref)
        np.testing.assert_array_equal(w, w_ref)
        np.testing.assert_array_equal(s, sol.sensitivity(t)[..., free if cols is not None else slice(None)])
        q1, w1, s1 = sol.state_sensitivity(1234.5)  # one time
        assert q1.shape == (4,) and w1.shape == (3,) and s1.shape == s.shape[1:]
        assert sol.state_sensitivity(np.array([500.0]))[2].shape == (1,) + s.shape[1:]
        assert sol.state_sensitivity(np.zeros(0) + 500.0)[2].shape == (0,) + s.shape[1:]  # no times
    no_s = integrate.integrate_attitude(BODY, env, 100.0, Q0, w0, THETA, 3000.0, sensitivities=False)
    with pytest.raises(ValueError, match="without variational"):
        no_s.state_sensitivity(t)


class _DuckEnvironment:
    """An environment the compiled path cannot read (no spline): integrate_attitude uses scipy."""

    def __init__(self, env):
        self.env, self.epoch = env, env.epoch

    def at(self, t):
        return self.env.at(t)

    def check_span(self, a, b):
        self.env.check_span(a, b)


def test_fallback_to_scipy_for_an_unknown_environment(env):
    w0 = np.deg2rad([0.3, 0.05, -0.08])
    duck = integrate.integrate_attitude(BODY, _DuckEnvironment(env), 0.0, Q0, w0, THETA, 500.0)
    ref = integrate.integrate_attitude(BODY, env, 0.0, Q0, w0, THETA, 500.0, method="scipy")
    assert not isinstance(duck.solution, dop853.DenseSolution)
    assert duck.n_steps == ref.n_steps and np.array_equal(duck.state(250.0)[0], ref.state(250.0)[0])
    with pytest.raises(ValueError, match="unknown integration method"):
        integrate.integrate_attitude(BODY, env, 0.0, Q0, w0, THETA, 500.0, method="rk4")


def test_guards(env):
    free = dynamics.RigidBody([3740.0, 7980.0, 7690.0], dynamics.Torques(False, False, False, False, False))
    q0, theta = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(dynamics.N_PARAM)
    for method in integrate.METHODS:
        with pytest.raises(RuntimeError, match="more than 100 right-hand-side evaluations"):
            integrate.integrate_attitude(free, None, 0.0, q0, [0.01, 0.0, 0.0], theta, 1e5, sensitivities=False,
                                         max_nfev=100, method=method)
        with pytest.raises(ValueError, match=r"non-physical initial rate \|ω0\| = 2 rad/s"):
            integrate.integrate_attitude(free, None, 0.0, q0, [2.0, 0.0, 0.0], theta, 10.0, method=method)
        with pytest.raises(ValueError, match="non-finite"):
            integrate.integrate_attitude(free, None, 0.0, q0, [np.nan, 0.0, 0.0], theta, 10.0, method=method)
    # the cap counts as scipy's: stopping exactly at the evaluations scipy needs is not an error
    ok = integrate.integrate_attitude(free, None, 0.0, q0, [0.01, 0.002, 0.0], theta, 1000.0, sensitivities=False)
    again = integrate.integrate_attitude(free, None, 0.0, q0, [0.01, 0.002, 0.0], theta, 1000.0, sensitivities=False,
                                         max_nfev=ok.nfev)
    assert again.nfev == ok.nfev
    # NaN in the environment from t = 1000 s on: both integrators stop with a RuntimeError
    spl = copy.deepcopy(env._spline)
    spl.c[:, np.searchsorted(spl.x, 1000.0):, :] = np.nan
    bad = Environment(env.epoch, env.t0, env.t1, spl, env.has_density, env.has_field)
    w0 = np.deg2rad([0.3, 0.05, -0.08])
    for method, match in (("dop853", "non-finite"), ("scipy", "")):
        with pytest.raises(RuntimeError, match="attitude integration stopped at t = ") as info:
            integrate.integrate_attitude(BODY, bad, 0.0, Q0, w0, THETA, 3000.0, method=method, max_nfev=20_000)
        assert match in str(info.value) and 800.0 < float(str(info.value).split()[6]) <= 1000.0
    with pytest.raises(RuntimeError, match=r"stopped at t = 1500\.0 s .*non-finite"):  # NaN from the start
        integrate.integrate_attitude(BODY, bad, 1500.0, Q0, w0, THETA, 3000.0)
