"""One frame's least-squares problem (§3.2, Eq. 9-13): observations + body model + the
free-parameter selection, evaluated into weighted normal equations.

`Problem.evaluate(x)` = forward kinematics -> segmentation (§3.6) -> residuals and
per-part normal equations (Eq. 15/16) -> §3.7 part weights and Eq. 13 type weights ->
H = J^T P J, g = J^T P r over the free parameters.  No full Jacobian is stored; tests and
small problems can ask for the rows (`Problem.rows`).
"""

import dataclasses
import threading
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..errors import InputError
from . import grouped, visibility, weights
from .field import SQRT_D_SKIN, part_distances, segmentation_guess
from .kinematics import frames
from .residuals import (
    Terms,
    free_space_pass,
    fuzzy_points_pass,
    pack_terms,
    points_pass,
    rays_pass,
    state_geometry,
)
from .state import StateLayout

GROUPED = True  # grouped.grouped_points_pass where it applies (False: points_pass everywhere)

BACKGROUND_RAY_LENGTH = 50.0  # m: a background ray is free space this far from its camera
TWISTS = ("l_shoulder.rx", "r_shoulder.rx", "l_hip.rz", "r_hip.rz")
# kernel modes (residuals.py): 0 Eq. 15/16 as f - 1/2, 2 their distance form; 1 is the
# coarse stages' radial distance (lm.solve)
FIELD_RESIDUAL_MODES = {"field": 0, "distance": 2}
DISTAL = ("l_elbow", "r_elbow", "l_wrist", "r_wrist", "l_knee", "r_knee", "l_ankle", "r_ankle", "neck",
          "head")


@dataclass
class Options:
    """Solver options (defaults suit tracking at 30 Hz with 5 mm stereo noise)."""

    lambda_points: float = 1.0  # lambda_type of Eq. 13, in [0, 1]
    lambda_rays: float = 1.0
    # free space (residuals.free_space_pass; needs Observations.point_viewpoints): the segment
    # from a point's camera to the point, shortened by free_space_margin, crosses no skin.
    # Weighted as stereo points times lambda_free_space (0: off); at most free_space_rays
    # segments per frame (every k-th point)
    lambda_free_space: float = 1.0
    free_space_margin: float = 0.03  # m
    free_space_rays: int = 1000
    # ... also for the point's own body part (the closest, §3.6), shortened by
    # free_space_own more: a part cannot hold points that it would itself hide from their
    # camera (a hidden arm lying on the torso's points, claiming them through its back).
    # < 0: the own part is exempt (before session 18).  Fitted MPJPE over capture samples
    # against exempt (README "Results", session 18): fast 44.76 -> 43.13 mm (16 samples),
    # walk 19.21 -> 18.77 (12)
    free_space_own: float = 0.04  # m
    # background rays: "auto" = only in frames without stereo points (with points the free
    # space in front of them was thought to suffice, and in an early tracker background
    # rays next to the silhouette fought the tracking model's coarser shape: demo MPJPE 62 ->
    # 154 mm with them), "on" (the tracker and the fit: SEQUENCE_TERMS), "off"
    background_rays: str = "auto"
    # visibility (visibility.py): per point and silhouette ray, which body parts the start
    # state shows visible on its line of sight (another part in front, by more than
    # visibility_margin, hides one).  Segmentation (§3.6) then prefers the closest visible
    # part, and rows left on a hidden part are weighted by visibility_floor.  Points need
    # Observations.point_viewpoints; rays start at their camera
    visibility: bool = False
    visibility_floor: float = 1.0
    visibility_margin: float = 0.03  # m
    # fuzzy segmentation (§3.6's "weighted or fuzzy assignment", residuals.fuzzy_share): > 0,
    # a stereo point is shared between its two closest parts by the posterior of a mixture
    # with this Gaussian distance noise (m); 0 = the paper's hard closest-part assignment.
    # Not with `visibility`
    fuzzy_segmentation: float = 0.0
    # Eq. 15/16 residual: "field" = f - 1/2 as in the paper; "distance" = the same residual
    # in its distance form (residuals.field_distance: same skin, same slope there, linear in
    # the distance outside it)
    field_residual: str = "field"
    # the skin is Eq. 7's blend of every primitive, but Eq. 15/16 sum the assigned part's
    # primitives only, whose own skin lies inside the blend where parts meet (pelvis, hips,
    # shoulders): with blend_field the other parts' field at the observation is added to
    # the sum (a fixed offset in its row: residuals.rest_field), so that points on the
    # true skin have zero residual.  On in the global fit (fitting_options), not in the
    # tracker (its body is not the subject's); fuzzy_segmentation's points keep their
    # parts' own sums
    blend_field: bool = False
    part_weighting: bool = True  # §3.7 dynamic weights
    type_normalisation: bool = True  # Eq. 13
    reject_distance: float = 0.06  # m: observations farther than this from every part are rejected
    robust_sigma: float = 0.02  # m: Cauchy scale on the geometric distance; <= 0 for plain least squares
    max_iterations: int = 50
    ftol: float = 1e-6  # relative cost change
    xtol: float = 1e-6  # relative step
    # m: converged on step (Status.STEP) also when an accepted step moved no primitive's
    # centre further than this: the body's own motion, where xtol's is the state vector's,
    # whose twists and flat modes (pelvis tilt against the spine) keep the cost creeping
    # down long after the body has stopped moving.  0: off
    step_tolerance: float = 0.0
    gtol: float = 1e-8  # max |gradient| (scaled, see lm.py)
    mu0: float = 1e-3  # initial damping relative to the scaled diagonal
    # restarts (lm.solve): while a solution looks like a local minimum, re-solve from the
    # start ("start"), the best solution so far ("best") or alternately ("alternate") with
    # every joint perturbed by up to +-restart_degrees, keep the best fit score.  A local
    # minimum (a limb swung onto another limb's points) leaves that limb's points unexplained
    # yet near the body: more than restart_unexplained of the points between
    # reject_distance and restart_near from the model, in clusters (lm.unexplained_fraction;
    # measured on the basin test: converged <= 1.1 %, 1.3 % with 20 % outliers; local minima
    # >= 2.8 %).  With restart_tolerance > 0 the test is instead a fit score (RMS distance
    # of the points to the skin, truncated at score_cap) above restart_tolerance.  Good
    # solves never restart, so this costs nothing where the first solve converges.
    restarts: int = 5
    restart_from: str = "start"
    restart_degrees: float = 15.0
    restart_tolerance: float = 0.0
    restart_unexplained: float = 0.02
    # which restart replaces the best solution: "explained" = one that halves its
    # unexplained fraction (lm._better_restart); "score" = any lower fit score (a global
    # search from crude starts, e.g. the automatic initialisation)
    restart_keep: str = "explained"
    restart_near: float = 0.3  # m
    score_cap: float = 0.05
    # coarse stages (metric residuals, lm.solve) before Eq. 15/16: (Cauchy scale, rejection
    # distance) in m per stage, each run for up to coarse_iterations; () = none
    coarse_schedule: tuple = ((0.2, 1.0), (0.1, 0.5), (0.03, 0.2))
    coarse_iterations: int = 30
    # the coarse stages use at most this many stereo points (every k-th; 0: all): they only
    # bring the limbs into the reach of Eq. 15, which then uses every point
    coarse_points: int = 1000
    # per coarse stage, DoFs (or whole joints) held fixed: twists and distal joints first
    coarse_hold: tuple = (TWISTS + DISTAL, TWISTS, ())
    # coarse stages also pull every part towards its k nearest points (model-to-data
    # correspondences, symmetric ICP), so a limb whose points went to a neighbour comes back
    model_to_data: int = 0
    coarse_ftol: float = 1e-3
    # the Eq. 15/16 stage runs its first subset_iterations iterations on the coarse stages'
    # subset (coarse_points), the rest of max_iterations on every observation: with a fixed
    # iteration budget (the tracker's 10) the cheap iterations do the travelling.  Tracker,
    # 5 of 10, fitted MPJPE over capture samples (README "Results"): fast 77.9 -> 67.4 mm
    # (8 samples), the ring 24.7 -> 21.4 with its masks and 28.4 -> 19.7 without (2), arms
    # unchanged, the walk 63.9 -> 69.2 (16; its far arm's fate spreads 30-140 mm per
    # sample); 25 % faster.  Run to convergence it ends where all points end
    # (tests/solver/test_speed_paths.py).  0: every iteration on every observation
    subset_iterations: int = 0
    damping_floor: float = 1e-3  # Moré scaling floor, fraction of the largest scale
    max_step_angle: float = 0.25  # rad per iteration
    max_step_translation: float = 0.1  # m per iteration
    max_step_relative: float = 0.25  # skeleton / radii / shape: fraction per iteration
    # neutral_prior (beyond the paper): 0.5 w |q|^2 over the free rotations q of
    # neutral_joints, towards 0 (upright, the T-pose's); w = the option times the median
    # diagonal of J^T P J over the free rotations (root and joints) the data see, at the
    # start of each LM run (unit-free, following each stage's residual).  The
    # walk seen in profile turned the pelvis 25-100 deg (truth 69-81) with the spine's
    # twists at their +-35 deg limits undoing it, and let the hidden far clavicle wander to
    # its limits (shoulder 170-250 mm off): pelvis-against-chest twist is a near-null mode
    # (curvature ~1e-4 of a typical DoF's even with the body seen all round).  The price:
    # a real twist between pelvis and chest is recovered only in part (the pelvis turns
    # instead; tests/solver/test_collision.py)
    neutral_prior: float = 0.0
    neutral_joints: tuple = ("spine1", "spine2", "l_clavicle", "r_clavicle")
    # self-penetration (collision.py): a hinge row per arm primitive whose centre is less than
    # collision_margin of its own skin radius outside the trunk's skin (per forearm and hand
    # primitive, outside the thighs' too; per leg primitive, less than half that outside the
    # other leg's skin: collision.PAIRS), weighted by
    # lambda_collision times the same median diagonal per (0.1 m)^2.  Margin 1 (the skins
    # may touch, not overlap) against 0.5, fitted MPJPE over capture samples: walk 29.9 ->
    # 26.2 mm (16), fast 54.2 -> 52.5 (8), the ring and the arms the same; half a radius of
    # overlap lets the arm claim the trunk's points.  The ground-truth poses of the walk and
    # the arms never violate it; the fast one's do by up to 31 mm (a hand at the hip, which
    # the tracking model's proportions put into the pelvis).  0: off
    lambda_collision: float = 0.0
    collision_margin: float = 1.0


SEED_CELL = 0.1  # m: Problem.seed_segmentation's grid


# Eq. 15/16 in their distance form, the neutral prior on the spine and clavicles, the
# self-penetration rows and the background rays in every frame: the data terms of both
# tracking and the global fit.  Background rays "on" (2,000 a camera) against "auto" (300),
# fitted MPJPE over capture samples (per-sample difference, standard error; session 34):
# the demo 23.87 -> 21.68 mm (-2.20, 0.50; 10 seeds, all better; the far arm, hidden behind
# the torso from both cameras: seed 0, 300 rays, wrist 112 -> 99 mm off), walk 14.54 -> 13.34
# (-1.19, 0.38; 9 of 12 better), fast 31.22 -> 28.40 (-2.81, 1.02; 13 of 16 better), arms
# 11.28 -> 11.37.  "on" in the tracker alone (300 rays): the demo 22.54, walk 14.38, fast
# 32.05; in both with 300: the demo 22.21, walk 13.73, fast 31.97; with 1,000: 21.54, 13.89,
# 31.63 (capture.observations.Params.background_rays_per_camera)
SEQUENCE_TERMS = dict(field_residual="distance", neutral_prior=0.03, lambda_collision=1.0,
                      background_rays="on")


def tracking_options(**overrides):
    """Options for frame-to-frame tracking from a good start (previous frame or prediction):
    one narrow coarse stage, looser cost tolerance, SEQUENCE_TERMS (README "Results": walk
    56.8 -> 26.2 mm fitted MPJPE over 16 capture samples, the ring 22 -> 15, with the
    inflated detailed body of sessions 1-9).  The coarse stage runs at most 5 iterations, as
    the tracker's always did: from a good start it only brings the limbs within reach of
    Eq. 15, whose minimum it does not share (`bench solver`, 30 frames from 5-degree starts,
    against 30 iterations: median named-joint error 17.0 -> 16.5 mm, 15 -> 12 iterations).
    Converged also when a step moves no primitive's centre more than 1 mm (step_tolerance;
    session 28, fitted MPJPE over capture samples against none: fast 33.62 -> 33.05 mm,
    per-sample difference -0.58, standard error 0.56; walk 14.77 -> 14.53, -0.24, 0.20;
    arms 10.80 -> 10.77).  A coarse stage of 3 iterations instead of 5 (with it): `bench
    solver`'s error 16.5 -> 14.6 mm, but fast 34.19 (+1.15 against 33.05, 0.78; 11 of 16
    worse), walk 14.83.  The cost tolerance 3e-3 (was 1e-4, session 30): the iterations it
    drops change a relative cost by 1e-4..3e-3 and move no named joint measurably (`bench
    solver`'s 30 frames traced to ftol 1e-4: the stop at 3e-3 leaves the median worst-joint
    error at 16.50 mm, 6.57 -> 5.90 Eq. 15 iterations, ~7 % faster); fitted MPJPE over capture
    samples against 1e-4: fast 32.57 -> 33.01 (+0.44, standard error 0.71; 7 of 16 better),
    walk 15.01 -> 14.59 (-0.42, 0.25; 9 of 12 better), the demo 23.97 -> 24.17 (+0.20, 0.72;
    10 seeds, 5 better), arms 10.77 -> 10.70; `bench track` unchanged (its solves stop on
    their budgets and the step tolerance)."""
    kw = dict(coarse_schedule=((0.03, 0.2),), coarse_hold=((),), coarse_iterations=5, ftol=3e-3,
              coarse_ftol=1e-2, step_tolerance=1e-3,
              restarts=0,  # the tracker has its own recovery (track.py)
              **SEQUENCE_TERMS)
    kw.update(overrides)
    return Options(**kw)


def fitting_options(**overrides):
    """Options of the global fit's data terms (fit.FitOptions): SEQUENCE_TERMS and, as the
    tracker (track.TrackOptions says why), no §3.7 part weights.  Against Options' defaults
    (the paper's f - 1/2 with §3.7 weights), fitted MPJPE over capture samples: walk 23.9 ->
    21.3 mm (12), fast 53.2 -> 50.3 (16), arms 19.8 -> 14.0 (2; the paper's terms made the
    fit worse than the tracking, 14.1, moving the shoulders 2-3 cm up and back), the ring
    11.6 -> 6.9 (2).  And blend_field (the skin's blended field in Eq. 15/16), session 20:
    fast 38.99 -> 38.14 (-0.85, standard error 0.30; 13 of 16 better), walk 17.78 -> 17.66
    (-0.12, 0.17), arms 11.26 -> 10.86 (README "Results"); in the tracking too it cost the
    walk 3.4 mm (its tracking body's blend is not the subject's)."""
    kw = dict(SEQUENCE_TERMS, part_weighting=False, blend_field=True)
    kw.update(overrides)
    return Options(**kw)


def same_state(kept, x):
    """np.array_equal(kept, x) for a kept float state (the caches' test: the same x), in a
    kernel when x is a 1-D float array too (np.array_equal costs 4.5 us, ~80 tests a solve)."""
    if isinstance(x, np.ndarray) and x.dtype == np.float64 and x.ndim == 1 == kept.ndim:
        return kept.shape == x.shape and _equal(kept, x)
    return np.array_equal(kept, x)


@njit(cache=True, nogil=True)
def _equal(a, b):
    for i in range(a.shape[0]):
        if not a[i] == b[i]:
            return False
    return True


@njit(cache=True, nogil=True)
def _seen_median(H, cols):
    """Median of H's diagonal over `cols` where it exceeds 1e-9 of its largest (the DoFs the
    data see), 0 if none: np.median's value (the middle one, or the mean of the middle two)."""
    diag = np.empty(cols.shape[0])
    for a in range(cols.shape[0]):
        diag[a] = H[cols[a], cols[a]]
    top = diag[0]
    for a in range(1, diag.shape[0]):  # np.max: NaN wins
        if diag[a] > top or diag[a] != diag[a]:
            top = diag[a]
    if 1e-300 > top:  # Python's max(top, 1e-300)
        top = 1e-300
    seen = np.sort(diag[diag > 1e-9 * top])
    m = seen.shape[0]
    if m == 0:
        return 0.0
    if m % 2 == 1:
        return seen[m // 2]
    return (seen[m // 2 - 1] + seen[m // 2]) / 2.0


@njit(cache=True, nogil=True)
def regularisers(cost, w_collision, r, J, w_neutral, neutral_cols, x, neutral_state, want, H, g):
    """Problem._regularisers' sums: `cost` plus 1/2 w |r|^2 of the collision rows (r, J; w_collision
    > 0) and of the neutral prior's identity rows (x[neutral_state] on columns neutral_cols;
    w_neutral > 0), in that order; with `want` their g += w J^T r and H += w J^T J."""
    if w_collision > 0.0 and r.shape[0]:
        s = 0.0
        for i in range(r.shape[0]):
            s += r[i] * r[i]
        cost += 0.5 * w_collision * s
        if want:
            for a in range(J.shape[1]):
                s = 0.0
                for i in range(r.shape[0]):
                    s += J[i, a] * r[i]
                g[a] += w_collision * s
                for b in range(J.shape[1]):
                    s = 0.0
                    for i in range(r.shape[0]):
                        s += J[i, a] * J[i, b]
                    H[a, b] += w_collision * s
    if w_neutral > 0.0:
        rn = np.empty(neutral_cols.shape[0])
        s = 0.0
        for a in range(neutral_cols.shape[0]):
            rn[a] = x[neutral_state[a]]
            s += rn[a] * rn[a]
        cost += 0.5 * w_neutral * s
        if want:
            _add_identity_rows(H, g, neutral_cols, rn, w_neutral)
    return cost


@njit(cache=True, nogil=True)
def _add_identity_rows(H, g, cols, r, w):
    """g[cols] += w r and H[cols, cols] += w (cols distinct): the numpy statements' sums, without
    their fancy indexing (5 us a call)."""
    for a in range(cols.shape[0]):
        c = cols[a]
        g[c] += w * r[a]
        H[c, c] += w


# entries kept per table and model (_per_model): some keys keep coming, e.g. the free
# indices of every distinct set of joints a tracker holds
MAX_KEPT = 256
_KEPT_LOCK = threading.Lock()  # the tracker's starts run on threads (parallel.py)
_MISSING = object()


def _per_model(model, table, key, build):
    """build(), once per model and key: kept on the model (tables that depend only on its
    structure, which no code changes after loading); past MAX_KEPT keys the oldest goes."""
    cache = model.__dict__.setdefault(table, {})
    value = cache.get(key, _MISSING)
    if value is _MISSING:
        value = build()
        with _KEPT_LOCK:
            while len(cache) >= MAX_KEPT:
                del cache[next(iter(cache))]
            cache[key] = value
    return value


def _layout(model):
    """The model's StateLayout (built once per model: 47 us a build, 2-3 Problems a solve;
    no code changes it or the model's bounds after loading)."""
    return _per_model(model, "_layout_cache", None, lambda: StateLayout(model))


def _selection(layout, free):
    """layout.select(free), kept per model for a named selection ("pose", ...)."""
    if isinstance(free, str):  # a copy: Problem.free reaches the caller as Result.free
        return _per_model(layout.model, "_selection_cache", free, lambda: layout.select(free)).copy()
    return layout.select(free)


def _free_tables(model, layout, free, neutral_joints):
    """(rotation columns, neutral-prior columns) of the free indices `free`
    (Options.neutral_prior / lambda_collision), once per model, selection and joints."""
    def build():
        rotation = np.flatnonzero((free >= 3) & (free < model.n_dof))
        names = [layout.names[k] for k in free]
        neutral = np.array([c for c, n in enumerate(names) if n.split(".")[0] in neutral_joints], np.int64)
        for a in (rotation, neutral):
            a.setflags(write=False)
        return rotation, neutral

    return _per_model(model, "_free_tables_cache", (free.tobytes(), tuple(neutral_joints)), build)


def _collisions(model, layout, margin):
    """collision.Collisions of `model` (built once per model and margin)."""
    from .collision import Collisions

    return _per_model(model, "_collisions_cache", margin,
                      lambda: Collisions(model, frames(model, layout.default_state(), layout), margin))


@dataclass
class Observations:
    """Clean observations of one frame.  Build with `make_observations`."""

    points: np.ndarray  # [n, 3] stereo points (m, world)
    ray_origins: np.ndarray  # [m, 3] silhouette rays: camera centre
    ray_directions: np.ndarray  # [m, 3] unit directions
    dropped_points: int = 0  # NaN/inf rows removed
    dropped_rays: int = 0
    # [n, 3] the camera centre each stereo point was seen from (free-space term), or None
    point_viewpoints: np.ndarray = None
    # [k, 3] rays through background pixels (free space: no skin on them), or None
    background_origins: np.ndarray = None
    background_directions: np.ndarray = None
    # [n, 3] RGB (0-255) of each stereo point, or None
    point_colours: np.ndarray = None
    # [n, n_parts] 0/1: the body parts each point may belong to (appearance.py: its colour
    # rules the others out), or None (any part)
    point_parts: np.ndarray = None

    @property
    def n(self):
        return self.points.shape[0] + self.ray_origins.shape[0]

    def point_subset(self, index):
        """The same observations with only the stereo points `index` (and their viewpoints,
        colours and allowed parts)."""
        def rows(a):
            return None if a is None else np.ascontiguousarray(a[index])

        return dataclasses.replace(self, points=np.ascontiguousarray(self.points[index]),
                                   point_viewpoints=rows(self.point_viewpoints),
                                   point_colours=rows(self.point_colours), point_parts=rows(self.point_parts))


def make_observations(points=None, ray_origins=None, ray_directions=None, point_viewpoints=None,
                      background_origins=None, background_directions=None, point_colours=None):
    """Validate shapes, drop (and count) rows with NaN/inf or zero-length ray directions.
    point_viewpoints: optional [n, 3] camera centre of each point; background_*: optional
    rays through background pixels (both feed the free-space term); point_colours: optional
    [n, 3] RGB of each point (appearance.py)."""
    def arr(v, what):
        if v is None:
            return np.zeros((0, 3))
        a = np.asarray(v, dtype=float)
        if a.size == 0:
            return np.zeros((0, 3))
        if a.ndim != 2 or a.shape[1] != 3:
            raise InputError(f"{what} must be an array of shape (n, 3), got {a.shape}")
        return a

    P = arr(points, "points")
    ok = np.all(np.isfinite(P), axis=1)
    O, U = arr(ray_origins, "ray origins"), arr(ray_directions, "ray directions")
    if O.shape != U.shape:
        raise InputError(f"ray origins {O.shape} and directions {U.shape} differ in shape")
    norm = np.linalg.norm(U, axis=1) if U.size else np.zeros(0)
    okr = np.all(np.isfinite(O), axis=1) & np.all(np.isfinite(U), axis=1) & (norm > 1e-12)
    U = U[okr] / norm[okr, None]
    V = None
    if point_viewpoints is not None:
        V = arr(point_viewpoints, "point viewpoints")
        if V.shape != P.shape:
            raise InputError(f"point viewpoints {V.shape} and points {P.shape} differ in shape")
        V = np.ascontiguousarray(V[ok])  # NaN rows: viewpoint unknown, no free-space segment
    BO, BU = arr(background_origins, "background ray origins"), arr(background_directions,
                                                                    "background ray directions")
    if BO.shape != BU.shape:
        raise InputError(f"background ray origins {BO.shape} and directions {BU.shape} differ in shape")
    bnorm = np.linalg.norm(BU, axis=1) if BU.size else np.zeros(0)
    okb = np.all(np.isfinite(BO), axis=1) & np.all(np.isfinite(BU), axis=1) & (bnorm > 1e-12)
    C = None
    if point_colours is not None:
        C = np.asarray(point_colours, float).reshape(-1, 3) if np.size(point_colours) else np.zeros((0, 3))
        if C.shape != P.shape:
            raise InputError(f"point colours {C.shape} and points {P.shape} differ in shape")
        C = np.ascontiguousarray(C[ok])
    return Observations(np.ascontiguousarray(P[ok]), np.ascontiguousarray(O[okr]), np.ascontiguousarray(U),
                        int((~ok).sum()), int((~okr).sum()), V, np.ascontiguousarray(BO[okb]),
                        np.ascontiguousarray(BU[okb] / bnorm[okb, None]), C)


def _terms(model, layout, free):
    """The Jacobian term tables (residuals.Terms, packed) of `model` for the free indices
    `free`, built once per model and selection: they depend only on the model's structure,
    which no code changes after loading (0.55 ms a build; a tracker builds 6-12 problems a
    frame)."""
    def build():
        terms = Terms(model, layout, free)
        return (terms, *pack_terms(terms, model.n_parts, model.n_primitives))

    return _per_model(model, "_terms_cache", free.tobytes(), build)


@dataclass
class Evaluation:
    """Everything `Problem.evaluate` computes at one state."""

    cost: float  # 0.5 sum c_type P_bp rho(r_i)
    H: np.ndarray  # [n_free, n_free] J^T P J
    g: np.ndarray  # [n_free] J^T P r (gradient of cost)
    point_part: np.ndarray  # [n_points] body part of each point, -1 rejected
    ray_part: np.ndarray
    point_residual: np.ndarray
    ray_residual: np.ndarray
    ray_points: np.ndarray  # [n_rays, 3] X* of Eq. 16
    point_counts: np.ndarray  # [n_parts]
    ray_counts: np.ndarray
    stats: dict = field(default_factory=dict)
    free_space_counts: np.ndarray = None  # [n_parts] free-space violations per part

    @property
    def n_used(self):
        return int(self.point_counts.sum() + self.ray_counts.sum())


class Problem:
    """The per-frame problem for `model`, `observations` and free parameters `free`
    (anything `StateLayout.select` takes: "pose", "fit", ...)."""

    def __init__(self, model, observations, free="pose", options=None, unseen_parts=()):
        self.model = model
        self.obs = observations
        self.options = options or Options()
        # body parts no observation of this frame sees (a limb the tracker held: track.py),
        # which take no silhouette rays (see _visibility)
        self.unseen_parts = np.unique(np.asarray(unseen_parts, np.int64))
        self.layout = _layout(model)
        self.free = _selection(self.layout, free)
        self.terms, self._terms, self._idx = _terms(model, self.layout, self.free)
        self._grouped_terms = grouped.applies_to_terms(self._terms)
        self.coef_points = 1.0
        self.coef_rays = 1.0
        self.part_scale = np.zeros(model.n_parts)
        if self.options.field_residual not in FIELD_RESIDUAL_MODES:
            raise InputError(f"solver option field_residual must be 'field' or 'distance', "
                             f"got {self.options.field_residual!r}")
        self.mode = self.fine_mode
        self.coarse_sigma = 0.03
        self.reject = self.options.reject_distance
        self._m2d = None
        n, m, n_parts, k = observations.points.shape[0], observations.ray_origins.shape[0], model.n_parts, \
            self.terms.max_act
        self._pt = dict(assign=np.full(n, -1, np.int64), resid=np.zeros(n), weight=np.zeros(n),
                        dist=np.zeros(n),
                        geo=np.zeros(n))
        # fuzzy segmentation (Options.fuzzy_segmentation): each point's second part and the
        # first one's share; empty when off
        nz = n if self.options.fuzzy_segmentation > 0.0 else 0
        if nz and self.options.visibility:
            raise InputError("solver options fuzzy_segmentation and visibility cannot be combined")
        self._pt.update(assign2=np.full(nz, -1, np.int64), share=np.ones(nz))
        self._ry = dict(assign=np.full(m, -1, np.int64), resid=np.zeros(m), weight=np.zeros(m),
                        dist=np.zeros(m),
                        t=np.zeros(m), geo=np.zeros(m))
        self._Hp = np.zeros((n_parts, k, k))
        self._gp = np.zeros((n_parts, k))
        self._Hr = np.zeros((n_parts, k, k))
        self._gr = np.zeros((n_parts, k))
        self._skin_gradient = np.ones(n_parts)
        self._free_space_segments()
        nf = self._fs_O.shape[0]
        self._fs = dict(assign=np.full(nf, -1, np.int64), t=np.zeros(nf), resid=np.zeros(nf),
                        weight=np.zeros(nf), geo=np.zeros(nf))
        self._Hf = np.zeros((n_parts, k, k))
        self._gf = np.zeros((n_parts, k))
        self._no_rows = np.zeros((0, k))
        self._no_vis = np.zeros((0, n_parts))
        self._vis_p = self._vis_r = self._no_vis  # visibility weights (Problem.start)
        self._vis_weighted = False  # _vis_p holds weights other than 0 and 1 (grouped.applies)
        # (key, stats, normal equations or None) of the pass Problem.start ran, until the next pass
        self._fresh = None
        # (x, points stats at x, the segmentation before) of a speculative trial (trial_cost)
        self._speculation = None
        self._no_stats = np.zeros((0, 3))
        # Options.neutral_prior / lambda_collision: the free rotation columns (their weights'
        # scale) and the weights (set by start)
        self._rotation_cols, self._neutral_cols = _free_tables(model, self.layout, self.free,
                                                               self.options.neutral_joints)
        self._neutral_state = self.free[self._neutral_cols]  # their state indices
        self._neutral_weight = 0.0
        self._collision_weight = 0.0
        self._collisions = _collisions(model, self.layout, self.options.collision_margin) \
            if self.options.lambda_collision > 0 else None
        # (x, _geometry's tuple at x) and (that tuple, collision rows there): an accepted
        # trial's evaluation runs at the trial's state
        self._geometry_at = None
        self._collision_rows = None
        self._no_collision_rows = (np.zeros(0), np.zeros((0, self.free.size)))
        self._no_H, self._no_g = np.zeros((0, 0)), np.zeros(0)  # (H, g) of a cost-only call
        self._fused_tables = None  # fused.run's tables, built at its first run

    @property
    def fine_mode(self):
        """The kernels' mode of the Eq. 15/16 stage (Options.field_residual)."""
        return FIELD_RESIDUAL_MODES[self.options.field_residual]

    @property
    def n_free(self):
        return self.free.size

    def _free_space_segments(self):
        """Segments camera -> point (every k-th point), shortened by the margin."""
        o, P, V = self.options, self.obs.points, self.obs.point_viewpoints
        if V is None or o.lambda_free_space <= 0 or P.shape[0] == 0 or o.free_space_rays <= 0:
            sel = np.zeros(0, np.int64)
        else:
            sel = np.arange(0, P.shape[0], max(1, -(-P.shape[0] // o.free_space_rays)), dtype=np.int64)
            sel = sel[np.all(np.isfinite(V[sel]), axis=1)]
        BO, BU = self.obs.background_origins, self.obs.background_directions
        use = o.background_rays == "on" or (o.background_rays == "auto" and P.shape[0] == 0)
        if BO is None or o.lambda_free_space <= 0 or not use:
            BO = BU = np.zeros((0, 3))
        if sel.size == 0 and len(BO) == 0:  # none (the common case without viewpoints): no arithmetic
            self._fs_index, self._fs_O, self._fs_U = sel, np.zeros((0, 3)), np.zeros((0, 3))
            self._fs_length, self._fs_kind = np.zeros(0), np.zeros(0, np.int64)
            return
        D = P[sel] - V[sel] if sel.size else np.zeros((0, 3))
        L = np.linalg.norm(D, axis=1)
        self._fs_index = sel
        self._fs_O = np.ascontiguousarray(np.concatenate([V[sel] if sel.size else np.zeros((0, 3)), BO]))
        self._fs_U = np.ascontiguousarray(np.concatenate([D / np.maximum(L, 1e-12)[:, None], BU]))
        self._fs_length = np.concatenate([L - o.free_space_margin, np.full(len(BO), BACKGROUND_RAY_LENGTH)])
        self._fs_kind = np.concatenate([np.zeros(sel.size, np.int64), np.ones(len(BO), np.int64)])

    def _geometry(self, x):
        """(Frames, reach, radii, shape, geo, dofg, part spheres) at state x: what the kernels
        take; kept for the next call at the same x."""
        if self._geometry_at is not None and same_state(self._geometry_at[0], x):
            return self._geometry_at[1]
        fr, reach, geo, dofg, sphere = state_geometry(self.model, x, self.layout, self.terms.part_ptr,
                                                      self.terms.part_prims)
        s = self.layout.slices
        radii = np.ascontiguousarray(x[s["radii"]]).reshape(-1, 3)
        shape = np.ascontiguousarray(x[s["shape"]])
        out = (fr, reach, radii, shape, geo, dofg, sphere)
        self._geometry_at = (np.array(x, float, copy=True), out)
        return out

    def primitive_centres(self, x):
        """[n_primitives, 3] world centres of the primitives at state x (the geometry's own
        array: copy it to keep it)."""
        return self._geometry(x)[0].prim_c

    def _run(self, x, segment, want, rows_p=None, rows_r=None, trial=None, points=None):
        """The kernels of every observation type; returns per-type stats arrays.
        trial: (stats, the points' assignment before) of a speculative trial (trial_cost):
        the points' pass segments and evaluates at x and accumulates into `stats` the
        trial's under the previous segmentation; rays and free space run as a trial.
        points: the speculation's points stats at x (evaluate after it): the points' pass
        is not run again."""
        self._fresh = None
        if points is None:
            self._drop_speculation()
        a = self.model.arrays
        fr, reach, radii, shape, geo, dofg, sphere = self._geometry(x)
        n_parts = self.model.n_parts
        sp, sr, sf = np.zeros((n_parts, 3)), np.zeros((n_parts, 3)), np.zeros((n_parts, 3))
        # the rays' and free space's blocks: only their passes write them (without rays or
        # segments they stay zero)
        if self.obs.ray_origins.shape[0]:
            self._Hr[...] = self._gr[...] = 0.0
        if self._fs_O.shape[0]:
            self._Hf[...] = self._gf[...] = 0.0
        if points is None:  # else they hold the speculation's points
            self._Hp[...] = self._gp[...] = 0.0
        common = (geo, dofg, self._terms, self._idx, n_parts, radii, shape, fr.prim_R, fr.prim_c, fr.prim_l,
                  a.prim_part, reach, sphere)
        P, R = self._pt, self._ry
        own_points = P["assign"] if trial is None else trial[1]  # the free-space segments' own parts
        if points is not None:
            sp = points
        elif self.mode == 1 and self.options.model_to_data > 0 and self.obs.points.shape[0]:
            if segment or self._m2d is None:
                self._m2d = self._model_to_data(fr)
            Xm, am = self._m2d
            n = Xm.shape[0]
            points_pass(Xm, *common, False, np.inf, np.inf, self.part_scale, want, self.mode, am.copy(),
                        np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), self._Hp, self._gp, sp,
                        self._no_rows, self._no_vis, self._no_stats)
        if self.obs.points.shape[0] and points is None:
            # a speculative trial: a full pass at x that also judges the trial (points_pass)
            seg_p, want_p, judged = (segment, want, self._no_stats) if trial is None \
                else (True, True, trial[0])
            args = (self.obs.points, *common, seg_p, self.reject, self._search_bound(), self.part_scale,
                    want_p, self.mode, P["assign"], P["resid"], P["weight"], P["dist"], P["geo"], self._Hp,
                    self._gp, sp, self._no_rows if rows_p is None else rows_p)
            if P["assign2"].size:  # Options.fuzzy_segmentation (never a speculative trial)
                fuzzy_points_pass(*args, self.options.fuzzy_segmentation, P["assign2"], P["share"])
            elif GROUPED and grouped.applies(self._grouped_terms, seg_p, want_p, rows_p is not None,
                                             self.mode, self._vis_weighted, self._blend):
                # points_pass's arguments but radii, shape, segment, want, rows (and blend)
                grouped.grouped_points_pass(*args[:6], *args[8:14], *args[15:18], args[19], *args[20:28],
                                            self._vis_p, judged)
            else:
                points_pass(*args, self._vis_p, judged, self._blend)
        if self.obs.ray_origins.shape[0]:
            rays_pass(self.obs.ray_origins, self.obs.ray_directions, *common, segment, self.reject,
                      self.part_scale, want, self.mode, R["assign"], R["t"], R["resid"], R["weight"],
                      R["dist"], R["geo"], self._Hr, self._gr, sr,
                      self._no_rows if rows_r is None else rows_r, self._vis_r, self._blend)
        if self._fs_O.shape[0] and rows_p is None:
            F = self._fs
            n_background = self._fs_O.shape[0] - self._fs_index.size
            own = np.concatenate([own_points[self._fs_index], np.full(n_background, -2, np.int64)])
            free_space_pass(self._fs_O, self._fs_U, self._fs_length, own, self._fs_kind, geo, dofg,
                            self._terms, self._idx, n_parts, radii, shape, fr.prim_R, fr.prim_c, fr.prim_l,
                            sphere, segment, self.part_scale, self._skin_gradient, self.mode, want,
                            F["assign"], F["t"],
                            F["resid"],
                            F["weight"], F["geo"], self._Hf, self._gf, sf, float(self.options.free_space_own))
        self._sf = sf
        return sp, sr

    @property
    def _blend(self):
        """Options.blend_field where the residual is Eq. 15/16's (not the coarse distance)."""
        return bool(self.options.blend_field) and self.mode != 1

    def _search_bound(self):
        """How far the points' segmentation needs exact distances: the rejection distance,
        or restart_near where lm.solve's restart test (unexplained_fraction) reads them."""
        o = self.options
        return max(self.reject, o.restart_near) if o.restarts > 0 else self.reject

    def _drop_speculation(self):
        """A speculative trial (trial_cost) that no evaluation took: back to the
        segmentation before it."""
        if self._speculation is not None:
            self._pt["assign"][:] = self._speculation[2]
            self._speculation = None

    def _model_to_data(self, fr):
        """For every part, its k nearest stereo points (radial distance), forced to that part."""
        k = min(self.options.model_to_data, self.obs.points.shape[0])
        D = np.empty((self.obs.points.shape[0], self.model.n_parts))
        part_distances(self.obs.points, fr.prim_R, fr.prim_c, fr.prim_l, self.model.arrays.prim_part, D)
        near = np.argpartition(D, k - 1, axis=0)[:k]  # [k, n_parts]
        X = np.ascontiguousarray(self.obs.points[near.T.ravel()])
        parts = np.repeat(np.arange(self.model.n_parts, dtype=np.int64), k)
        return X, parts

    def _scales(self, sp, sr):
        return weights.scales(sp, sr, bool(self.options.part_weighting), float(self.coef_points),
                              float(self.coef_rays))

    def skin_gradients(self, x):
        """Per part: the field's gradient at a lone primitive's skin, 2 sqrt(d_T) / l, with l
        the part's mean radius (field units per metre).  They depend only on the radii and
        shape entries of x (Eq. 6): the last ones are kept per model (a tracker's every solve
        has the same)."""
        s = self.layout.slices
        key = (np.ascontiguousarray(x[s["radii"]]).tobytes(), np.ascontiguousarray(x[s["shape"]]).tobytes())
        kept = self.model.__dict__.get("_skin_gradients_kept")
        if kept is None or kept[0] != key:
            fr = self._geometry(x)[0]  # the frames the pass at x (start) takes next
            part, n_parts = self.model.arrays.prim_part, self.model.n_parts
            counts = _per_model(self.model, "_part_sizes_cache", None,
                                lambda: np.maximum(np.bincount(part, minlength=n_parts), 1))
            mean_l = np.bincount(part, fr.prim_l.mean(axis=1), n_parts) / counts
            kept = (key, 2.0 * SQRT_D_SKIN / np.maximum(mean_l, 1e-6))
            self.model.__dict__["_skin_gradients_kept"] = kept
        return kept[1].copy()

    def seed_segmentation(self, points, parts):
        """First guesses of the points' parts for the next pass (which segments them, §3.6,
        as from none): the parts of `points` (a segmentation of nearby points at the state of
        that pass, e.g. the coarse subset's) in each point's SEED_CELL grid cell.  The pass
        finds the same parts (up to ties in rounding), sooner: a problem's first pass from
        none tests every part within the rejection distance (lm.subset_stages)."""
        if self.obs.points.shape[0] and points.shape[0] and self._pt["assign2"].size == 0:
            segmentation_guess(self.obs.points, np.ascontiguousarray(points, float),
                               np.ascontiguousarray(parts, np.int64), SEED_CELL, self._pt["assign"])

    def start(self, x):
        """Fix the Eq. 13 type coefficients at the start state `x` (called by the LM)."""
        o = self.options
        self.coef_points = self.coef_rays = 1.0
        self._skin_gradient = self.skin_gradients(x)
        self._visibility(x)
        if self.mode == 1:
            self.part_scale = np.full(self.model.n_parts, self.coarse_sigma)
        elif o.robust_sigma > 0:
            # Cauchy scale per part: sigma in field units (r / scale ~ distance to the skin / sigma)
            self.part_scale = o.robust_sigma * self._skin_gradient
        else:
            self.part_scale = np.zeros(self.model.n_parts)
        sp, sr = self._run(x, True, True)
        _, _, Pp, Pr = self._scales(sp, sr)
        if o.type_normalisation:
            self.coef_points = weights.type_coefficient(o.lambda_points, (Pp * sp[:, 2]).sum(),
                                                        sp[:, 0].sum())
            self.coef_rays = weights.type_coefficient(o.lambda_rays, (Pr * sr[:, 2]).sum(), sr[:, 0].sum())
        else:
            self.coef_points, self.coef_rays = float(o.lambda_points), float(o.lambda_rays)
        self._neutral_weight = self._collision_weight = 0.0
        normal = None
        if max(o.neutral_prior, o.lambda_collision) > 0.0 and self._rotation_cols.size:
            normal = self._normal_equations(sp, sr, True)
            scale = _seen_median(normal[0], self._rotation_cols)
            self._neutral_weight = o.neutral_prior * scale
            self._collision_weight = o.lambda_collision * scale / 0.01
        # what evaluate(x) would compute again right after (lm.levenberg_marquardt): kept
        self._fresh = (self._pass_key(x), sp, sr, normal)

    def _visibility(self, x):
        """Visibility weights of every point and ray at the start state (visibility.py), and
        none of any ray for an unseen part (Problem.unseen_parts).  A limb hidden behind the
        trunk from every camera is closest to some of the trunk's outline rays; given them,
        Eq. 16 pulls it onto that outline, where it takes more: the global fit drew the demo's
        hidden far arm out to the silhouette's edge, 100-200 mm from where it was, even from
        its true pose (session 35).  Such a ray goes to the closest part that is not unseen
        (the segmentation's "prefer a part visible there"), or to none."""
        o, obs = self.options, self.obs
        self._vis_p = self._vis_r = self._no_vis
        if o.visibility:
            self._visibility_weights(x)
        self._vis_weighted = self._vis_p.shape[0] > 0
        allowed = obs.point_parts
        if allowed is not None and obs.points.shape[0]:
            # the parts each point's colour allows (appearance.py), as visibility weights of 0
            if allowed.shape != (obs.points.shape[0], self.model.n_parts):
                raise InputError(f"point_parts has shape {allowed.shape}, expected "
                                 f"{(obs.points.shape[0], self.model.n_parts)}")
            self._vis_p = allowed if self._vis_p.shape[0] == 0 else self._vis_p * allowed
        if self.unseen_parts.size and obs.ray_origins.shape[0]:
            if self._vis_r.shape[0] == 0:
                self._vis_r = np.ones((obs.ray_origins.shape[0], self.model.n_parts))
            self._vis_r[:, self.unseen_parts] = 0.0

    def _visibility_weights(self, x):
        o, obs = self.options, self.obs
        # hidden parts are marked by a weight below 1, even with no down-weighting asked for
        floor = min(o.visibility_floor, 1.0 - 1e-9)
        if obs.point_viewpoints is not None and obs.points.shape[0]:
            self._vis_p = visibility.visibility(self.model, x, *visibility.point_lines(
                obs.points, obs.point_viewpoints), o.visibility_margin, floor, self.layout)
        if obs.ray_origins.shape[0]:
            self._vis_r = visibility.visibility(self.model, x, *visibility.ray_lines(
                obs.ray_origins, obs.ray_directions, BACKGROUND_RAY_LENGTH), o.visibility_margin, floor,
                self.layout)

    def _pass_key(self, x):
        """What a full pass (_run with segment and want) depends on besides the observations."""
        return (np.array(x, float, copy=True), self.mode, self.reject, self.part_scale, self._vis_p,
                self._vis_r)

    def _normal_equations(self, sp, sr, want):
        """(H, g, cost) of the last pass (per-type stats sp, sr): the per-part blocks scaled by
        the §3.7 and Eq. 13 weights and scattered to the free columns (want=False: cost only)."""
        sf = self._sf
        # free-space rows are field residuals like the points' (the rays' without points)
        coef = self.coef_points if self.obs.points.shape[0] else self.coef_rays
        t = self.terms
        nf = self.n_free
        H, g, sc = np.zeros((nf, nf)), np.zeros(nf), np.empty((3, self.model.n_parts))
        cost = weights.normal_equations(
            sp, sr, sf, self._Hp, self._gp, self._Hr, self._gr, self._Hf, self._gf, t.part_cols, t.part_nact,
            bool(self.options.part_weighting), float(self.coef_points), float(self.coef_rays),
            float(coef * self.options.lambda_free_space), want, H, g, sc)
        return H, g, cost

    def _regularisers(self, x, want, H, g, cost):
        """`cost` plus that at `x` of the collision rows and the neutral prior
        (Options.lambda_collision, neutral_prior; weights fixed by start); with `want`, their
        gradient and Gauss-Newton curvature are added to g and H."""
        r, J = self._no_collision_rows
        if self._collision_weight > 0.0:  # collision.py hinge rows
            geometry = self._geometry(x)  # the last pass's, at the same x
            if self._collision_rows is None or self._collision_rows[0] is not geometry:
                self._collision_rows = (geometry, *self._collisions.rows(geometry[0], self.free))
            r, J = self._collision_rows[1:]
        neutral = self._neutral_weight > 0.0 and self._neutral_cols.size
        return regularisers(cost, self._collision_weight, r, J, self._neutral_weight if neutral else 0.0,
                            self._neutral_cols, x, self._neutral_state, want, H, g)

    def _same_pass(self, key, x):
        now = (self.part_scale, self._vis_p, self._vis_r)
        return (same_state(key[0], x) and key[1] == self.mode and key[2] == self.reject
                and all(a is b for a, b in zip(key[3:], now, strict=True)))

    def evaluate(self, x, want=True, segment=True):
        """Cost, H = J^T P J and g = J^T P r at full state `x` (segmentation and §3.7 weights
        recomputed here unless segment=False, which reuses the previous assignment)."""
        fresh, self._fresh = self._fresh, None
        normal = None
        spec = self._speculation
        if segment and want and fresh is not None and self._same_pass(fresh[0], x):
            sp, sr, normal = fresh[1:]  # start(x) just ran this pass: its buffers hold it
        elif segment and want and spec is not None and same_state(spec[0], x):
            self._speculation = None  # the accepted speculative trial did the points' pass
            sp, sr = self._run(x, segment, want, points=spec[1])
        else:
            sp, sr = self._run(x, segment, want)
        H, g, cost = normal if normal is not None else self._normal_equations(sp, sr, want)
        cost = self._regularisers(x, want, H, g, cost)
        U, O = self.obs.ray_directions, self.obs.ray_origins
        return Evaluation(
            cost=cost, H=H, g=g, point_part=self._pt["assign"].copy(), ray_part=self._ry["assign"].copy(),
            point_residual=self._pt["resid"].copy(), ray_residual=self._ry["resid"].copy(),
            ray_points=O + self._ry["t"][:, None] * U if U.shape[0] else np.zeros((0, 3)),
            point_counts=sp[:, 0].copy(),
            ray_counts=sr[:, 0].copy(), free_space_counts=self._sf[:, 0].copy(),
            stats={"point_weight": self._pt["weight"].copy(), "ray_weight": self._ry["weight"].copy(),
                   "point_distance": self._pt["dist"].copy(), "ray_distance": self._ry["dist"].copy(),
                   "point_skin_distance": self._pt["geo"].copy(),
                   "ray_skin_distance": self._ry["geo"].copy()})

    def trial_cost(self, x, speculate=False):
        """evaluate(x, want=False, segment=False).cost (the previous segmentation and §3.7
        weights; what an LM trial step is judged by) without building an Evaluation.

        speculate (the LM expects the step to be accepted): the stereo points' pass also
        segments them anew and computes their normal equations at x (residuals.points_pass,
        trial_stats), so that evaluate(x) next runs only the rays' and free space's; if
        anything else follows, the previous segmentation is put back.  The same cost and
        the same evaluation, bit for bit (tests/solver/test_speed_paths.py); a rejected
        step costs a full points' pass instead of a trial's.  Not with model_to_data or
        fuzzy segmentation."""
        self._drop_speculation()
        trial = None
        plain = not (self.mode == 1 and self.options.model_to_data > 0) and self._pt["assign2"].size == 0
        if speculate and self.obs.points.shape[0] and plain:
            trial = (np.zeros((self.model.n_parts, 3)), self._pt["assign"].copy())
        sp, sr = self._run(x, False, False, trial=trial)
        if trial is not None:
            self._speculation = (np.array(x, float, copy=True), sp, trial[1])
            sp = trial[0]
        _, _, cost = self._normal_equations(sp, sr, False)
        return self._regularisers(x, False, self._no_H, self._no_g, cost)

    def rows(self, x, segment=True):
        """Unweighted residuals and dense Jacobian rows over the free parameters, points
        then rays: (r [n_obs], J [n_obs, n_free], parts [n_obs]); rejected rows are zero.
        With fuzzy segmentation, each point's row on its closest part only."""
        n, m = self.obs.points.shape[0], self.obs.ray_origins.shape[0]
        k = self.terms.max_act
        rp, rr = np.zeros((n, k)), np.zeros((m, k))
        self._run(x, segment, False, rp, rr)
        parts = np.concatenate([self._pt["assign"], self._ry["assign"]])
        J = np.zeros((n + m, self.n_free))
        compact = np.concatenate([rp, rr])
        for o in range(n + m):
            bp = parts[o]
            if bp >= 0:
                nact = self.terms.part_nact[bp]
                J[o, self.terms.part_cols[bp, :nact]] = compact[o, :nact]
        r = np.concatenate([self._pt["resid"], self._ry["resid"]])
        return r, J, parts

    def normal_equations(self, x, pose=None):
        """The per-frame normal-equation pieces for a block-arrow global fit: with `pose`
        the state indices of this frame's own parameters (default: the pose slices), returns
        dict(H_pp, H_ps, H_ss, g_p, g_s, cost, pose_cols, shared_cols) where *_p are the free
        pose columns and *_s all other free columns (skeleton, radii, shape)."""
        ev = self.evaluate(x)
        pose = np.arange(self.layout.n_pose) if pose is None else np.asarray(pose)
        is_pose = np.isin(self.free, pose)
        ip, is_ = np.flatnonzero(is_pose), np.flatnonzero(~is_pose)
        H = ev.H
        return {"H_pp": H[np.ix_(ip, ip)], "H_ps": H[np.ix_(ip, is_)], "H_ss": H[np.ix_(is_, is_)],
                "g_p": ev.g[ip], "g_s": ev.g[is_], "cost": ev.cost,
                "pose_cols": self.free[ip], "shared_cols": self.free[is_], "evaluation": ev}
