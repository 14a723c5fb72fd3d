"""Levenberg-Marquardt (§3.2) over the weighted normal equations of problem.Problem.

The loop (`levenberg_marquardt`) is kept apart from its small numba helpers (steps.py), scipy
`_lsq` style: `update_scaling` (Moré 1978 diagonal scaling D = max over iterations of
sqrt(diag J^T P J)), `damped_step` (solve (H + mu D^2) dx = -g on the parameters not held
at a bound, then project onto the bounds: joint limits, positive radii), `gain_ratio` and
`update_damping` (Nielsen's rule), and `termination`.

A trial step is judged with the current segmentation and weights (so the gain ratio
compares like with like; silhouette points X* are re-estimated); once a step is accepted,
segmentation (§3.6), X* (§3.4) and the §3.7 weights are recomputed at the new state.
"""

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from ..progress import call as report
from . import fused
from .problem import Observations, Options, Problem, _per_model, make_observations
from .steps import (
    _rejected,
    _scaled_gradient,
    clip,
    damped_step,
    gain_ratio,
    largest_move,
    update_damping,
    update_scaling,
)

DEBUG = False
FUSED = True  # fused.py where it applies (False: the Python loop, e.g. to compare)


class Status(IntEnum):
    """Why the solver stopped (never an exception)."""

    NO_OBSERVATIONS = -1  # nothing usable (empty, all NaN, or all rejected): start state returned
    MAX_ITERATIONS = 0  # iteration limit reached (not converged)
    GRADIENT = 1  # converged: scaled gradient <= gtol
    COST = 2  # converged: relative cost decrease <= ftol
    STEP = 3  # converged: relative step <= xtol (or no step lowers the cost any more)


@dataclass
class Result:
    x: np.ndarray  # full state vector
    status: Status
    cost: float
    initial_cost: float
    iterations: int
    evaluations: int
    free: np.ndarray  # state indices that were optimised
    dropped_points: int = 0  # NaN/inf input rows
    dropped_rays: int = 0
    rejected_points: int = 0  # far from every body part at the solution
    rejected_rays: int = 0
    evaluation: object = None  # problem.Evaluation at x (segmentation, residuals, ...)
    history: list = field(default_factory=list)  # cost after each accepted step

    @property
    def converged(self):
        return self.status > 0

    @property
    def message(self):
        return {Status.NO_OBSERVATIONS: "no usable observations", Status.MAX_ITERATIONS: "iteration limit",
                Status.GRADIENT: "converged (gradient)", Status.COST: "converged (cost)",
                Status.STEP: "converged (step)"}[self.status]


def step_limits(layout, options):
    """Largest change per iteration of each state entry (a crude trust region); kept per
    model and limits (20 us a build, 3 LM runs a solve).  A copy: the caller's own."""
    m = layout.model
    key = (options.max_step_translation, options.max_step_angle, options.max_step_relative,
           m.skeleton.tobytes(), m.radii.tobytes())
    return _per_model(m, "_step_limits_cache", key, lambda: _step_limits(layout, options)).copy()


def _step_limits(layout, options):
    lim = np.full(layout.size, np.inf)
    s = layout.slices
    lim[:3] = options.max_step_translation
    lim[3:s["joints"].stop] = options.max_step_angle
    lim[s["skeleton"]] = options.max_step_relative * layout.model.skeleton
    lim[s["radii"]] = options.max_step_relative * layout.model.radii.ravel()
    lim[s["shape"]] = options.max_step_relative
    return lim


def scaled_gradient(g, D, cost):
    """max_j |g_j| / (D_j |r|_P): the cosine-like gradient measure of MINPACK."""
    if g.size == 0:
        return 0.0
    return _scaled_gradient(g, D, float(cost))


def _norm(v):
    """np.linalg.norm of a 1-D float array (its own formula: sqrt of v . v), without its checks."""
    return math.sqrt(v.dot(v))


def termination(actual, cost, dx, x, ftol, xtol, moved=math.inf, step_tolerance=0.0):
    """Status after an accepted step, or None to continue; moved: how far the step moved the
    primitives' centres (m), against Options.step_tolerance."""
    if abs(actual) <= ftol * max(cost, 1e-300):
        return Status.COST
    if _norm(dx) <= xtol * (xtol + _norm(x)) or (step_tolerance > 0.0 and moved <= step_tolerance):
        return Status.STEP
    return None


def levenberg_marquardt(problem, x0, progress=None, max_iterations=None, ftol=None):
    """Minimise problem's cost from full state x0 over problem.free; returns a Result."""
    o = problem.options
    max_iterations = o.max_iterations if max_iterations is None else max_iterations
    ftol = o.ftol if ftol is None else ftol
    layout = problem.layout
    x = clip(layout.check(x0), layout.lower, layout.upper)
    free = problem.free
    lo, hi = layout.lower[free], layout.upper[free]
    limit = step_limits(layout, o)[free]
    obs = problem.obs

    def result(status, xr, ev, cost0, it, nev, history):
        rej_p = _rejected(ev.point_part) if ev is not None else obs.points.shape[0]
        rej_r = _rejected(ev.ray_part) if ev is not None else obs.ray_origins.shape[0]
        return Result(x=xr, status=status, cost=ev.cost if ev is not None else 0.0, initial_cost=cost0,
                      iterations=it, evaluations=nev, free=free, dropped_points=obs.dropped_points,
                      dropped_rays=obs.dropped_rays, rejected_points=rej_p, rejected_rays=rej_r,
                      evaluation=ev, history=history)

    if obs.n == 0 or free.size == 0:
        return result(Status.NO_OBSERVATIONS, np.array(x0, float, copy=True), None, 0.0, 0, 0, [])
    problem.start(x)
    ev = problem.evaluate(x)
    nev = 1
    if ev.n_used == 0:
        return result(Status.NO_OBSERVATIONS, np.array(x0, float, copy=True), ev, 0.0, 0, nev, [])
    cost0 = ev.cost
    D = np.zeros(free.size)
    update_scaling(D, ev.H, o.damping_floor)
    mu, nu = o.mu0, 2.0
    history = [ev.cost]
    centres = problem.primitive_centres(x).copy() if o.step_tolerance > 0.0 else None
    if FUSED and not DEBUG and fused.applies(problem, progress):  # the same iterations in one kernel
        status, x, ev, it, n, costs = fused.run(problem, x, ev, D, mu, nu, lo, hi, limit, max_iterations,
                                                ftol, centres)
        return result(Status(status), x, ev, cost0, it, nev + n, history + costs)
    status = Status.MAX_ITERATIONS
    it = 0
    speculate = True
    while it < max_iterations:
        if scaled_gradient(ev.g, D, ev.cost) <= o.gtol:
            status = Status.GRADIENT
            break
        it += 1
        xf = x[free]
        dx, pred = damped_step(ev.H, ev.g, D, mu, xf, lo, hi, limit)
        if not np.any(dx):
            status = Status.STEP
            break
        xt = x.copy()
        xt[free] = xf + dx
        # trial cost with this iteration's segmentation and §3.7 weights (a consistent model)
        # (speculating that it is accepted unless the last one was not: Problem.trial_cost)
        cost_t = problem.trial_cost(xt, speculate=speculate)
        nev += 1
        actual = ev.cost - cost_t
        rho = gain_ratio(actual, pred)
        if DEBUG:
            print(it, f"{ev.cost:.4f} pred {pred:.3g} act {actual:.3g} rho {rho:.3f} mu {mu:.3g} "
                  f"|dx| {np.abs(dx).max():.3g}")
        mu, nu = update_damping(mu, nu, rho)
        speculate = rho > 0.0
        if rho > 0.0:
            # accepted: re-segment, re-weight, re-estimate X* and the normal equations there
            x, cost_before = xt, ev.cost
            ev = problem.evaluate(x)
            nev += 1
            if ev.n_used == 0:
                status = Status.NO_OBSERVATIONS
                break
            update_scaling(D, ev.H, o.damping_floor)
            history.append(ev.cost)
            moved = math.inf
            if centres is not None:
                now = problem.primitive_centres(x)
                moved = largest_move(centres, now)
                centres[:] = now
            stop = termination(actual, cost_before, dx, xf, ftol, o.xtol, moved, o.step_tolerance)
            if progress is not None:
                report(progress, it / max(1, max_iterations), f"cost {ev.cost:.4g}")
            if stop is not None:
                status = stop
                break
        elif _norm(dx) <= o.xtol * (o.xtol + _norm(xf)) or mu > 1e16:
            status = Status.STEP  # no decrease even with a tiny step: at the minimum
            break
    return result(status, x, ev, cost0, it, nev, history)


def _held_dofs(model, names):
    """DoF indices whose name or articulation is listed in `names`."""
    return np.array([k for k, n in enumerate(model.dof_names) if n in names or n.split(".")[0] in names],
                    np.int64)


def fit_score(result, cap):
    """RMS over the points of the first-order distance |r| / |grad r| to their part's skin,
    truncated at `cap` (rejected points count as `cap`): comparable between solutions."""
    ev = result.evaluation
    if ev is None or ev.point_part.size == 0:
        return np.inf
    d = np.minimum(ev.stats["point_skin_distance"], cap)
    return float(np.sqrt(np.mean(d * d)))


def unexplained_fraction(result, points, reject, near, cell=0.08, min_count=3):
    """Fraction of the points that are farther than `reject` from every body part but within
    `near` of one, and clustered (at least `min_count` of them in a `cell`-sized voxel): a
    piece of body the model leaves unexplained (scattered outliers are rarely clustered)."""
    ev = result.evaluation
    if ev is None or ev.point_part.size == 0:
        return 0.0
    d = ev.stats["point_distance"]
    X = points[(ev.point_part < 0) & (d > reject) & (d < near)]
    if X.shape[0] < min_count:
        return 0.0
    return float(clustered(X, cell, min_count).sum()) / points.shape[0]


def clustered(X, cell=0.08, min_count=3):
    """Which of the points X lie in a `cell`-sized voxel holding at least `min_count` of them
    (scattered outliers rarely do)."""
    v = np.clip(np.floor(X / cell), -VOXEL_RANGE, VOXEL_RANGE - 1).astype(np.int64) + VOXEL_RANGE
    # one int64 per voxel: np.unique over rows (axis=0) is ~6x slower
    key = (v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    return counts[inverse] >= min_count


VOXEL_RANGE = 1 << 20  # clustered: voxel indices per axis (±84 km in 8 cm cells)


def restart_quality(result, points, options):
    """(fit score, unexplained fraction) of a solution: what the restarts compare."""
    return (fit_score(result, options.score_cap),
            unexplained_fraction(result, points, options.reject_distance, options.restart_near))


def needs_restart(quality, options):
    """Does a solution of `quality` (restart_quality) look like a local minimum (see
    Options.restarts)?"""
    score, fraction = quality
    if options.restart_tolerance > 0.0:
        return score > options.restart_tolerance
    return fraction > options.restart_unexplained


def solve(model, observations, state, free="pose", options=None, progress=None):
    """Fit `model` to one frame's observations from full state `state` (with
    `options.restarts`, also from perturbed copies of the start, or of the best solution so
    far, see Options.restart_from; which solution wins: Options.restart_keep).

    observations: an Observations (make_observations) or an [n, 3] array of points.
    free: "pose" (tracking), "fit" (pose + skeleton + shape), or any StateLayout.select input.
    Returns a Result; never raises for bad data (status NO_OBSERVATIONS / MAX_ITERATIONS).
    """
    options = options or Options()
    if not isinstance(observations, Observations):
        observations = make_observations(points=observations)
    best = _solve_once(model, observations, state, free, options, progress)
    if options.restarts <= 0 or best.status == Status.NO_OBSERVATIONS:
        return best
    quality = restart_quality(best, observations.points, options)
    rng = np.random.default_rng(0)
    n_dof = model.n_dof
    for k in range(options.restarts):
        if not needs_restart(quality, options):
            break
        from_best = options.restart_from == "best" or (options.restart_from == "alternate" and k % 2 == 1)
        start = best.x.copy() if from_best else np.array(state, float, copy=True)
        spread = options.restart_degrees
        start[3:n_dof] += np.deg2rad(rng.uniform(-spread, spread, n_dof - 3))
        again = _solve_once(model, observations, start, free, options, None)
        if again.status == Status.NO_OBSERVATIONS:
            continue
        q = restart_quality(again, observations.points, options)
        if _better_restart(q, quality, options):
            again.iterations += best.iterations
            best, quality = again, q
    return best


def _better_restart(again, best, options):
    """Does a restart's solution (quality `again`, restart_quality) replace the best one?
    With the fit-score criterion (restart_tolerance > 0) or restart_keep="score": a lower
    score.  Else it must explain what the best left unexplained (its unexplained fraction at
    most half the best's, and lower by half the threshold) -- a lower score alone can come
    from a wrong pose that suits a wrong body shape better (with a 5 % wrong skeleton 15-25 %
    of the points stay unexplained)."""
    if options.restart_tolerance > 0.0 or options.restart_keep == "score":
        return again[0] < best[0]
    return again[1] < min(best[1] - 0.5 * options.restart_unexplained, 0.5 * best[1])


def coarse_observations(observations, n):
    """Every k-th stereo point so that at most n remain (all rays); `observations` if n <= 0
    or it has no more than n points."""
    P = observations.points
    if n <= 0 or P.shape[0] <= n:
        return observations
    return observations.point_subset(np.arange(0, P.shape[0], -(-P.shape[0] // n)))


@dataclass
class Stages:
    """A solve after its cheap stages (`subset_stages`): the coarse stages and the first
    subset_iterations Eq. 15/16 iterations, on the coarse subset; `finish` runs the rest on
    every observation.  `result` is the last cheap stage's (its evaluation is of the
    subset), None if none ran; a NO_OBSERVATIONS result is final."""

    problem: object  # problem.Problem over every observation (the full stage's)
    state: np.ndarray
    result: object
    iterations: int
    evaluations: int
    max_iterations: int  # left for the full stage
    # (points, parts): the subset's segmentation at `state`, the full stage's first guesses
    # (Problem.seed_segmentation), or None
    seed: tuple = None


def subset_stages(model, observations, state, free, options):
    """The coarse stages then the first subset_iterations of the Eq. 15/16 stage, on at most
    coarse_points stereo points, from `state`: a Stages."""
    if not isinstance(observations, Observations):
        observations = make_observations(points=observations)
    problem = Problem(model, observations, free, options)
    iterations = evaluations = 0
    last_result = None
    schedule = options.coarse_schedule if options.coarse_iterations > 0 else ()
    coarse_obs = coarse_observations(observations, options.coarse_points)
    stage_problems = []
    for stage in range(len(schedule)):
        names = options.coarse_hold[stage] if stage < len(options.coarse_hold) else ()
        held = _held_dofs(model, names)
        keep = np.setdiff1d(problem.free, held)
        stage_problems.append(problem if keep.size == problem.free.size and coarse_obs is observations
                              else Problem(model, coarse_obs, keep, options))
    for stage, (sigma, reject) in enumerate(schedule):
        # coarse stages: metric residuals (distance to the closest primitive) with a wide,
        # then narrower robust scale reach limbs that start too far from their points for
        # the short-range field of Eq. 15 to see them; DoFs that are barely observable while
        # the limbs are far off (twists, distal joints) are held in the early stages
        p = stage_problems[stage]
        p.mode, p.coarse_sigma, p.reject = 1, sigma, reject
        coarse = levenberg_marquardt(p, state, None, options.coarse_iterations, options.coarse_ftol)
        if coarse.status == Status.NO_OBSERVATIONS:
            return Stages(problem, state, coarse, iterations, evaluations, 0)
        state = coarse.x
        iterations += coarse.iterations
        evaluations += coarse.evaluations
        last_result = coarse
    max_iterations = options.max_iterations
    sub = min(options.subset_iterations, max_iterations - 1)
    if sub > 0 and coarse_obs is not observations:
        # the first iterations of the Eq. 15/16 stage on the subset (Options.subset_iterations),
        # in the last coarse stage's problem when it frees the same parameters
        last = stage_problems[-1] if stage_problems else None
        p = last if last is not None and last.obs is coarse_obs and np.array_equal(last.free, problem.free) \
            else Problem(model, coarse_obs, problem.free, options)
        p.mode, p.reject = p.fine_mode, options.reject_distance
        first = levenberg_marquardt(p, state, None, sub)
        if first.status != Status.NO_OBSERVATIONS:
            state = first.x
            iterations += first.iterations
            evaluations += first.evaluations
            max_iterations -= first.iterations
            last_result = first
    seed = None
    if last_result is not None and coarse_obs is not observations and last_result.evaluation is not None:
        seed = (coarse_obs.points, last_result.evaluation.point_part)
    return Stages(problem, state, last_result, iterations, evaluations, max_iterations, seed)


def finish(stages, progress=None):
    """The Eq. 15/16 stage on every observation after `subset_stages`: the solve's Result
    (iterations and evaluations of every stage)."""
    if stages.result is not None and stages.result.status == Status.NO_OBSERVATIONS:
        return stages.result
    problem = stages.problem
    problem.mode, problem.reject = problem.fine_mode, problem.options.reject_distance
    if stages.seed is not None:
        problem.seed_segmentation(*stages.seed)
    result = levenberg_marquardt(problem, stages.state, progress, max(1, stages.max_iterations))
    result.iterations += stages.iterations
    result.evaluations += stages.evaluations
    return result


def _solve_once(model, observations, state, free, options, progress):
    """Coarse stages then the Eq. 15/16 stage from `state`."""
    return finish(subset_stages(model, observations, state, free, options), progress)
