"""Compiled DOP853 (Dormand–Prince 8(5,3)) for the attitude equations and their variational
equations, with 7th-order dense output (METHODS.md §1a, "Integration"; issue 15).

scipy's ``solve_ivp(method="DOP853")`` spends ~85 µs of Python per step around a right-hand
side that, compiled, costs a few µs; here the whole stepping loop — stages, the environment
splines at every stage time, the variational equations, error control and the dense-output
coefficients — runs in one :func:`numba.njit` call.

The method and its control follow scipy's implementation (``scipy/integrate/_ivp/rk.py``, class
``DOP853``) so that both agree at the tolerance level with the same ``rtol``/``atol``:

* error norm: scipy's ``_estimate_error_norm`` (the 5th- and 3rd-order estimates combined as in
  Hairer's DOP853, RMS over the components, scale ``atol + rtol·max(|y|, |y_new|)``);
* step factor ``SAFETY · err^(−1/8)`` within [``MIN_FACTOR``, ``MAX_FACTOR``], no growth right
  after a rejection, the step clipped to ``max_step`` and to the end of the interval;
* initial step: scipy's ``select_initial_step`` (Hairer–Nørsett–Wanner II.4);
* dense output: the three extra stages and the seven coefficient rows of scipy's
  ``Dop853DenseOutput``, evaluated the same way;
* ``nfev`` counts as scipy's (1 + 1 for the initial step, 12 per attempted step, 3 per accepted step).

References
----------
E. Hairer, S. P. Nørsett, G. Wanner, *Solving Ordinary Differential Equations I: Nonstiff
Problems*, 2nd ed., Springer 1993, Sec. II.5 and II.6 (DOP853 and its dense output).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .constants import OMEGA_EARTH_VECTOR
from .dynamics import NORM_GAIN

__all__ = ["OK", "TOO_SMALL_STEP", "NFEV_CAP", "NON_FINITE", "DenseSolution", "integrate", "spline_arrays",
           "spline_eval", "rhs_flags"]

N_STAGES = 12  # stages of the 8th-order step (the 13th, f at the new point, is FSAL)
N_STAGES_EXTENDED = 16  # with the three extra stages of the dense output
N_DENSE = 7  # coefficient rows of the 7th-order interpolant
SAFETY = 0.9  # as scipy's rk.py
MIN_FACTOR = 0.2
MAX_FACTOR = 10.0
ERROR_EXPONENT = -1.0 / 8.0  # −1/(error-estimator order + 1)
#: Status codes of :func:`integrate`.
OK, TOO_SMALL_STEP, NFEV_CAP, NON_FINITE = 0, 1, 2, 3
_OMEGA_E = np.array(OMEGA_EARTH_VECTOR)  # Earth rate in Greenwich axes [rad/s]
_KAPPA = NORM_GAIN  # norm stabilisation gain κ [1/s]

# ---------------------------------------------------------------------------- Butcher tableau
# The DOP853 coefficients (Hairer–Nørsett–Wanner; Hairer's Fortran dop853.f) with the values as
# published in scipy's scipy/integrate/_ivp/dop853_coefficients.py (BSD licence); only the
# constants are taken, the integrator below is our own.
_C = np.array([0.0,
               0.526001519587677318785587544488e-01,
               0.789002279381515978178381316732e-01,
               0.118350341907227396726757197510,
               0.281649658092772603273242802490,
               0.333333333333333333333333333333,
               0.25,
               0.307692307692307692307692307692,
               0.651282051282051282051282051282,
               0.6,
               0.857142857142857142857142857142,
               1.0,
               1.0,
               0.1,
               0.2,
               0.777777777777777777777777777778])

_A = np.zeros((N_STAGES_EXTENDED, N_STAGES_EXTENDED))
_A[1, 0] = 5.26001519587677318785587544488e-2

_A[2, 0] = 1.97250569845378994544595329183e-2
_A[2, 1] = 5.91751709536136983633785987549e-2

_A[3, 0] = 2.95875854768068491816892993775e-2
_A[3, 2] = 8.87627564304205475450678981324e-2

_A[4, 0] = 2.41365134159266685502369798665e-1
_A[4, 2] = -8.84549479328286085344864962717e-1
_A[4, 3] = 9.24834003261792003115737966543e-1

_A[5, 0] = 3.7037037037037037037037037037e-2
_A[5, 3] = 1.70828608729473871279604482173e-1
_A[5, 4] = 1.25467687566822425016691814123e-1

_A[6, 0] = 3.7109375e-2
_A[6, 3] = 1.70252211019544039314978060272e-1
_A[6, 4] = 6.02165389804559606850219397283e-2
_A[6, 5] = -1.7578125e-2

_A[7, 0] = 3.70920001185047927108779319836e-2
_A[7, 3] = 1.70383925712239993810214054705e-1
_A[7, 4] = 1.07262030446373284651809199168e-1
_A[7, 5] = -1.53194377486244017527936158236e-2
_A[7, 6] = 8.27378916381402288758473766002e-3

_A[8, 0] = 6.24110958716075717114429577812e-1
_A[8, 3] = -3.36089262944694129406857109825
_A[8, 4] = -8.68219346841726006818189891453e-1
_A[8, 5] = 2.75920996994467083049415600797e1
_A[8, 6] = 2.01540675504778934086186788979e1
_A[8, 7] = -4.34898841810699588477366255144e1

_A[9, 0] = 4.77662536438264365890433908527e-1
_A[9, 3] = -2.48811461997166764192642586468
_A[9, 4] = -5.90290826836842996371446475743e-1
_A[9, 5] = 2.12300514481811942347288949897e1
_A[9, 6] = 1.52792336328824235832596922938e1
_A[9, 7] = -3.32882109689848629194453265587e1
_A[9, 8] = -2.03312017085086261358222928593e-2

_A[10, 0] = -9.3714243008598732571704021658e-1
_A[10, 3] = 5.18637242884406370830023853209
_A[10, 4] = 1.09143734899672957818500254654
_A[10, 5] = -8.14978701074692612513997267357
_A[10, 6] = -1.85200656599969598641566180701e1
_A[10, 7] = 2.27394870993505042818970056734e1
_A[10, 8] = 2.49360555267965238987089396762
_A[10, 9] = -3.0467644718982195003823669022

_A[11, 0] = 2.27331014751653820792359768449
_A[11, 3] = -1.05344954667372501984066689879e1
_A[11, 4] = -2.00087205822486249909675718444
_A[11, 5] = -1.79589318631187989172765950534e1
_A[11, 6] = 2.79488845294199600508499808837e1
_A[11, 7] = -2.85899827713502369474065508674
_A[11, 8] = -8.87285693353062954433549289258
_A[11, 9] = 1.23605671757943030647266201528e1
_A[11, 10] = 6.43392746015763530355970484046e-1

_A[12, 0] = 5.42937341165687622380535766363e-2
_A[12, 5] = 4.45031289275240888144113950566
_A[12, 6] = 1.89151789931450038304281599044
_A[12, 7] = -5.8012039600105847814672114227
_A[12, 8] = 3.1116436695781989440891606237e-1
_A[12, 9] = -1.52160949662516078556178806805e-1
_A[12, 10] = 2.01365400804030348374776537501e-1
_A[12, 11] = 4.47106157277725905176885569043e-2

_A[13, 0] = 5.61675022830479523392909219681e-2
_A[13, 6] = 2.53500210216624811088794765333e-1
_A[13, 7] = -2.46239037470802489917441475441e-1
_A[13, 8] = -1.24191423263816360469010140626e-1
_A[13, 9] = 1.5329179827876569731206322685e-1
_A[13, 10] = 8.20105229563468988491666602057e-3
_A[13, 11] = 7.56789766054569976138603589584e-3
_A[13, 12] = -8.298e-3

_A[14, 0] = 3.18346481635021405060768473261e-2
_A[14, 5] = 2.83009096723667755288322961402e-2
_A[14, 6] = 5.35419883074385676223797384372e-2
_A[14, 7] = -5.49237485713909884646569340306e-2
_A[14, 10] = -1.08347328697249322858509316994e-4
_A[14, 11] = 3.82571090835658412954920192323e-4
_A[14, 12] = -3.40465008687404560802977114492e-4
_A[14, 13] = 1.41312443674632500278074618366e-1

_A[15, 0] = -4.28896301583791923408573538692e-1
_A[15, 5] = -4.69762141536116384314449447206
_A[15, 6] = 7.68342119606259904184240953878
_A[15, 7] = 4.06898981839711007970213554331
_A[15, 8] = 3.56727187455281109270669543021e-1
_A[15, 12] = -1.39902416515901462129418009734e-3
_A[15, 13] = 2.9475147891527723389556272149
_A[15, 14] = -9.15095847217987001081870187138


#: weights of the 8th-order solution (row 12 of A: stage 12 is f at the new point)
_B = _A[N_STAGES, :N_STAGES].copy()
#: 3rd-order error weights (B − B̂₃) and 5th-order error weights, over the 13 stages
_E3 = np.zeros(N_STAGES + 1)
_E3[:-1] = _B
_E3[0] -= 0.244094488188976377952755905512
_E3[8] -= 0.733846688281611857341361741547
_E3[11] -= 0.220588235294117647058823529412e-1
_E5 = np.zeros(N_STAGES + 1)
_E5[0] = 0.1312004499419488073250102996e-1
_E5[5] = -0.1225156446376204440720569753e+1
_E5[6] = -0.4957589496572501915214079952
_E5[7] = 0.1664377182454986536961530415e+1
_E5[8] = -0.3503288487499736816886487290
_E5[9] = 0.3341791187130174790297318841
_E5[10] = 0.8192320648511571246570742613e-1
_E5[11] = -0.2235530786388629525884427845e-1

#: rows 3…6 of the dense-output coefficients (rows 0…2 follow from y, y_new, f, f_new)
_D = np.zeros((N_DENSE - 3, N_STAGES_EXTENDED))
_D[0, 0] = -0.84289382761090128651353491142e+1
_D[0, 5] = 0.56671495351937776962531783590
_D[0, 6] = -0.30689499459498916912797304727e+1
_D[0, 7] = 0.23846676565120698287728149680e+1
_D[0, 8] = 0.21170345824450282767155149946e+1
_D[0, 9] = -0.87139158377797299206789907490
_D[0, 10] = 0.22404374302607882758541771650e+1
_D[0, 11] = 0.63157877876946881815570249290
_D[0, 12] = -0.88990336451333310820698117400e-1
_D[0, 13] = 0.18148505520854727256656404962e+2
_D[0, 14] = -0.91946323924783554000451984436e+1
_D[0, 15] = -0.44360363875948939664310572000e+1

_D[1, 0] = 0.10427508642579134603413151009e+2
_D[1, 5] = 0.24228349177525818288430175319e+3
_D[1, 6] = 0.16520045171727028198505394887e+3
_D[1, 7] = -0.37454675472269020279518312152e+3
_D[1, 8] = -0.22113666853125306036270938578e+2
_D[1, 9] = 0.77334326684722638389603898808e+1
_D[1, 10] = -0.30674084731089398182061213626e+2
_D[1, 11] = -0.93321305264302278729567221706e+1
_D[1, 12] = 0.15697238121770843886131091075e+2
_D[1, 13] = -0.31139403219565177677282850411e+2
_D[1, 14] = -0.93529243588444783865713862664e+1
_D[1, 15] = 0.35816841486394083752465898540e+2

_D[2, 0] = 0.19985053242002433820987653617e+2
_D[2, 5] = -0.38703730874935176555105901742e+3
_D[2, 6] = -0.18917813819516756882830838328e+3
_D[2, 7] = 0.52780815920542364900561016686e+3
_D[2, 8] = -0.11573902539959630126141871134e+2
_D[2, 9] = 0.68812326946963000169666922661e+1
_D[2, 10] = -0.10006050966910838403183860980e+1
_D[2, 11] = 0.77771377980534432092869265740
_D[2, 12] = -0.27782057523535084065932004339e+1
_D[2, 13] = -0.60196695231264120758267380846e+2
_D[2, 14] = 0.84320405506677161018159903784e+2
_D[2, 15] = 0.11992291136182789328035130030e+2

_D[3, 0] = -0.25693933462703749003312586129e+2
_D[3, 5] = -0.15418974869023643374053993627e+3
_D[3, 6] = -0.23152937917604549567536039109e+3
_D[3, 7] = 0.35763911791061412378285349910e+3
_D[3, 8] = 0.93405324183624310003907691704e+2
_D[3, 9] = -0.37458323136451633156875139351e+2
_D[3, 10] = 0.10409964950896230045147246184e+3
_D[3, 11] = 0.29840293426660503123344363579e+2
_D[3, 12] = -0.43533456590011143754432175058e+2
_D[3, 13] = 0.96324553959188282948394950600e+2
_D[3, 14] = -0.39177261675615439165231486172e+2
_D[3, 15] = -0.14972683625798562581422125276e+3


# ---------------------------------------------------------------------------- environment splines
def spline_arrays(env):
    """(breakpoints x, coefficients c, has_density) of ``env``'s spline for the compiled evaluation,
    or ``None`` when ``env`` is not a :class:`recon.environment.Environment` over a piecewise
    polynomial that extrapolates (the caller then falls back to scipy's integrator)."""
    spl = getattr(env, "_spline", None)
    x, c = getattr(spl, "x", None), getattr(spl, "c", None)
    if x is None or c is None or getattr(spl, "extrapolate", None) is not True or np.ndim(c) != 3 or c.shape[2] < 10:
        return None
    return (np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(c, dtype=np.float64),
            bool(getattr(env, "has_density", False)))


@njit(cache=True)
def _spline_interval(x, t):
    """Index i of the piece with x[i] ≤ t < x[i+1], clipped to the first and last pieces
    (extrapolation) and t = x[-1] in the last: scipy's ``find_interval`` for PPoly."""
    nx = x.shape[0]
    if t >= x[nx - 1]:
        return nx - 2
    if t < x[0]:
        return 0
    lo, hi = 0, nx - 2
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if x[mid] <= t:
            lo = mid
        else:
            hi = mid - 1
    return lo


@njit(cache=True)
def spline_eval(t, x, c, out):
    """Fill ``out`` (c.shape[2],) with the piecewise polynomial (x, c) at t.

    The sum runs from the constant term upward with powers built by repeated multiplication,
    the order of scipy's ``evaluate_poly1``, so that the values are those of
    ``CubicSpline.__call__`` to the last bit (tested).
    """
    if t != t:  # NaN time: NaN values, as scipy
        out[:] = np.nan
        return
    i = _spline_interval(x, t)
    s = t - x[i]
    k = c.shape[0] - 1
    for j in range(out.shape[0]):
        res = 0.0
        z = 1.0
        for kp in range(k + 1):
            res = res + c[k - kp, i, j] * z
            if kp < k:
                z *= s
        out[j] = res


# ---------------------------------------------------------------------------- right-hand side
def rhs_flags(body, env_used, has_density):
    """int64 switches of the compiled right-hand side: (gravity gradient, aerodynamic, gyrostatic,
    magnetic, constant, environment used, density present), as :func:`recon.dynamics.rhs` sets them."""
    tq = body.torques
    needs_env = bool(env_used and (tq.gravity_gradient or tq.aerodynamic or tq.magnetic))
    return np.array([needs_env and tq.gravity_gradient, needs_env and tq.aerodynamic, bool(tq.gyrostatic),
                     needs_env and tq.magnetic, bool(tq.constant), needs_env, needs_env and has_density], dtype=np.int64)


@njit(cache=True)
def _to_body(q, u0, u1, u2, out):
    """out = R(q)ᵀ u, the quadratic formula of :func:`recon.dynamics.to_body` (q need not be unit)."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    d = q0 * q0 - (q1 * q1 + q2 * q2 + q3 * q3)
    qu = q1 * u0 + q2 * u1 + q3 * u2
    out[0] = d * u0 + 2.0 * qu * q1 - 2.0 * q0 * (q2 * u2 - q3 * u1)
    out[1] = d * u1 + 2.0 * qu * q2 - 2.0 * q0 * (q3 * u0 - q1 * u2)
    out[2] = d * u2 + 2.0 * qu * q3 - 2.0 * q0 * (q1 * u1 - q2 * u0)


@njit(cache=True)
def _to_body_jacobian(q, u0, u1, u2, j):
    """j (3×4) = ∂(R(q)ᵀ u)/∂q, as :func:`recon.dynamics.to_body_jacobian`."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    qu = q1 * u0 + q2 * u1 + q3 * u2
    j[0, 0] = 2.0 * q0 * u0 - 2.0 * (q2 * u2 - q3 * u1)
    j[1, 0] = 2.0 * q0 * u1 - 2.0 * (q3 * u0 - q1 * u2)
    j[2, 0] = 2.0 * q0 * u2 - 2.0 * (q1 * u1 - q2 * u0)
    # −2 u qvᵀ + 2 (qv·u) I + 2 qv uᵀ + 2 q0 [u]×
    j[0, 1] = 2.0 * qu
    j[0, 2] = -2.0 * u0 * q2 + 2.0 * q1 * u1 - 2.0 * q0 * u2
    j[0, 3] = -2.0 * u0 * q3 + 2.0 * q1 * u2 + 2.0 * q0 * u1
    j[1, 1] = -2.0 * u1 * q1 + 2.0 * q2 * u0 + 2.0 * q0 * u2
    j[1, 2] = 2.0 * qu
    j[1, 3] = -2.0 * u1 * q3 + 2.0 * q2 * u2 - 2.0 * q0 * u0
    j[2, 1] = -2.0 * u2 * q1 + 2.0 * q3 * u0 - 2.0 * q0 * u1
    j[2, 2] = -2.0 * u2 * q2 + 2.0 * q3 * u1 + 2.0 * q0 * u0
    j[2, 3] = 2.0 * qu


@njit(cache=True)
def _add_skew_times(m0, m1, m2, scale, j, acc):
    """acc (3×4) += scale · [m]× j."""
    for c in range(4):
        acc[0, c] += scale * (m1 * j[2, c] - m2 * j[1, c])
        acc[1, c] += scale * (m2 * j[0, c] - m0 * j[2, c])
        acc[2, c] += scale * (m0 * j[1, c] - m1 * j[0, c])


@njit(cache=True)
def _rhs_state(t, y, out, theta, inertia, gm, flags, sx, sc, ws, a, b, jacobian):
    """f(t, y; θ) into out[:7] and, with ``jacobian``, ∂f/∂y into ``a`` (7×7) and ∂f/∂θ into ``b``
    (7×12): the model of :func:`recon.dynamics._rhs_core` (tested equal to rounding), written
    without temporaries because it runs 15 times a step. ``ws`` (≥ 40) is scratch."""
    env = ws[0:10]
    rb, vb, bb, wb = ws[10:13], ws[13:16], ws[16:19], ws[19:22]
    rg = vg = bg = ws[22:25]
    rho = 0.0
    if flags[5] != 0:
        spline_eval(t, sx, sc, env)
        rg, vg, bg = env[0:3], env[3:6], env[7:10]
        rho = np.exp(env[6]) if flags[6] != 0 else 0.0 * env[6]
    gg, aero, gyro, mag, const = flags[0] != 0, flags[1] != 0, flags[2] != 0, flags[3] != 0, flags[4] != 0
    q = y[0:4]
    w0, w1, w2 = y[4], y[5], y[6]
    i0, i1, i2 = inertia[0], inertia[1], inertia[2]
    if const:
        m_0, m_1, m_2 = theta[9], theta[10], theta[11]
    else:
        m_0 = m_1 = m_2 = 0.0
    if jacobian:
        jq = ws[25:37].reshape((3, 4))  # ∂(R(q)ᵀ u)/∂q of the current u
        dm = a[4:7, 0:4]  # ∂M/∂q accumulates here, divided by I at the end
        dm[:, :] = 0.0
        b[:, :] = 0.0
    if gg:
        _to_body(q, rg[0], rg[1], rg[2], rb)
        rn = np.sqrt(rg[0] * rg[0] + rg[1] * rg[1] + rg[2] * rg[2])
        c = 3.0 * gm / rn**5
        ir0, ir1, ir2 = i0 * rb[0], i1 * rb[1], i2 * rb[2]
        m_0 += c * (rb[1] * ir2 - rb[2] * ir1)
        m_1 += c * (rb[2] * ir0 - rb[0] * ir2)
        m_2 += c * (rb[0] * ir1 - rb[1] * ir0)
        if jacobian:
            # c ([r_b]× diag(I) − [I r_b]×) ∂r_b/∂q
            _to_body_jacobian(q, rg[0], rg[1], rg[2], jq)
            for col in range(4):
                j0, j1, j2 = jq[0, col], jq[1, col], jq[2, col]
                dm[0, col] += c * ((rb[1] * i2 * j2 - rb[2] * i1 * j1) - (ir1 * j2 - ir2 * j1))
                dm[1, col] += c * ((rb[2] * i0 * j0 - rb[0] * i2 * j2) - (ir2 * j0 - ir0 * j2))
                dm[2, col] += c * ((rb[0] * i1 * j1 - rb[1] * i0 * j0) - (ir0 * j1 - ir1 * j0))
    if aero:
        _to_body(q, vg[0], vg[1], vg[2], vb)
        s = rho * np.sqrt(vg[0] * vg[0] + vg[1] * vg[1] + vg[2] * vg[2])
        p0, p1, p2 = theta[0], theta[1], theta[2]
        m_0 += s * (vb[1] * p2 - vb[2] * p1)
        m_1 += s * (vb[2] * p0 - vb[0] * p2)
        m_2 += s * (vb[0] * p1 - vb[1] * p0)
        if jacobian:
            _to_body_jacobian(q, vg[0], vg[1], vg[2], jq)
            _add_skew_times(p0, p1, p2, -s, jq, dm)
            # ∂M/∂p = s [v_b]×
            b[4, 1], b[4, 2] = -s * vb[2], s * vb[1]
            b[5, 0], b[5, 2] = s * vb[2], -s * vb[0]
            b[6, 0], b[6, 1] = -s * vb[1], s * vb[0]
    if mag:
        bt0, bt1, bt2 = bg[0] * 1e-9, bg[1] * 1e-9, bg[2] * 1e-9
        _to_body(q, bt0, bt1, bt2, bb)
        d0, d1, d2 = theta[6], theta[7], theta[8]
        m_0 += d1 * bb[2] - d2 * bb[1]
        m_1 += d2 * bb[0] - d0 * bb[2]
        m_2 += d0 * bb[1] - d1 * bb[0]
        if jacobian:
            _to_body_jacobian(q, bt0, bt1, bt2, jq)
            _add_skew_times(d0, d1, d2, 1.0, jq, dm)
            # ∂M/∂m = −[b_b]×
            b[4, 7], b[4, 8] = bb[2], -bb[1]
            b[5, 6], b[5, 8] = -bb[2], bb[0]
            b[6, 6], b[6, 7] = bb[1], -bb[0]
    k0, k1, k2 = (theta[3], theta[4], theta[5]) if gyro else (0.0, 0.0, 0.0)
    h0, h1, h2 = i0 * w0 + k0, i1 * w1 + k1, i2 * w2 + k2  # I ω + k
    out[4] = (m_0 - (w1 * h2 - w2 * h1)) / i0
    out[5] = (m_1 - (w2 * h0 - w0 * h2)) / i1
    out[6] = (m_2 - (w0 * h1 - w1 * h0)) / i2
    _to_body(q, _OMEGA_E[0], _OMEGA_E[1], _OMEGA_E[2], wb)
    r0, r1, r2 = w0 - wb[0], w1 - wb[1], w2 - wb[2]  # ω relative to Greenwich
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    ne = 1.0 - (q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    # q̇ = ½ Ξ(q) ω_rel + κ (1 − |q|²) q
    out[0] = 0.5 * (-q1 * r0 - q2 * r1 - q3 * r2) + _KAPPA * ne * q0
    out[1] = 0.5 * (q0 * r0 - q3 * r1 + q2 * r2) + _KAPPA * ne * q1
    out[2] = 0.5 * (q3 * r0 + q0 * r1 - q1 * r2) + _KAPPA * ne * q2
    out[3] = 0.5 * (-q2 * r0 + q1 * r1 + q0 * r2) + _KAPPA * ne * q3
    if not jacobian:
        return
    # ∂q̇/∂q = ½ Ω(ω_rel) − ½ Ξ(q) ∂(R(q)ᵀ ω_E)/∂q + κ ((1 − |q|²) I − 2 q qᵀ)
    _to_body_jacobian(q, _OMEGA_E[0], _OMEGA_E[1], _OMEGA_E[2], jq)
    xm = ws[37:49].reshape((4, 3))
    xm[0, 0], xm[0, 1], xm[0, 2] = -q1, -q2, -q3
    xm[1, 0], xm[1, 1], xm[1, 2] = q0, -q3, q2
    xm[2, 0], xm[2, 1], xm[2, 2] = q3, q0, -q1
    xm[3, 0], xm[3, 1], xm[3, 2] = -q2, q1, q0
    om = ws[49:65].reshape((4, 4))
    om[0, 0], om[0, 1], om[0, 2], om[0, 3] = 0.0, -r0, -r1, -r2
    om[1, 0], om[1, 1], om[1, 2], om[1, 3] = r0, 0.0, r2, -r1
    om[2, 0], om[2, 1], om[2, 2], om[2, 3] = r1, -r2, 0.0, r0
    om[3, 0], om[3, 1], om[3, 2], om[3, 3] = r2, r1, -r0, 0.0
    for r in range(4):
        for c in range(4):
            xj = xm[r, 0] * jq[0, c] + xm[r, 1] * jq[1, c] + xm[r, 2] * jq[2, c]
            a[r, c] = 0.5 * om[r, c] - 0.5 * xj + _KAPPA * ((ne if r == c else 0.0) - 2.0 * q[r] * q[c])
        for c in range(3):
            a[r, 4 + c] = 0.5 * xm[r, c]
    # ∂ω̇/∂q = (∂M/∂q)/I;  ∂ω̇/∂ω = ([h]× − [ω]× I)/I
    for c in range(4):
        dm[0, c] /= i0
        dm[1, c] /= i1
        dm[2, c] /= i2
    a[4, 4], a[4, 5], a[4, 6] = 0.0, (w2 * i1 - h2) / i0, (-w1 * i2 + h1) / i0
    a[5, 4], a[5, 5], a[5, 6] = (-w2 * i0 + h2) / i1, 0.0, (w0 * i2 - h0) / i1
    a[6, 4], a[6, 5], a[6, 6] = (w1 * i0 - h1) / i2, (-w0 * i1 + h0) / i2, 0.0
    if const:
        b[4, 9], b[5, 10], b[6, 11] = 1.0, 1.0, 1.0
    for i in range(3):
        ii = inertia[i]
        for c in range(12):
            b[4 + i, c] /= ii
    if gyro:  # ∂ω̇/∂k = −[ω]× / I
        b[4, 3], b[4, 4], b[4, 5] = 0.0, w2 / i0, -w1 / i0
        b[5, 3], b[5, 4], b[5, 5] = -w2 / i1, 0.0, w0 / i1
        b[6, 3], b[6, 4], b[6, 5] = w1 / i2, -w0 / i2, 0.0


@njit(cache=True)
def _rhs(t, y, out, theta, inertia, gm, flags, sx, sc, ws, a, b, nc, th_cols, th_pos):
    """ẏ of (q, ω) and, when ``nc`` > 0, of the 7×nc sensitivity block S stored row-major after them:
    Ṡ = ∂f/∂y · S + [∂f/∂θ columns carried]."""
    _rhs_state(t, y, out, theta, inertia, gm, flags, sx, sc, ws, a, b, nc > 0)
    if nc == 0:
        return
    # row by row with the innermost loop over contiguous columns (vectorises)
    for i in range(7):
        row = out[7 + i * nc:7 + (i + 1) * nc]
        row[:] = 0.0
        for j in range(7):
            aij = a[i, j]
            src = y[7 + j * nc:7 + (j + 1) * nc]
            for k in range(nc):
                row[k] += aij * src[k]
    for m in range(th_pos.shape[0]):
        for i in range(7):
            out[7 + i * nc + th_pos[m]] += b[i, th_cols[m]]


@njit(cache=True)
def _rms_scaled(u, scale):
    acc = 0.0
    for i in range(u.shape[0]):
        acc += (u[i] / scale[i]) ** 2
    return np.sqrt(acc / u.shape[0])


@njit(cache=True)
def _stage_state(y, k, h, s, ys):
    """ys = y + h · Σ_{j<s} A[s, j] K[j] (scipy: ``y + np.dot(K[:s].T, a[:s]) * h``)."""
    n = y.shape[0]
    ys[:] = 0.0
    for j in range(s):  # stage-wise, contiguous over the components (vectorises); zeros of A skipped
        a = _A[s, j]
        if a != 0.0:
            kj = k[j]
            for i in range(n):
                ys[i] += kj[i] * a
    for i in range(n):
        ys[i] = y[i] + ys[i] * h


@njit(cache=True)
def _combine(k, w, m, out):
    """out = Σ_{j<m} w[j] K[j] (zero weights skipped), contiguous over the components."""
    out[:] = 0.0
    for j in range(m):
        c = w[j]
        if c != 0.0:
            kj = k[j]
            for i in range(out.shape[0]):
                out[i] += kj[i] * c


@njit(cache=True)
def _done(status, n_steps, ts, y_old, coeffs, nfev, t_at, w_at):
    """The result tuple of :func:`integrate`, trimmed to the steps taken."""
    return (status, n_steps, ts[:n_steps + 1].copy(), y_old[:n_steps].copy(), coeffs[:n_steps].copy(), nfev, t_at,
            w_at)


@njit(cache=True)
def _norm3(y):
    return np.sqrt(y[4] * y[4] + y[5] * y[5] + y[6] * y[6])


@njit(cache=True)
def _error_norm(k, y, y_new, atol, rtol, h_abs, err5, err3):
    """scipy's DOP853._estimate_error_norm: the 5th- and 3rd-order estimates combined (Hairer),
    RMS over the components, scale atol + rtol·max(|y|, |y_new|); 1 is the tolerance."""
    _combine(k, _E5, N_STAGES + 1, err5)
    _combine(k, _E3, N_STAGES + 1, err3)
    n = y.shape[0]
    e5 = 0.0
    e3 = 0.0
    for i in range(n):
        sc_i = atol[i] + max(abs(y[i]), abs(y_new[i])) * rtol
        e5 += (err5[i] / sc_i) ** 2
        e3 += (err3[i] / sc_i) ** 2
    if e5 == 0.0 and e3 == 0.0:
        return 0.0
    return h_abs * e5 / np.sqrt((e5 + 0.01 * e3) * n)


@njit(cache=True)
def _step_factor(err, rejected):
    """scipy's step-size factor after an error norm ``err``: the step is accepted when err < 1 (then
    at most 1 after a rejection in the same step), else shrunk, at least by MIN_FACTOR (also for a
    NaN error, as Python's max(0.2, nan) in scipy)."""
    if err < 1.0:
        factor = MAX_FACTOR if err == 0.0 else min(MAX_FACTOR, SAFETY * err**ERROR_EXPONENT)
        return min(1.0, factor) if rejected else factor
    factor = SAFETY * err**ERROR_EXPONENT
    if not factor > MIN_FACTOR:
        factor = MIN_FACTOR
    return factor


@njit(cache=True)
def _store_dense(n_steps, cap, ts, y_old, coeffs, y, y_new, k, h):
    """Step ``n_steps``'s dense-output coefficients (scipy's ``_dense_output_impl``: the first three
    rows from the ends, the rest from the extended stages), the per-step arrays grown geometrically
    when full. Returns (ts, y_old, coeffs, cap, whether the coefficients are finite)."""
    n = y.shape[0]
    if n_steps == cap:
        cap *= 2
        ts2 = np.empty(cap + 1)
        ts2[:n_steps + 1] = ts[:n_steps + 1]
        y2 = np.empty((cap, n))
        y2[:n_steps] = y_old[:n_steps]
        c2 = np.empty((cap, N_DENSE, n))
        c2[:n_steps] = coeffs[:n_steps]
        ts, y_old, coeffs = ts2, y2, c2
    cf = coeffs[n_steps]
    for i in range(n):
        dy = y_new[i] - y[i]
        f_old = k[0, i]
        cf[0, i] = dy
        cf[1, i] = h * f_old - dy
        cf[2, i] = 2.0 * dy - h * (k[N_STAGES, i] + f_old)
        y_old[n_steps, i] = y[i]
    for r in range(N_DENSE - 3):
        row = cf[3 + r]
        _combine(k, _D[r], N_STAGES_EXTENDED, row)
        for i in range(n):
            row[i] *= h
    return ts, y_old, coeffs, cap, np.all(np.isfinite(cf))


@njit(cache=True)
def integrate(t0, t1, y0, rtol, atol, max_step, max_nfev, theta, inertia, gm, flags, sx, sc, nc, th_cols, th_pos):
    """DOP853 from (t0, y0) to t1 (either direction), all compiled.

    Parameters
    ----------
    t0, t1 : float
        Interval (t1 ≠ t0).
    y0 : ndarray, shape (7 + 7 nc,)
        (q, ω) and, row-major, the 7×nc sensitivity block.
    rtol : float
    atol : ndarray, shape (n,)
        Tolerances with scipy's meaning: local error ≤ atol + rtol·|y| per component (RMS norm).
    max_step : float
        Largest step [s] (``np.inf``: none).
    max_nfev : int
        Stop with status ``NFEV_CAP`` before the right-hand side is evaluated more often.
    theta, inertia, gm, flags
        Model of :func:`recon.dynamics._rhs_core`; ``flags`` from :func:`rhs_flags`.
    sx, sc : ndarray
        Environment spline (:func:`spline_arrays`; dummies when ``flags[5]`` is 0).
    nc : int
        Sensitivity columns carried (0: state only).
    th_cols, th_pos : ndarray of int64
        For each carried θ column: its index into ∂f/∂θ and its position among the nc columns.

    Returns
    -------
    status : int
        ``OK``, ``TOO_SMALL_STEP`` (scipy's failure), ``NFEV_CAP`` or ``NON_FINITE`` (a non-finite
        derivative at the start, step-size control driven to the minimum by NaN error estimates, or
        non-finite dense-output coefficients).
    n_steps : int
        Accepted steps.
    ts : ndarray, shape (n_steps + 1,)
        Step boundaries, in integration order.
    y_old : ndarray, shape (n_steps, n)
        State at the start of each step.
    coeffs : ndarray, shape (n_steps, 7, n)
        Dense-output coefficients of each step (scipy's ``Dop853DenseOutput.F``).
    nfev : int
        Right-hand-side evaluations.
    t_at, w_at : float
        Where it stopped (last accepted time, or the time of the refused evaluation) and |ω| there.
    """
    n = y0.shape[0]
    direction = 1.0 if t1 > t0 else -1.0
    ws = np.zeros(max(65, sc.shape[2]))
    am = np.zeros((7, 7))
    bm = np.zeros((7, 12))
    k = np.empty((N_STAGES_EXTENDED, n))
    ys = np.empty(n)
    y_new = np.empty(n)
    err5 = np.empty(n)
    err3 = np.empty(n)
    scale = np.empty(n)
    cap = 64
    ts = np.empty(cap + 1)
    y_old = np.empty((cap, n))
    coeffs = np.empty((cap, N_DENSE, n))
    t = t0
    y = y0.copy()
    f = np.empty(n)
    ts[0] = t0
    n_steps = 0
    nfev = 1
    if nfev > max_nfev:
        return _done(NFEV_CAP, 0, ts, y_old, coeffs, nfev, t, _norm3(y))
    _rhs(t, y, f, theta, inertia, gm, flags, sx, sc, ws, am, bm, nc, th_cols, th_pos)
    if not np.all(np.isfinite(f)):  # scipy would go on with a NaN step until the nfev cap
        return _done(NON_FINITE, 0, ts, y_old, coeffs, nfev, t, _norm3(y))

    # initial step: scipy's select_initial_step (Hairer–Nørsett–Wanner II.4)
    interval = abs(t1 - t0)
    for i in range(n):
        scale[i] = atol[i] + abs(y[i]) * rtol
    d0 = _rms_scaled(y, scale)
    d1 = _rms_scaled(f, scale)
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    h0 = min(h0, interval)
    for i in range(n):
        ys[i] = y[i] + h0 * direction * f[i]
    nfev += 1
    if nfev > max_nfev:
        return _done(NFEV_CAP, 0, ts, y_old, coeffs, nfev, t + h0 * direction, _norm3(ys))
    _rhs(t + h0 * direction, ys, k[1], theta, inertia, gm, flags, sx, sc, ws, am, bm, nc, th_cols, th_pos)
    for i in range(n):
        scale[i] = (k[1, i] - f[i]) / scale[i]  # reuse: (f1 − f0)/scale
    d2 = np.sqrt(np.sum(scale * scale) / n) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** (1.0 / 8.0)
    h_abs = min(100.0 * h0, h1, interval, max_step)

    while True:
        min_step = 10.0 * abs(np.nextafter(t, direction * np.inf) - t)
        if h_abs > max_step:
            h_abs = max_step
        elif h_abs < min_step:
            h_abs = min_step
        rejected = False
        err_nan = False
        while True:
            if h_abs != h_abs:  # NaN step (non-finite initial-step estimate)
                return _done(NON_FINITE, n_steps, ts, y_old, coeffs, nfev, t, _norm3(y))
            if h_abs < min_step:  # step control gave up; say why when NaN errors drove it there
                return _done(NON_FINITE if err_nan else TOO_SMALL_STEP, n_steps, ts, y_old, coeffs, nfev, t, _norm3(y))
            h = h_abs * direction
            t_new = t + h
            if direction * (t_new - t1) > 0:
                t_new = t1
            h = t_new - t
            h_abs = abs(h)
            k[0] = f
            for s in range(1, N_STAGES):
                _stage_state(y, k, h, s, ys)
                nfev += 1
                if nfev > max_nfev:
                    return _done(NFEV_CAP, n_steps, ts, y_old, coeffs, nfev, t + _C[s] * h, _norm3(ys))
                _rhs(t + _C[s] * h, ys, k[s], theta, inertia, gm, flags, sx, sc, ws, am, bm, nc, th_cols, th_pos)
            _combine(k, _B, N_STAGES, y_new)
            for i in range(n):
                y_new[i] = y[i] + h * y_new[i]
            nfev += 1
            if nfev > max_nfev:
                return _done(NFEV_CAP, n_steps, ts, y_old, coeffs, nfev, t + h, _norm3(y_new))
            _rhs(t + h, y_new, k[N_STAGES], theta, inertia, gm, flags, sx, sc, ws, am, bm, nc, th_cols, th_pos)
            err = _error_norm(k, y, y_new, atol, rtol, h_abs, err5, err3)
            h_abs *= _step_factor(err, rejected)
            if err < 1.0:
                break
            err_nan = err != err  # a NaN error is a rejection too (its factor MIN_FACTOR)
            rejected = True

        # dense output: three more stages, then the coefficient rows (scipy's _dense_output_impl)
        for s in range(N_STAGES + 1, N_STAGES_EXTENDED):
            _stage_state(y, k, h, s, ys)
            nfev += 1
            if nfev > max_nfev:
                return _done(NFEV_CAP, n_steps, ts, y_old, coeffs, nfev, t + _C[s] * h, _norm3(ys))
            _rhs(t + _C[s] * h, ys, k[s], theta, inertia, gm, flags, sx, sc, ws, am, bm, nc, th_cols, th_pos)
        ts, y_old, coeffs, cap, finite = _store_dense(n_steps, cap, ts, y_old, coeffs, y, y_new, k, h)
        if not finite:  # cannot pass the error test with NaN, but the three dense stages are not tested
            return _done(NON_FINITE, n_steps, ts, y_old, coeffs, nfev, t, _norm3(y))
        n_steps += 1
        ts[n_steps] = t_new
        t = t_new
        y[:] = y_new
        f[:] = k[N_STAGES]
        if direction * (t - t1) >= 0:
            return _done(OK, n_steps, ts, y_old, coeffs, nfev, t, _norm3(y))


# ---------------------------------------------------------------------------- dense output
@njit(cache=True)
def _dense_eval(ts, y_old, coeffs, tq, lo, hi):
    """Components lo:hi of the dense solution at the times tq, shape (len(tq), hi − lo).

    The step is chosen as scipy's ``OdeSolution`` does (a time on a step boundary belongs to
    the earlier step; outside the span the first or last step extrapolates), and the polynomial
    is evaluated in the same nested form as ``Dop853DenseOutput``.
    """
    n_seg = ts.shape[0] - 1
    ascending = ts[n_seg] >= ts[0]
    m = tq.shape[0]
    out = np.empty((m, hi - lo))
    for p in range(m):
        t = tq[p]
        # ind: elements of ts below t (ascending) or, descending, elements of ts ≤ t
        a, b = 0, n_seg + 1
        if ascending:
            while a < b:
                mid = (a + b) // 2
                if ts[mid] < t:
                    a = mid + 1
                else:
                    b = mid
            ind = a
        else:
            while a < b:
                mid = (a + b) // 2
                if ts[mid] > t:
                    a = mid + 1
                else:
                    b = mid
            ind = n_seg + 1 - a
        seg = min(max(ind - 1, 0), n_seg - 1)
        if not ascending:
            seg = n_seg - 1 - seg
        t_old = ts[seg]
        x = (t - t_old) / (ts[seg + 1] - t_old)
        for c in range(lo, hi):
            acc = 0.0
            for i in range(N_DENSE):
                acc += coeffs[seg, N_DENSE - 1 - i, c]
                acc *= x if i % 2 == 0 else 1.0 - x
            out[p, c - lo] = acc + y_old[seg, c]
    return out


class DenseSolution:
    """Piecewise 7th-order DOP853 interpolant over the accepted steps.

    Called as scipy's ``OdeSolution`` (``sol(t)`` → (n,) or (n, m); ``sol.ts`` the step
    boundaries), and with :meth:`at` for (..., components) directly.
    """

    def __init__(self, ts, y_old, coeffs):
        self.ts = ts
        self.y_old = y_old
        self.coeffs = coeffs
        self.n = y_old.shape[1]

    def at(self, t, lo=0, hi=None):
        """Components lo:hi at times t (any shape), shape t.shape + (hi − lo,)."""
        hi = self.n if hi is None else hi
        t = np.asarray(t, dtype=np.float64)
        out = _dense_eval(self.ts, self.y_old, self.coeffs, np.ascontiguousarray(t.reshape(-1)), int(lo), int(hi))
        return out.reshape(t.shape + (hi - lo,))

    def __call__(self, t):
        return np.moveaxis(self.at(t), -1, 0)
