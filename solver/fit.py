"""Fitting (§3.1): one least-squares problem over all frames at once.

Unknowns: every frame's posture (root + joint angles) and one shared set of skeleton
parameters, primitive radii and high-level shape parameters, started from the tracking
result.  The data term of frame f depends on its pose x_f and the shared block s only, so
the normal equations are block-arrow shaped:

    [ A_1          B_1 ] [dx_1]     [g_1]
    [      ...     ... ] [ .. ] = - [ ..]
    [          A_F B_F ] [dx_F]     [g_F]
    [ B_1' ... B_F' C  ] [ ds ]     [g_s]

and are solved by the Schur complement on s: (C - sum B_f' A_f^-1 B_f) ds = -(g_s - sum
B_f' A_f^-1 g_f), then dx_f = -A_f^-1 (g_f + B_f ds).  Time and memory are linear in F.

Beyond the paper (optional; weights are relative to the data's own curvature, so 1.0
means "as stiff as the data on average"):
- temporal smoothness of the pose: velocity ||x_{f+1} - x_f||^2 and acceleration
  ||x_{f-1} - 2 x_f + x_{f+1}||^2 terms.  They couple neighbouring frames, so the pose part
  becomes block-banded (f with f + 1 and f + 2) and is eliminated by a block Cholesky
  (numba, one thread); still linear in F.  Like Eq. 13's type coefficients, the temporal
  terms are balanced at the start: with unit weights they weigh at most as much as the
  data there, so a fast motion (large accelerations at the frame rate) is smoothed
  proportionally less instead of being flattened (balance_smoothness).
- joint-limit priors: a quadratic penalty inside a margin next to each joint limit;
- floor contact: ankles may not sink below their standing height over the floor plane,
  an ankle within contact_height of it stands on it, and an ankle that is on the floor in
  two consecutive frames may not slide;
- "most informative frames" (§4): the shared parameters are estimated from the k frames
  whose data constrain them best (greedy D-optimal choice on each frame's Schur-reduced
  information about s); the other frames only refine their pose.

The LM loop is lm.py's: a trial step is judged with the current segmentation (§3.6) and
weights (§3.7), which are recomputed once it is accepted (resegment_trial: one evaluation
per iteration instead, the trial segmented at its own state); the per-frame Problems are
built once.  Finally a frame whose data cost rose by more than frame_fallback gets its
start pose back if that explains its data better.
"""

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..errors import SolverError
from ..progress import call
from . import parallel
from .joint_fit import named_joint_jacobian, single_blas_thread
from .kinematics import dof_support
from .lm import Status, step_limits, update_damping
from .problem import Options, Problem, fitting_options
from .state import StateLayout


@dataclass
class FitOptions:
    solver: Options = field(default_factory=fitting_options)  # data terms (problem.fitting_options)
    max_iterations: int = 25
    ftol: float = 1e-5                      # relative decrease of the total cost
    shared: tuple = ("skeleton", "shape")   # shared slices; add "radii" to free every primitive radius
    shared_prior: float = 0.0               # relative weight pulling s towards its start value
    prior_factors: dict = field(default_factory=dict)  # shared entry name -> factor on shared_prior
    velocity: float = 0.0                   # relative weight of pose velocity smoothness
    acceleration: float = 0.0               # relative weight of pose acceleration smoothness
    limit_prior: float = 0.0                # relative weight of the joint-limit prior
    limit_margin: float = 0.1               # fraction of a joint's range next to each limit
    anchor: float = 0.0                     # relative weight pulling each pose towards its start
    floor: tuple = None                     # (normal (3,), offset): plane n.X + offset = 0, n up
    floor_weight: float = 0.0               # relative weight of the floor-contact terms
    contact_height: float = 0.03            # m above standing height that counts as contact
    informative_frames: int = 0             # > 0: estimate s from that many frames only
    balance_smoothness: bool = True         # Eq. 13 for the temporal terms (see _Regularisers)
    entry_damping: bool = False             # step limits by per-entry damping (see _damped_step)
    resegment_trial: bool = False          # judge a trial step with its own segmentation (1 evaluation)
    frame_fallback: float = 0.5             # a frame whose data cost rose by more than this fraction
                                            # gets its start pose back (if that is better); < 0: off


@dataclass
class FitResult:
    states: list                 # full state of every frame (shared entries equal)
    status: Status
    cost: float
    initial_cost: float
    data_cost: float
    initial_data_cost: float
    iterations: int
    history: list = field(default_factory=list)
    informative_frames: list = field(default_factory=list)   # list positions used for s
    fallback_frames: list = field(default_factory=list)      # frames given their start pose back
    smoothness_factor: float = 1.0                           # Eq. 13-like factor applied to K


def transfer_state(source_model, target_model, x):
    """A state of `target_model` with every entry of `x` (a `source_model` state) whose name
    both models share (pose, skeleton and shape parameters; radii stay the target's)."""
    src, dst = StateLayout(source_model), StateLayout(target_model)
    y = dst.default_state()
    where = {name: i for i, name in enumerate(src.names)}
    for j, name in enumerate(dst.names):
        if not name.startswith("radius.") and name in where:
            y[j] = x[where[name]]
    return np.clip(y, dst.lower, dst.upper)


# ----------------------------------------------------------------------------- linear algebra
#
# The pose part of the system is block-banded: frame f couples with f + 1 (velocity terms,
# foot sliding) and f + 2 (acceleration terms).  It is factored by a block Cholesky
# M = L L' with n x n blocks (L[f, f], L[f + 1, f], L[f + 2, f]), which the Schur complement
# on the shared block needs once per solve: time and memory linear in F, one thread.


@njit(cache=True, nogil=True)
def _lower_solve(L, X):
    """X <- L^-1 X for lower-triangular L (in place, every column)."""
    n, m = X.shape
    for i in range(n):
        d = L[i, i]
        for c in range(m):
            s = X[i, c]
            for k in range(i):
                s -= L[i, k] * X[k, c]
            X[i, c] = s / d


@njit(cache=True, nogil=True)
def _upper_solve(L, X):
    """X <- L'^-1 X for lower-triangular L (in place, every column)."""
    n, m = X.shape
    for i in range(n - 1, -1, -1):
        d = L[i, i]
        for c in range(m):
            s = X[i, c]
            for k in range(i + 1, n):
                s -= L[k, i] * X[k, c]
            X[i, c] = s / d


@njit(cache=True, nogil=True)
def _hold_blocks(A, C1, C2, B, g, held):
    """Held pose entries: rows and columns zero, unit diagonal, zero gradient (their step is
    exactly zero).  In place."""
    F, n = g.shape
    for f in range(F):
        for j in range(n):
            if held[f, j]:
                g[f, j] = 0.0
                for k in range(n):
                    A[f, j, k] = 0.0
                    A[f, k, j] = 0.0
                A[f, j, j] = 1.0
                for k in range(B.shape[2]):
                    B[f, j, k] = 0.0
                if f + 1 < F:
                    for k in range(n):
                        C1[f, k, j] = 0.0
                if f >= 1:
                    for k in range(n):
                        C1[f - 1, j, k] = 0.0
                if f + 2 < F:
                    for k in range(n):
                        C2[f, k, j] = 0.0
                if f >= 2:
                    for k in range(n):
                        C2[f - 2, j, k] = 0.0


@njit(cache=True, nogil=True)
def solve_banded_arrow(A, C1, C2, B, g, C, g_s):
    """Solve [[M, B], [B', C]] [dx; ds] = -[g; g_s] where M is block-banded with diagonal
    blocks A[f], sub-diagonal blocks C1[f] = M[f + 1, f] and C2[f] = M[f + 2, f], and B[f]
    the arrow blocks, by the Schur complement on ds: (C - sum B_f' M^-1 B_f) ds = -(g_s -
    sum B_f' M^-1 g_f), dx = -M^-1 (g + B ds).  Returns (dx [F, n], ds [n_s])."""
    F, n = g.shape
    n_s = C.shape[0]
    m = 1 + n_s
    Ld = np.zeros((F, n, n))                 # L[f, f]
    L1 = np.zeros((max(F - 1, 1), n, n))     # L[f + 1, f]
    L2 = np.zeros((max(F - 2, 1), n, n))     # L[f + 2, f]
    Y = np.zeros((F, n, m))
    for f in range(F):
        Mff = A[f].copy()
        R = np.empty((n, m))
        R[:, 0] = g[f]
        R[:, 1:] = B[f]
        if f >= 1:
            Mff -= L1[f - 1] @ L1[f - 1].T
            R -= L1[f - 1] @ Y[f - 1]
        if f >= 2:
            Mff -= L2[f - 2] @ L2[f - 2].T
            R -= L2[f - 2] @ Y[f - 2]
        Ld[f] = np.linalg.cholesky(Mff)
        _lower_solve(Ld[f], R)
        Y[f] = R
        if f + 1 < F:                        # L[f+1, f] = (M[f+1, f] - L[f+1, f-1] L[f, f-1]') L[f, f]^-T
            W = C1[f].copy()
            if f >= 1:
                W -= L2[f - 1] @ L1[f - 1].T
            Wt = np.ascontiguousarray(W.T)
            _lower_solve(Ld[f], Wt)
            L1[f] = Wt.T
        if f + 2 < F:                        # L[f + 2, f] = M[f + 2, f] L[f, f]^-T
            Wt = np.ascontiguousarray(C2[f].T)
            _lower_solve(Ld[f], Wt)
            L2[f] = Wt.T
    Z = Y                                    # back substitution: Z = M^-1 [g | B]
    for f in range(F - 1, -1, -1):
        R = Y[f].copy()
        if f + 1 < F:
            R -= L1[f].T @ Z[f + 1]
        if f + 2 < F:
            R -= L2[f].T @ Z[f + 2]
        _upper_solve(Ld[f], R)
        Z[f] = R
    Zg = np.ascontiguousarray(Z[:, :, 0])
    Zb = np.ascontiguousarray(Z[:, :, 1:])
    S = C.copy()
    r = g_s.copy()
    for f in range(F):
        Bt = np.ascontiguousarray(B[f].T)
        S -= Bt @ Zb[f]
        r -= Bt @ Zg[f]
    ds = np.linalg.solve(S, -r) if n_s else np.zeros(0)
    dx = np.empty((F, n))
    for f in range(F):
        dx[f] = -(Zg[f] + Zb[f] @ ds)
    return dx, ds


@njit(cache=True, nogil=True)
def _quadratic(A, C1, C2, B, g, C, g_s, dX, ds):
    """g.dx + 0.5 dx' H dx of the assembled (undamped) system: minus the predicted decrease."""
    F = dX.shape[0]
    q = g_s @ ds + 0.5 * ds @ (C @ ds)
    for f in range(F):
        q += g[f] @ dX[f] + 0.5 * dX[f] @ (A[f] @ dX[f]) + dX[f] @ (B[f] @ ds)
        if f + 1 < F:
            q += dX[f + 1] @ (C1[f] @ dX[f])
        if f + 2 < F:
            q += dX[f + 2] @ (C2[f] @ dX[f])
    return q


# ----------------------------------------------------------------------------- regularisers

def smoothness_matrix(options, n_frames):
    """K with 0.5 x' K x = velocity/2 sum |x_{f+1} - x_f|^2 + acceleration/2 sum |x_{f-1} - 2 x_f + x_{f+1}|^2
    (per pose entry), as its three bands: K[f, f], K[f + 1, f], K[f + 2, f]."""
    K = np.zeros((n_frames, n_frames))
    if options.velocity > 0 and n_frames > 1:
        D1 = np.diff(np.eye(n_frames), axis=0)
        K += options.velocity * D1.T @ D1
    if options.acceleration > 0 and n_frames > 2:
        D2 = np.diff(np.eye(n_frames), n=2, axis=0)
        K += options.acceleration * D2.T @ D2
    return K


class _Regularisers:
    """Quadratic (Gauss-Newton) pose terms of the whole sequence: cost, per-frame gradient,
    per-frame Hessian diagonal blocks and the couplings C1[f] = H[f + 1, f], C2[f] = H[f + 2, f]."""

    def __init__(self, model, layout, options, n_frames, scale, start=None):
        self.model, self.layout, self.o = model, layout, options
        self.start = start                      # [F, n] poses the anchor term pulls towards
        self.n = layout.n_pose
        self.F = n_frames
        self.scale = scale                      # data curvature per pose entry: weights are relative
        self.K = smoothness_matrix(options, n_frames)
        lo, hi = layout.lower[:self.n], layout.upper[:self.n]
        self.limited = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
        self.lo, self.hi = lo, hi
        self.ankles = [list(model.named_joint_names).index(j) for j in ("l_ankle", "r_ankle")]
        self.floor = None
        if options.floor is not None and options.floor_weight > 0:
            normal = np.asarray(options.floor[0], float)
            norm = np.linalg.norm(normal)
            if norm == 0:
                raise SolverError("floor normal must be non-zero")
            self.floor = (normal / norm, float(options.floor[1]) / norm)
            self.standing = self._standing_height()

    def balance_smoothness(self, X, data_cost):
        """Eq. 13 for the smoothness terms: like each observation type's coefficient, the
        temporal terms are normalised at the start so that, with unit weights, they weigh
        at most as much as the data there.  A fast motion (large true accelerations at the
        frame rate) thus gets proportionally weaker smoothing instead of being flattened.
        Returns the factor applied to K."""
        unit = smoothness_matrix(type(self.o)(velocity=float(self.o.velocity > 0),
                                              acceleration=float(self.o.acceleration > 0)), self.F)
        start = 0.5 * float(np.sum(X * (unit @ X) * self.scale))
        factor = min(1.0, data_cost / start) if start > 0 else 1.0
        self.K = self.K * factor
        return factor

    def _blocks(self):
        F, n = self.F, self.n
        return (np.zeros((F, n)), np.zeros((F, n, n)), np.zeros((max(F - 1, 1), n, n)),
                np.zeros((max(F - 2, 1), n, n)))

    def evaluate(self, X, contact=None):
        """(cost, grads [F, n], diag blocks [F, n, n], C1, C2, contact) at poses X [F, n]."""
        o, n, F = self.o, self.n, self.F
        grads, diag, C1, C2 = self._blocks()
        cost = 0.0
        w = self.scale
        if np.any(self.K):
            KX = self.K @ X                                   # [F, n]
            cost += 0.5 * float(np.sum(X * KX * w))
            grads += KX * w
            idx = np.arange(n)
            diag[:, idx, idx] += np.diagonal(self.K)[:, None] * w
            if F > 1:
                C1[:F - 1, idx, idx] += np.diagonal(self.K, -1)[:, None] * w
            if F > 2:
                C2[:F - 2, idx, idx] += np.diagonal(self.K, -2)[:, None] * w
        if o.limit_prior > 0:
            rng = np.where(self.limited, self.hi - self.lo, 1.0)
            u = (X - self.lo) / rng
            m = o.limit_margin
            r = np.where(u < m, (m - u) / m, np.where(u > 1 - m, (u - (1 - m)) / m, 0.0)) * self.limited
            dr = np.where(u < m, -1.0 / (m * rng), np.where(u > 1 - m, 1.0 / (m * rng), 0.0)) * self.limited
            wl = o.limit_prior * w
            cost += 0.5 * float(np.sum(wl * r * r))
            grads += wl * r * dr
            idx = np.arange(n)
            diag[:, idx, idx] += wl * dr * dr
        if o.anchor > 0 and self.start is not None:
            # towards the start (the tracked poses): a DoF the data leave free in a frame stays
            wa = o.anchor * w
            d = X - self.start
            cost += 0.5 * float(np.sum(wa * d * d))
            grads += wa * d
            idx = np.arange(n)
            diag[:, idx, idx] += wa
        if self.floor is not None:
            c, contact = self._floor_terms(X, grads, diag, C1, contact)
            cost += c
        return cost, grads, diag, C1, C2, contact

    def _standing_height(self):
        """Height of the ankles over the soles at the rest pose: the lowest skin point of the
        foot primitives along the floor normal (each primitive's lone skin, d = d_T)."""
        from .field import SQRT_D_SKIN
        from .kinematics import frames, named_joint_positions

        x = self.layout.default_state()
        fr = frames(self.model, x, self.layout)
        normal, _ = self.floor
        feet = [i for i, p in enumerate(self.model.part_names) if "foot" in p]
        sel = np.isin(self.model.arrays.prim_part, feet)
        local_normal = np.einsum("kji,j->ki", fr.prim_R[sel], normal)       # R^T n per primitive
        extent = SQRT_D_SKIN * np.linalg.norm(fr.prim_l[sel] * local_normal, axis=1)
        lowest = np.min(fr.prim_c[sel] @ normal - extent)
        ankle = named_joint_positions(self.model, x, self.layout)[self.ankles] @ normal
        return float(np.mean(ankle) - lowest)

    def _floor_terms(self, X, grads, diag, C1, contact):
        """Floor contact of the ankles (Gauss-Newton blocks), heights h over the floor
        relative to standing height: an ankle in contact (h < contact_height) stands on the
        floor, r = h (both signs: a planted foot neither floats nor sinks); any other ankle
        only may not sink, r = min(h, 0); an ankle in contact in two consecutive frames may
        not slide, r = T (P_{f+1} - P_f) with T the projection onto the floor."""
        normal, offset = self.floor
        wf = self.o.floor_weight * float(np.mean(self.scale))
        n, F = self.n, self.F
        full = self.layout.default_state()
        P, J = [], []
        for f in range(F):
            x = full.copy()
            x[:n] = X[f]
            Xj, Jj = named_joint_jacobian(self.model, x, self.layout)
            P.append(Xj[self.ankles])
            J.append(Jj[self.ankles][:, :, :n])
        P, J = np.array(P), np.array(J)                      # [F, 2, 3], [F, 2, 3, n]
        height = P @ normal + offset - self.standing          # [F, 2]
        if contact is None:
            contact = height < self.o.contact_height
        cost = 0.0
        for f in range(F):
            for a in range(2):
                if contact[f, a] or height[f, a] < 0:         # standing on / sinking into the floor
                    Jr = normal @ J[f, a]
                    cost += 0.5 * wf * height[f, a] ** 2
                    grads[f] += wf * height[f, a] * Jr
                    diag[f] += wf * np.outer(Jr, Jr)
        tangent = np.eye(3) - np.outer(normal, normal)
        for f in range(F - 1):
            for a in range(2):
                if contact[f, a] and contact[f + 1, a]:       # sliding: r = T (P_{f+1} - P_f)
                    r = tangent @ (P[f + 1, a] - P[f, a])
                    J0, J1 = -tangent @ J[f, a], tangent @ J[f + 1, a]
                    cost += 0.5 * wf * float(r @ r)
                    grads[f] += wf * J0.T @ r
                    grads[f + 1] += wf * J1.T @ r
                    diag[f] += wf * J0.T @ J0
                    diag[f + 1] += wf * J1.T @ J1
                    C1[f] += wf * J1.T @ J0
        return cost, contact


# ----------------------------------------------------------------------------- the fit

class _Sequence:
    """Per-frame problems (built once, reused by every iteration) and the block-arrow
    normal equations of the data term."""

    def __init__(self, model, observations, states, options, unseen=None):
        self.model, self.o = model, options
        self.layout = StateLayout(model)
        self.unseen = unseen_parts(model, unseen, len(states))
        self.n_pose = self.layout.n_pose
        self.shared = self.layout.select(list(options.shared))
        if np.any(self.shared < self.n_pose):
            raise SolverError("the shared parameters must not include pose entries")
        self.F = len(states)
        self.X = np.array([self.layout.check(np.asarray(s, float))[:self.n_pose] for s in states])
        self.s = np.asarray(states[0], float)[self.shared].copy()
        self.s0 = self.s.copy()
        self.full = np.asarray(states[0], float).copy()
        self.observations = observations
        self.problems = [None] * self.F
        self.informative = list(range(self.F))

    def state(self, f, X=None, s=None):
        x = self.full.copy()
        x[:self.n_pose] = self.X[f] if X is None else X[f]
        x[self.shared] = self.s if s is None else s
        return x

    def build_problems(self, informative):
        self.informative = sorted(informative)
        inf = set(self.informative)
        pose = np.arange(self.n_pose)
        for f in range(self.F):
            free = np.concatenate([pose, self.shared]) if f in inf else pose
            self.problems[f] = Problem(self.model, self.observations[f], free, self.o.solver, self.unseen[f])
        parallel.map_ordered(lambda f: self.problems[f].start(self.state(f)), range(self.F))

    def evaluate(self, X, s, want=True, segment=True):
        """The data term at poses X and shared s: a _Blocks (with `want`, also each frame's
        A_f, B_f, g_f and the summed C, g_s)."""
        n, n_s, F = self.n_pose, self.shared.size, self.F
        out = _Blocks(costs=np.zeros(F))
        if want:
            out.A, out.B, out.g = np.zeros((F, n, n)), np.zeros((F, n, n_s)), np.zeros((F, n))
            out.C, out.g_s = np.zeros((n_s, n_s)), np.zeros(n_s)

        def one(f):  # frames are independent: on several cores (parallel.py)
            p = self.problems[f]
            return p.evaluate(self.state(f, X, s), want=want, segment=segment) if p.obs.n else None

        for f, ev in enumerate(parallel.imap_ordered(one, range(self.F))):
            if ev is None:
                continue
            p = self.problems[f]
            out.costs[f] = ev.cost
            if want:
                out.A[f], out.g[f] = ev.H[:n, :n], ev.g[:n]
                if p.n_free > n:
                    out.B[f] = ev.H[:n, n:]
                    out.C += ev.H[n:, n:]
                    out.g_s += ev.g[n:]
        out.cost = float(out.costs.sum())
        return out

    def trial(self, X, s, speculate):
        """The data cost of a trial step to poses X and shared s, each frame's judged with
        its current segmentation (Problem.trial_cost; `speculate`: as lm.py): a _Blocks
        with costs only."""
        def one(f):
            p = self.problems[f]
            return p.trial_cost(self.state(f, X, s), speculate=speculate) if p.obs.n else 0.0

        out = _Blocks(costs=np.array(parallel.map_ordered(one, range(self.F)), float))
        out.cost = float(out.costs.sum())
        return out


@dataclass
class _Blocks:
    """The data term of every frame at one state of the sequence."""

    costs: np.ndarray                       # [F] data cost per frame
    cost: float = 0.0
    A: np.ndarray = None                    # [F, n, n] pose-pose blocks
    B: np.ndarray = None                    # [F, n, n_s] pose-shared blocks
    g: np.ndarray = None                    # [F, n]
    C: np.ndarray = None                    # [n_s, n_s] summed shared-shared block
    g_s: np.ndarray = None


def select_informative_frames(seq, k):
    """Greedy D-optimal choice of `k` frames: each step adds the frame that most increases
    log det of the summed information about the shared parameters, each frame's being its
    Schur-reduced block C_f - B_f' A_f^-1 B_f (its pose marginalised out)."""
    seq.build_problems(range(seq.F))
    n, n_s = seq.n_pose, seq.shared.size

    def info(f):
        p = seq.problems[f]
        if p.obs.n == 0:
            return np.zeros((n_s, n_s))
        H = p.evaluate(seq.state(f)).H
        A = H[:n, :n] + 1e-9 * (np.trace(H[:n, :n]) / n + 1e-12) * np.eye(n)
        return H[n:, n:] - H[n:, :n] @ np.linalg.solve(A, H[:n, n:])

    infos = parallel.map_ordered(info, range(seq.F))
    eps = 1e-6 * max(1e-300, float(np.mean([np.trace(i) for i in infos])) / max(n_s, 1))
    total, chosen = eps * np.eye(n_s), []
    for _ in range(min(k, seq.F)):
        gains = [-np.inf if f in chosen else np.linalg.slogdet(total + infos[f])[1] for f in range(seq.F)]
        best = int(np.argmax(gains))
        chosen.append(best)
        total = total + infos[best]
    return sorted(chosen)


def fit_sequence(model, observations, states, options=None, progress=None, unseen=None):
    """Fit all frames at once: `observations[f]` (solver Observations) and start `states[f]`
    (full state vectors of `model`, e.g. the tracking result moved to the shape model with
    `transfer_state`).  `unseen[f]` (optional): names of the joint DoFs no observation of
    frame f saw (track.FrameTrack.held); the body parts they move take no silhouette rays
    there (Problem.unseen_parts).  Returns a FitResult; bad data is a status, never an
    exception.  Dense linear algebra runs on one BLAS thread (small blocks; threads only
    spin)."""
    with single_blas_thread():
        return _fit_sequence(model, observations, states, options or FitOptions(), progress, unseen)


def unseen_parts(model, unseen, n_frames):
    """Per frame, the body parts that the DoFs unseen[f] (names) move (kinematics.dof_support);
    none in any frame when `unseen` is None."""
    if unseen is None:
        return [np.zeros(0, np.int64)] * n_frames
    layout, support = StateLayout(model), dof_support(model)
    return [np.flatnonzero(support[[layout.index(n) for n in names]].max(axis=0) > 0) if names
            else np.zeros(0, np.int64) for names in unseen]


def _fit_sequence(model, observations, states, o, progress, unseen=None):
    if len(observations) != len(states) or not states:
        raise SolverError(f"fit_sequence: {len(observations)} observation sets for {len(states)} states")
    if unseen is not None and len(unseen) != len(states):
        raise SolverError(f"fit_sequence: {len(unseen)} lists of unseen DoFs for {len(states)} states")
    seq = _Sequence(model, observations, states, o, unseen)
    n, F, n_s = seq.n_pose, seq.F, seq.shared.size
    if 0 < o.informative_frames < F:
        informative = select_informative_frames(seq, o.informative_frames)
    else:
        informative = range(F)
    seq.build_problems(informative)
    layout = seq.layout
    lo_p, hi_p = layout.lower[:n], layout.upper[:n]
    lo_s, hi_s = layout.lower[seq.shared], layout.upper[seq.shared]
    limit = step_limits(layout, o.solver)
    lim_p, lim_s = limit[:n], limit[seq.shared]

    data = seq.evaluate(seq.X, seq.s)
    start_costs, start_X = data.costs.copy(), seq.X.copy()
    scale = np.mean(np.diagonal(data.A, axis1=1, axis2=2), axis=0) + 1e-12
    reg = _Regularisers(model, layout, o, F, scale, seq.X.copy())
    smooth_factor = reg.balance_smoothness(seq.X, data.cost) if o.balance_smoothness else 1.0
    # prior on s: Hessian prior_h / unit of s, relative to the data's mean curvature in
    # units of each parameter's own size
    s_scale = np.where(np.abs(seq.s0) > 1e-9, np.abs(seq.s0), 1.0)
    prior_h = (o.shared_prior * float(np.mean(np.diag(data.C) * s_scale ** 2)) / s_scale ** 2
               if n_s else np.zeros(0))
    prior_h *= _prior_factors(layout, seq.shared, o.prior_factors)

    def total(X, s, data_cost, contact=None):
        rc, rg, rd, c1, c2, contact = reg.evaluate(X, contact)
        ds = s - seq.s0
        return data_cost + rc + 0.5 * float(prior_h @ ds ** 2), (rg, rd, c1, c2, contact, prior_h * ds)

    cost, (rg, rd, c1, c2, contact, pg) = total(seq.X, seq.s, data.cost)
    initial_cost, initial_data = cost, data.cost
    D_p = np.zeros((F, n))
    D_s = np.zeros(n_s)
    mu, nu = o.solver.mu0, 2.0
    history, status, it = [cost], Status.MAX_ITERATIONS, 0
    speculate = True
    while it < o.max_iterations:
        it += 1
        call(progress, it / o.max_iterations, f"fit iteration {it}, cost {cost:.5g}")
        # assemble: data blocks + regularisers, Moré scaling, damping
        A_f, g_f = data.A + rd, data.g + rg
        Cd, gs = data.C + np.diag(prior_h), data.g_s + pg
        D_p = np.maximum(D_p, np.sqrt(np.maximum(np.diagonal(A_f, axis1=1, axis2=2), 0)))
        D_s = np.maximum(D_s, np.sqrt(np.maximum(np.diag(Cd), 0)))
        floor = o.solver.damping_floor * max(D_p.max(), D_s.max() if n_s else 0, 1e-300)
        Dp2, Ds2 = np.maximum(D_p, floor) ** 2, np.maximum(D_s, floor) ** 2
        # parameters at a bound that the gradient pushes outwards are held fixed this iteration
        held_p = ((seq.X <= lo_p) & (g_f > 0)) | ((seq.X >= hi_p) & (g_f < 0))
        held_s = ((seq.s <= lo_s) & (gs > 0)) | ((seq.s >= hi_s) & (gs < 0))
        dX, ds, mu = _damped_step(A_f, c1, c2, data.B, g_f, Cd, gs, held_p, held_s, Dp2, Ds2, mu,
                                  lim_p, lim_s, o.entry_damping)
        Xt = np.clip(seq.X + dX, lo_p, hi_p)
        st = np.clip(seq.s + ds, lo_s, hi_s)
        dX, ds = Xt - seq.X, st - seq.s
        pred = -_quadratic(A_f, c1, c2, data.B, g_f, Cd, gs, dX, ds)
        if o.resegment_trial:
            # one evaluation per iteration: the trial is segmented (§3.6) and weighted (§3.7)
            # at its own state, so an accepted step lowers the objective as it will be used
            trial = seq.evaluate(Xt, st)
        else:
            # as lm.py: judged with this iteration's segmentation, re-segmented once accepted
            trial = seq.trial(Xt, st, speculate)
        trial_cost, trial_reg = total(Xt, st, trial.cost, None if o.resegment_trial else contact)
        actual = cost - trial_cost
        rho = actual / pred if pred > 0 else (-1.0 if actual <= 0 else 1.0)
        mu, nu = update_damping(mu, nu, rho)
        speculate = rho > 0
        if rho > 0:
            previous = cost
            if o.resegment_trial:
                seq.X, seq.s, data, cost = Xt, st, trial, trial_cost
                rg, rd, c1, c2, contact, pg = trial_reg
            else:
                # the segmentation is recomputed at the new state (§3.6), which changes the
                # objective: its cost there may be a little above the trial's (not undone:
                # a step that only the new segmentation judges worse is still progress)
                seq.X, seq.s, data = Xt, st, seq.evaluate(Xt, st)
                cost, (rg, rd, c1, c2, contact, pg) = total(seq.X, seq.s, data.cost)
            history.append(cost)
            if abs(previous - cost) <= o.ftol * max(previous, 1e-300):
                status = Status.COST
                break
        elif mu > 1e16:
            status = Status.STEP
            break
    fallback = []
    if o.frame_fallback >= 0:
        fallback = _frame_fallback(seq, data, start_X, start_costs, o.frame_fallback)
    if fallback:
        cost = total(seq.X, seq.s, data.cost)[0]
    call(progress, 1.0, f"fit done, cost {cost:.5g}")
    return FitResult(states=[seq.state(f) for f in range(F)], status=status, cost=cost,
                     initial_cost=initial_cost, data_cost=data.cost, initial_data_cost=initial_data,
                     iterations=it, history=history, informative_frames=list(seq.informative),
                     fallback_frames=fallback, smoothness_factor=smooth_factor)


def _prior_factors(layout, shared, factors):
    """Per shared entry, its factor on the body prior (FitOptions.prior_factors, 1 where
    unnamed); a name that is not a shared entry is an error."""
    names = [layout.names[i] for i in shared]
    out = np.ones(len(names))
    for name, value in factors.items():
        if name not in names:
            raise SolverError(f"FitOptions.prior_factors: {name!r} is not a shared parameter")
        out[names.index(name)] = float(value)
    return out


def _damped_step(A, C1, C2, B, g, C, g_s, held_p, held_s, Dp2, Ds2, mu, lim_p, lim_s, per_entry):
    """The LM step of the whole system (Moré-scaled damping mu D^2, held entries fixed),
    kept inside the per-iteration limits (a trust region): mu is raised until no entry moves
    more than its limit (lm.py's rule: one barely observed DoF slows every frame, which on
    rendered sequences keeps poorly determined DoFs from drifting onto wrong data); with
    `per_entry` only the offending entries get extra damping (faster convergence when the
    data determine every DoF).  A uniform shortening is the last resort.  Returns (dX, ds, mu)."""
    A_h, C1_h, C2_h, B_h, g_h = A.copy(), C1.copy(), C2.copy(), B.copy(), g.copy()
    _hold_blocks(A_h, C1_h, C2_h, B_h, g_h, held_p)
    B_h[:, :, held_s] = 0.0
    C_h = C.copy()
    C_h[held_s, :] = 0.0
    C_h[:, held_s] = 0.0
    C_h[held_s, held_s] = 1.0
    gs_h = np.where(held_s, 0.0, g_s)
    idx = np.arange(A.shape[1])
    damp_p = mu * np.where(held_p, 0.0, Dp2)
    damp_s = mu * np.where(held_s, 0.0, Ds2)
    for _ in range(12):
        A_d = A_h.copy()
        A_d[:, idx, idx] += damp_p
        dX, ds = solve_banded_arrow(A_d, C1_h, C2_h, B_h, g_h, C_h + np.diag(damp_s), gs_h)
        over_p, over_s = np.abs(dX) / lim_p, np.abs(ds) / lim_s
        excess = max(np.max(over_p), np.max(over_s, initial=0.0))
        if excess <= 1.0:
            return dX, ds, mu
        if not per_entry:
            mu *= 4.0
            damp_p, damp_s = damp_p * 4.0, damp_s * 4.0
            continue
        # the offending entries' damping grows with the square of their excess (a step
        # scales ~1/damping once the damping dominates), at least 4x
        grow_p = np.where(over_p > 1.0, np.maximum(4.0, over_p ** 2), 1.0)
        grow_s = np.where(over_s > 1.0, np.maximum(4.0, over_s ** 2), 1.0)
        damp_p = np.where(over_p > 1.0, np.maximum(damp_p, mu * Dp2) * grow_p, damp_p)
        damp_s = np.where(over_s > 1.0, np.maximum(damp_s, mu * Ds2) * grow_s, damp_s)
    return dX / excess, ds / excess, mu


def _frame_fallback(seq, data, start_X, start_costs, tolerance):
    """Per frame: the fit must not explain a frame's own data much worse than the start did
    (a step that lowers the total can trade one frame for its neighbours through the
    smoothness terms, or for the shared body: a limb pulled off its points stops feeling
    them).  A frame whose data cost rose by more than `tolerance` gets its start pose back
    (with the fitted body) if that explains its data better.  Returns those frames."""
    back = []
    for f in np.flatnonzero(data.costs > start_costs * (1 + tolerance)):
        p = seq.problems[f]
        x = seq.state(f)
        x[:seq.n_pose] = start_X[f]
        cost = p.evaluate(x, want=False).cost
        if cost < data.costs[f]:
            seq.X[f] = start_X[f]
            data.cost += cost - data.costs[f]
            data.costs[f] = cost
            back.append(int(f))
    return back
