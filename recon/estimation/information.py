"""Nonlinear Kalman filter in information form — variants f1 and f2 — and the nonlinear
Rauch–Tung–Striebel smoother (METHODS.md §1c), generic over user-supplied model functions.

Model, one step (t_{n-1}, t_n]:

    x_n = F_n(x_{n-1}) + η_n,   cov η_n = L_n        (process)
    y_n = G_n(x_n) + ξ_n,       cov ξ_n = K_n        (all measurement samples in (t_{n-1}, t_n];
                                                      their number m_n varies and may be zero)

Every model function returns its value *and* its Jacobian: ``F(x) -> (F(x), A)``,
``G(x) -> (G(x), B)``. F, L, G, K are per step — the caller passes this step's models.
K and L may be full matrices or 1-D vectors of variances (diagonal; a diagonal K is used as a
vector, never as a dense m×m matrix).

Prediction (:func:`predict`):

    x'_n = F_n(x̂_{n-1}),   A_n = ∂F_n(x̂_{n-1})/∂x
    Z_n = A_n^{-T} P_{n-1}^{-1} A_n^{-1},   P'_n^{-1} = Z_n − Z_n (L_n^{-1} + Z_n)^{-1} Z_n

(P'_n^{-1} = (A_n P_{n-1} A_nᵀ + L_n)^{-1} by the matrix inversion lemma.)

Variant f1 (:func:`update_f1`), update at the node t_n:

    f1(x_n) = (x_n − x'_n)ᵀ P'_n^{-1} (x_n − x'_n) + [y_n − G_n(x_n)]ᵀ K_n^{-1} [y_n − G_n(x_n)]
    x̂_n = argmin f1 (Gauss–Newton from x'_n),   P_n^{-1} = P'_n^{-1} + B_nᵀ K_n^{-1} B_n,   B_n = ∂G_n(x̂_n)/∂x

Variant f2 (:func:`update_f2`), update expressed at t_{n-1}, G̃_n = G_n ∘ F_n:

    C_n = P_{n-1}^{-1} − P_{n-1}^{-1} [P_{n-1}^{-1} + A_nᵀ L_n^{-1} A_n]^{-1} P_{n-1}^{-1}
    f2(x) = (x − x̂_{n-1})ᵀ C_n (x − x̂_{n-1}) + [y_n − G̃_n(x)]ᵀ K_n^{-1} [y_n − G̃_n(x)]
    x*_{n-1} = argmin f2 (Gauss–Newton from x̂_{n-1}),   x̂_n = F_n(x*_{n-1})
    P_n^{-1} = A_n^{-T} (C_n + U_nᵀ K_n^{-1} U_n) A_n^{-1},   U_n = ∂G̃_n(x*_{n-1})/∂x

Choice of linearisation points in f2: C_n is part of the cost f2 and stays fixed while it is
minimised, so its A_n is the prediction's, ∂F_n(x̂_{n-1})/∂x. In the final P_n^{-1} the
Hessian C_n + U_nᵀK_n^{-1}U_n of f2 at x*_{n-1} is carried to t_n through the map that produces
x̂_n = F_n(x*_{n-1}), so there A_n = ∂F_n(x*_{n-1})/∂x (and U_n = B(F_n(x*)) A_n(x*)). For a
linear F the two coincide and both variants are the ordinary Kalman filter.

Smoother (:func:`smooth`), backwards from x̃_N = x̂_N, Q_N = P_N:

    g(x_n) = (x_n − x̂_n)ᵀ P_n^{-1} (x_n − x̂_n) + [x̃_{n+1} − F_{n+1}(x_n)]ᵀ L_{n+1}^{-1} [x̃_{n+1} − F_{n+1}(x_n)]
    x̃_n = argmin g (Gauss–Newton from x̂_n)
    Q_n = P_n + P_n A_{n+1}ᵀ P'_{n+1}^{-1} (Q_{n+1} − P'_{n+1}) P'_{n+1}^{-1} A_{n+1} P_n

with A_{n+1} and P'_{n+1} those of the forward prediction (A_{n+1} at x̂_n).

Gauss–Newton (:func:`gauss_newton`) stops when the step δ is small in the metric of the current
information matrix H (the GN Hessian), √(δᵀHδ) ≤ atol + rtol·√f — √(δᵀHδ) is, in units of σ, the
change the step makes and δᵀHδ the decrease of the cost it predicts. Steps are halved until the
cost decreases. For a linear model one step reaches the minimum (``iterations == 1``).

Innovation statistics (every update): ν = y_n − G_n(x'_n), S = B P'_n Bᵀ + K_n with B at x'_n,

    NIS = νᵀ S^{-1} ν,   S^{-1} = K^{-1} − K^{-1} B (P'_n^{-1} + Bᵀ K^{-1} B)^{-1} Bᵀ K^{-1}

(never an m×m inverse), its degrees of freedom m, and per-sample standardised innovations
ν_i / √S_ii for a k·σ test (:func:`innovation_outliers`, or ``reject_sigma=`` in the updates,
which drops the flagged samples before the update — ν_i and S_ii do not depend on the other
samples, so a single pass is exact).

All states are :class:`Gaussian` (mean and *information* matrix with a cached Cholesky factor).
Matrices that must be symmetric positive definite are factorised by Cholesky; when one is not,
:class:`FilterError` names the step and the matrix.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from scipy.linalg import blas, lapack

__all__ = [
    "FilterError",
    "Gaussian",
    "GaussNewtonOptions",
    "GaussNewtonResult",
    "Prediction",
    "Update",
    "StepModel",
    "ForwardResult",
    "Smoothed",
    "gauss_newton",
    "predict",
    "update_f1",
    "update_f2",
    "innovation_outliers",
    "forward_pass",
    "smooth",
]

Model = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

_SYM_RTOL = 1e-8  # relative asymmetry tolerated in a user-supplied symmetric matrix


class FilterError(ValueError):
    """A matrix that must be symmetric positive definite is not (or a Jacobian is singular).

    Attributes ``step`` (the step label, or None) and ``matrix`` (the matrix's name) say where.
    """

    def __init__(self, message: str, *, step: Any = None, matrix: str | None = None):
        super().__init__(message)
        self.step = step
        self.matrix = matrix


# ---------------------------------------------------------------------------------------------
# small numerical helpers
# ---------------------------------------------------------------------------------------------


def _where(step: Any) -> str:
    return f"step {step}: " if step is not None else ""


def _sym(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + M.T)


def _chol(M: np.ndarray, name: str, step: Any = None) -> np.ndarray:
    """Lower Cholesky factor R of the symmetric matrix M = R Rᵀ, or :class:`FilterError`.

    LAPACK potrf itself (what scipy's ``cho_factor`` calls, the upper triangle zeroed): the
    wrapper's checks cost more than the factorisation of the filter's 27 × 27 matrices.
    """
    if not np.isfinite(M).all():
        raise FilterError(f"{_where(step)}{name} has non-finite entries", step=step, matrix=name)
    c, info = lapack.dpotrf(M, lower=1, clean=1)
    if info != 0:
        why = f"its leading minor of order {info} is not positive" if info > 0 else f"LAPACK potrf info {info}"
        raise FilterError(f"{_where(step)}{name} is not symmetric positive definite ({why})", step=step, matrix=name)
    return c


def _check_symmetric(M: np.ndarray, name: str, step: Any) -> np.ndarray:
    scale = np.max(np.abs(M)) if M.size else 0.0
    if M.size and np.max(np.abs(M - M.T)) > _SYM_RTOL * scale:
        raise FilterError(f"{_where(step)}{name} is not symmetric", step=step, matrix=name)
    return _sym(M)


def _tri_solve(R: np.ndarray, b: np.ndarray, *, lower: bool = True, trans: bool = False, unit: bool = False) -> np.ndarray:
    """R^{-1} b (R^{-T} b with ``trans``) for a triangular R; b a vector or a matrix of columns.

    BLAS trsm rather than LAPACK trtrs (scipy's solve_triangular): OpenBLAS runs the latter
    multi-threaded even for tiny matrices, which on a busy machine costs milliseconds per call.
    """
    b = np.asarray(b, dtype=float)
    B = b.reshape(-1, 1) if b.ndim == 1 else b
    if B.size == 0:
        return np.zeros(b.shape)
    X = blas.dtrsm(1.0, R, B, lower=int(lower), trans_a=int(trans), diag=int(unit))
    return X[:, 0] if b.ndim == 1 else X


def _cho_solve(R: np.ndarray, b: np.ndarray) -> np.ndarray:
    """M^{-1} b from the lower Cholesky factor R of M = R Rᵀ."""
    return _tri_solve(R, _tri_solve(R, b), trans=True)


def _inv_spd(R: np.ndarray) -> np.ndarray:
    """M^{-1} = R^{-T} R^{-1} from the lower Cholesky factor R of M (only where the matrix itself is needed)."""
    W = _tri_solve(R, np.eye(R.shape[0]))
    return _sym(W.T @ W)


def _vector(v: Any, name: str, step: Any, size: int | None = None) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{_where(step)}{name} must be a 1-D array, got shape {a.shape}")
    if size is not None and a.shape[0] != size:
        raise ValueError(f"{_where(step)}{name} must have length {size}, got {a.shape[0]}")
    if not np.isfinite(a).all():
        raise ValueError(f"{_where(step)}{name} has non-finite entries")
    return a


def _call_model(fun: Model, x: np.ndarray, m: int, name: str, step: Any) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate a model function ``fun(x) -> (value (m,), Jacobian (m, n))`` and check its shapes."""
    n = x.shape[0]
    out = fun(x)
    if not (isinstance(out, tuple | list) and len(out) == 2):
        raise ValueError(f"{_where(step)}{name}(x) must return a pair (value, Jacobian)")
    val = np.asarray(out[0], dtype=float)
    jac = np.asarray(out[1], dtype=float)
    if val.shape != (m,):
        raise ValueError(f"{_where(step)}{name}(x) returned a value of shape {val.shape}, expected ({m},)")
    if jac.shape != (m, n):
        raise ValueError(f"{_where(step)}{name}(x) returned a Jacobian of shape {jac.shape}, expected ({m}, {n})")
    if not (np.isfinite(val).all() and np.isfinite(jac).all()):
        raise FilterError(f"{_where(step)}{name}(x) is not finite at x = {x}", step=step, matrix=name)
    return val, jac


@dataclass(frozen=True, eq=False)
class _Noise:
    """A noise covariance given as a full SPD matrix or as a 1-D vector of variances."""

    var: np.ndarray | None  # diagonal case: variances (m,)
    chol: np.ndarray | None  # full case: lower Cholesky factor (m, m)
    cov: np.ndarray | None  # full case: the matrix

    @classmethod
    def of(cls, M: Any, m: int, name: str, step: Any) -> _Noise:
        a = np.asarray(M, dtype=float)
        if a.ndim == 1:
            if a.shape != (m,):
                raise ValueError(f"{_where(step)}{name} given as variances must have length {m}, got {a.shape[0]}")
            if not (np.isfinite(a) & (a > 0)).all():
                raise FilterError(
                    f"{_where(step)}{name} is not symmetric positive definite (variances must be finite and > 0)",
                    step=step,
                    matrix=name,
                )
            return cls(var=a, chol=None, cov=None)
        if a.shape != (m, m):
            raise ValueError(f"{_where(step)}{name} must have shape ({m}, {m}) or ({m},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise FilterError(f"{_where(step)}{name} has non-finite entries", step=step, matrix=name)
        a = _check_symmetric(a, name, step)
        return cls(var=None, chol=_chol(a, name, step), cov=a)

    @property
    def size(self) -> int:
        return self.var.shape[0] if self.var is not None else self.chol.shape[0]

    def whiten(self, v: np.ndarray) -> np.ndarray:
        """R^{-1} v with M = R Rᵀ (v a vector or a matrix of columns), so vᵀM^{-1}v = |R^{-1}v|²."""
        if self.var is not None:
            sd = np.sqrt(self.var)
            return v / (sd if v.ndim == 1 else sd[:, None])
        return _tri_solve(self.chol, v)

    def diagonal(self) -> np.ndarray:
        return self.var if self.var is not None else np.diag(self.cov)

    def inverse(self) -> np.ndarray:
        """M^{-1} as a matrix (used for the n×n process noise only)."""
        if self.var is not None:
            return np.diag(1.0 / self.var)
        return _inv_spd(self.chol)

    def subset(self, keep: np.ndarray, name: str, step: Any) -> _Noise:
        if self.var is not None:
            return _Noise(var=self.var[keep], chol=None, cov=None)
        sub = self.cov[np.ix_(keep, keep)]
        return _Noise(var=None, chol=_chol(sub, name, step), cov=sub)


# ---------------------------------------------------------------------------------------------
# states and results
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Gaussian:
    """A Gaussian estimate in information form: mean ``x`` (n,) and information matrix
    ``info`` = P^{-1} (n, n), symmetrised on construction.

    The lower Cholesky factor ``chol`` (info = chol cholᵀ) is computed once, on first use; it
    raises :class:`FilterError` when ``info`` is not positive definite.
    """

    x: np.ndarray
    info: np.ndarray

    def __post_init__(self):
        x = np.asarray(self.x, dtype=float)
        info = np.asarray(self.info, dtype=float)
        if x.ndim != 1:
            raise ValueError(f"Gaussian mean must be 1-D, got shape {x.shape}")
        if info.shape != (x.shape[0], x.shape[0]):
            raise ValueError(f"Gaussian information matrix must have shape {(x.shape[0],) * 2}, got {info.shape}")
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "info", _sym(info))

    @classmethod
    def from_covariance(cls, x: Any, cov: Any) -> Gaussian:
        """The Gaussian of mean x and covariance ``cov`` (its information matrix by Cholesky)."""
        cov = _check_symmetric(np.asarray(cov, dtype=float), "covariance", None)
        return cls(x=x, info=_inv_spd(_chol(cov, "covariance")))

    @classmethod
    def _checked(cls, x: np.ndarray, info: np.ndarray, name: str, step: Any, chol: np.ndarray | None = None) -> Gaussian:
        """Build and factorise at once, so that a non-SPD ``info`` is reported with its name and step."""
        g = cls(x=x, info=info)
        g.__dict__["chol"] = _chol(g.info, name, step) if chol is None else chol
        return g

    @property
    def dim(self) -> int:
        return self.x.shape[0]

    @cached_property
    def chol(self) -> np.ndarray:
        return _chol(self.info, "information matrix")

    def solve(self, b: Any) -> np.ndarray:
        """P b = info^{-1} b by the Cholesky factor."""
        return _cho_solve(self.chol, b)

    def covariance(self) -> np.ndarray:
        """P = info^{-1}."""
        return _inv_spd(self.chol)

    def std(self) -> np.ndarray:
        """Standard deviations √P_ii."""
        W = _tri_solve(self.chol, np.eye(self.dim))
        return np.sqrt(np.sum(W * W, axis=0))

    def mahalanobis2(self, x: Any) -> float:
        """(x − mean)ᵀ info (x − mean)."""
        d = np.asarray(x, dtype=float) - self.x
        return float(np.sum((self.chol.T @ d) ** 2))


@dataclass(frozen=True)
class GaussNewtonOptions:
    """Stopping rules of :func:`gauss_newton`: converged when √(δᵀHδ) ≤ atol + rtol·√f;
    at most ``max_iter`` steps, each halved at most ``max_halvings`` times until f decreases."""

    rtol: float = 1e-8
    atol: float = 1e-10
    max_iter: int = 50
    max_halvings: int = 30


@dataclass(frozen=True, eq=False)
class GaussNewtonResult:
    """Minimiser of f(x) = (x − m)ᵀΛ(x − m) + |r(x)|² and the state of the last linearisation.

    ``hessian`` = Λ + JᵀJ at ``x`` (with lower Cholesky factor ``chol``), ``aux`` whatever the
    residual function returned alongside r and J at ``x``; ``status`` is ``"converged"``,
    ``"max_iter"`` or ``"line_search_failed"``.
    """

    x: np.ndarray
    hessian: np.ndarray
    chol: np.ndarray
    cost: float
    iterations: int
    converged: bool
    status: str
    step_norm: float
    aux: Any = None


@dataclass(frozen=True, eq=False)
class Prediction:
    """Result of :func:`predict`: the predicted state (x'_n, P'_n^{-1}) as ``state``, the
    Jacobian ``A`` = A_n = ∂F_n(x̂_{n-1})/∂x, the prior ``prior`` = (x̂_{n-1}, P_{n-1}^{-1}), and
    the step's F and L (kept for the smoother)."""

    state: Gaussian
    A: np.ndarray
    prior: Gaussian
    F: Model = field(repr=False)
    L: Any = field(repr=False)
    step: Any = None

    @property
    def x(self) -> np.ndarray:
        """x'_n."""
        return self.state.x

    @property
    def info(self) -> np.ndarray:
        """P'_n^{-1}."""
        return self.state.info


@dataclass(frozen=True, eq=False)
class Update:
    """Result of :func:`update_f1` / :func:`update_f2`: the posterior (x̂_n, P_n^{-1}) as ``state``.

    ``innovation`` ν = y − G(x'_n), ``innovation_std`` √S_ii, ``standardized`` ν_i/√S_ii — all
    over every sample given (also the rejected ones); ``mask`` marks the samples used, ``nis``
    = νᵀS^{-1}ν and ``dof`` = their number over the used samples only. ``iterations``,
    ``converged``, ``status`` and ``cost`` report the Gauss–Newton minimisation (0 iterations,
    converged, when there were no measurements and the prediction was kept). ``x_star`` is
    x*_{n-1} of variant f2 (None for f1).
    """

    state: Gaussian
    prediction: Prediction
    variant: str
    nis: float
    dof: int
    innovation: np.ndarray
    innovation_std: np.ndarray
    standardized: np.ndarray
    mask: np.ndarray
    iterations: int
    converged: bool
    status: str
    cost: float
    x_star: np.ndarray | None = None
    step: Any = None

    @property
    def x(self) -> np.ndarray:
        """x̂_n."""
        return self.state.x

    @property
    def info(self) -> np.ndarray:
        """P_n^{-1}."""
        return self.state.info

    @property
    def n_rejected(self) -> int:
        return int(np.count_nonzero(~self.mask))


@dataclass(frozen=True, eq=False)
class StepModel:
    """The models of one step (t_{n-1}, t_n]: ``F(x) -> (F_n(x), A)``, process-noise covariance ``L``
    (n×n or variances (n,)), measurements ``y`` (m,) — m may be 0 — with ``G(x) -> (G_n(x), B)``
    and their covariance ``K`` (m×m or variances (m,)); G and K may be None when m = 0.
    ``label`` names the step in messages (default: its index n = 1, 2, …)."""

    F: Model
    L: Any
    y: Any = None
    G: Model | None = None
    K: Any = None
    label: Any = None


@dataclass(frozen=True, eq=False)
class ForwardResult:
    """Result of :func:`forward_pass`: the initial estimate and one :class:`Update` per step
    (each holding its :class:`Prediction`). Array properties are stacked over the steps."""

    initial: Gaussian
    updates: tuple[Update, ...]

    def __len__(self) -> int:
        return len(self.updates)

    @property
    def x(self) -> np.ndarray:
        """x̂_n, n = 0 … N, shape (N+1, dim)."""
        return np.array([self.initial.x] + [u.x for u in self.updates])

    @property
    def info(self) -> np.ndarray:
        """P_n^{-1}, n = 0 … N, shape (N+1, dim, dim)."""
        return np.array([self.initial.info] + [u.info for u in self.updates])

    def covariances(self) -> np.ndarray:
        """P_n, n = 0 … N."""
        return np.array([self.initial.covariance()] + [u.state.covariance() for u in self.updates])

    @property
    def x_pred(self) -> np.ndarray:
        """x'_n, n = 1 … N."""
        return np.array([u.prediction.x for u in self.updates])

    @property
    def info_pred(self) -> np.ndarray:
        """P'_n^{-1}, n = 1 … N."""
        return np.array([u.prediction.info for u in self.updates])

    @property
    def A(self) -> np.ndarray:
        """A_n = ∂F_n(x̂_{n-1})/∂x, n = 1 … N."""
        return np.array([u.prediction.A for u in self.updates])

    @property
    def nis(self) -> np.ndarray:
        return np.array([u.nis for u in self.updates])

    @property
    def dof(self) -> np.ndarray:
        return np.array([u.dof for u in self.updates], dtype=int)

    @property
    def iterations(self) -> np.ndarray:
        return np.array([u.iterations for u in self.updates], dtype=int)

    @property
    def converged(self) -> np.ndarray:
        return np.array([u.converged for u in self.updates], dtype=bool)


@dataclass(frozen=True, eq=False)
class Smoothed:
    """Result of :func:`smooth`: x̃_n (N+1, dim) and Q_n (N+1, dim, dim), n = 0 … N, with the
    Gauss–Newton report of each step (the last, n = N, is x̂_N itself: 0 iterations)."""

    x: np.ndarray
    cov: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    cost: np.ndarray

    def gaussian(self, n: int) -> Gaussian:
        return Gaussian.from_covariance(self.x[n], self.cov[n])


# ---------------------------------------------------------------------------------------------
# Gauss–Newton
# ---------------------------------------------------------------------------------------------


def gauss_newton(
    residual: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, Any]],
    x0: np.ndarray,
    prior_mean: np.ndarray,
    prior_info: np.ndarray,
    options: GaussNewtonOptions = GaussNewtonOptions(),  # noqa: B008 - frozen, immutable
    *,
    name: str = "cost",
    step: Any = None,
) -> GaussNewtonResult:
    """Minimise f(x) = (x − m)ᵀ Λ (x − m) + |r(x)|² by Gauss–Newton with step halving.

    Parameters
    ----------
    residual : callable
        ``residual(x) -> (r, J, aux)``: the whitened residual r = W (y − h(x)) (W the inverse
        Cholesky factor of the noise covariance), the whitened model Jacobian J = W ∂h/∂x
        (so ∂r/∂x = −J), and anything the caller wants back from the final point.
    x0 : ndarray
        Starting point.
    prior_mean, prior_info : ndarray
        m and Λ (symmetric, positive semi-definite; Λ + JᵀJ must be positive definite).
    options : GaussNewtonOptions
        Tolerances and iteration limits.
    name, step : str, optional
        Used in error messages ("H of <name>").

    Returns
    -------
    GaussNewtonResult
        With the Hessian H = Λ + JᵀJ and its Cholesky factor at the returned point.
    """
    x = np.array(x0, dtype=float)
    Lam = prior_info

    def cost(x, r):
        d = x - prior_mean
        return float(d @ Lam @ d + r @ r)

    r, J, aux = residual(x)
    f = cost(x, r)
    iterations = 0
    while True:
        # H = Λ + Jᵀ J,   δ = H^{-1} (Jᵀ r − Λ (x − m))
        H = _sym(Lam + J.T @ J)
        R = _chol(H, f"Gauss-Newton Hessian of {name}", step)
        g = J.T @ r - Lam @ (x - prior_mean)
        delta = _cho_solve(R, g)
        # √(δᵀ H δ): the step in the metric of the current information matrix
        step_norm = float(np.sqrt(max(delta @ g, 0.0)))
        if step_norm <= options.atol + options.rtol * np.sqrt(f):
            status = "converged"
            break
        if iterations >= options.max_iter:
            status = "max_iter"
            break
        alpha = 1.0
        for _ in range(options.max_halvings + 1):
            xt = x + alpha * delta
            rt, Jt, auxt = residual(xt)
            ft = cost(xt, rt)
            if np.isfinite(ft) and ft <= f:
                break
            alpha *= 0.5
        else:
            status = "line_search_failed"
            break
        x, r, J, aux, f = xt, rt, Jt, auxt, ft
        iterations += 1
    return GaussNewtonResult(
        x=x,
        hessian=H,
        chol=R,
        cost=f,
        iterations=iterations,
        converged=status == "converged",
        status=status,
        step_norm=step_norm,
        aux=aux,
    )


# ---------------------------------------------------------------------------------------------
# prediction
# ---------------------------------------------------------------------------------------------


def _prior(x_hat: Any, info_hat: Any, step: Any) -> Gaussian:
    name = "P_{n-1}^{-1} (prior information matrix)"
    if isinstance(x_hat, Gaussian) and info_hat is None:
        try:
            x_hat.chol  # noqa: B018 - factorise (cached) so that a bad prior is reported here
        except FilterError as exc:
            raise FilterError(f"{_where(step)}{name} is not symmetric positive definite", step=step, matrix=name) from exc
        return x_hat
    x = _vector(x_hat, "x̂_{n-1}", step)
    info = np.asarray(info_hat, dtype=float)
    if info.shape != (x.shape[0], x.shape[0]):
        raise ValueError(f"{_where(step)}P_{{n-1}}^{{-1}} must have shape {(x.shape[0],) * 2}, got {info.shape}")
    return Gaussian._checked(x, _check_symmetric(info, name, step), name, step)


def _lu(A: np.ndarray, name: str, step: Any) -> tuple[np.ndarray, np.ndarray]:
    """LU factors (LAPACK getrf, as scipy's ``lu_factor``) of the square Jacobian A, or
    :class:`FilterError` when it is singular."""
    lu, piv, _ = lapack.dgetrf(A)  # an exactly singular U (info > 0) is caught by the test below
    d = np.abs(np.diag(lu))
    if d.size and (d.min() == 0.0 or d.min() <= np.finfo(float).eps * d.max() * A.shape[0]):
        raise FilterError(f"{_where(step)}{name} is singular", step=step, matrix=name)
    return lu, piv


def _lu_solve_transposed(lu: tuple[np.ndarray, np.ndarray], b: np.ndarray) -> np.ndarray:
    """A^{-T} b from the LU factors A = P L U (as LAPACK getrs with trans='T', by trsm)."""
    LU, piv = lu
    # Uᵀ Y = b,  Lᵀ X = Y,  A^{-T} b = P X
    X = _tri_solve(LU, _tri_solve(LU, b, lower=False, trans=True), lower=True, trans=True, unit=True)
    # P as one row permutation: the interchanges i ↔ piv[i], applied last to first, composed on indices
    order = list(range(len(piv)))
    for i, j in reversed(list(enumerate(piv.tolist()))):
        order[i], order[j] = order[j], order[i]
    return X[order]


def predict(x_hat: Any, info_hat: Any, F: Model, L: Any, *, step: Any = None) -> Prediction:
    """Prediction step: x'_n = F_n(x̂_{n-1}) and P'_n^{-1} = Z_n − Z_n (L_n^{-1} + Z_n)^{-1} Z_n.

    Parameters
    ----------
    x_hat, info_hat : array_like
        x̂_{n-1} (n,) and P_{n-1}^{-1} (n, n). ``x_hat`` may be a :class:`Gaussian` with
        ``info_hat=None``.
    F : callable
        ``F(x) -> (F_n(x), A)`` with A = ∂F_n/∂x (n, n), invertible.
    L : array_like
        Process-noise covariance L_n, (n, n) or variances (n,).
    step : optional
        Label used in error messages.

    Returns
    -------
    Prediction
        ``state`` = (x'_n, P'_n^{-1}), ``A`` = A_n at x̂_{n-1}, ``prior``.

    Raises
    ------
    FilterError
        When P_{n-1}^{-1}, L_n, L_n^{-1} + Z_n or P'_n^{-1} is not SPD, or A_n is singular.
    """
    prior = _prior(x_hat, info_hat, step)
    n = prior.dim
    noise = _Noise.of(L, n, "L_n (process-noise covariance)", step)
    # x'_n = F_n(x̂_{n-1}),   A_n = ∂F_n(x̂_{n-1})/∂x
    x_pred, A = _call_model(F, prior.x, n, "F_n", step)
    lu = _lu(A, "A_n = dF_n/dx", step)
    # Z_n = A_n^{-T} P_{n-1}^{-1} A_n^{-1} = V Vᵀ,   V = A_n^{-T} R,   P_{n-1}^{-1} = R Rᵀ
    V = _lu_solve_transposed(lu, prior.chol)
    Z = _sym(V @ V.T)
    # P'_n^{-1} = Z_n − Z_n (L_n^{-1} + Z_n)^{-1} Z_n = Z_n − Wᵀ W,   W = S^{-1} Z_n,   L_n^{-1} + Z_n = S Sᵀ
    S = _chol(_sym(noise.inverse() + Z), "L_n^{-1} + Z_n", step)
    W = _tri_solve(S, Z)
    info_pred = _sym(Z - W.T @ W)
    state = Gaussian._checked(x_pred, info_pred, "P'_n^{-1} (predicted information matrix)", step)
    return Prediction(state=state, A=A, prior=prior, F=F, L=L, step=step)


# ---------------------------------------------------------------------------------------------
# updates
# ---------------------------------------------------------------------------------------------


def _measurements(y: Any, G: Model | None, K: Any, step: Any) -> tuple[np.ndarray, _Noise | None]:
    y = np.zeros(0) if y is None else _vector(y, "y_n", step)
    if y.shape[0] == 0:
        return y, None
    if G is None or K is None:
        raise ValueError(f"{_where(step)}G_n and K_n are required when y_n has {y.shape[0]} samples")
    return y, _Noise.of(K, y.shape[0], "K_n (measurement-noise covariance)", step)


@dataclass(frozen=True, eq=False)
class _Innovations:
    nu: np.ndarray  # ν over all samples
    sd: np.ndarray  # √S_ii over all samples
    keep: np.ndarray  # samples used
    y: np.ndarray  # kept samples
    G: Model  # model of the kept samples
    noise: _Noise  # K of the kept samples
    nis: float
    dof: int


def _innovations(pred: Gaussian, y: np.ndarray, G: Model, noise: _Noise, reject_sigma: float | None, step: Any) -> _Innovations:
    """Innovation statistics at x'_n (B = ∂G_n(x'_n)/∂x), k·σ rejection, NIS over the kept samples."""
    if reject_sigma is not None and not reject_sigma > 0:
        raise ValueError(f"reject_sigma must be positive, got {reject_sigma}")
    m = y.shape[0]
    g, B = _call_model(G, pred.x, m, "G_n", step)
    # ν = y_n − G_n(x'_n)
    nu = y - g
    # S_ii = K_ii + (B P'_n Bᵀ)_ii = K_ii + |R^{-1} b_i|²,   P'_n^{-1} = R Rᵀ
    Wb = _tri_solve(pred.chol, B.T)
    sd = np.sqrt(noise.diagonal() + np.sum(Wb * Wb, axis=0))
    # reject |ν_i| / √S_ii > k  (ν_i and S_ii do not depend on the other samples)
    keep = np.ones(m, dtype=bool) if reject_sigma is None else np.abs(nu / sd) <= reject_sigma
    if not np.all(keep):
        noise = noise.subset(keep, "K_n (measurement-noise covariance, kept samples)", step)
        G = _kept_model(G, keep)
    nu_k, B_k = nu[keep], B[keep]
    nis = 0.0
    if nu_k.size:
        # NIS = νᵀ S^{-1} ν,   S^{-1} = K^{-1} − K^{-1} B (P'^{-1} + Bᵀ K^{-1} B)^{-1} Bᵀ K^{-1}
        a = noise.whiten(nu_k)
        Bw = noise.whiten(B_k)
        M = _chol(_sym(pred.info + Bw.T @ Bw), "P'_n^{-1} + B^T K_n^{-1} B", step)
        t = _tri_solve(M, Bw.T @ a)
        nis = float(a @ a - t @ t)
    return _Innovations(nu=nu, sd=sd, keep=keep, y=y[keep], G=G, noise=noise, nis=nis, dof=int(nu_k.size))


def _kept_model(G: Model, keep: np.ndarray) -> Model:
    if np.all(keep):
        return G

    def G_kept(x):
        g, B = G(x)
        return np.asarray(g, dtype=float)[keep], np.asarray(B, dtype=float)[keep]

    return G_kept


def _no_update(prediction: Prediction, variant: str, step: Any) -> Update:
    empty = np.zeros(0)
    return Update(
        state=prediction.state,
        prediction=prediction,
        variant=variant,
        nis=0.0,
        dof=0,
        innovation=empty,
        innovation_std=empty,
        standardized=empty,
        mask=np.zeros(0, dtype=bool),
        iterations=0,
        converged=True,
        status="no_measurements",
        cost=0.0,
        x_star=None,
        step=step,
    )


def update_f1(
    prediction: Prediction,
    y: Any,
    G: Model | None,
    K: Any,
    *,
    reject_sigma: float | None = None,
    options: GaussNewtonOptions = GaussNewtonOptions(),  # noqa: B008 - frozen, immutable
    step: Any = None,
) -> Update:
    """Update variant f1 at the node t_n: x̂_n = argmin f1, P_n^{-1} = P'_n^{-1} + B_nᵀ K_n^{-1} B_n.

    f1(x_n) = (x_n − x'_n)ᵀ P'_n^{-1} (x_n − x'_n) + [y_n − G_n(x_n)]ᵀ K_n^{-1} [y_n − G_n(x_n)],
    minimised by Gauss–Newton from x'_n; B_n = ∂G_n(x̂_n)/∂x at the minimiser.

    Parameters
    ----------
    prediction : Prediction
        From :func:`predict`.
    y : array_like
        y_n (m,), all samples of the step; m may be 0 (then the prediction is kept).
    G : callable
        ``G(x) -> (G_n(x) (m,), B (m, n))``. Ignored when m = 0.
    K : array_like
        K_n, (m, m) or variances (m,).
    reject_sigma : float, optional
        Drop the samples with |ν_i|/√S_ii > reject_sigma before the update (``Update.mask``).
    options : GaussNewtonOptions
    step : optional
        Label for messages (default: the prediction's).

    Returns
    -------
    Update
    """
    step = prediction.step if step is None else step
    y, noise = _measurements(y, G, K, step)
    if noise is None:
        return _no_update(prediction, "f1", step)
    pred = prediction.state
    inn = _innovations(pred, y, G, noise, reject_sigma, step)
    if inn.dof == 0:
        return _all_rejected(prediction, "f1", inn, step)

    def residual(x):
        g, B = _call_model(inn.G, x, inn.dof, "G_n", step)
        return inn.noise.whiten(inn.y - g), inn.noise.whiten(B), None

    # x̂_n = argmin f1, Gauss–Newton from x'_n;  the GN Hessian at x̂_n is P'_n^{-1} + B_nᵀ K_n^{-1} B_n
    gn = gauss_newton(residual, pred.x, pred.x, pred.info, options, name="f1", step=step)
    # P_n^{-1} = P'_n^{-1} + B_nᵀ K_n^{-1} B_n,   B_n = ∂G_n(x̂_n)/∂x
    state = Gaussian._checked(gn.x, gn.hessian, "P_n^{-1} (posterior information matrix)", step, chol=gn.chol)
    return _updated(state, prediction, "f1", inn, gn, None, step)


def _all_rejected(prediction: Prediction, variant: str, inn: _Innovations, step: Any) -> Update:
    """Every sample rejected: the prediction is kept, the innovations are reported."""
    return Update(
        state=prediction.state,
        prediction=prediction,
        variant=variant,
        nis=0.0,
        dof=0,
        innovation=inn.nu,
        innovation_std=inn.sd,
        standardized=inn.nu / inn.sd,
        mask=inn.keep,
        iterations=0,
        converged=True,
        status="all_rejected",
        cost=0.0,
        x_star=None,
        step=step,
    )


def update_f2(
    x_hat_prev: Any,
    info_prev: Any,
    y: Any,
    F: Model,
    G: Model | None,
    L: Any,
    K: Any,
    *,
    prediction: Prediction | None = None,
    reject_sigma: float | None = None,
    options: GaussNewtonOptions = GaussNewtonOptions(),  # noqa: B008 - frozen, immutable
    step: Any = None,
    composed: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None = None,
) -> Update:
    """Update variant f2, expressed at t_{n-1}: x*_{n-1} = argmin f2, x̂_n = F_n(x*_{n-1}).

    C_n = P_{n-1}^{-1} − P_{n-1}^{-1} [P_{n-1}^{-1} + A_nᵀ L_n^{-1} A_n]^{-1} P_{n-1}^{-1},
    f2(x) = (x − x̂_{n-1})ᵀ C_n (x − x̂_{n-1}) + [y_n − G̃_n(x)]ᵀ K_n^{-1} [y_n − G̃_n(x)],  G̃_n = G_n ∘ F_n,
    P_n^{-1} = A_n^{-T} (C_n + U_nᵀ K_n^{-1} U_n) A_n^{-1},  U_n = ∂G̃_n(x*_{n-1})/∂x.

    In C_n, A_n = ∂F_n(x̂_{n-1})/∂x (the prediction's; C_n is fixed while f2 is minimised);
    in P_n^{-1}, A_n = ∂F_n(x*_{n-1})/∂x (the map that carries x*_{n-1} to x̂_n).

    Parameters
    ----------
    x_hat_prev, info_prev : array_like
        x̂_{n-1} and P_{n-1}^{-1} (``x_hat_prev`` may be a :class:`Gaussian`, ``info_prev=None``).
    y : array_like
        y_n (m,); m may be 0 (then the prediction is kept).
    F, G : callable
        ``F(x) -> (F_n(x), A)``, ``G(x) -> (G_n(x), B)``.
    L, K : array_like
        L_n (n, n) or (n,), K_n (m, m) or (m,).
    prediction : Prediction, optional
        :func:`predict` of the same prior and F, L if already computed (then ``x_hat_prev``,
        ``info_prev`` are not used, and F, L may be None to take the prediction's).
    reject_sigma : float, optional
        As in :func:`update_f1` (innovations from the prediction x'_n).
    options : GaussNewtonOptions
    step : optional
        Label for messages.
    composed : callable, optional
        ``composed(x) -> (G̃_n(x), U, F_n(x), A)``: the measurement model of the state at t_{n-1}
        evaluated in one go (one forward integration for the attitude filter), instead of
        G_n(F_n(x)); then ``G`` is not called (pass None) and B at x'_n for the innovations is
        U A^{-1} at x̂_{n-1}.

    Returns
    -------
    Update
        With ``x_star`` = x*_{n-1}.
    """
    if prediction is None:
        prediction = predict(x_hat_prev, info_prev, F, L, step=step)
    F = prediction.F if F is None else F
    L = prediction.L if L is None else L
    step = prediction.step if step is None else step
    prior, pred, A0 = prediction.prior, prediction.state, prediction.A
    n = prior.dim
    if composed is not None:
        g_hat, u_hat, _, a_hat = composed(prior.x)
        # B at x'_n = F_n(x̂_{n-1}):  U = B A  ⇒  B = U A^{-1}
        b_hat = _lu_solve_transposed(_lu(a_hat, "A_n = dF_n/dx", step), np.ascontiguousarray(np.asarray(u_hat, float).T)).T

        def G(x, g_hat=g_hat, b_hat=b_hat):  # G_n, known at x'_n only: all the innovations need
            return g_hat, b_hat

    y, noise = _measurements(y, G, K, step)
    if noise is None:
        return _no_update(prediction, "f2", step)
    lnoise = _Noise.of(L, n, "L_n (process-noise covariance)", step)

    inn = _innovations(pred, y, G, noise, reject_sigma, step)
    if inn.dof == 0:
        return _all_rejected(prediction, "f2", inn, step)

    # C_n = P_{n-1}^{-1} − P_{n-1}^{-1} [P_{n-1}^{-1} + A_nᵀ L_n^{-1} A_n]^{-1} P_{n-1}^{-1} = P_{n-1}^{-1} − Wᵀ W,
    #   W = S^{-1} P_{n-1}^{-1},   P_{n-1}^{-1} + A_nᵀ L_n^{-1} A_n = S Sᵀ   (A_n at x̂_{n-1})
    Aw = lnoise.whiten(A0)
    S = _chol(_sym(prior.info + Aw.T @ Aw), "P_{n-1}^{-1} + A_n^T L_n^{-1} A_n", step)
    W = _tri_solve(S, prior.info)
    C = _sym(prior.info - W.T @ W)

    def residual(x):
        if composed is not None:
            g, U, fx, A = composed(x)
            return (inn.noise.whiten(inn.y - np.asarray(g, float)[inn.keep]), inn.noise.whiten(np.asarray(U, float)[inn.keep]),
                    (fx, A))
        # G̃_n(x) = G_n(F_n(x)),   U = ∂G̃_n/∂x = B(F_n(x)) A(x)
        fx, A = _call_model(F, x, n, "F_n", step)
        g, B = _call_model(inn.G, fx, inn.dof, "G_n", step)
        return inn.noise.whiten(inn.y - g), inn.noise.whiten(B @ A), (fx, A)

    # x*_{n-1} = argmin f2, Gauss–Newton from x̂_{n-1};  its Hessian there is C_n + U_nᵀ K_n^{-1} U_n
    gn = gauss_newton(residual, prior.x, prior.x, C, options, name="f2", step=step)
    # x̂_n = F_n(x*_{n-1})
    x_new, A_star = gn.aux
    lu = _lu(A_star, "A_n = dF_n/dx at x*_{n-1}", step)
    # P_n^{-1} = A_n^{-T} (C_n + U_nᵀ K_n^{-1} U_n) A_n^{-1} = V Vᵀ,   V = A_n^{-T} R,   C_n + U_nᵀ K_n^{-1} U_n = R Rᵀ
    V = _lu_solve_transposed(lu, gn.chol)
    state = Gaussian._checked(x_new, _sym(V @ V.T), "P_n^{-1} (posterior information matrix)", step)
    return _updated(state, prediction, "f2", inn, gn, gn.x, step)


def _updated(state, prediction, variant, inn, gn, x_star, step) -> Update:
    """The :class:`Update` of a Gauss–Newton update with its innovation statistics."""
    return Update(state=state, prediction=prediction, variant=variant, nis=inn.nis, dof=inn.dof, innovation=inn.nu,
                  innovation_std=inn.sd, standardized=inn.nu / inn.sd, mask=inn.keep, iterations=gn.iterations,
                  converged=gn.converged, status=gn.status, cost=gn.cost, x_star=x_star, step=step)


def innovation_outliers(update: Update, k: float) -> np.ndarray:
    """Samples whose standardised innovation |ν_i|/√S_ii exceeds k (boolean, over all samples
    given to the update). Re-run the update with ``reject_sigma=k`` to drop them."""
    return np.abs(update.standardized) > k


# ---------------------------------------------------------------------------------------------
# forward pass and smoother
# ---------------------------------------------------------------------------------------------


def _step_model(s: Any, n: int) -> StepModel:
    if isinstance(s, StepModel):
        return s
    if isinstance(s, tuple | list) and len(s) in (2, 5):
        return StepModel(*s)
    raise ValueError(f"step {n}: expected a StepModel or a tuple (F, L, y, G, K) / (F, L), got {type(s).__name__}")


def forward_pass(
    x0: Any,
    info0: Any,
    steps: Iterable[StepModel | tuple] | Callable[[int, Gaussian], StepModel | tuple | None],
    variant: str = "f1",
    *,
    n_steps: int | None = None,
    reject_sigma: float | None = None,
    options: GaussNewtonOptions = GaussNewtonOptions(),  # noqa: B008 - frozen, immutable
) -> ForwardResult:
    """Run the filter (:func:`predict` then :func:`update_f1` or :func:`update_f2`) over the steps.

    Parameters
    ----------
    x0, info0 : array_like
        x̂_0 and P_0^{-1}, the estimate at t_0 (before the first step's data).
    steps : iterable or callable
        The step models n = 1 … N: an iterable of :class:`StepModel` or tuples (F, L, y, G, K)
        (or (F, L) for a step without data), or a callable ``steps(n, estimate) -> StepModel``
        called with the step index and the current :class:`Gaussian` x̂_{n-1} — for models built
        step by step — until it returns None or ``n_steps`` steps have run.
    variant : {"f1", "f2"}
    n_steps : int, optional
        Number of steps when ``steps`` is a callable.
    reject_sigma : float, optional
        k·σ rejection in every update (see :func:`update_f1`).
    options : GaussNewtonOptions

    Returns
    -------
    ForwardResult
        x'_n, P'_n^{-1}, A_n, x̂_n, P_n^{-1} for every step — all the smoother needs.
    """
    if variant not in ("f1", "f2"):
        raise ValueError(f"variant must be 'f1' or 'f2', got {variant!r}")
    initial = _prior(x0, info0, 0)
    current = initial
    if callable(steps):
        limit = np.iinfo(np.int64).max if n_steps is None else n_steps

        def generate():
            for n in range(1, limit + 1):
                s = steps(n, current)
                if s is None:
                    return
                yield s

        source = generate()
    else:
        source = iter(steps)
    updates = []
    for n, s in enumerate(source, start=1):
        sm = _step_model(s, n)
        label = n if sm.label is None else sm.label
        pred = predict(current, None, sm.F, sm.L, step=label)
        if variant == "f1":
            up = update_f1(pred, sm.y, sm.G, sm.K, reject_sigma=reject_sigma, options=options, step=label)
        else:
            up = update_f2(
                None, None, sm.y, sm.F, sm.G, sm.L, sm.K, prediction=pred, reject_sigma=reject_sigma, options=options, step=label
            )
        updates.append(up)
        current = up.state
    return ForwardResult(initial=initial, updates=tuple(updates))


def smooth(
    forward_steps: ForwardResult | Sequence[Update],
    F: Sequence[Model] | None = None,
    L: Sequence[Any] | None = None,
    *,
    options: GaussNewtonOptions = GaussNewtonOptions(),  # noqa: B008 - frozen, immutable
) -> Smoothed:
    """Nonlinear RTS smoother, backwards from x̃_N = x̂_N, Q_N = P_N.

    g(x_n) = (x_n − x̂_n)ᵀ P_n^{-1} (x_n − x̂_n) + [x̃_{n+1} − F_{n+1}(x_n)]ᵀ L_{n+1}^{-1} [x̃_{n+1} − F_{n+1}(x_n)],
    x̃_n = argmin g (Gauss–Newton from x̂_n),
    Q_n = P_n + P_n A_{n+1}ᵀ P'_{n+1}^{-1} (Q_{n+1} − P'_{n+1}) P'_{n+1}^{-1} A_{n+1} P_n,

    with A_{n+1} = ∂F_{n+1}(x̂_n)/∂x and P'_{n+1} of the forward prediction.

    Parameters
    ----------
    forward_steps : ForwardResult or sequence of Update
        The forward pass (each update holds its prediction and, through it, x̂_{n-1}).
    F, L : sequences, optional
        F_{n+1}, L_{n+1} for the updates in order (``F[k]`` is the model of ``forward_steps[k]``);
        default: those the forward pass used.
    options : GaussNewtonOptions

    Returns
    -------
    Smoothed
        x̃_n and Q_n for n = 0 … N.
    """
    updates = list(forward_steps.updates if isinstance(forward_steps, ForwardResult) else forward_steps)
    N = len(updates)
    if N == 0:
        raise ValueError("smooth needs at least one forward step")
    if F is not None and len(F) != N:
        raise ValueError(f"F must have one model per forward step ({N}), got {len(F)}")
    if L is not None and len(L) != N:
        raise ValueError(f"L must have one matrix per forward step ({N}), got {len(L)}")
    states = [updates[0].prediction.prior] + [u.state for u in updates]
    dim = states[0].dim
    xs = np.empty((N + 1, dim))
    Qs = np.empty((N + 1, dim, dim))
    iters = np.zeros(N + 1, dtype=int)
    conv = np.ones(N + 1, dtype=bool)
    costs = np.zeros(N + 1)
    # x̃_N = x̂_N,   Q_N = P_N
    xs[N] = states[N].x
    Qs[N] = states[N].covariance()
    for n in range(N - 1, -1, -1):
        pred = updates[n].prediction  # of step n+1: x'_{n+1}, P'_{n+1}^{-1}, A_{n+1} at x̂_n
        label = pred.step if pred.step is not None else n + 1
        Fn = pred.F if F is None else F[n]
        lnoise = _Noise.of(pred.L if L is None else L[n], dim, "L_{n+1} (process-noise covariance)", label)
        est = states[n]
        x_next = xs[n + 1]

        def residual(x, Fn=Fn, lnoise=lnoise, x_next=x_next, label=label):
            fx, A = _call_model(Fn, x, dim, "F_{n+1}", label)
            return lnoise.whiten(x_next - fx), lnoise.whiten(A), None

        # x̃_n = argmin g, Gauss–Newton from x̂_n
        gn = gauss_newton(residual, est.x, est.x, est.info, options, name="g (smoother)", step=label)
        xs[n], iters[n], conv[n], costs[n] = gn.x, gn.iterations, gn.converged, gn.cost
        # Q_n = P_n + P_n A_{n+1}ᵀ P'_{n+1}^{-1} (Q_{n+1} − P'_{n+1}) P'_{n+1}^{-1} A_{n+1} P_n = P_n + J (Q_{n+1} − P'_{n+1}) Jᵀ,
        #   J = P_n A_{n+1}ᵀ P'_{n+1}^{-1}
        P = est.covariance()
        J = (pred.info @ pred.A @ P).T
        Q = _sym(P + J @ (Qs[n + 1] - pred.state.covariance()) @ J.T)
        _chol(Q, "Q_n (smoothed covariance)", label)
        Qs[n] = Q
    return Smoothed(x=xs, cov=Qs, iterations=iters, converged=conv, cost=costs)
