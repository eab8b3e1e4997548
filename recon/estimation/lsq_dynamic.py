"""Batch least squares over intervals of magnetometer data with the full motion model — the
dissertation's "integral statistical method" (METHODS.md §1b, Φ (2)); method name ``lsq_dynamic``.

On an interval [t0, t1] the reconstruction is the solution of the motion equations of
:mod:`recon.dynamics` that minimises

    Φ = Σ_s Σ_i { Σ_n [h_si(n) − ĥ_si(t_n)]² − N_s Δ_si² } / σ_s²,   Δ_si = mean_n [h_si(n) − ĥ_si(t_n)]   (2)

with ĥ_s(t) = M_sᵀ G(t)ᵀ H(t) (:func:`recon.estimation.sensors.field_in_sensors`). The bias Δ of
every sensor axis is eliminated analytically, so Φ is a sum of squares of *centred* residuals.
With one sensor and σ = 1 this is exactly (2); several sensors enter with weights 1/σ_s².

Unknowns z = (δφ, ω0, θ_free) (layout: :data:`recon.integrate.Z_ATTITUDE`, ``Z_OMEGA``,
``Z_THETA``): δφ a body-frame rotation of the initial attitude about the current reference
quaternion (three independent parameters, so the norm holds exactly), ω0 the initial absolute
angular velocity and the torque parameters switched on in the parameter file. Model values and
their derivatives at *every* sample time come from the DOP853 dense output of the motion
equations and their variational equations (:mod:`recon.integrate`).

Search, needing no knowledge of the motion (:func:`global_first_stage`): the kinematic
candidates of :mod:`recon.estimation.first_stage`, each grown with the full dynamics on windows
that double in length up to the interval; then Levenberg–Marquardt and Gauss–Newton on the whole
interval with k·σ rejection (:mod:`recon.estimation.engine`). Along a chain of overlapping
intervals (:func:`reconstruct`) each interval starts from the previous solution, evaluated at the
new start, and falls back to the global stage when that fit is not ``ok``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import dynamics
from .. import quaternion as quat
from ..integrate import Z_ATTITUDE, Z_NAMES, Z_OMEGA, Z_THETA, Z_UNITS, integrate_attitude
from .chain import Chain, blended_state, interval_bounds, owners
from .engine import Evaluation, IntervalFit, consider_covariance, fit_with_rejection, refine, with_overrides
from .first_stage import distinct_candidates, kinematic_candidates, screen_magnitudes
from .products import attitude_series, interval_series, interval_tables, sample_residuals, sensor_mountings
from .progress import Progress
from .sensors import Measurements, SensorModel, centred_residuals, field_in_sensors
from .status import Status

__all__ = ["METHOD", "DynamicModel", "InitialState", "DynamicProblem", "fit_interval", "global_first_stage",
           "screened_first_stage", "reconstruct",
           "product", "model_field"]

METHOD = "lsq_dynamic"


@dataclass(frozen=True)
class DynamicModel:
    """What the estimator knows of the satellite: the rigid body, the magnetometers, the initial
    guesses of the torque parameters θ_p (also the centre of their prior), which components of z
    are estimated, and the prior's 1-σ σ_θ (``inf``: no prior on that component)."""

    body: dynamics.RigidBody
    sensors: SensorModel
    theta_prior: np.ndarray  # (12,)
    free: np.ndarray  # (18,) bool
    theta_sigma: np.ndarray = None  # (12,); None: no prior at all

    @classmethod
    def from_params(cls, params, sensors=None) -> DynamicModel:
        """From a parameter file (path, dict or SatelliteParams); ``sensors`` defaults to ``use: true``."""
        from ..params import load_params

        params = load_params(params)
        free = np.concatenate([np.ones(6, bool), np.asarray(params.theta_estimated(), bool)])
        return cls(dynamics.RigidBody(params.inertia()), SensorModel.from_params(params, sensors),
                   np.asarray(params.theta_prior(), float), free, np.asarray(params.theta_prior_sigma(), float))

    def prior_rows(self, theta, free):
        """The prior's pseudo-residuals (θ_j − θ_p,j)/σ_θ,j of the free θ with a finite σ, and
        their Jacobian over the free z (the second sum of Φ (2′), docs/METHODS.md)."""
        n_free = int(np.sum(free))
        if self.theta_sigma is None:
            return np.zeros(0), np.zeros((0, n_free))
        sig = np.asarray(self.theta_sigma, float)
        use = free[Z_THETA] & np.isfinite(sig)
        r = (np.asarray(theta, float) - self.theta_prior)[use] / sig[use]
        col = np.cumsum(free) - 1  # column of each z component among the free ones
        jac = np.zeros((int(use.sum()), n_free))
        jac[np.arange(len(r)), col[Z_THETA][use]] = 1.0 / sig[use]
        return r, jac


@dataclass(frozen=True)
class InitialState:
    """A point of the search: attitude q0 and absolute rate ω0 [rad/s] at t0, torque parameters θ."""

    t0: float
    q0: np.ndarray
    w0: np.ndarray
    theta: np.ndarray

    def updated(self, dz_full) -> InitialState:
        """Multiplicative attitude update q_ref ⊗ exp(δφ/2), additive for the rest."""
        q = quat.normalize(quat.multiply(self.q0, quat.from_rotation_vector(dz_full[Z_ATTITUDE])))
        return InitialState(self.t0, q, self.w0 + dz_full[Z_OMEGA], self.theta + dz_full[Z_THETA])

    def z(self) -> np.ndarray:
        """z at the solution (δφ = 0 about q0)."""
        return np.concatenate([np.zeros(3), self.w0, self.theta])


def model_field(model: DynamicModel, solution, env, t_s, jacobian=False):
    """ĥ (n, s, 3) [nT] in each sensor's frame at t_s; with ``jacobian`` also ∂ĥ/∂z (n, s, 3, 18)
    (the chain rule ∂ĥ/∂q · ∂q/∂z through the variational equations)."""
    q, _ = solution.state(t_s)
    b_g = env.at(t_s)[3]
    if not jacobian:
        return field_in_sensors(model.sensors, q, b_g)
    h, dh_dq = field_in_sensors(model.sensors, q, b_g, jacobian=True)
    return h, np.einsum("nsik,nkz->nsiz", dh_dq, solution.sensitivity(t_s)[:, 0:4, :])


@dataclass
class DynamicProblem:
    """Φ (2) on [t0, t1] for the :mod:`recon.estimation.engine`."""

    model: DynamicModel
    env: object
    t0: float
    t1: float
    rtol: float = 1e-10

    @property
    def interval(self):
        return self.t0, self.t1

    def evaluate(self, point: InitialState, meas: Measurements, free, jacobian=True) -> Evaluation:
        sol = integrate_attitude(self.model.body, self.env, point.t0, point.q0, point.w0, point.theta, self.t1,
                                 sensitivities=jacobian, rtol=self.rtol, columns=free)
        out = model_field(self.model, sol, self.env, meas.t_s, jacobian=jacobian)
        h, jac = out if jacobian else (out, None)
        r, jr, bias, res, valid = centred_residuals(self.model.sensors, meas, h, jac, free)
        # the prior on θ keeps Φ bounded along the directions an interval cannot determine (the
        # torque parameters on intervals shorter than an orbit); on long intervals the data dominate
        r_p, j_p = self.model.prior_rows(point.theta, free)
        if len(r_p):
            r = np.concatenate([r, r_p])
            jr = None if jr is None else np.vstack([jr, j_p])
        return Evaluation(r, jr, bias, res, valid, sol, len(r_p))

    def step(self, point: InitialState, dz_full) -> InitialState:
        return point.updated(dz_full)


def fit_interval(model: DynamicModel, env, meas: Measurements, guess: InitialState, t1, settings=None, lm=True) -> IntervalFit:
    """One interval from ``guess``: LM → GN with k·σ rejection and the verdict (engine)."""
    settings = settings or _default_settings()
    problem = DynamicProblem(model, env, guess.t0, t1, settings.rtol)
    return with_mounting_consider(problem, meas, fit_with_rejection(problem, meas, guess, settings, model.free, lm=lm))


def with_mounting_consider(problem: DynamicProblem, meas: Measurements, fit: IntervalFit) -> IntervalFit:
    """The fit with the magnetometers' mounting errors δ_s (``mounting_sigma_deg``) as consider
    parameters in its covariance: P_z = σ̂² (JᵀJ)⁻¹ + G P_δ Gᵀ, G = ∂ẑ/∂δ (docs/METHODS.md §1b).

    A mounting error leaves the residuals at the noise level (it rotates each sensor by hundredths
    of a degree) but turns the fitted body frame by about the sensors' mean δ, and its rate by
    δ × ω: without it the formal σ of the attitude and ω are 2–3 times smaller than the errors on
    a simulated flight with 0.01–0.06° mountings. Uses the fit's own solution and its samples
    kept, and keeps the gain G_δ (``fit.mounting_gain``); a fit without a covariance, or sensors
    without a mounting σ, are returned as they are.
    """
    sensors = problem.model.sensors
    if fit.covariance is None or fit.solution is None or not sensors.has_mounting_error:
        return fit
    kept = meas.with_rejected(fit.rejected)
    h, jac = model_field(problem.model, fit.solution, problem.env, kept.t_s, jacobian=True)
    jac = np.concatenate([jac, sensors.mounting_jacobian(h)], axis=-1)
    full_free = np.concatenate([fit.free, np.ones(jac.shape[-1] - len(fit.free), bool)])
    _, jr, _, _, _ = centred_residuals(sensors, kept, h, jac, full_free)
    nf = int(fit.free.sum())
    j_z = jr[:, :nf]
    _, j_p = problem.model.prior_rows(fit.point.theta, fit.free)
    add, fit.mounting_gain = consider_covariance(j_z.T @ j_z + j_p.T @ j_p, j_z, jr[:, nf:], sensors.mounting_covariance())
    fit.covariance = fit.covariance + add
    return fit


def _default_settings():
    from ..params import LsqSettings

    return LsqSettings()


def _as_state(model, cand) -> InitialState:
    return InitialState(cand.t0, cand.q0, cand.w0, model.theta_prior.copy())


def global_first_stage(model: DynamicModel, env, meas: Measurements, t0, t1, settings=None):
    """Global stage: kinematic candidates, each grown with the full dynamics on windows that
    double in length up to the interval end. Returns (best InitialState at t0 or None, message).

    A short first window can be ambiguous (the field turns little, and a uniform rotation about
    another axis fits as well), a long one violates the uniform-rotation model; the candidates
    of windows of 1, ½, 2 and 4 × ``first_window_s`` are tried in turn until one fits. The
    windows start at the first sample of the interval (a telemetry gap may open it) and, when
    none of those fits, at the first samples after one and two thirds of it; a solution found
    from a later start is propagated back to t0 with the motion equations.
    """
    settings = settings or _default_settings()
    has_data = meas.valid.any(axis=1)
    t_data = meas.t_s[has_data]
    if len(t_data) < 20:
        return None, "too few samples for the first guess"

    def field_greenwich(t_s):
        return env.at(t_s)[3]

    tried, best, best_rms = [], None, np.inf
    for frac in (0.0, 1.0 / 3.0, 2.0 / 3.0):
        i = np.searchsorted(t_data, t0 + frac * (t1 - t0))
        if i >= len(t_data) or t1 - t_data[i] < 0.3 * (t1 - t0):
            continue
        ts = float(t_data[i])
        for factor in (1.0, 0.5, 2.0, 4.0):
            window = factor * settings.first_window_s
            cands = distinct_candidates(kinematic_candidates(model.sensors, field_greenwich, meas, ts, window), tried)
            tried += cands
            guess, rms = _grow(model, env, meas, ts, t1, [_as_state(model, c) for c in cands], window, settings)
            if guess is not None and rms < best_rms:
                best, best_rms = guess, rms
            if best_rms <= settings.bad_fit_factor:
                break
        if best_rms <= settings.bad_fit_factor:
            break
    if best is None:
        return None, f"no candidate of {len(tried)} fits the interval"
    if best.t0 > t0 + 1e-6:
        try:
            back = integrate_attitude(model.body, env, best.t0, best.q0, best.w0, best.theta, t0, sensitivities=False)
        except (RuntimeError, ValueError) as exc:
            return None, f"the solution from {best.t0 - t0:.0f} s could not be propagated back: {exc}"
        q, w = back.state(t0)
        best = InitialState(t0, quat.normalize(q), w, best.theta)
    return best, f"global stage: weighted RMS {best_rms:.2f} after growing"


def screened_first_stage(model: DynamicModel, env, meas: Measurements, t0, t1, settings=None):
    """:func:`global_first_stage` after the magnitude screen of the first stage
    (:func:`recon.estimation.first_stage.screen_magnitudes`): wild samples below the reader's
    non-physical cut would steer the search and its growing fits (no k·σ rejection there), so they
    are flagged as rejected first — in the returned measurements, for the fit that follows too.
    Returns (measurements, guess or None, message)."""
    meas, n_wild = screen_magnitudes(model.sensors, meas, np.linalg.norm(env.at(meas.t_s)[3], axis=1))
    guess, msg = global_first_stage(model, env, meas, t0, t1, settings)
    if n_wild.any():
        msg = ("magnitude screen rejected " + ", ".join(f"{s} {n}" for s, n in zip(model.sensors.sensors, n_wild, strict=True)
                                                        if n) + "; " + msg)
    return meas, guess, msg


def _grow(model, env, meas, t0, t1, starts, window_s, settings):
    quick = with_overrides(settings, lm_max_iter=15, gn_max_iter=2)
    theta_free = model.free.copy()
    kin_free = theta_free.copy()
    kin_free[Z_THETA] = False
    best, best_rms = None, np.inf
    for guess in starts:
        t_w = 2.0 * window_s
        ok = True
        while True:
            t_end = min(t0 + t_w, t1)
            sub = meas.window(t0, t_end)
            # torque parameters join once the window is long enough to feel them
            free = theta_free if (t_end - t0) >= 2400.0 else kin_free
            fit = refine(DynamicProblem(model, env, guess.t0, t_end, quick.rtol), sub, guess, quick, free)
            if fit.solution is None:
                ok = False
                break
            guess = fit.point
            rms = np.sqrt(fit.sigma2)
            if rms > 3.0 * settings.bad_fit_factor:  # lost: next candidate
                ok = False
                break
            if t_end >= t1:
                break
            t_w *= 2.0
        if ok and rms < best_rms:
            best, best_rms = guess, rms
            if rms <= settings.bad_fit_factor:
                break
    return best, best_rms


def reconstruct(telemetry, params=None, *, start=None, duration_s=None, sensors=None, interval_s=None, overlap_s=None,
                global_every_interval=False, settings=None, progress=None, pair_product=None, screen=True, client=None,
                out_dir=None, segment_intervals=None) -> Chain:
    """Batch least squares on a chain of overlapping intervals, in independent segments.

    The intervals are cut into segments of ``segment_intervals`` (:func:`.parallel.segment_ranges`);
    the first interval of a segment starts from the global first stage, each further one from its
    predecessor's solution (falling back to the global stage when that fit is not ``ok``). A
    segment is one task: on a dask cluster with ``client``, else in this process, one after the
    other — the same segments either way, so the result does not depend on the number of workers
    or on having any. Neighbouring segments join at their overlapping intervals like any two
    neighbours (the product's blend, :func:`recon.estimation.chain.blended_state`).

    Parameters
    ----------
    telemetry : Segment, path or xarray.Dataset
        A prepared :class:`~recon.estimation.segment.Segment`, or telemetry (with ``params``,
        ``start``, ``duration_s``, ``sensors``, ``pair_product`` and ``screen`` passed to
        :func:`~recon.estimation.segment.prepare`, which screens the sensors unless told which).
    interval_s, overlap_s : float, optional
        Interval length and overlap [s]; ``methods.lsq`` of the parameter file when None.
    global_every_interval : bool
        Solve every interval from the global stage alone (to measure how often it converges
        without help) instead of starting from the predecessor.
    progress : bool or callable, optional
        True: a progress bar (intervals done / total, failures so far, segments done); a callable
        receives ``(done, total, failed=…, fit=…, segments=…, reused=…)`` after each interval (with
        a client: after each segment, ``fit`` its last interval;
        :class:`~recon.estimation.progress.Progress`).
    client : distributed.Client, optional
        Run the segments as tasks on this cluster (:func:`recon.estimation.parallel.client`).
    out_dir : path, optional
        Keep every finished segment in ``<out_dir>/.partial/lsq_dynamic/`` as it completes and
        reuse those found there: a run interrupted and started again recomputes only the segments
        that had not finished, with the same result as an uninterrupted run. The key of a segment
        digests the telemetry (its SHA-256 and content), the parameters and settings, the sensors,
        the segment's interval bounds and the ``recon`` sources (:class:`.parallel.PartialStore`).
        None: nothing kept.
    segment_intervals : int, optional
        Intervals per segment; ``methods.lsq.segment_intervals`` when None.

    Returns
    -------
    Chain
        With ``segments`` ([(first, end), …] interval indices, end exclusive) and
        ``reused_segments`` (how many came from ``out_dir``).
    """
    from . import parallel
    from .segment import Segment, prepare

    seg = telemetry if isinstance(telemetry, Segment) else prepare(telemetry, params, start=start, duration_s=duration_s,
                                                                   sensors=sensors, pair_product=pair_product, screen=screen)
    lsq_cfg = seg.params.methods.lsq
    settings = settings or lsq_cfg
    interval_s = float(interval_s or lsq_cfg.interval_s)
    overlap_s = float(overlap_s if overlap_s is not None else lsq_cfg.overlap_s)
    segment_intervals = int(segment_intervals or lsq_cfg.segment_intervals)
    if seg.t_last - seg.t_first < 0.1 * interval_s:
        raise ValueError(f"the selected span ({seg.t_last - seg.t_first:.0f} s) is too short for intervals of {interval_s:.0f} s")
    model = DynamicModel.from_params(seg.params, seg.sensors.sensors)
    bounds = interval_bounds(seg.t_first, seg.t_last, interval_s, overlap_s)
    ranges = parallel.segment_ranges(len(bounds), segment_intervals)
    base = _run_digest(seg, settings, global_every_interval) if out_dir is not None else ""
    store = parallel.PartialStore(out_dir, METHOD) if out_dir is not None else None
    _prepare_orbit(seg.orbit, bounds, client=client, store=store, base=base, progress=progress is True)
    items = [(bounds[i:j], seg.meas.window(bounds[i][0], bounds[j - 1][1])) for i, j in ranges]
    keys = ["segment-" + parallel.digest(base, i, j, item[0], item[1].t_s, item[1].h_nT, item[1].rejected)
            for (i, j), item in zip(ranges, items, strict=True)]
    context = _SegmentContext(model, settings, seg.make_env, bool(global_every_interval))
    bar = Progress(progress, len(bounds), METHOD, "interval")
    tally = {"done": 0, "failed": 0, "segments": 0, "reused": 0}

    def postfix():
        return {"segments": f"{tally['segments']}/{len(ranges)}", "reused": tally["reused"]}

    def interval_done(fit):  # this process only: one update per interval
        tally["done"] += 1
        tally["failed"] += not fit.ok
        bar.update(tally["done"], len(bounds), failed=tally["failed"], fit=fit, postfix=postfix())

    def segment_done(k, result, reused):
        fits = result[0]
        tally["segments"] += 1
        tally["reused"] += reused
        if reused or client is not None:
            tally["done"] += len(fits)
            tally["failed"] += sum(not f.ok for f in fits)
        bar.update(tally["done"], len(bounds), failed=tally["failed"], fit=fits[-1], postfix=postfix())

    func = _fit_segment if client is not None else _SerialSegment(interval_done)
    try:
        results = parallel.run_segments(func, context, items, keys, client=client, on_done=segment_done, name=METHOD,
                                        store=store)
    finally:
        bar.close()
    fits = [f for res in results for f in res[0]]
    envs = [e for res in results for e in res[1]]
    failed = [f for f in fits if not f.ok]
    import logging

    log = logging.getLogger("recon")
    if tally["reused"]:
        log.info("%s: %d of %d segments reused from %s", METHOD, tally["reused"], len(ranges), store.folder)
    if failed:
        log.warning("%s: %d of %d intervals failed: %s", METHOD, len(failed), len(fits),
                    "; ".join(f"{f.t0:.0f}–{f.t1:.0f} s {f.status}: {f.message}" for f in failed[:10]))
    chain = Chain(seg, model, fits, bounds, envs, method=METHOD, builder=product)
    chain.segments = ranges
    chain.reused_segments = tally["reused"]
    return chain


@dataclass
class _SegmentContext:
    """What every segment task shares: the model, the engine's settings and the environment factory."""

    model: DynamicModel
    settings: object
    make_env: object
    global_every_interval: bool


class _SerialSegment:
    """:func:`_fit_segment` in this process, reporting each interval as it is done."""

    def __init__(self, report):
        self.report = report

    def __call__(self, ctx, item):
        return _fit_segment(ctx, item, report=self.report)


def _fit_segment(ctx: _SegmentContext, item, report=None):
    """One segment (a task): its chain of intervals, the first from the global stage. ``item`` is
    (interval bounds, the segment's samples). Returns (fits, environments), one of each per interval."""
    bounds, seg_meas = item
    model, settings = ctx.model, ctx.settings
    fits, envs = [], []
    prev = None
    for a, b in bounds:
        meas = seg_meas.window(a, b)
        env = ctx.make_env(a, b)
        envs.append(env)
        fit = None
        if prev is not None and prev.ok and not ctx.global_every_interval:
            q, w = prev.state(a)
            fit = fit_interval(model, env, meas, InitialState(a, quat.normalize(q), w, prev.point.theta.copy()), b, settings)
        if fit is None or not fit.ok:
            fit = _from_global_stage(model, env, meas, a, b, settings)
        fits.append(fit)
        prev = fit
        if report is not None:
            report(fit)
    return fits, envs


def _from_global_stage(model, env, meas, a, b, settings):
    """An interval fitted from the global first stage (or the reason it could not be)."""
    if meas.n_usable_times() < settings.min_samples:
        fit = IntervalFit(t0=a, t1=b, status=Status.TOO_FEW_SAMPLES, free=model.free.copy(),
                          message="too few samples for the interval")
    else:
        meas, guess, msg = screened_first_stage(model, env, meas, a, b, settings)  # magnitude screen first
        if guess is None:
            fit = IntervalFit(t0=a, t1=b, status=Status.NOT_CONVERGED, free=model.free.copy(), message=msg)
        else:
            fit = fit_interval(model, env, meas, guess, b, settings)
            fit.message = (fit.message + "; " if fit.message else "") + msg
    fit.global_stage = True
    return fit


#: Margin [s] of the orbit prepared around each interval: more than the environments' own (60 s).
ORBIT_MARGIN_S = 120.0


def _orbit_plan(orbit, bounds, margin_s=ORBIT_MARGIN_S):
    """The span each set of a propagated TLE sequence must cover for the environments of ``bounds``:
    {set index: (lo, hi)} [s], empty for any other orbit. An interval that one set's validity
    holds sees that set's arc (:meth:`recon.orbit.TLESequence.arc`); a longer one sees the
    sequence, each time from its nearest set."""
    from ..orbit import TLESequence

    if not isinstance(orbit, TLESequence) or orbit.model == "sgp4":
        return {}
    limit = orbit.max_distance_days * 86400.0
    plan = {}

    def need(k, lo, hi):
        e = float(orbit.tle_t_s[k])
        lo, hi = max(lo, e - limit), min(hi, e + limit)
        old = plan.get(k, (lo, hi))
        plan[k] = (min(old[0], lo), max(old[1], hi))

    for a, b in bounds:
        k = int(orbit.nearest(0.5 * (a + b)))
        e = float(orbit.tle_t_s[k])
        if a >= e - limit - 1e-6 and b <= e + limit + 1e-6:
            need(k, a - margin_s, b + margin_s)
            continue
        t = np.arange(a - margin_s, b + margin_s + 10.0, 10.0)
        ks = orbit.nearest(t)
        for j in np.unique(ks):
            need(int(j), float(t[ks == j].min()) - 10.0, float(t[ks == j].max()) + 10.0)
    return plan


def _orbit_arc(orbit, item):
    """One set's arc (a task): its state fitted to its SGP4 positions, if the sequence does, and
    propagated over the planned (lo, hi) in one go — the same pieces wherever it is computed."""
    k, lo, hi = item
    arc = orbit._set_orbit(k)
    arc.cover(lo, hi)
    return arc


def _prepare_orbit(orbit, bounds, *, client=None, store=None, base="", progress=False):
    """Fit and propagate, before the intervals, every TLE arc they will use — as tasks with a
    ``client`` (the fits of the sets are most of a TLE flight's cost), kept in ``store``.

    A TLE sequence builds and extends its arcs on demand, and an arc's pieces (hence its values,
    at the 1e-12 level) depend on the order of the requests; segments fitted in any order on any
    worker must all read the same arcs, so each is computed here over its whole planned span in
    one go (:func:`_orbit_plan`) and installed in ``orbit``, whose copies the tasks then only read.
    """
    import copy

    from . import parallel

    plan = _orbit_plan(orbit, bounds)
    todo = [(k, lo, hi) for k, (lo, hi) in sorted(plan.items())
            if getattr(orbit._arcs.get(k), "_recon_plan", None) != (lo, hi)]  # not already installed for this plan
    if not todo:
        return
    bare = copy.copy(orbit)  # the sets and models, none of the arcs already built: what the tasks need
    bare._arcs = {}
    bar = Progress(progress, len(todo), f"{METHOD} orbit", "TLE set")
    done = []

    def arc_done(i, arc, reused):
        done.append(i)
        bar.update(len(done), len(todo))

    try:
        keys = ["orbit-" + parallel.digest(base, "orbit", k, lo, hi) for k, lo, hi in todo]
        arcs = parallel.run_segments(_orbit_arc, bare, todo, keys, client=client, store=store, on_done=arc_done,
                                     name=f"{METHOD}-orbit")
    finally:
        bar.close()
    for (k, lo, hi), arc in zip(todo, arcs, strict=True):
        arc._recon_plan = (lo, hi)
        orbit._arcs[k] = arc


def _run_digest(seg, settings, global_every_interval):
    """What every segment's result depends on besides its bounds and samples: the code, the telemetry
    (SHA-256 of its file and its content — the orbit comes from it), the epoch, the parameters,
    the settings and the sensors."""
    from . import parallel

    if hasattr(settings, "model_dump"):
        settings = settings.model_dump()
    else:  # any object with the attributes of methods.lsq
        from ..params import LsqSettings

        settings = {k: getattr(settings, k) for k in LsqSettings.model_fields if hasattr(settings, k)}
    return parallel.digest(METHOD, parallel.CACHE_VERSION, parallel.code_digest(),
                           str(seg.telemetry.attrs.get("input_sha256", "")), parallel.dataset_digest(seg.telemetry),
                           str(seg.epoch), seg.params.to_dict(), settings, list(seg.sensors.sensors),
                           bool(global_every_interval), seg.orbit_source)


def omega_dot(model: DynamicModel, fit, env, t_s):
    """ω̇ [rad/s²] of an interval's solution at t_s, from the motion equations with its θ."""
    q, w = fit.state(t_s)
    theta = fit.point.theta
    return np.array([dynamics.rhs(t, np.concatenate([qi, wi]), theta, model.body, env)[4:7]
                     for t, qi, wi in zip(np.atleast_1d(t_s), np.atleast_2d(q), np.atleast_2d(w), strict=True)])


def omega_dot_and_sigma(model: DynamicModel, fit, env, t_s, drag_relative_sigma=0.0):
    """ω̇ [rad/s²] of an interval's solution at t_s and its 1-σ (n, 3): the fit's covariance P_z
    through the motion equations, ∂ω̇/∂z = ∂f_ω/∂y · S(t) + ∂f_ω/∂θ with S(t) = ∂(q, ω)/∂z of the
    variational equations, plus the aerodynamic torque's density-model error
    (:func:`recon.dynamics.omega_dot_and_sigma`; NaN σ without a covariance)."""
    t = np.atleast_1d(np.asarray(t_s, float))
    q, w = fit.state(t)
    theta_of_z = np.full(len(fit.free), -1)
    theta_of_z[Z_THETA] = np.arange(dynamics.N_PARAM)
    cov = fit.covariance if fit.covariance is not None else np.zeros((int(fit.free.sum()),) * 2)
    sens = fit.solution.sensitivity(t)[..., fit.free]
    wdot, sigma = dynamics.omega_dot_and_sigma(model.body, env, t, q, w, fit.point.theta, sens, cov, theta_of_z[fit.free],
                                               drag_relative_sigma)
    return wdot, (sigma if fit.covariance is not None else np.full_like(sigma, np.nan))


def product(chain: Chain, *, step_s=10.0):
    """The ``lsq_dynamic`` product (CONVENTIONS): the series on a uniform grid — the interval
    solutions blended across each overlap so that attitude, ω and ω̇ are continuous
    (:func:`recon.estimation.chain.blended_state`) —, the per-interval series, per-interval
    estimates with covariances and fit statistics, overlap mismatches, and the residuals and
    rejection flags of every magnetometer sample (each from the interval owning its time, the
    switch at the middle of the overlap)."""
    import xarray as xr

    from ..epochs import at_seconds

    seg, model, fits, epoch = chain.segment, chain.model, chain.fits, chain.epoch
    tel = seg.telemetry
    t_a, t_b = chain.bounds[0][0], chain.bounds[-1][1]
    t = np.arange(t_a, t_b + 1e-9, step_s)
    drag_sigma = float(seg.params.aerodynamics.drag_relative_sigma)
    q, w, wd, sa, sw, swd = blended_state(fits, chain.bounds, t,
                                          lambda k, ts: omega_dot_and_sigma(model, fits[k], chain.envs[k], ts, drag_sigma))
    data = attitude_series(t, q, w, sa, sw, chain.orbit, label="intervals blended across their overlaps")
    data["omega_dot"] = (("time", "axis"), wd, {"units": "rad s-2", "long_name": "absolute angular acceleration in body axes, "
                                                "from the motion equations, blended across the overlaps (continuous)"})
    data["omega_dot_sigma"] = (("time", "axis"), swd, {"units": "rad s-2", "long_name": "1-sigma of omega_dot: the covariance "
                                                       "(mounting errors considered) through the motion equations, and the "
                                                       "aerodynamic torque's density-model error (drag_relative_sigma)"})
    data["interval_index"] = ("time", owners(chain.bounds, t).astype(np.int16),
                              {"long_name": "interval whose solution the stitched series uses"})
    res, in_seg = sample_residuals(tel, epoch, t_a, t_b, model.sensors.sensors, lambda ts: owners(chain.bounds, ts), fits,
                                   lambda k, ts: model_field(model, fits[k].solution, chain.envs[k], ts), chain.meas.t_s)
    data.update(res)
    data.update(interval_tables(fits, epoch, model.sensors.n_sensors, Z_NAMES, lambda f: f.point.z(), lambda f: f.point.q0))
    data.update(interval_series(fits, epoch, chain.bounds, t_a, step_s, data["quaternion"][1]))
    data.update(sensor_mountings(model.sensors.sensors, model.sensors.mounts))
    data["parameter_units"] = ("parameter", np.array(Z_UNITS), {"long_name": "units of each component of z"})
    names = [str(s) for s in tel["sensor"].values]
    ds = xr.Dataset(data, coords={"time": at_seconds(t, epoch), "component": ["q0", "q1", "q2", "q3"], "axis": ["x", "y", "z"],
                                  "time_mag": tel["time_mag"].values, "sensor": names, "sensor_used": list(model.sensors.sensors),
                                  "interval": np.arange(len(fits)), "parameter": list(Z_NAMES), "parameter2": list(Z_NAMES),
                                  "sample": np.arange(data["interval_time"][1].shape[1]), "row": ["x", "y", "z"],
                                  "col": ["x", "y", "z"]},
                    attrs={"epoch": np.datetime_as_string(epoch), "sensors_used": " ".join(model.sensors.sensors),
                           "sensor_selection": seg.sensor_selection, "orbit_source": seg.orbit_source})
    ds["estimate"].attrs["long_name"] = "z at the interval start: dphi (0 at the solution), omega0, theta"
    ds["parameter"].attrs["units"] = " ".join(Z_UNITS)
    return ds.isel(time_mag=np.flatnonzero(in_seg))

