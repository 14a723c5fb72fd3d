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
  becomes block-tridiagonal (over pairs of frames when accelerations are used) and is
  eliminated with a block Thomas recursion; still linear in F.
- joint-limit priors: a quadratic penalty inside a margin next to each joint limit;
- floor contact: ankles may not sink below their standing height over the floor plane,
  and an ankle that is on the floor in two consecutive frames may not slide;
- "most informative frames" (§4): the shared parameters are estimated from the k frames
  whose data constrain them best (greedy D-optimal choice on each frame's Schur-reduced
  information about s); the other frames only refine their pose.
"""

from dataclasses import dataclass, field

import numpy as np

from ..errors import SolverError
from ..progress import call
from .joint_fit import named_joint_jacobian
from .lm import Status, step_limits, update_damping
from .problem import Options, Problem
from .state import StateLayout


@dataclass
class FitOptions:
    solver: Options = field(default_factory=Options)  # data terms: Eq. 13 / §3.7 weights, robust loss
    max_iterations: int = 25
    ftol: float = 1e-5                      # relative decrease of the total cost
    shared: tuple = ("skeleton", "shape")   # shared slices; add "radii" to free every primitive radius
    shared_prior: float = 0.0               # relative weight pulling s towards its start value
    velocity: float = 0.0                   # relative weight of pose velocity smoothness
    acceleration: float = 0.0               # relative weight of pose acceleration smoothness
    limit_prior: float = 0.0                # relative weight of the joint-limit prior
    limit_margin: float = 0.1               # fraction of a joint's range next to each limit
    floor: tuple = None                     # (normal (3,), offset): plane n.X + offset = 0, n up
    floor_weight: float = 0.0               # relative weight of the floor-contact terms
    contact_height: float = 0.03            # m above standing height that counts as contact
    informative_frames: int = 0             # > 0: estimate s from that many frames only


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

def solve_block_tridiagonal(diag, lower, rhs):
    """Solve the symmetric block-tridiagonal system M Z = R by block elimination (Thomas).

    diag[k]: M[k, k]; lower[k]: M[k + 1, k] (len(diag) - 1 of them, None for zero);
    rhs[k]: the rows of R for block k (2-D).  Returns the list of Z blocks."""
    n = len(diag)
    pivots, reduced = [diag[0]], [rhs[0]]
    for k in range(1, n):
        L = lower[k - 1]
        if L is None:
            pivots.append(diag[k])
            reduced.append(rhs[k])
            continue
        W = np.linalg.solve(pivots[k - 1], L.T).T          # L Dp^-1 (Dp symmetric)
        pivots.append(diag[k] - W @ L.T)
        reduced.append(rhs[k] - W @ reduced[k - 1])
    Z = [None] * n
    Z[-1] = np.linalg.solve(pivots[-1], reduced[-1])
    for k in range(n - 2, -1, -1):
        r = reduced[k] if lower[k] is None else reduced[k] - lower[k].T @ Z[k + 1]
        Z[k] = np.linalg.solve(pivots[k], r)
    return Z


def solve_block_arrow(diag, lower, B, C, g, g_s):
    """Solve [[M, B], [B', C]] [dx; ds] = -[g; g_s] with M block-tridiagonal (diag, lower),
    B the list of arrow blocks (or None for blocks with no shared coupling), by the Schur
    complement on ds.  Returns (dx blocks, ds)."""
    n_s = C.shape[0]
    rhs = [np.column_stack([g[k], np.zeros((len(g[k]), n_s)) if B[k] is None else B[k]])
           for k in range(len(diag))]
    Z = solve_block_tridiagonal(diag, lower, rhs)
    S, r = C.copy(), g_s.copy()
    for k, Zk in enumerate(Z):
        if B[k] is not None:
            S -= B[k].T @ Zk[:, 1:]
            r -= B[k].T @ Zk[:, 0]
    ds = np.linalg.solve(S, -r) if n_s else np.zeros(0)
    dx = [-(Zk[:, 0] + Zk[:, 1:] @ ds) for Zk in Z]
    return dx, ds


# ----------------------------------------------------------------------------- regularisers

class _Regularisers:
    """Quadratic (Gauss-Newton) pose terms of the whole sequence: cost, per-frame gradient,
    per-frame Hessian diagonal blocks and the couplings between frames (f, f + 1), (f, f + 2)."""

    def __init__(self, model, layout, options, n_frames, scale):
        self.model, self.layout, self.o = model, layout, options
        self.n = layout.n_pose
        self.F = n_frames
        self.scale = scale                      # data curvature per pose entry: weights are relative
        K = np.zeros((n_frames, n_frames))      # temporal smoothness, exactly quadratic
        if options.velocity > 0 and n_frames > 1:
            D1 = np.diff(np.eye(n_frames), axis=0)
            K += options.velocity * D1.T @ D1
        if options.acceleration > 0 and n_frames > 2:
            D2 = np.diff(np.eye(n_frames), n=2, axis=0)
            K += options.acceleration * D2.T @ D2
        self.K = K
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

    def groups_needed(self):
        return 2 if self.o.acceleration > 0 and self.F > 2 else 1

    def evaluate(self, X, contact=None):
        """(cost, grads [F, n], diag blocks [F, n, n], couplings {(f, f2): block}) at poses X [F, n]."""
        o, n, F = self.o, self.n, self.F
        grads = np.zeros((F, n))
        diag = np.zeros((F, n, n))
        coupling = {}
        cost = 0.0
        w = self.scale
        if np.any(self.K):
            KX = self.K @ X                                   # [F, n]
            cost += 0.5 * float(np.sum(X * KX * w))
            grads += KX * w
            for f in range(F):
                diag[f] += self.K[f, f] * np.diag(w)
                for f2 in (f + 1, f + 2):
                    if f2 < F and self.K[f, f2] != 0:
                        coupling[(f, f2)] = coupling.get((f, f2), 0) + self.K[f, f2] * np.diag(w)
        if o.limit_prior > 0:
            rng = np.where(self.limited, self.hi - self.lo, 1.0)
            u = (X - self.lo) / rng
            m = o.limit_margin
            r = np.where(u < m, (m - u) / m, np.where(u > 1 - m, (u - (1 - m)) / m, 0.0)) * self.limited
            dr = np.where(u < m, -1.0 / (m * rng), np.where(u > 1 - m, 1.0 / (m * rng), 0.0)) * self.limited
            wl = o.limit_prior * w
            cost += 0.5 * float(np.sum(wl * r * r))
            grads += wl * r * dr
            diag += np.einsum("fj,jk->fjk", wl * dr * dr, np.eye(n))
        if self.floor is not None:
            c, contact = self._floor_terms(X, grads, diag, coupling, contact)
            cost += c
        return cost, grads, diag, coupling, contact

    def _floor_terms(self, X, grads, diag, coupling, contact):
        """Penetration and foot-skate residuals of the ankles (Gauss-Newton blocks)."""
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
                if height[f, a] < 0:                          # penetration: r = height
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
                    coupling[(f, f + 1)] = coupling.get((f, f + 1), 0) + wf * J1.T @ J0
        return cost, contact


# ----------------------------------------------------------------------------- the fit

class _Sequence:
    """Per-frame problems and the assembled block-arrow normal equations."""

    def __init__(self, model, observations, states, options):
        self.model, self.o = model, options
        self.layout = StateLayout(model)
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
            p = Problem(self.model, self.observations[f], free, self.o.solver)
            p.start(self.state(f))
            self.problems[f] = p

    def evaluate(self, X, s, want=True, segment=True):
        """Data cost and the per-frame blocks (A_f, B_f or None, g_f), C and g_s."""
        n_s = self.shared.size
        C, g_s = np.zeros((n_s, n_s)), np.zeros(n_s)
        cost, blocks = 0.0, []
        for f, p in enumerate(self.problems):
            if p.obs.n == 0:
                blocks.append((np.zeros((self.n_pose, self.n_pose)), None, np.zeros(self.n_pose)))
                continue
            ev = p.evaluate(self.state(f, X, s), want=want, segment=segment)
            cost += ev.cost
            if not want:
                continue
            n = self.n_pose
            if p.n_free > n:
                blocks.append((ev.H[:n, :n], ev.H[:n, n:], ev.g[:n]))
                C += ev.H[n:, n:]
                g_s += ev.g[n:]
            else:
                blocks.append((ev.H, None, ev.g))
        return cost, blocks, C, g_s


def select_informative_frames(seq, k):
    """Greedy D-optimal choice of `k` frames: each step adds the frame that most increases
    log det of the summed information about the shared parameters, each frame's being its
    Schur-reduced block C_f - B_f' A_f^-1 B_f (its pose marginalised out)."""
    seq.build_problems(range(seq.F))
    n, n_s = seq.n_pose, seq.shared.size
    infos = []
    for f, p in enumerate(seq.problems):
        if p.obs.n == 0:
            infos.append(np.zeros((n_s, n_s)))
            continue
        H = p.evaluate(seq.state(f)).H
        A = H[:n, :n] + 1e-9 * (np.trace(H[:n, :n]) / n + 1e-12) * np.eye(n)
        infos.append(H[n:, n:] - H[n:, :n] @ np.linalg.solve(A, H[:n, n:]))
    eps = 1e-6 * max(1e-300, float(np.mean([np.trace(i) for i in infos])) / max(n_s, 1))
    total, chosen = eps * np.eye(n_s), []
    for _ in range(min(k, seq.F)):
        gains = [-np.inf if f in chosen else np.linalg.slogdet(total + infos[f])[1] for f in range(seq.F)]
        best = int(np.argmax(gains))
        chosen.append(best)
        total = total + infos[best]
    return sorted(chosen)


def fit_sequence(model, observations, states, options=None, progress=None):
    """Fit all frames at once: `observations[f]` (solver Observations) and start `states[f]`
    (full state vectors of `model`, e.g. the tracking result moved to the shape model with
    `transfer_state`).  Returns a FitResult; bad data is a status, never an exception."""
    o = options or FitOptions()
    if len(observations) != len(states) or not states:
        raise SolverError(f"fit_sequence: {len(observations)} observation sets for {len(states)} states")
    seq = _Sequence(model, observations, states, o)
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

    data_cost, blocks, C, g_s = seq.evaluate(seq.X, seq.s)
    scale = np.mean([np.diag(A) for A, _B, _g in blocks], axis=0) + 1e-12
    reg = _Regularisers(model, layout, o, F, scale)
    # prior on s: Hessian prior_h / unit of s, relative to the data's mean curvature in
    # units of each parameter's own size
    s_scale = np.where(np.abs(seq.s0) > 1e-9, np.abs(seq.s0), 1.0)
    prior_h = (o.shared_prior * float(np.mean(np.diag(C) * s_scale ** 2)) / s_scale ** 2
               if n_s else np.zeros(0))

    def total(X, s, data, contact=None):
        rc, rg, rd, rcp, contact = reg.evaluate(X, contact)
        ds = s - seq.s0
        return data + rc + 0.5 * float(prior_h @ ds ** 2), (rg, rd, rcp, contact, prior_h * ds)

    cost, (rg, rd, rcp, contact, pg) = total(seq.X, seq.s, data_cost)
    initial_cost, initial_data = cost, data_cost
    G = reg.groups_needed()
    D_p = np.zeros((F, n))
    D_s = np.zeros(n_s)
    mu, nu = o.solver.mu0, 2.0
    history, status, it = [cost], Status.MAX_ITERATIONS, 0
    while it < o.max_iterations:
        it += 1
        call(progress, it / o.max_iterations, f"fit iteration {it}, cost {cost:.5g}")
        # assemble: data blocks + regularisers, Moré scaling, damping
        A_f = [blocks[f][0] + rd[f] for f in range(F)]
        g_f = [blocks[f][2] + rg[f] for f in range(F)]
        Cd = C + np.diag(prior_h)
        gs = g_s + pg
        for f in range(F):
            D_p[f] = np.maximum(D_p[f], np.sqrt(np.maximum(np.diag(A_f[f]), 0)))
        D_s = np.maximum(D_s, np.sqrt(np.maximum(np.diag(Cd), 0)))
        floor = o.solver.damping_floor * max(D_p.max(), D_s.max() if n_s else 0, 1e-300)
        Dp2, Ds2 = np.maximum(D_p, floor) ** 2, np.maximum(D_s, floor) ** 2
        # parameters at a bound that the gradient pushes outwards are held fixed this iteration
        held_p = [((seq.X[f] <= lo_p) & (g_f[f] > 0)) | ((seq.X[f] >= hi_p) & (g_f[f] < 0)) for f in range(F)]
        held_s = ((seq.s <= lo_s) & (gs > 0)) | ((seq.s >= hi_s) & (gs < 0))
        A_h, B_h, g_h, C_h, gs_h, rcp_h = _hold(A_f, [b[1] for b in blocks], g_f, Cd, gs, rcp, held_p, held_s)
        # the damped step; damping raised until no entry moves more than its per-iteration
        # limit (a trust region), then a uniform shortening as the last resort
        for _ in range(12):
            diag_k, lower_k, B_k, g_k = _super_blocks(A_h, B_h, g_h, rcp_h, Dp2, mu, G, n)
            dx_k, ds = solve_block_arrow(diag_k, lower_k, B_k, C_h + np.diag(mu * Ds2), g_k, gs_h)
            dX = np.concatenate(dx_k).reshape(F, n)
            excess = max(np.max(np.abs(dX) / lim_p), np.max(np.abs(ds) / lim_s, initial=0.0))
            if excess <= 1.0:
                break
            mu *= 4.0
        if excess > 1.0:
            dX, ds = dX / excess, ds / excess
        Xt = np.clip(seq.X + dX, lo_p, hi_p)
        st = np.clip(seq.s + ds, lo_s, hi_s)
        dX, ds = Xt - seq.X, st - seq.s
        pred = -_quadratic(A_f, [b[1] for b in blocks], g_f, rcp, Cd, gs, dX, ds)
        trial_data, _, _, _ = seq.evaluate(Xt, st, want=False, segment=False)
        trial_cost, _ = total(Xt, st, trial_data, contact)
        actual = cost - trial_cost
        rho = actual / pred if pred > 0 else (-1.0 if actual <= 0 else 1.0)
        mu, nu = update_damping(mu, nu, rho)
        if rho > 0:
            seq.X, seq.s = Xt, st
            previous = cost
            data_cost, blocks, C, g_s = seq.evaluate(seq.X, seq.s)
            cost, (rg, rd, rcp, contact, pg) = total(seq.X, seq.s, data_cost)
            history.append(cost)
            if abs(previous - cost) <= o.ftol * max(previous, 1e-300):
                status = Status.COST
                break
        elif mu > 1e16:
            status = Status.STEP
            break
    call(progress, 1.0, f"fit done, cost {cost:.5g}")
    return FitResult(states=[seq.state(f) for f in range(F)], status=status, cost=cost,
                     initial_cost=initial_cost, data_cost=data_cost, initial_data_cost=initial_data,
                     iterations=it, history=history, informative_frames=list(seq.informative))


def _super_blocks(A_f, B_f, g_f, coupling, Dp2, mu, G, n):
    """Group frames in blocks of G (G = 2 when pose terms couple f and f + 2) and add the
    damping: the block-tridiagonal pose system of the Schur elimination."""
    F = len(A_f)
    K = (F + G - 1) // G
    diag, B, g = [], [], []
    for k in range(K):
        fs = list(range(k * G, min((k + 1) * G, F)))
        m = len(fs) * n
        M = np.zeros((m, m))
        Bk = None
        gk = np.zeros(m)
        for a, f in enumerate(fs):
            M[a * n:(a + 1) * n, a * n:(a + 1) * n] = A_f[f] + np.diag(mu * Dp2[f])
            gk[a * n:(a + 1) * n] = g_f[f]
            if B_f[f] is not None:
                if Bk is None:
                    Bk = np.zeros((m, B_f[f].shape[1]))
                Bk[a * n:(a + 1) * n] = B_f[f]
        diag.append(M)
        B.append(Bk)
        g.append(gk)
    lower = [None] * (K - 1)
    for (f, f2), block in coupling.items():
        kf, kf2 = f // G, f2 // G
        af, af2 = f % G, f2 % G
        if kf == kf2:   # inside one super-block: symmetric pair
            diag[kf][af2 * n:(af2 + 1) * n, af * n:(af + 1) * n] += block
            diag[kf][af * n:(af + 1) * n, af2 * n:(af2 + 1) * n] += block.T
        elif kf2 == kf + 1:
            if lower[kf] is None:
                lower[kf] = np.zeros((diag[kf2].shape[0], diag[kf].shape[0]))
            lower[kf][af2 * n:(af2 + 1) * n, af * n:(af + 1) * n] += block
        else:
            raise SolverError("pose coupling wider than the block size")
    return diag, lower, B, g


def _hold(A_f, B_f, g_f, C, g_s, coupling, held_p, held_s):
    """The system with held parameters removed (their rows and columns zero, unit diagonal,
    zero gradient), so that their step is exactly zero."""
    A_h, B_h, g_h = [], [], []
    for f, A in enumerate(A_f):
        h = held_p[f]
        A = A.copy()
        A[h, :] = 0.0
        A[:, h] = 0.0
        A[h, h] = 1.0
        g = np.where(h, 0.0, g_f[f])
        B = None if B_f[f] is None else np.where(h[:, None] | held_s[None, :], 0.0, B_f[f])
        A_h.append(A)
        B_h.append(B)
        g_h.append(g)
    C = C.copy()
    C[held_s, :] = 0.0
    C[:, held_s] = 0.0
    C[held_s, held_s] = 1.0
    coupling_h = {(f, f2): np.where(held_p[f2][:, None] | held_p[f][None, :], 0.0, block)
                  for (f, f2), block in coupling.items()}
    return A_h, B_h, g_h, C, np.where(held_s, 0.0, g_s), coupling_h


def _quadratic(A_f, B_f, g_f, coupling, C, g_s, dX, ds):
    """g.dx + 0.5 dx' H dx of the assembled (undamped) system."""
    q = float(g_s @ ds + 0.5 * ds @ C @ ds)
    for f in range(len(A_f)):
        q += float(g_f[f] @ dX[f] + 0.5 * dX[f] @ A_f[f] @ dX[f])
        if B_f[f] is not None:
            q += float(dX[f] @ B_f[f] @ ds)
    for (f, f2), block in coupling.items():
        q += float(dX[f2] @ block @ dX[f])
    return q
