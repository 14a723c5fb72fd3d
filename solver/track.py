"""Tracking a sequence frame by frame (§3.1 "Tracking", §3.5), with lost-track handling.

At each frame the pose parameters (root + joint angles) are fitted to that frame's
observations, starting from the previous result.  Following §3.5 and the refinement the
paper leaves as future work, the frame is solved twice: from the smoothed constant-velocity
prediction over the previous n = 5 frames (solver/prediction.py) and from the unpredicted
state (the previous result); the solution with the smaller residual is kept.  Both go
through the solver's cheap stages (coarse stages and the first Eq. 15 iterations on a
1,000-point subset, lm.subset_stages); where they end there within TrackOptions.agreement
of each other, only the better is solved on to the end (lm.finish), else both are.

Each frame gets a status:
- ``tracked``: the kept solution explains the data as well as the sequence so far does;
- ``recovered``: it did not, and a restart (from perturbed previous / predicted states)
  found a solution that does; or a limb that the solution had lost (hidden, then seen
  again, its points left unexplained) was put back on its points (`Tracker._reacquire`);
- ``lost``: nothing explained the data; the best state found is kept (never NaN).  A frame
  with no observations at all is *bridged* by the prediction (status ``lost``, `bridged`).

Joint DoFs that no observation sees keep their last value (TrackOptions.min_support);
once a whole sequence is tracked, `bridge_held` fills each such run between the frames
that saw the DoF on either side, from the principal components of the rest of the motion
(PCA gap filling; linear interpolation where they predict nothing).  The global fit is
told which DoFs were held (fit.fit_sequence's `unseen`).

Lost frames do not enter the prediction history, so the next frame is predicted from the
last good ones.  `Tracker` is step-wise (the Blender operator drives it frame by frame and
can `reset` it to a pose the artist corrected, the paper's interactive correction);
`track` runs a whole list of frames.
"""

import time
from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit

from ..errors import Cancelled, SolverError
from ..progress import call
from . import lm, parallel
from .appearance import Appearance, learn, with_point_parts
from .field import part_distances
from .kinematics import dof_support, frames, named_joint_positions
from .prediction import HISTORY, constant_velocity
from .problem import Options, tracking_options
from .state import StateLayout

TRACKED, RECOVERED, LOST = "tracked", "recovered", "lost"
# (base, middle, end) named joints of each limb (TrackOptions.reacquire_points)
LIMB_CHAINS = (("l_shoulder", "l_elbow", "l_wrist"), ("r_shoulder", "r_elbow", "r_wrist"),
               ("l_hip", "l_knee", "l_ankle"), ("r_hip", "r_knee", "r_ankle"))


@dataclass
class TrackOptions:
    # problem.Options: from the previous frame or the prediction the start is close, and a
    # few iterations per frame suffice (more let unobserved limbs drift; measured on the demo).
    # No §3.7 part weights: they give a part with few observations as much total weight as
    # any other, and the few a hidden limb gets are other parts' (the walk's far arm takes
    # 10-170 torso, pelvis and near-thigh points per frame).  Fitted MPJPE over 4 capture
    # samples with / without them: walk 73.7 / 51.7, ring 40.6 / 30.2 (3 samples), ring with
    # true masks 37.0 / 30.2, fast 113 / 115, arms 18.7 / 19.1 mm (README, "Results").
    # The first 5 Eq. 15 iterations on the 1,000-point subset (Options.subset_iterations).
    # 7 there and 3 on every point (session 27): `bench track` faster, capture samples the
    # same to noise (fast -0.85 mm, standard error 0.78), but a limb re-acquired or found
    # by the recentred solves ends 5-10 cm off (tests/solver/test_track.py)
    solver: object = field(default_factory=lambda: tracking_options(
        max_iterations=10, subset_iterations=5, part_weighting=False))
    history: int = HISTORY                # n of §3.5
    use_prediction: bool = True           # solve from the prediction too and keep the better
    # ... but where both starts' cheap stages (lm.subset_stages: the coarse stage and the
    # first subset_iterations on the 1,000-point subset) end with every named joint within
    # `agreement` of each other, they are in one basin and only the one whose subset
    # solution scores better (frame_score) is solved on every observation (lm.finish).
    # Elsewhere both are, and the better final solution is kept.  On `bench track`'s walk
    # (model-made, 4,000 points) the cheap stages end 9 mm apart (median; 22 mm at the 75th
    # percentile) and its 4,000-point passes drop from 11.3 to 7.0 a frame; on the captures
    # 32 mm (walk) and 122 mm (fast) apart, so little changes there.  Always finishing only
    # the better: fast sample 4's worst bone 3.5 % off (README "Results", session 17)
    agreement: float = 0.02               # m
    # A frame is lost when its median inlier distance to the model exceeds both max_distance
    # and distance_factor times the sequence's typical one, or its inlier ratio falls below
    # min_inlier_ratio times the typical one ("typical" = median over the good frames so far).
    max_distance: float = 0.04            # m
    distance_factor: float = 1.5
    min_inlier_ratio: float = 0.6
    # a frame whose best inlier ratio falls below recentre_ratio times the typical one is
    # also solved from the prediction moved by the shift of the data's centroid since the
    # last good frame (a jump or a fast step outruns the constant-velocity prediction).
    # 0.95 (was 0.9) with the two recentred solves below: walk 69.2 -> 56.8 mm over 16
    # capture samples (7 better, 2 worse), fast 56.9 -> 54.4 (8; 3 better, none worse), the
    # ring with its masks 21.4 -> 22.2 (2), without them unchanged
    recentre_ratio: float = 0.95
    # ... both with the tracker's solver options and with the coarse stages of a far start
    # (Options' own: Cauchy 20, 10, 3 cm, rejection 1, 0.5, 0.2 m, twists and distal joints
    # held early), keeping the better: the limbs outrun the prediction as much as the root
    # does.  Fast (its jump), fitted MPJPE over 8 capture samples: 67.4 -> 56.9 mm (7
    # better); the walk and the ring unchanged (README, "Results").  None: only the first
    recentre_coarse: tuple = field(default_factory=lambda: (Options.coarse_schedule, Options.coarse_hold))
    restarts: int = 6                     # recovery attempts of a lost frame
    restart_angle: float = 0.35           # rad: perturbation of the joint angles in a restart
    restart_translation: float = 0.05     # m: perturbation of the root position in a restart
    # limb re-acquisition: a cluster of at least reacquire_points stereo points that the
    # solution leaves unexplained (rejected, in voxels of reacquire_cell holding >= 3 of
    # them) between reacquire_gap and reacquire_near from the body, within a limb's reach of its
    # shoulder or hip, is tried as that limb: its wrist or ankle is put on the cluster's
    # farthest point (fit_pose_to_joints over the limb's DoFs) and the frame solved again
    # from there; kept if its frame score is lower, the limb then explains at least
    # reacquire_share of those points and the rest of the frame is explained nearly as well
    # (reacquire_rest; else an object held near the body takes an arm).  0: off
    reacquire_points: int = 25
    reacquire_cell: float = 0.08          # m
    reacquire_gap: float = 0.1            # m: how far from every part the cluster must be ...
    reacquire_near: float = 0.3           # m: ... and how near (farther: not this body)
    reacquire_share: float = 0.8          # of the cluster's points within reach the limb must take
    reacquire_rest: float = 0.05          # how much worse the rest of the frame may be explained
    # §4 "decide whether to let the data guide the fitting or ... where no data is
    # available": joint DoFs that move fewer than min_support observations keep their last
    # tracked value (a constant-velocity prediction runs away over a long occlusion)
    min_support: int = 25
    # ... and the rest is solved again around them from the solution with those joints put
    # back: changes to `solver` for that solve.  Only the held limb moved, and a limb with
    # too little data to move it; no coarse stage and no subset then, 5 iterations on every
    # observation.  Against the whole schedule again (session 12, capture samples on this
    # machine): tracking 25 % faster on the walk (12 samples) and 20 % on the fast (16),
    # fitted MPJPE walk 19.11 -> 19.52 mm (per-sample differences +0.41, standard error
    # 0.64), fast 52.46 -> 51.94 (-0.52, 2.70): within the spread (README, "Results")
    held_solver: dict = field(default_factory=lambda: dict(coarse_iterations=0, subset_iterations=0,
                                                            max_iterations=5))
    # ... where a part's silhouette rays count only if they come from cameras at least this
    # many degrees apart as seen from it (view_supported_rays; in frames with stereo points).
    # The walk's far arm, hidden behind the torso from the stereo pair, keeps ~20 of the
    # torso's outline rays per part (at frame 3, 18 of the far upper arm's 21) and drifted
    # into the body with them.  Fitted MPJPE, mean over capture samples 0-3, with / without,
    # the tracker's Eq. 15 in its distance form: walk 40.8 / 56.9, fast 74.7 / 89.0, arms
    # 18.4 / 18.4; with f - 1/2: walk 55.2 / 52.9, fast 73.2 / 100.5; the 4-camera ring
    # (views 60 deg apart) is unaffected (README, "Results")
    support_views: float = 20.0
    # the points' colours rule out the parts they cannot belong to (appearance.py), learnt
    # from the frames tracked so far (appearance.learn: each point near one part only).  A
    # hidden hand no longer takes the trousers' points
    appearance: bool = True
    seed: int = 0


@dataclass
class FrameTrack:
    """The tracking result of one frame."""

    index: int
    state: np.ndarray
    status: str
    # which start won: "previous", "predicted", "recentred", "recentred wide", "restart <k>",
    # "reacquired <wrist or ankle>" (Tracker._reacquire), "bridged"
    start: str = "previous"
    bridged: bool = False            # no observations: the state is the prediction
    distance: float = 0.0            # m, median radial distance of the inliers to the model
    inlier_ratio: float = 0.0        # observations used / observations given
    score: float = 0.0               # mean capped squared distance over all observations (m^2)
    cost: float = 0.0                # the LM's weighted cost
    iterations: int = 0
    solver_status: str = ""
    n_points: int = 0
    n_rays: int = 0
    seconds: float = 0.0
    held: list = field(default_factory=list)   # DoF names held at the last value (no data)
    # DoF names whose value bridge_held interpolated (held here, seen before and after)
    interpolated: list = field(default_factory=list)


def limb_tables(model, layout, support):
    """Per limb of LIMB_CHAINS: (chain, its named joints' indices, its DoFs' state indices,
    the body parts those DoFs move) -- what Tracker._reacquire needs of it."""
    names = list(model.named_joint_names)
    out = []
    for chain in LIMB_CHAINS:
        dofs = [k for k, name in enumerate(layout.names[:model.n_dof]) if name.split(".")[0] in chain]
        out.append((chain, [names.index(j) for j in chain], dofs,
                    np.flatnonzero(support[dofs].max(axis=0) > 0)))
    return out


def _distances(result, reject_distance):
    """(capped, inlier distances) of an LM result's observations (stereo points, then rays):
    each one's geometric distance to the model (m) capped at `reject_distance`, which rejected
    observations count as, and the uncapped distances of those used; None without an
    evaluation."""
    ev = result.evaluation
    if ev is None:
        return None
    d = np.concatenate([ev.stats["point_distance"], ev.stats["ray_distance"]])
    used = np.concatenate([ev.point_part, ev.ray_part]) >= 0
    capped = np.minimum(np.abs(d), reject_distance)
    capped[~used] = reject_distance
    return capped, np.abs(d[used])


@njit(cache=True, nogil=True)
def _median(x):
    """np.median of a 1-D float array, the same value (the middle one, or the mean of the two
    middle ones), by selection in a copy: ~3x faster than numpy's at 4,000 entries."""
    return np.median(x)


def capped_distances(result, reject_distance):
    """Per observation (stereo points, then rays) of an LM result: its geometric distance to
    the model (m), capped at `reject_distance`, which rejected observations count as; None
    without an evaluation."""
    both = _distances(result, reject_distance)
    return None if both is None else both[0]


def frame_score(result, reject_distance):
    """(score, median inlier distance, inlier ratio) of an LM result, comparable across start
    states: distances are geometric (metres), rejected observations count as `reject_distance`."""
    both = _distances(result, reject_distance)
    if both is None or both[0].size == 0:
        return np.inf, np.inf, 0.0
    capped, inlier = both
    median = float(_median(inlier)) if inlier.size else np.inf
    return float(np.mean(capped ** 2)), median, float(inlier.size / capped.size)


def view_supported_rays(ray_part, origins, ray_points, n_parts, min_angle_deg):
    """Per body part, its silhouette rays where they come from cameras at least
    min_angle_deg apart as seen from the part (its rays' X*), else 0: the rays of one
    viewpoint (or of a narrow stereo pair) fix a limb across the line of sight only, not its
    depth, and those next to the torso's outline are the torso's."""
    out = np.zeros(n_parts)
    if ray_part.size == 0:  # no rays (stereo points only): nothing to count, no loop over the parts
        return out
    cos_max = np.cos(np.radians(min_angle_deg))
    for bp in range(n_parts):
        sel = ray_part == bp
        if not sel.any():
            continue
        cams = np.unique(origins[sel], axis=0)
        if cams.shape[0] < 2:
            continue
        V = cams - ray_points[sel].mean(axis=0)
        V /= np.maximum(np.linalg.norm(V, axis=1, keepdims=True), 1e-12)
        if np.min(V @ V.T) <= cos_max:
            out[bp] = sel.sum()
    return out


class Tracker:
    """Step-wise tracker of one sequence (pose parameters only)."""

    def __init__(self, model, start_state, options=None, start_frame=False):
        """start_frame: `start_state` estimates the first frame to be tracked itself (an
        initialisation of that frame), not the frame before it; it then leaves the history
        once that frame is tracked, so it adds no false velocity to the prediction."""
        self.model = model
        self.start_frame = start_frame
        self.layout = StateLayout(model)
        self.options = options or TrackOptions()
        self.pose = self.layout.select("pose")
        self.support = dof_support(model)
        self.limbs = limb_tables(model, self.layout, self.support)
        self.rng = np.random.default_rng(self.options.seed)
        # the body parts' colours, learnt as the tracking goes (TrackOptions.appearance)
        self.appearance = Appearance(model.n_parts) if self.options.appearance else None
        self.reset(start_state)

    def reset(self, state):
        """Restart from `state` (e.g. a pose corrected by hand): it becomes the whole history."""
        self.history = [self.layout.check(np.array(state, float, copy=True))]
        self.inlier_ratios = []
        self.distances = []
        # the last good frame's observations (its state: self.state), whose data-to-model
        # centroid offset _recentred needs (_centroid_offset: computed there, in the few
        # frames that recentre)
        self.last_good_observations = None

    def _centroid_offset(self, observations, x):
        """Centroid of the stereo points minus the model's (primitive centres) at state x."""
        if observations.points.shape[0] == 0:
            return None
        model_centre = frames(self.model, x, self.layout).prim_c.mean(axis=0)
        P = observations.points
        return np.array([_median(P[:, k]) for k in range(3)]) - model_centre

    def _recentred(self, observations, predicted):
        """The prediction moved so that the data-to-model centroid offset is the last good one."""
        if self.last_good_observations is None:
            return None
        before = self._centroid_offset(self.last_good_observations, self.state)
        now = self._centroid_offset(observations, predicted)
        if before is None or now is None:
            return None
        x = predicted.copy()
        x[:3] += now - before
        return np.clip(x, self.layout.lower, self.layout.upper)

    @property
    def state(self):
        return self.history[-1]

    def predicted(self):
        o = self.options
        if not o.use_prediction or len(self.history) < 2:
            return self.state.copy()
        return constant_velocity(self.history, o.history, self.layout.lower, self.layout.upper)

    def _solve(self, observations, start, label):
        stages = lm.subset_stages(self.model, observations, start, "pose", self.options.solver)
        return self._finish(observations, start, stages, label)

    def _finish(self, observations, start, stages, label):
        """_solve from `start` after its cheap stages `stages` (lm.subset_stages)."""
        result = lm.finish(stages)
        held = self._unobserved(result, observations)
        if held.size:
            # unobserved joints keep their last value; the rest is re-fitted around them
            x = result.x.copy()
            x[held] = self.state[held]
            free = np.setdiff1d(self.pose, held)
            result = lm.solve(self.model, observations, x, free,
                              replace(self.options.solver, **self.options.held_solver))
        x = result.x if np.all(np.isfinite(result.x)) else start
        score, distance, ratio = frame_score(result, self.options.solver.reject_distance)
        return dict(x=x, result=result, score=score, distance=distance, ratio=ratio, label=label, held=held)

    def _solve_all(self, observations, jobs):
        """_solve from every (start, label, solver options or None) of `jobs`, in their
        order: the cheap stages from each start (lm.subset_stages; on several cores,
        parallel.py, with the same results as one after the other), then the full stage
        (lm.finish) from each, or, where the cheap stages agree (_agree), only from the one
        whose subset solution scores best (frame_score), the one candidate returned."""
        solver = self.options.solver
        stages = parallel.map_ordered(
            lambda job: lm.subset_stages(self.model, observations, job[0], "pose", job[2] or solver), jobs)
        if len(jobs) > 1 and all(st.result is not None for st in stages) and self._agree(stages):
            k = min(range(len(jobs)), key=lambda j: frame_score(stages[j].result, solver.reject_distance)[0])
            return [self._finish(observations, jobs[k][0], stages[k], jobs[k][1])]
        return parallel.map_ordered(lambda j: self._finish(observations, jobs[j][0], stages[j], jobs[j][1]),
                                    range(len(jobs)))

    def _agree(self, stages):
        """Do the cheap stages' solutions (lm.Stages) put every named joint within
        TrackOptions.agreement of each other?"""
        joints = [named_joint_positions(self.model, st.state, self.layout) for st in stages]
        return all(np.linalg.norm(j - joints[0], axis=1).max() <= self.options.agreement for j in joints[1:])

    def _unobserved(self, result, observations):
        """Joint DoFs (not the root) whose moving parts carry fewer than min_support
        observations at the solution (silhouette rays count where they see the part from
        views support_views apart, or in frames without stereo points)."""
        ev = result.evaluation
        if ev is None or self.options.min_support <= 0:
            return np.zeros(0, np.int64)
        rays = ev.ray_counts
        if ev.point_counts.sum() > 0 and self.options.support_views > 0:
            rays = view_supported_rays(ev.ray_part, observations.ray_origins, ev.ray_points, len(rays),
                                       self.options.support_views)
        counts = ev.point_counts + rays
        if ev.free_space_counts is not None:  # a limb in front of the observed surface must move
            counts = counts + ev.free_space_counts
        seen = self.support @ counts
        return np.flatnonzero((seen < self.options.min_support) & (np.arange(len(seen)) >= 6))

    def _unexplained_far(self, observations, c):
        """Indices of the stereo points that solution `c` rejects, that lie in voxels
        (reacquire_cell) holding at least 3 of them, farther than reacquire_gap from every body
        part (not a misfit of its skin) and within reacquire_near of one (not someone or
        something else): a piece of this body that the model has left."""
        none = np.zeros(0, np.int64)
        ev = c["result"].evaluation
        o = self.options
        if ev is None or ev.point_part.size != observations.points.shape[0]:
            return none
        index = np.flatnonzero(ev.point_part < 0)
        if index.size < o.reacquire_points:
            return none
        index = index[lm.clustered(observations.points[index], o.reacquire_cell)]
        if index.size < o.reacquire_points:
            return none
        # the segmentation's radial distance to the closest part (§3.6, field.closest_part's)
        fr = frames(self.model, c["x"], self.layout)
        d = np.empty((index.size, self.model.n_parts))
        part_distances(np.ascontiguousarray(observations.points[index]), fr.prim_R, fr.prim_c, fr.prim_l,
                       self.model.arrays.prim_part, d)
        d = d.min(axis=1)
        return index[(d > o.reacquire_gap) & (d <= o.reacquire_near)]

    def _reacquire(self, observations, best):
        """Limb re-acquisition (TrackOptions.reacquire_points): a limb the tracking lost (e.g.
        hidden, then seen again) whose points the solution leaves unexplained, away from the
        body, is put on them and the frame solved again; kept if its frame score is lower, the
        limb now explains most of those points (reacquire_share) and the rest of the frame
        nearly as well as before (reacquire_rest).  Returns `best` itself when nothing won."""
        from .joint_fit import fit_pose_to_joints

        o = self.options
        index = self._unexplained_far(observations, best)
        if index.size < o.reacquire_points:
            return best
        for chain, joints, dofs, parts in self.limbs:
            U = observations.points[index]
            x = best["x"]
            base, middle, end = named_joint_positions(self.model, x, self.layout)[joints]
            reach = 1.1 * (np.linalg.norm(middle - base) + np.linalg.norm(end - middle))
            d = np.linalg.norm(U - base, axis=1)
            near = d <= reach
            if near.sum() < o.reacquire_points:
                continue
            far = U[near][np.argmax(d[near])]
            try:
                seed, _ = fit_pose_to_joints(self.model, x, {chain[2]: far}, free=dofs, init_root=False)
            except (SolverError, ValueError, np.linalg.LinAlgError):  # a hypothesis less
                continue
            c = self._solve(observations, seed, f"reacquired {chain[2]}")
            ev = c["result"].evaluation
            if ev is None:
                continue
            taken = np.isin(ev.point_part[index[near]], parts).mean()
            rest = np.ones(observations.n, bool)
            rest[index[near]] = False
            r = o.solver.reject_distance
            before = np.mean(capped_distances(best["result"], r)[rest] ** 2)
            after = np.mean(capped_distances(c["result"], r)[rest] ** 2)
            if (c["score"] < best["score"] and taken >= o.reacquire_share
                    and after <= (1.0 + o.reacquire_rest) * before):
                best = c
                index = index[ev.point_part[index] < 0]  # what the next limbs may still take
                if index.size < o.reacquire_points:
                    break
        return best

    def _good(self, c):
        o = self.options
        ratio = np.median(self.inlier_ratios) if self.inlier_ratios else 1.0
        distance = np.median(self.distances) if self.distances else 0.0
        return (c["distance"] <= max(o.max_distance, o.distance_factor * distance)
                and c["ratio"] >= o.min_inlier_ratio * ratio)

    def _restart_states(self, predicted):
        o = self.options
        n_pose = self.layout.n_pose
        for k in range(o.restarts):
            base = (self.state if k % 2 == 0 else predicted).copy()
            base[6:n_pose] += self.rng.uniform(-o.restart_angle, o.restart_angle, n_pose - 6)
            base[0:3] += self.rng.uniform(-o.restart_translation, o.restart_translation, 3)
            yield np.clip(base, self.layout.lower, self.layout.upper), f"restart {k + 1}"

    def step(self, index, observations):
        """Track frame `index` (solver Observations, or None for no data); returns a FrameTrack."""
        t0 = time.perf_counter()
        predicted = self.predicted()
        n_points = 0 if observations is None else observations.points.shape[0]
        n_rays = 0 if observations is None else observations.ray_origins.shape[0]
        if observations is None or observations.n == 0:
            return FrameTrack(index, predicted, LOST, "bridged", bridged=True, n_points=n_points,
                              n_rays=n_rays, solver_status="no observations",
                              seconds=time.perf_counter() - t0)
        observations = with_point_parts(observations, self.appearance)
        jobs = [(self.state, "previous", None)]
        if self.options.use_prediction and len(self.history) >= 2:
            jobs.append((predicted, "predicted", None))
        best = min(self._solve_all(observations, jobs), key=lambda c: c["score"])
        if self.inlier_ratios and best["ratio"] < self.options.recentre_ratio * np.median(self.inlier_ratios):
            start = self._recentred(observations, predicted)
            if start is not None:
                jobs = [(start, "recentred", None)]
                if self.options.recentre_coarse is not None:
                    schedule, hold = self.options.recentre_coarse
                    jobs.append((start, "recentred wide",
                                 replace(self.options.solver, coarse_schedule=schedule, coarse_hold=hold)))
                for c in self._solve_all(observations, jobs):
                    if c["score"] < best["score"]:
                        best = c
        status = TRACKED
        if best["result"].status == lm.Status.NO_OBSERVATIONS:
            # every observation is far from the model: nothing to fit, bridge with the prediction
            return FrameTrack(index, predicted, LOST, "bridged", bridged=True, n_points=n_points,
                              n_rays=n_rays, inlier_ratio=0.0, solver_status=best["result"].message,
                              seconds=time.perf_counter() - t0)
        if not self._good(best):
            for start, label in self._restart_states(predicted):
                c = self._solve(observations, start, label)
                if c["score"] < best["score"]:
                    best = c
                if self._good(best):
                    break
            status = RECOVERED if self._good(best) else LOST
        if status != LOST and self.options.reacquire_points > 0:
            again = self._reacquire(observations, best)
            if again is not best:
                best, status = again, RECOVERED
        result = best["result"]
        track = FrameTrack(index, best["x"], status, best["label"], distance=best["distance"],
                           inlier_ratio=best["ratio"], score=best["score"], cost=result.cost,
                           iterations=result.iterations, solver_status=result.message, n_points=n_points,
                           n_rays=n_rays, seconds=time.perf_counter() - t0,
                           held=[self.layout.names[k] for k in best.get("held", [])])
        if status != LOST:
            if self.start_frame:  # the initialisation was of this very frame
                self.history, self.start_frame = [], False
            self.history = (self.history + [best["x"]])[-max(self.options.history, 2):]
            self.inlier_ratios.append(best["ratio"])
            self.distances.append(best["distance"])
            self.last_good_observations = observations
            if status == TRACKED:
                self.learn_appearance(observations, best["x"])
        return track

    def learn_appearance(self, observations, x):
        """Add a tracked frame's points to the parts' colours (appearance.learn at state x):
        step() does after every TRACKED frame; a caller continuing an earlier run (the
        add-on's re-tracked sub-range) replays that run's tracked frames."""
        if self.appearance is not None:
            learn(self.model, [x], [observations], appearance=self.appearance)


def track(model, frames, start_state, options=None, progress=None, start_frame=False, appearance=None):
    """Track `frames`, a list of (index, solver Observations or None), from `start_state`
    (with start_frame, an estimate of the first of those frames; else of the frame before).
    An entry's observations may also be a function of the predicted state returning them
    (observations that depend on the model, e.g. silhouettes it seeds).  `appearance`: the
    parts' colours learnt so far (an appearance.Appearance the tracker goes on learning
    into, e.g. shared by a sequence's forward and backward passes), else a new one
    (TrackOptions.appearance).

    Returns the list of FrameTrack.  If `progress` raises `Cancelled`, the exception carries
    the frames tracked so far in `err.results` (nothing computed is lost)."""
    tracker = Tracker(model, start_state, options, start_frame)
    if appearance is not None and tracker.appearance is not None:
        tracker.appearance = appearance
    results = []
    for k, (index, observations) in enumerate(frames):
        try:
            call(progress, k / max(len(frames), 1), f"frame {index}")
        except Cancelled as err:
            err.results = results
            raise
        if callable(observations):
            observations = observations(tracker.predicted())
        results.append(tracker.step(index, observations))
    call(progress, 1.0, f"{len(results)} frames")
    return results


def _runs(mask):
    """(start, stop) of each run of True in a 1-D bool array."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2], strict=True))


def motion_basis(train):
    """(mean, scale, singular values, right singular vectors) of the standardised rows
    `train` (frames x DoFs): the principal components of a motion."""
    mu = train.mean(axis=0)
    sd = train.std(axis=0) + 1e-3  # rad: a DoF that barely moves is not divided into noise
    _, sv, Vt = np.linalg.svd((train - mu) / sd, full_matrices=False)
    return mu, sd, sv, Vt


def pca_predict(basis, X, missing, k, ridge=1e-3):
    """The entries `missing` (bool per column) of the rows of X from their other entries, by
    the k leading principal components of a motion (motion_basis): the component scores are
    fitted to the observed entries (ridge-damped least squares) and the missing ones read
    off the reconstruction (Federolf 2013, "A novel approach to solve the missing marker
    problem in marker-based motion analysis that exploits the segment coordination patterns
    in multi-limb motion data").  k = 0: the mean."""
    mu, sd, sv, Vt = basis
    k = min(k, sv.size)
    if k == 0:
        return np.broadcast_to(mu[missing], (X.shape[0], int(missing.sum()))).copy()
    V = Vt[:k].T
    A = V[~missing]
    Z = (X[:, ~missing] - mu[~missing]) / sd[~missing]
    damping = ridge * float(sv[:k] @ sv[:k]) / max(1, Vt.shape[1])
    scores = np.linalg.solve(A.T @ A + damping * np.eye(k), A.T @ Z.T).T
    return scores @ V[missing].T * sd[missing] + mu[missing]


def fill_run(basis, X, missing, k, before, after, w):
    """Missing entries of the run X (rows = its frames) by pca_predict, its error at the
    observed frames `before` and `after` the run interpolated linearly across it (at the
    fractions `w` of the way from one to the other) and removed, so the fill meets both
    (k = 0: linear interpolation between them)."""
    P = pca_predict(basis, np.vstack([before, X, after]), missing, k)
    w = np.asarray(w, float)[:, None]
    return P[1:-1] + (1 - w) * (before[missing] - P[0]) + w * (after[missing] - P[-1])


def fill_rank(positions, rows, missing, max_rank, block=2, tests=40):
    """The number of principal components (0..max_rank) that best predicts the `missing`
    columns of `rows` (the states at track `positions`) from their other columns, each of up
    to `tests` of them left out together with the frames within `block` of it (neighbouring
    frames are near copies); 0 (linear interpolation) when too few remain."""
    errors = np.zeros(max_rank + 1)
    counted = 0
    for t in np.unique(np.linspace(0, len(positions) - 1, min(tests, len(positions))).astype(int)):
        keep = np.abs(positions - positions[t]) > block
        if keep.sum() < max_rank + 3:
            continue
        basis, row = motion_basis(rows[keep]), rows[t:t + 1]
        counted += 1
        for k in range(max_rank + 1):
            e = pca_predict(basis, row, missing, k) - row[:, missing]
            errors[k] += float(np.mean(e * e))
    return int(np.argmin(errors)) if counted else 0


def bridge_held(tracks, layout, max_rank=6, window=120):
    """`tracks` (in frame order) with every DoF that was held over a run of frames
    (FrameTrack.held: no observation saw the parts it moves, so the tracker kept its last
    value) filled in between the frames on either side of the run, where it was observed.
    Beyond the paper (§3.5 holds nothing), as mocap software fills a marker's gaps from the
    other markers (Federolf 2013): over the up to `window` frames nearest the run where the
    held DoFs (those of a limb, held over the same frames) were observed (not lost), the
    principal components of the joint angles they and the DoFs observed throughout the run
    take; the held DoFs are predicted from the others with the number of components
    (0..max_rank) that predicts them best on those frames (fill_rank), and the
    prediction is shifted to meet the observed values on both sides (fill_run).  With no
    component chosen this is linear interpolation in frame number (FrameTrack.index).  A hidden limb then
    moves as the rest of the body said it moved while it was seen (the walk's far arm swings
    with the near one), instead of freezing and snapping back.  Runs at either end of the
    tracks, or next to a lost frame, keep the held value.  The filled DoFs are listed in
    FrameTrack.interpolated; the result is clipped to the joint limits."""
    n = len(tracks)
    if n < 3:
        return list(tracks)
    held = np.zeros((n, layout.size), bool)
    for f, t in enumerate(tracks):
        for name in t.held:
            held[f, layout.index(name)] = True
    states = np.array([t.state for t in tracks], float)
    index = np.array([t.index for t in tracks], float)
    filled = states.copy()
    lost = np.array([t.status == LOST for t in tracks])
    joints = np.arange(6, layout.n_pose)  # joint angles (the root says nothing of a limb)
    bridged = np.zeros_like(held)
    groups = {}  # DoFs held over the same run and seen in the same frames (a limb) go together
    for k in np.flatnonzero(held.any(axis=0)):
        for f, g in _runs(held[:, k]):
            groups.setdefault((f, g, held[:, k].tobytes()), []).append(k)
    for (f, g, _), dofs in groups.items():
        a, b = f - 1, g  # the observed frames around the run f..g-1
        if a < 0 or b >= n or lost[a] or lost[b]:
            continue
        seen = np.flatnonzero(~held[:, dofs[0]] & ~lost)
        columns = joints[~held[f:g][:, joints].any(axis=0) | np.isin(joints, dofs)]
        missing = np.isin(columns, dofs)
        train = np.sort(seen[np.argsort(np.abs(seen - 0.5 * (a + b)), kind="stable")[:window]])
        rows = states[np.ix_(train, columns)]
        rank = fill_rank(train, rows, missing, min(max_rank, max(0, train.size - 4)))
        w = (index[f:g] - index[a]) / (index[b] - index[a])  # in frame number
        filled[f:g, columns[missing]] = fill_run(motion_basis(rows), states[f:g][:, columns], missing, rank,
                                                 states[a, columns], states[b, columns], w)
        bridged[f:g, columns[missing]] = True
    filled = np.where(bridged, np.clip(filled, layout.lower, layout.upper), states)
    out = []
    for f, t in enumerate(tracks):
        if bridged[f].any():
            names = [layout.names[k] for k in np.flatnonzero(bridged[f])]
            t = replace(t, state=filled[f], interpolated=names)
        out.append(t)
    return out
