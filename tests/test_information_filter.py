"""Tests of the nonlinear information-form Kalman filter (variants f1, f2) and the nonlinear RTS
smoother of :mod:`recon.estimation.information` (METHODS.md §1c).

Linear models are checked against filterpy's KalmanFilter and rts_smoother; a nonlinear
pendulum against scipy.optimize.minimize of f1, f2 and g written out here with dense inverses.
"""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy import optimize, stats

from recon.estimation import information as inf

# units: a "physical-looking" scale for the pendulum; the linear tests are dimensionless
RAD = 1.0
SEC = 1.0
METRE = 1.0

REL_TOL = 1e-9  # agreement of means in units of their σ, of covariances in units of σ_i σ_j
ANGLE_TOL = 1e-7 * RAD
RATE_TOL = 1e-7 * RAD / SEC

# number of measurement samples per step in the linear problems: many empty steps
M_PATTERN = (0, 1, 3, 7, 0, 0, 2, 5, 1, 0, 4, 7, 3, 0, 0, 0, 6, 1, 2, 0, 9, 3, 1, 0, 2)


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def affine(A, b=None):
    """Model function x -> (A x + b, A) — the filter treats it as a general nonlinear function."""
    A = np.asarray(A, dtype=float)
    b = np.zeros(A.shape[0]) if b is None else np.asarray(b, dtype=float)
    return lambda x: (A @ x + b, A)


def random_spd(rng, n, scale=1.0, floor=0.05):
    M = rng.standard_normal((n, n))
    return scale * (M @ M.T / n + floor * np.eye(n))


def well_conditioned(rng, n):
    Q1, _ = np.linalg.qr(rng.standard_normal((n, n)))
    Q2, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return Q1 @ np.diag(rng.uniform(0.8, 1.2, n)) @ Q2.T


def linear_problem(seed, n=5, pattern=M_PATTERN, offsets=False):
    """A linear(-affine) Gaussian state-space model with a variable number of samples per step.

    K alternates between full matrices and vectors of variances; L between full and diagonal.
    Returns the prior and, per step, the matrices (for filterpy) and the StepModel (for us).
    """
    rng = np.random.default_rng(seed)
    x0 = rng.standard_normal(n)
    P0 = random_spd(rng, n, scale=2.0)
    truth = x0 + np.linalg.cholesky(P0) @ rng.standard_normal(n)
    steps = []
    for k, m in enumerate(pattern):
        A = well_conditioned(rng, n)
        b = rng.standard_normal(n) if offsets else np.zeros(n)
        if k % 3 == 2:
            Lvar = rng.uniform(0.01, 0.2, n)
            L_ours, L_dense = Lvar, np.diag(Lvar)
        else:
            L_ours = L_dense = random_spd(rng, n, scale=0.1)
        truth = A @ truth + b + np.linalg.cholesky(L_dense) @ rng.standard_normal(n)
        H = rng.standard_normal((m, n))
        c = rng.standard_normal(m) if offsets else np.zeros(m)
        if k % 2:
            Kvar = rng.uniform(0.05, 0.5, m)
            K_ours, K_dense = Kvar, np.diag(Kvar)
        else:
            K_ours = K_dense = random_spd(rng, m, scale=0.3) if m else np.zeros((0, 0))
        y = H @ truth + c + (np.linalg.cholesky(K_dense) @ rng.standard_normal(m) if m else np.zeros(0))
        steps.append(
            dict(
                A=A,
                b=b,
                L=L_dense,
                H=H,
                c=c,
                K=K_dense,
                y=y,
                model=inf.StepModel(F=affine(A, b), L=L_ours, y=y, G=affine(H, c) if m else None, K=K_ours if m else None),
            )
        )
    return x0, P0, steps


def filterpy_run(x0, P0, steps):
    """filterpy's KalmanFilter step by step and its RTS smoother (offsets handled by shifting)."""
    n = x0.shape[0]
    # dim_z is only a default: with H and R passed to update() every step may have its own size
    kf = KalmanFilter(dim_x=n, dim_z=1)
    kf.x = x0.copy()
    kf.P = P0.copy()
    Xs, Ps = [x0.copy()], [P0.copy()]
    for s in steps:
        kf.F = s["A"]
        kf.Q = s["L"]
        kf.predict(u=s["b"], B=np.eye(n))
        if s["y"].shape[0]:
            kf.update(s["y"] - s["c"], R=s["K"], H=s["H"])
        Xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
    Xs, Ps = np.array(Xs), np.array(Ps)
    # filterpy's smoother knows no offsets: smooth δ_n = x_n − m_n with m_n = A_n m_{n-1} + b_n, m_0 = 0
    mean = [np.zeros(n)]
    for s in steps:
        mean.append(s["A"] @ mean[-1] + s["b"])
    mean = np.array(mean)
    Fs = [np.eye(n)] + [s["A"] for s in steps]
    Qs = [np.zeros((n, n))] + [s["L"] for s in steps]
    xs, Qsm, _, _ = kf.rts_smoother(Xs - mean, Ps.copy(), Fs, Qs)
    return Xs, Ps, xs + mean, Qsm


def mean_error(x, x_ref, P_ref):
    """max |x − x_ref| in units of the reference σ."""
    return float(np.max(np.abs(x - x_ref) / np.sqrt(np.einsum("...ii->...i", P_ref))))


def cov_error(P, P_ref):
    """max |P − P_ref|_ij in units of σ_i σ_j."""
    sd = np.sqrt(np.einsum("...ii->...i", P_ref))
    return float(np.max(np.abs(P - P_ref) / (sd[..., :, None] * sd[..., None, :])))


# ---------------------------------------------------------------------------------------------
# 1–2. linear models: filterpy, and f1 ≡ f2
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("offsets", [False, True], ids=["linear", "affine"])
@pytest.mark.parametrize("variant", ["f1", "f2"])
def test_linear_matches_filterpy(variant, offsets):
    x0, P0, steps = linear_problem(seed=11 if offsets else 7, n=5, offsets=offsets)
    Xs, Ps, xs_fp, Qs_fp = filterpy_run(x0, P0, steps)

    fwd = inf.forward_pass(x0, np.linalg.inv(P0), [s["model"] for s in steps], variant=variant)
    assert len(fwd) == len(steps)
    assert mean_error(fwd.x, Xs, Ps) <= REL_TOL
    assert cov_error(fwd.covariances(), Ps) <= REL_TOL
    # a linear model is solved by one Gauss–Newton step; empty steps keep the prediction
    for s, up in zip(steps, fwd.updates, strict=True):
        m = s["y"].shape[0]
        assert up.dof == m
        assert up.converged
        assert up.iterations == (1 if m else 0)
        if m == 0:
            assert up.state is up.prediction.state

    sm = inf.smooth(fwd)
    assert mean_error(sm.x, xs_fp, Qs_fp) <= REL_TOL
    assert cov_error(sm.cov, Qs_fp) <= REL_TOL
    assert np.all(sm.converged) and np.all(sm.iterations <= 1)
    # the smoother ends at the filter
    np.testing.assert_array_equal(sm.x[-1], fwd.x[-1])


def test_f1_and_f2_coincide_on_linear_model():
    x0, P0, steps = linear_problem(seed=3, n=6, offsets=True)
    models = [s["model"] for s in steps]
    assert sum(1 for s in steps if s["y"].shape[0] == 0) >= 5
    f1 = inf.forward_pass(x0, np.linalg.inv(P0), models, variant="f1")
    f2 = inf.forward_pass(x0, np.linalg.inv(P0), models, variant="f2")
    P1 = f1.covariances()
    assert mean_error(f2.x, f1.x, P1) <= REL_TOL
    assert cov_error(f2.covariances(), P1) <= REL_TOL
    np.testing.assert_allclose(f2.nis, f1.nis, rtol=1e-10, atol=1e-12)
    s1, s2 = inf.smooth(f1), inf.smooth(f2)
    assert mean_error(s2.x, s1.x, s1.cov) <= REL_TOL
    assert cov_error(s2.cov, s1.cov) <= REL_TOL


def test_forward_pass_with_step_callable():
    x0, P0, steps = linear_problem(seed=5, n=4, pattern=(2, 0, 3, 1))
    seen = []

    def step_models(n, estimate):
        seen.append((n, estimate.x.copy()))
        return steps[n - 1]["model"] if n <= len(steps) else None

    fwd = inf.forward_pass(x0, np.linalg.inv(P0), step_models)
    ref = inf.forward_pass(x0, np.linalg.inv(P0), [s["model"] for s in steps])
    np.testing.assert_array_equal(fwd.x, ref.x)
    # the callable sees x̂_{n-1}
    for n, x_prev in seen[: len(steps)]:
        np.testing.assert_array_equal(x_prev, ref.x[n - 1])
    assert len(inf.forward_pass(x0, np.linalg.inv(P0), step_models, n_steps=2)) == 2


# ---------------------------------------------------------------------------------------------
# 3. prediction: the form written equals the covariance (Woodbury) form
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("process_scale", [1e-4, 1.0, 1e2])
def test_prediction_equals_woodbury_form(process_scale):
    rng = np.random.default_rng(21)
    n = 6
    A = well_conditioned(rng, n)
    P = random_spd(rng, n)
    L = random_spd(rng, n, scale=process_scale)
    x = rng.standard_normal(n)
    pred = inf.predict(x, np.linalg.inv(P), affine(A), L)
    ref = np.linalg.inv(A @ P @ A.T + L)
    np.testing.assert_allclose(pred.x, A @ x, rtol=1e-14)
    np.testing.assert_array_equal(pred.A, A)
    err = np.linalg.norm(pred.info - ref) / np.linalg.norm(ref)
    assert err <= 1e-11
    np.testing.assert_allclose(pred.state.covariance(), A @ P @ A.T + L, rtol=1e-10, atol=1e-12 * process_scale)


def test_gaussian_helpers():
    rng = np.random.default_rng(2)
    P = random_spd(rng, 4)
    g = inf.Gaussian.from_covariance(rng.standard_normal(4), P)
    np.testing.assert_allclose(g.covariance(), P, rtol=1e-12)
    b = rng.standard_normal(4)
    np.testing.assert_allclose(g.solve(b), P @ b, rtol=1e-11)
    np.testing.assert_allclose(g.std(), np.sqrt(np.diag(P)), rtol=1e-12)
    np.testing.assert_allclose(g.chol @ g.chol.T, g.info, rtol=1e-12)
    with pytest.raises(ValueError, match="shape"):
        inf.Gaussian(np.zeros(3), np.eye(4))


# ---------------------------------------------------------------------------------------------
# 4. a nonlinear pendulum: Gauss–Newton against scipy.optimize.minimize
# ---------------------------------------------------------------------------------------------

DT = 0.1 * SEC
OMEGA0_SQ = 9.81 / SEC**2  # g / l
ARM = 1.0 * METRE
BEACONS = np.array([[1.6, -0.2], [-1.3, 0.4], [0.3, -2.0]]) * METRE
SIGMA_RANGE = 0.02 * METRE
SIGMA_RATE = 0.05 * METRE / SEC


def pendulum_F(x):
    """One symplectic-Euler step of the pendulum θ'' = −(g/l) sin θ; state (θ, ω)."""
    th, om = x
    om1 = om - OMEGA0_SQ * np.sin(th) * DT
    th1 = th + om1 * DT
    dom = np.array([-OMEGA0_SQ * np.cos(th) * DT, 1.0])
    A = np.array([np.array([1.0, 0.0]) + DT * dom, dom])
    return np.array([th1, om1]), A


def pendulum_G(x):
    """Ranges and range rates from the beacons to the bob at ARM (sin θ, −cos θ)."""
    th, om = x
    p = ARM * np.array([np.sin(th), -np.cos(th)])
    dp = ARM * np.array([np.cos(th), np.sin(th)])  # ∂p/∂θ
    v = om * dp
    dv_th = om * ARM * np.array([-np.sin(th), np.cos(th)])
    d = p - BEACONS
    r = np.linalg.norm(d, axis=1)
    u = d / r[:, None]
    rate = np.sum(u * v, axis=1)
    # ∂r/∂θ = u·∂p/∂θ;  ∂ṙ/∂θ = (∂u/∂θ)·v + u·∂v/∂θ,  ∂u/∂θ = (∂p/∂θ − u (u·∂p/∂θ)) / r
    dr_th = u @ dp
    du_th = (dp[None, :] - u * dr_th[:, None]) / r[:, None]
    drate_th = np.sum(du_th * v, axis=1) + u @ dv_th
    drate_om = u @ dp
    B = np.vstack([np.column_stack([dr_th, np.zeros(3)]), np.column_stack([drate_th, drate_om])])
    return np.concatenate([r, rate]), B


K_PEND = np.concatenate([np.full(3, SIGMA_RANGE**2), np.full(3, SIGMA_RATE**2)])
L_PEND = np.diag([(1e-3 * RAD) ** 2, (2e-2 * RAD / SEC) ** 2])


def pendulum_data(seed, n_steps):
    rng = np.random.default_rng(seed)
    x0 = np.array([0.6 * RAD, -0.4 * RAD / SEC])
    P0 = np.diag([(0.3 * RAD) ** 2, (0.6 * RAD / SEC) ** 2])
    truth = x0 + np.sqrt(np.diag(P0)) * np.array([1.3, -1.1])  # ~1σ away: several GN iterations
    ys = []
    for _ in range(n_steps):
        truth = pendulum_F(truth)[0] + np.sqrt(np.diag(L_PEND)) * rng.standard_normal(2)
        ys.append(pendulum_G(truth)[0] + np.sqrt(K_PEND) * rng.standard_normal(6))
    return x0, P0, ys


def minimize_2d(fun, x0):
    """scipy's minimum of a smooth 2-D cost, polished to the precision the tests need."""
    res = optimize.minimize(fun, x0, method="Nelder-Mead", options=dict(xatol=1e-10, fatol=1e-14, maxiter=20000))
    res = optimize.minimize(fun, res.x, method="BFGS", jac="3-point", options=dict(gtol=1e-10))
    return res.x


def test_pendulum_f1_matches_minimize():
    x0, P0, ys = pendulum_data(seed=1, n_steps=1)
    pred = inf.predict(x0, np.linalg.inv(P0), pendulum_F, L_PEND)
    up = inf.update_f1(pred, ys[0], pendulum_G, K_PEND)
    assert up.converged and up.iterations >= 3

    # f1 written out: x' = F(x̂), P'^{-1} = (A P Aᵀ + L)^{-1}
    xp, A = pendulum_F(x0)
    Pp_inv = np.linalg.inv(A @ P0 @ A.T + L_PEND)
    Kinv = np.diag(1.0 / K_PEND)

    def f1(x):
        d = x - xp
        r = ys[0] - pendulum_G(x)[0]
        return d @ Pp_inv @ d + r @ Kinv @ r

    x_ref = minimize_2d(f1, xp)
    assert abs(up.x[0] - x_ref[0]) <= ANGLE_TOL
    assert abs(up.x[1] - x_ref[1]) <= RATE_TOL
    assert f1(up.x) <= f1(x_ref) + 1e-9
    # P_n^{-1} = P'^{-1} + Bᵀ K^{-1} B at x̂_n
    B = pendulum_G(up.x)[1]
    np.testing.assert_allclose(up.info, Pp_inv + B.T @ Kinv @ B, rtol=1e-9)
    # too few iterations allowed: reported as not converged
    short = inf.update_f1(pred, ys[0], pendulum_G, K_PEND, options=inf.GaussNewtonOptions(max_iter=1))
    assert not short.converged and short.status == "max_iter" and short.iterations == 1


def test_pendulum_f2_matches_minimize():
    x0, P0, ys = pendulum_data(seed=1, n_steps=1)
    up = inf.update_f2(x0, np.linalg.inv(P0), ys[0], pendulum_F, pendulum_G, L_PEND, K_PEND)
    assert up.converged and up.iterations >= 3

    # f2 written out: C = (P + A^{-1} L A^{-T})^{-1} with A at x̂_{n-1}, G̃ = G ∘ F
    A0 = pendulum_F(x0)[1]
    Ai = np.linalg.inv(A0)
    C = np.linalg.inv(P0 + Ai @ L_PEND @ Ai.T)
    Kinv = np.diag(1.0 / K_PEND)

    def f2(x):
        d = x - x0
        r = ys[0] - pendulum_G(pendulum_F(x)[0])[0]
        return d @ C @ d + r @ Kinv @ r

    x_ref = minimize_2d(f2, x0)
    assert abs(up.x_star[0] - x_ref[0]) <= ANGLE_TOL
    assert abs(up.x_star[1] - x_ref[1]) <= RATE_TOL
    x_new, A_star = pendulum_F(up.x_star)
    np.testing.assert_array_equal(up.x, x_new)
    # P_n^{-1} = A^{-T} (C + Uᵀ K^{-1} U) A^{-1} with A, U at x*_{n-1}
    U = pendulum_G(x_new)[1] @ A_star
    As_inv = np.linalg.inv(A_star)
    np.testing.assert_allclose(up.info, As_inv.T @ (C + U.T @ Kinv @ U) @ As_inv, rtol=1e-9)


@pytest.mark.parametrize("variant", ["f1", "f2"])
def test_pendulum_smoother_matches_minimize(variant):
    x0, P0, ys = pendulum_data(seed=4, n_steps=6)
    ys[2] = np.zeros(0)  # a step without data
    steps = [
        inf.StepModel(F=pendulum_F, L=L_PEND, y=y, G=pendulum_G if y.size else None, K=K_PEND if y.size else None) for y in ys
    ]
    fwd = inf.forward_pass(x0, np.linalg.inv(P0), steps, variant=variant)
    assert fwd.iterations[0] >= 3 and np.all(fwd.converged)
    sm = inf.smooth(fwd)
    assert np.all(sm.converged)
    Linv = np.linalg.inv(L_PEND)
    x_hat, info = fwd.x, fwd.info
    for n in range(len(ys)):
        # g written out with the smoother's own x̃_{n+1}
        def g(x, n=n):
            d = x - x_hat[n]
            r = sm.x[n + 1] - pendulum_F(x)[0]
            return d @ info[n] @ d + r @ Linv @ r

        x_ref = minimize_2d(g, x_hat[n])
        assert abs(sm.x[n, 0] - x_ref[0]) <= ANGLE_TOL
        assert abs(sm.x[n, 1] - x_ref[1]) <= RATE_TOL
    # the smoothed covariance is no larger than the filtered one
    P = fwd.covariances()
    for n in range(len(ys) + 1):
        assert np.all(np.linalg.eigvalsh(P[n] - sm.cov[n]) >= -1e-12)


# ---------------------------------------------------------------------------------------------
# 5. innovation statistics and k·σ rejection
# ---------------------------------------------------------------------------------------------


def test_nis_is_chi_square():
    rng = np.random.default_rng(2024)
    n, n_steps = 4, 400
    pattern = rng.integers(0, 7, n_steps)
    x0, P0, steps = linear_problem(seed=99, n=n, pattern=tuple(pattern))
    fwd = inf.forward_pass(x0, np.linalg.inv(P0), [s["model"] for s in steps])
    dof = int(fwd.dof.sum())
    mean = fwd.nis.sum() / dof
    lo, hi = stats.chi2.ppf([0.005, 0.995], dof) / dof
    assert lo <= mean <= hi, (mean, lo, hi)
    assert np.all(fwd.nis[fwd.dof == 0] == 0.0)


@pytest.mark.parametrize("variant", ["f1", "f2"])
@pytest.mark.parametrize("full_K", [False, True], ids=["diagK", "fullK"])
def test_outlier_rejection(variant, full_K):
    rng = np.random.default_rng(8)
    n, m, bad = 5, 10, 4
    A = well_conditioned(rng, n)
    H = rng.standard_normal((m, n))
    P0 = random_spd(rng, n)
    L = random_spd(rng, n, scale=0.1)
    x0 = rng.standard_normal(n)
    K = random_spd(rng, m, scale=0.2) if full_K else rng.uniform(0.05, 0.2, m)
    Kd = K if full_K else np.diag(K)
    truth = A @ x0
    y = H @ truth + np.linalg.cholesky(Kd) @ rng.standard_normal(m)
    Pp = A @ P0 @ A.T + L
    S = H @ Pp @ H.T + Kd
    y[bad] += 50 * np.sqrt(S[bad, bad])

    def run(y, G, K, **kw):
        if variant == "f1":
            return inf.update_f1(inf.predict(x0, np.linalg.inv(P0), affine(A), L), y, G, K, **kw)
        return inf.update_f2(x0, np.linalg.inv(P0), y, affine(A), G, L, K, **kw)

    up = run(y, affine(H), K)
    # NIS and standardised innovations against the dense S = H P' Hᵀ + K
    nu = y - H @ (A @ x0)
    np.testing.assert_allclose(up.innovation, nu, rtol=1e-12)
    np.testing.assert_allclose(up.nis, nu @ np.linalg.solve(S, nu), rtol=1e-10)
    np.testing.assert_allclose(up.standardized, nu / np.sqrt(np.diag(S)), rtol=1e-10)
    assert up.dof == m

    flagged = inf.innovation_outliers(up, 5.0)
    assert np.flatnonzero(flagged).tolist() == [bad]

    rej = run(y, affine(H), K, reject_sigma=5.0)
    np.testing.assert_array_equal(rej.mask, ~flagged)
    assert rej.n_rejected == 1 and rej.dof == m - 1
    keep = ~flagged
    ref = run(y[keep], affine(H[keep]), K[np.ix_(keep, keep)] if full_K else K[keep])
    np.testing.assert_allclose(rej.x, ref.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rej.info, ref.info, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rej.nis, ref.nis, rtol=1e-12)
    # the rejected sample's innovation is still reported
    np.testing.assert_array_equal(rej.standardized, up.standardized)
    # everything rejected: the prediction is kept
    none = run(y, affine(H), K, reject_sigma=1e-6)
    assert none.dof == 0 and none.n_rejected == m and none.status == "all_rejected"
    assert none.state is none.prediction.state


# ---------------------------------------------------------------------------------------------
# 6. bad input
# ---------------------------------------------------------------------------------------------


def _small():
    rng = np.random.default_rng(0)
    n, m = 3, 4
    return rng.standard_normal(n), np.eye(n), affine(well_conditioned(rng, n)), affine(rng.standard_normal((m, n))), m


def test_factorisation_helpers():
    """The LAPACK-direct factorisations: A^{-T} b from the LU factors with row interchanges (pivots
    composed into one permutation), the lower Cholesky factor with its upper triangle zero, and an
    indefinite or singular matrix reported by name."""
    rng = np.random.default_rng(5)
    for n in (1, 2, 5, 27):
        A = rng.standard_normal((n, n))
        A[0] *= 1e-3  # a small leading row: partial pivoting must interchange
        B = rng.standard_normal((n, 4))
        np.testing.assert_allclose(inf._lu_solve_transposed(inf._lu(A, "A", None), B), np.linalg.solve(A.T, B), rtol=1e-9,
                                   atol=1e-9)
        np.testing.assert_allclose(inf._lu_solve_transposed(inf._lu(A, "A", None), B[:, 0]), np.linalg.solve(A.T, B[:, 0]),
                                   rtol=1e-9, atol=1e-9)
        M = A @ A.T + n * np.eye(n)
        R = inf._chol(M, "M")
        assert np.all(np.triu(R, 1) == 0.0)
        np.testing.assert_allclose(R @ R.T, M, rtol=1e-13, atol=1e-13 * np.abs(M).max())
    with pytest.raises(inf.FilterError, match=r"step 4: M is not symmetric positive definite \(its leading minor of order 2"):
        inf._chol(np.diag([1.0, -1.0, 1.0]), "M", 4)
    with pytest.raises(inf.FilterError, match="singular"):
        inf._lu(np.array([[1.0, 2.0], [2.0, 4.0]]), "A", None)


def test_non_spd_matrices_raise_filter_error():
    x, info, F, G, m = _small()
    indefinite = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(inf.FilterError, match=r"step 7: L_n .*not symmetric positive definite") as e:
        inf.predict(x, info, F, indefinite, step=7)
    assert e.value.step == 7 and e.value.matrix.startswith("L_n")
    with pytest.raises(inf.FilterError, match=r"step 7: L_n"):
        inf.predict(x, info, F, np.array([1.0, 0.0, 1.0]), step=7)
    with pytest.raises(inf.FilterError, match=r"step 2: P_\{n-1\}\^\{-1\}"):
        inf.predict(x, indefinite, F, np.eye(3), step=2)
    pred = inf.predict(x, info, F, np.eye(3), step=5)
    with pytest.raises(inf.FilterError, match=r"step 5: K_n .*not symmetric positive definite"):
        inf.update_f1(pred, np.zeros(m), G, np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(inf.FilterError, match=r"step 5: K_n"):
        inf.update_f1(pred, np.zeros(m), G, np.array([1.0, -1.0, 1.0, 1.0]))
    with pytest.raises(inf.FilterError, match=r"K_n .*not symmetric"):
        inf.update_f2(x, info, np.zeros(m), F, G, np.eye(3), np.eye(m) + np.triu(np.ones((m, m)), 1))
    with pytest.raises(inf.FilterError, match=r"step 1: A_n .*singular"):
        inf.predict(x, info, affine(np.zeros((3, 3))), np.eye(3), step=1)
    # forward_pass names the step where it fails
    good = inf.StepModel(F=F, L=np.eye(3), y=np.zeros(m), G=G, K=np.ones(m))
    bad = inf.StepModel(F=F, L=indefinite, y=np.zeros(m), G=G, K=np.ones(m))
    with pytest.raises(inf.FilterError, match=r"step 3: L_n"):
        inf.forward_pass(x, info, [good, good, bad, good])


def test_mismatched_shapes_raise_value_error():
    x, info, F, G, m = _small()
    pred = inf.predict(x, info, F, np.eye(3))

    def raises_plain_value_error(match, fun, *args, **kw):
        with pytest.raises(ValueError, match=match) as e:
            fun(*args, **kw)
        assert not isinstance(e.value, inf.FilterError)

    shape_msg = r"G_n\(x\) returned a value of shape \(4,\), expected \(3,\)"
    raises_plain_value_error(shape_msg, inf.update_f1, pred, np.zeros(3), G, np.ones(3))
    raises_plain_value_error(r"K_n .*length 4", inf.update_f1, pred, np.zeros(m), G, np.ones(3))
    raises_plain_value_error(r"K_n .*shape \(4, 4\)", inf.update_f1, pred, np.zeros(m), G, np.eye(3))
    raises_plain_value_error(r"L_n .*shape \(3, 3\)", inf.predict, x, info, F, np.eye(2))
    raises_plain_value_error(r"P_\{n-1\}\^\{-1\} must have shape", inf.predict, x, np.eye(2), F, np.eye(3))
    raises_plain_value_error(r"F_n\(x\) returned a Jacobian", inf.predict, x, info, lambda x: (x, np.eye(2)), np.eye(3))
    raises_plain_value_error(r"pair", inf.predict, x, info, lambda x: x, np.eye(3))
    raises_plain_value_error(r"y_n must be a 1-D", inf.update_f1, pred, np.zeros((2, 2)), G, np.ones(4))
    raises_plain_value_error(r"G_n and K_n are required", inf.update_f1, pred, np.zeros(m), None, None)
    raises_plain_value_error(r"variant", inf.forward_pass, x, info, [], variant="f3")
    # an empty y needs neither G nor K
    up = inf.update_f1(pred, np.zeros(0), None, None)
    assert up.dof == 0 and up.state is pred.state
