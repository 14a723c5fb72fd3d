"""levenberg_marquardt's iterations compiled into one kernel, for a tracking step on stereo
points (lm.levenberg_marquardt uses it where `applies`).

Between its passes over the points, the Python loop spends ~300 us an iteration (the
Problem's bookkeeping, the normal equations' and regularisers' calls, the Evaluation's
copies), a quarter of a `bench solver` step, and holds the GIL while it does (the tracker's
two starts run on two threads).  `run` does the same iterations in one call: the damped step
(steps.py), the trial at the step (state_geometry's kernel, the speculative grouped pass or a
cost-only points_pass, the weights' cost, the collision rows and the neutral prior), the
acceptance and its evaluation, the damping and scaling updates and the termination tests,
in levenberg_marquardt's order with its kernels: the same numbers bit for bit
(tests/solver/test_speed_paths.py).

It applies to a Problem whose every pass is a grouped points pass (grouped.applies: pose or
skeleton columns, no visibility weights but the 0/1 of the points' colours, no blended
field) over stereo points alone (no silhouette rays, no free-space segments), without
model_to_data or fuzzy segmentation, and to a loop without a progress callback.
"""

import numpy as np
from numba import njit

from . import grouped
from . import problem as _problem
from .collision import group_rows
from .kinematics import empty_frames
from .problem import Evaluation, regularisers
from .residuals import geometry_kernel, points_pass
from .steps import _scaled_gradient, damped_step, gain_ratio, largest_move, update_damping, update_scaling
from .weights import normal_equations

# status codes of `_iterate` (lm.Status's values)
NO_OBSERVATIONS, MAX_ITERATIONS, GRADIENT, COST, STEP = -1, 0, 1, 2, 3


def applies(problem, progress):
    """Whether `run` computes problem's LM iterations (see the module doc)."""
    o, obs = problem.options, problem.obs
    return (progress is None and _problem.GROUPED and obs.points.shape[0] > 0
            and obs.ray_origins.shape[0] == 0 and problem._fs_O.shape[0] == 0
            and problem._pt["assign2"].size == 0 and not (problem.mode == 1 and o.model_to_data > 0)
            and grouped.applies(problem._grouped_terms, True, True, False, problem.mode,
                                problem._vis_weighted, problem._blend))


def run(problem, x, ev, D, mu, nu, lo, hi, limit, max_iterations, ftol, centres=None):
    """levenberg_marquardt's loop from state x with evaluation ev there (right after start),
    scaling D and damping mu, nu, and the primitives' centres at x where Options.step_tolerance
    is on (None: off): (status, x, evaluation, iterations, evaluations, costs after
    each accepted step).  Leaves the problem as the loop would for its next start."""
    o = problem.options
    model, free = problem.model, problem.free
    a = model.arrays
    n_parts, n_prims = model.n_parts, model.n_primitives
    fr, sl, col = _tables(problem)
    neutral = problem._neutral_weight if problem._neutral_weight > 0.0 and problem._neutral_cols.size else 0.0
    P = problem._pt
    history = np.empty(max(1, max_iterations))
    # the start's evaluation (levenberg_marquardt's own, fresh copies): the loop updates it
    ev_arrays = (ev.point_part, ev.point_residual, ev.stats["point_weight"], ev.stats["point_distance"],
                 ev.stats["point_skin_distance"])
    ev_counts = np.array(ev.point_counts, np.float64)
    cost, x, H, g, status, it, nev, n_hist = _iterate(
        # state_geometry's arrays
        a.dof_parent, a.dof_kind, a.dof_axis, a.dof_rot_ini, a.dof_offset, a.dof_dir, a.dof_skel, a.prim_bone,
        a.prim_rot, a.prim_c0, a.prim_c1, a.prim_skel, a.prim_shape, model.n_dof, sl, problem.terms.part_ptr,
        problem.terms.part_prims, fr.R, fr.p, fr.w, fr.tdir, fr.prim_R, fr.prim_c, fr.prim_l, fr.prim_c1,
        np.empty(n_prims), np.empty((n_prims, 18)), np.empty((model.n_dof, 12)), np.empty((n_parts, 4)),
        # the points' passes
        problem.obs.points, problem._terms, problem._idx, n_parts, a.prim_part, float(problem.reject),
        float(problem._search_bound()), problem.part_scale, problem.mode, P["assign"], P["resid"],
        P["weight"], P["dist"], P["geo"], problem._Hp, problem._gp, problem._Hr, problem._gr, problem._Hf,
        problem._gf, problem._vis_p,
        # the weights and the regularisers
        problem.terms.part_cols, problem.terms.part_nact, bool(o.part_weighting), float(problem.coef_points),
        float(problem.coef_rays), float(problem.coef_points * o.lambda_free_space),
        float(problem._collision_weight), *col, float(neutral), problem._neutral_cols, problem._neutral_state,
        # the loop
        x.copy(), free, lo, hi, limit, D, float(mu), float(nu), float(ev.cost), ev.H, ev.g, *ev_arrays,
        ev_counts, int(max_iterations), float(ftol), float(o.xtol), float(o.gtol), float(o.damping_floor),
        float(o.step_tolerance) if centres is not None else 0.0,
        centres if centres is not None else np.zeros((0, 3)), history)
    problem._speculation = problem._fresh = problem._geometry_at = problem._collision_rows = None
    evaluation = Evaluation(
        cost=cost, H=H, g=g, point_part=ev_arrays[0], ray_part=ev.ray_part, point_residual=ev_arrays[1],
        ray_residual=ev.ray_residual, ray_points=ev.ray_points, point_counts=ev_counts,
        ray_counts=ev.ray_counts, free_space_counts=ev.free_space_counts,
        stats={"point_weight": ev_arrays[2], "ray_weight": ev.stats["ray_weight"],
               "point_distance": ev_arrays[3], "ray_distance": ev.stats["ray_distance"],
               "point_skin_distance": ev_arrays[4], "ray_skin_distance": ev.stats["ray_skin_distance"]})
    return status, x, evaluation, it, nev, [float(h) for h in history[:n_hist]]


def _tables(problem):
    """(frames, the state slices' bounds, the collision tables) of `run` for `problem`: built
    at its first run (a solve's problems run 1-3 times), its frames the kernel's work arrays."""
    if problem._fused_tables is not None:
        return problem._fused_tables
    model, free = problem.model, problem.free
    s = problem.layout.slices
    sl = np.array([v for k in ("skeleton", "radii", "shape") for v in (s[k].start, s[k].stop)], np.int64)
    c = problem._collisions  # (its rows are used where the start gave them a weight)
    if c is not None:
        col = (c.limbs, c.limb_ptr, c.trunks, c.trunk_ptr, c.bone, c.ancestors, c.kind, c.lengths, c.margins,
               np.where(free < c.kind.shape[0], free, -1).astype(np.int64))
    else:
        none = np.zeros(0, np.int64)
        col = (none, np.zeros(1, np.int64), none, np.zeros(1, np.int64), none, np.zeros((0, 0), np.bool_),
               none, np.zeros(0), np.zeros(0), none)
    problem._fused_tables = (empty_frames(model), sl, col)
    return problem._fused_tables


@njit(cache=True, nogil=True)
def _iterate(dof_parent, dof_kind, dof_axis, dof_rot_ini, dof_offset, dof_dir, dof_skel, prim_bone, prim_rot,
             prim_c0, prim_c1, prim_skel, prim_shape, n_dof, sl, part_ptr, part_prims, R, p, w, tdir, Rw, cw,
             lw, c1w, reach, geo, dofg, sphere,
             X, terms, idx, n_parts, prim_part, reject, search, part_scale, mode, assign, resid, weight, dist,
             geo_dist, Hp, gp, Hr, gr, Hf, gf, visible,
             part_cols, part_nact, part_weighting, coef_points, coef_rays, coef_free,
             w_collision, limbs, limb_ptr, trunks, trunk_ptr, bone, anc, kind, lengths, margins, dofs,
             w_neutral, neutral_cols, neutral_state,
             x, free, lo, hi, limit, D, mu, nu, cost, H, g, ev_part, ev_resid, ev_weight, ev_dist, ev_geo,
             ev_counts, max_iterations, ftol, xtol, gtol, damping_floor, step_tolerance, centres, history):
    """levenberg_marquardt's iterations (see `run`, and lm.py for each step)."""
    nf = free.shape[0]
    none3 = np.zeros((n_parts, 3))  # the rays' and free space's stats: none
    no_rows, no_stats = np.zeros((0, Hp.shape[1])), np.zeros((0, 3))
    no_H, no_g = np.zeros((0, 0)), np.zeros(0)
    sc = np.empty((3, n_parts))
    r_col, J_col = np.empty(limbs.shape[0]), np.zeros((limbs.shape[0], nf))
    n_col = 0
    speculation = False  # a speculative trial's pass not yet taken by an evaluation
    spec_sp, spec_before = np.zeros((n_parts, 3)), np.empty(0, np.int64)
    status, it, nev, n_hist = MAX_ITERATIONS, 0, 0, 0
    speculate = True
    radii = np.empty(((sl[3] - sl[2]) // 3, 3))
    while it < max_iterations:
        if _scaled_gradient(g, D, cost) <= gtol:
            status = GRADIENT
            break
        it += 1
        xf = x[free]
        dx, pred = damped_step(H, g, D, mu, xf, lo, hi, limit)
        moved = False
        for j in range(nf):
            moved |= dx[j] != 0.0
        if not moved:
            status = STEP
            break
        xt = x.copy()
        for j in range(nf):
            xt[free[j]] = xf[j] + dx[j]
        # Problem.trial_cost(xt, speculate)
        if speculation:
            assign[:] = spec_before
            speculation = False
        for i in range(radii.shape[0]):
            for k in range(3):
                radii[i, k] = xt[sl[2] + 3 * i + k]
        shape = xt[sl[4]:sl[5]].copy()
        geometry_kernel(dof_parent, dof_kind, dof_axis, dof_rot_ini, dof_offset, dof_dir, dof_skel, prim_bone,
                        prim_rot, prim_c0, prim_c1, prim_skel, prim_shape, xt[:n_dof].copy(),
                        xt[sl[0]:sl[1]].copy(), radii, shape, part_ptr, part_prims, R, p, w, tdir, Rw, cw, lw,
                        c1w, reach, geo, dofg, sphere)
        Hp[:] = 0.0
        gp[:] = 0.0
        sp = np.zeros((n_parts, 3))
        if speculate:
            judged = np.zeros((n_parts, 3))
            spec_before = assign.copy()
            grouped.grouped_points_pass(X, geo, dofg, terms, idx, n_parts, Rw, cw, lw,
                                        prim_part, reach, sphere, reject, search, part_scale, mode, assign,
                                        resid, weight, dist, geo_dist, Hp, gp, sp, visible, judged)
            speculation = True
            spec_sp = sp
        else:
            points_pass(X, geo, dofg, terms, idx, n_parts, radii, shape, Rw, cw, lw, prim_part, reach,
                        sphere, False, reject, search, part_scale, False, mode, assign, resid, weight, dist,
                        geo_dist, Hp, gp, sp, no_rows, visible, no_stats, False)
            judged = sp
        cost_t = normal_equations(judged, none3, none3, Hp, gp, Hr, gr, Hf, gf, part_cols, part_nact,
                                  part_weighting, coef_points, coef_rays, coef_free, False, no_H, no_g, sc)
        if w_collision > 0.0:
            J_col[:] = 0.0
            n_col = group_rows(Rw, cw, lw, limbs, limb_ptr, trunks, trunk_ptr, bone, anc, kind, w, p, lengths,
                               margins, dofs, r_col, J_col)
        cost_t = regularisers(cost_t, w_collision, r_col[:n_col], J_col[:n_col], w_neutral, neutral_cols, xt,
                              neutral_state, False, no_H, no_g)
        nev += 1
        actual = cost - cost_t
        rho = gain_ratio(actual, pred)
        mu, nu = update_damping(mu, nu, rho)
        speculate = rho > 0.0
        if rho > 0.0:
            # Problem.evaluate(xt): the speculative trial's pass, or a pass at xt
            x, cost_before = xt, cost
            if speculation:
                speculation = False
                sp = spec_sp
            else:
                Hp[:] = 0.0
                gp[:] = 0.0
                sp = np.zeros((n_parts, 3))
                grouped.grouped_points_pass(X, geo, dofg, terms, idx, n_parts, Rw, cw, lw,
                                            prim_part, reach, sphere, reject, search, part_scale, mode,
                                            assign, resid, weight, dist, geo_dist, Hp, gp, sp, visible,
                                            no_stats)
            H, g = np.zeros((nf, nf)), np.zeros(nf)
            cost = normal_equations(sp, none3, none3, Hp, gp, Hr, gr, Hf, gf, part_cols, part_nact,
                                    part_weighting, coef_points, coef_rays, coef_free, True, H, g, sc)
            cost = regularisers(cost, w_collision, r_col[:n_col], J_col[:n_col], w_neutral, neutral_cols, x,
                                neutral_state, True, H, g)
            nev += 1
            ev_part[:] = assign
            ev_resid[:] = resid
            ev_weight[:] = weight
            ev_dist[:] = dist
            ev_geo[:] = geo_dist
            used = 0.0
            for bp in range(n_parts):
                ev_counts[bp] = sp[bp, 0]
                used += sp[bp, 0]
            if used == 0.0:
                status = NO_OBSERVATIONS
                break
            update_scaling(D, H, damping_floor)
            history[n_hist] = cost
            n_hist += 1
            moved = np.inf
            if step_tolerance > 0.0:  # cw: the trial's centres, at x
                moved = largest_move(centres, cw)
                centres[:] = cw
            if abs(actual) <= ftol * max(cost_before, 1e-300):  # lm.termination
                status = COST
                break
            if np.sqrt(np.dot(dx, dx)) <= xtol * (xtol + np.sqrt(np.dot(xf, xf))) or (
                    step_tolerance > 0.0 and moved <= step_tolerance):
                status = STEP
                break
        elif np.sqrt(np.dot(dx, dx)) <= xtol * (xtol + np.sqrt(np.dot(xf, xf))) or mu > 1e16:
            status = STEP
            break
    if speculation:  # as Problem._drop_speculation at the next pass
        assign[:] = spec_before
    return cost, x, H, g, status, it, nev, n_hist
