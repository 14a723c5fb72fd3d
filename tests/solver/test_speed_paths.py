"""Shortcuts taken for speed give exactly what the full computation gives."""

import dataclasses
import itertools

import numpy as np
import pytest

from metaball_mocap.solver import synthetic
from metaball_mocap.solver.problem import Options, Problem, make_observations
from metaball_mocap.solver.state import StateLayout


@pytest.mark.parametrize("mode", [0, 1])
def test_trial_cost_equals_full_cost(tracking_model, known, recovery_data, perturbed, mode):
    """A trial evaluation (no segmentation, no normal equations) takes the cost-only paths of
    points_pass and rays_pass; its cost, residuals and weights are bit for bit those of the
    full path (and to rounding those of the segmenting pass, grouped_points_pass's)."""
    model = tracking_model
    O, U = synthetic.silhouette_rays(model, known, "l_thigh", [0.5, -3.0, 0.5], 10, spread=0.6)
    obs = make_observations(recovery_data, O, U)
    problem = Problem(model, obs, "pose", Options())
    problem.mode = mode
    problem.start(known)
    x = perturbed(model, known, np.random.default_rng(5), 3.0, 0.01)
    ev_seg = problem.evaluate(x)  # segmentation at x, kept by the next two evaluations
    full = problem.evaluate(x, want=True, segment=False)
    trial = problem.evaluate(x, want=False, segment=False)
    assert trial.cost == full.cost == pytest.approx(ev_seg.cost, rel=1e-13)
    assert problem.trial_cost(x) == trial.cost  # what the LM calls: no Evaluation built
    np.testing.assert_array_equal(trial.point_residual, full.point_residual)
    # a ray's X* is re-estimated from its last t by every pass (Newton to 1e-13): equal to rounding
    np.testing.assert_allclose(trial.ray_residual, full.ray_residual, rtol=0, atol=1e-12)
    np.testing.assert_allclose(trial.stats["ray_weight"], full.stats["ray_weight"], rtol=1e-12)
    assert (full.ray_part >= 0).sum() > 5
    np.testing.assert_array_equal(trial.stats["point_weight"], full.stats["point_weight"])
    np.testing.assert_array_equal(trial.point_part, full.point_part)
    y = x.copy()
    y[StateLayout(model).index("l_elbow.rz")] += 0.05  # a trial step away from the segmentation
    assert problem.evaluate(y, want=False, segment=False).cost == problem.evaluate(y, segment=False).cost


def test_evaluation_after_start_reuses_its_pass(tracking_model, known, recovery_data, perturbed):
    """Problem.start(x) runs the full pass at x; evaluate(x) right after reuses it and returns
    exactly what a fresh pass gives."""
    model = tracking_model
    x = perturbed(model, known, np.random.default_rng(6), 3.0, 0.01)
    obs = make_observations(recovery_data)
    reused = Problem(model, obs, "pose", Options())
    reused.start(x)
    a = reused.evaluate(x)
    fresh = Problem(model, obs, "pose", Options())
    fresh.start(x)
    fresh._fresh = None  # force the pass
    b = fresh.evaluate(x)
    assert a.cost == pytest.approx(b.cost, rel=1e-12)  # the coefficients differ in rounding
    np.testing.assert_array_equal(a.H, b.H)
    np.testing.assert_array_equal(a.g, b.g)
    np.testing.assert_array_equal(a.point_part, b.point_part)
    np.testing.assert_array_equal(a.stats["point_skin_distance"], b.stats["point_skin_distance"])
    assert reused._fresh is None  # used once
    reused.start(x)
    reused.part_scale = reused.part_scale.copy()  # anything the pass depends on changed: no reuse
    c = reused.evaluate(x)
    assert reused._fresh is None and c.cost == b.cost


def test_term_tables_are_built_once_per_model_and_selection(tracking_model, known, recovery_data):
    """Problems of one model and free selection share their Jacobian term tables (built once,
    problem._terms); another selection or model gets its own, and the shared tables give the
    normal equations a freshly built set gives."""
    from metaball_mocap.solver import body
    from metaball_mocap.solver.residuals import Terms, pack_terms

    obs = make_observations(recovery_data)
    a, b = Problem(tracking_model, obs, "pose"), Problem(tracking_model, obs, "pose")
    assert a.terms is b.terms and a._idx is b._idx
    assert Problem(tracking_model, obs, "fit").terms is not a.terms
    assert Problem(body.from_dict(body.to_dict(tracking_model)), obs, "pose").terms is not a.terms
    fresh = Terms(tracking_model, a.layout, a.free)
    packed, idx = pack_terms(fresh, tracking_model.n_parts, tracking_model.n_primitives)
    np.testing.assert_array_equal(a._terms, packed)
    np.testing.assert_array_equal(a._idx, idx)
    a.start(known)
    cached = a.evaluate(known)
    a.terms, a._terms, a._idx = fresh, packed, idx
    a.start(known)
    np.testing.assert_array_equal(a.evaluate(known).H, cached.H)


def test_subset_iterations_reach_the_same_minimum(tracking_model, known, recovery_data, perturbed):
    """Options.subset_iterations: the first iterations of the Eq. 15 stage on the coarse
    subset, the rest on every point, within the same iteration budget; run to convergence
    the solve ends where the all-points solve ends (to a fraction of the 5 mm noise)."""
    from metaball_mocap.solver import lm
    from metaball_mocap.solver.kinematics import named_joint_positions
    from metaball_mocap.solver.problem import tracking_options

    x0 = perturbed(tracking_model, known, np.random.default_rng(11), 5.0, 0.03)
    obs = make_observations(recovery_data)
    plain = lm.solve(tracking_model, obs, x0, options=tracking_options(ftol=1e-9, max_iterations=60,
                                                                       step_tolerance=0.0))
    sub = lm.solve(tracking_model, obs, x0, options=tracking_options(ftol=1e-9, max_iterations=60,
                                                                     subset_iterations=5, step_tolerance=0.0))
    assert plain.converged and sub.converged
    assert sub.iterations <= 60 + tracking_options().coarse_iterations
    gap = np.linalg.norm(named_joint_positions(tracking_model, sub.x)
                         - named_joint_positions(tracking_model, plain.x), axis=1)
    assert gap.max() < 1e-3, gap.max()
    # (their costs differ in scale: Eq. 13's coefficients are fixed at each stage's start)
    budget = lm.solve(tracking_model, obs, x0, options=tracking_options(max_iterations=8, subset_iterations=5,
                                                                        coarse_iterations=3))
    assert budget.iterations <= 8 + 3


@pytest.mark.parametrize("mode", [0, 1, 2])
def test_twist_form_normal_equations_equal_the_rows(tracking_model, known, recovery_data, perturbed, mode):
    """Pose-only parts on one bone accumulate their normal equations in twist form
    (residuals.twist_parts: 6 x 6 per observation, H = Xi^T M Xi); H, g, the cost and the
    Eq. 13 coefficients (from sum w |J|^2) equal those of the compact rows, with the Cauchy
    loss (curvature and gradient weights differ), for points and rays, in every mode."""
    model = tracking_model
    O, U = synthetic.silhouette_rays(model, known, "l_lower_arm", [0.5, -3.0, 0.5], 40, spread=0.6)
    obs = make_observations(recovery_data, O, U)
    x = perturbed(model, known, np.random.default_rng(7), 3.0, 0.01)
    out = []
    for twist in (True, False):
        problem = Problem(model, obs, "pose", Options(robust_sigma=0.01))
        problem.mode = mode
        if not twist:
            problem._idx = problem._idx.copy()
            problem._idx[-model.n_parts:] = 0
        assert problem._idx[-model.n_parts:].sum() == (13 if twist else 0)  # all but pelvis and torso
        problem.start(x)
        out.append((problem.evaluate(x), problem.coef_points, problem.coef_rays))
    (a, ca, ra), (b, cb, rb) = out
    assert (a.ray_part >= 0).sum() > 20 and np.isin(a.point_part, [4, 7, 10]).any()
    np.testing.assert_allclose(a.H, b.H, rtol=1e-13, atol=1e-13 * np.abs(b.H).max())
    np.testing.assert_allclose(a.g, b.g, rtol=1e-13, atol=1e-13 * np.abs(b.g).max())
    assert a.cost == pytest.approx(b.cost, rel=1e-12)  # the coefficients differ in rounding
    assert ca == pytest.approx(cb, rel=1e-12) and ra == pytest.approx(rb, rel=1e-12)


def _grouping(model, state):
    """(Frames, reaches, part_ptr, part_prims, part spheres) of `model` at `state`: what the
    grouped segmentation searches take."""
    from metaball_mocap.solver.field import part_spheres
    from metaball_mocap.solver.kinematics import frames
    from metaball_mocap.solver.residuals import SQRT_D_T

    fr = frames(model, state, StateLayout(model))
    reach = fr.prim_l.max(axis=1) * SQRT_D_T
    terms = Problem(model, make_observations(np.zeros((1, 3))), "pose").terms
    return fr, reach, terms.part_ptr, terms.part_prims, part_spheres(fr.prim_c, reach, terms.part_ptr,
                                                                       terms.part_prims)


def test_grouped_ray_segmentation_equals_the_full_search(tracking_model, known):
    """rays_pass segments with ray_closest_part_grouped (the previous part first, whole parts
    skipped by their bounding spheres): the same part, distance and t as visiting every
    primitive, for rays near the body and far from it, whatever part is tried first."""
    from metaball_mocap.solver.field import ray_closest_part, ray_closest_part_grouped

    model = tracking_model
    fr, reach, part_ptr, part_prims, sphere = _grouping(model, known)
    rng = np.random.default_rng(3)
    centre = fr.prim_c.mean(axis=0)
    n_same_part = 0
    for k in range(600):
        O = centre + np.array([rng.uniform(-1, 1), -3.5, rng.uniform(-0.5, 0.5)])
        target = fr.prim_c[rng.integers(model.n_primitives)] + rng.normal(0, 0.05 if k % 2 else 0.4, 3)
        U = (target - O) / np.linalg.norm(target - O)
        full = ray_closest_part(fr.prim_R, fr.prim_c, fr.prim_l, model.arrays.prim_part, reach, O, U)
        first = int(rng.integers(-1, model.n_parts))
        grouped = ray_closest_part_grouped(fr.prim_R, fr.prim_c, fr.prim_l, reach, part_ptr, part_prims,
                                           sphere, first, O, U)
        assert grouped == full
        n_same_part += first == full[0]
    assert n_same_part > 10


def test_bounded_point_segmentation_equals_the_full_search(tracking_model, known):
    """points_pass segments with closest_part_grouped (the previous part first, whole parts
    skipped by their bounding spheres, the search cut at a bound): the same part and
    distance as visiting every primitive for points closer than the bound, (-1, inf) for
    the others, whatever part is tried first."""
    from metaball_mocap.solver.field import closest_part, closest_part_grouped

    model = tracking_model
    fr, reach, part_ptr, part_prims, sphere = _grouping(model, known)
    rng = np.random.default_rng(4)
    y = np.empty(3)
    counts = {"near": 0, "far": 0}
    for k in range(2000):
        X = fr.prim_c[rng.integers(model.n_primitives)] + rng.normal(0, (0.05, 0.15, 0.4)[k % 3], 3)
        full = closest_part(fr.prim_R, fr.prim_c, fr.prim_l, model.arrays.prim_part, reach, *X, y)
        first = int(rng.integers(-1, model.n_parts))
        bound = (0.02, 0.06, 0.3)[(k // 3) % 3]
        grouped = closest_part_grouped(fr.prim_R, fr.prim_c, fr.prim_l, reach, part_ptr, part_prims, sphere,
                                       first, *X, y, bound)
        if full[1] < bound:
            assert grouped == full
            counts["near"] += 1
        else:
            assert grouped == (-1, np.inf)
            counts["far"] += 1
    assert min(counts.values()) > 200


def test_free_space_skips_only_parts_that_cannot_reach_the_skin(tracking_model, known):
    """free_space_pass skips a part when _segment_field_bound says its field stays below the
    skin (or below the best part's peak) on the whole segment: the bound is never below the
    field sampled densely along the segment, on segments grazing, crossing, ending in front
    of and missing the body."""
    from metaball_mocap.solver.field import part_fields
    from metaball_mocap.solver.kinematics import frames
    from metaball_mocap.solver.residuals import _segment_field_bound

    model = tracking_model
    fr = frames(model, known, StateLayout(model))
    problem = Problem(model, make_observations(np.zeros((1, 3))), "pose")
    ptr, prims = problem.terms.part_ptr, problem.terms.part_prims
    rng = np.random.default_rng(4)
    n_pruned = 0
    for k in range(60):
        O = fr.prim_c.mean(axis=0) + np.array([rng.uniform(-1, 1), -3.5, rng.uniform(-0.5, 0.5)])
        target = fr.prim_c[rng.integers(model.n_primitives)] + rng.normal(0, 0.15, 3)
        U = (target - O) / np.linalg.norm(target - O)
        length = np.linalg.norm(target - O) * (1.0 if k % 2 else 2.0)
        t = np.linspace(0.0, length, 6001)
        peak = part_fields(model, known, O + t[:, None] * U).max(axis=0)
        for bp in range(model.n_parts):
            bound = _segment_field_bound(fr.prim_c, fr.prim_l, prims, ptr[bp], ptr[bp + 1], O, U, length)
            assert bound >= peak[bp] * (1 - 1e-9)
            n_pruned += bound <= 0.5
    assert n_pruned > 60 * model.n_parts // 2  # it does prune most parts


@pytest.mark.parametrize("mode", [0, 1, 2])
def test_a_speculative_trial_judges_and_evaluates_as_the_plain_passes(tracking_model, known, recovery_data,
                                                                      perturbed, mode):
    """Problem.trial_cost(x, speculate=True) also segments and evaluates the stereo points at
    x (the LM expects the step to be accepted): the same trial cost as a plain trial, then
    the same evaluation at x as a fresh pass, and after a rejected step the segmentation is
    the one before it -- with silhouette rays and free-space segments in the problem too."""
    model = tracking_model
    layout = StateLayout(model)
    O, U = synthetic.silhouette_rays(model, known, "l_thigh", [0.5, -3.0, 0.5], 10, spread=0.6)
    camera = np.array([0.3, -3.0, 1.2])
    obs = make_observations(recovery_data, O, U, point_viewpoints=np.tile(camera, (len(recovery_data), 1)))
    x0 = perturbed(model, known, np.random.default_rng(8), 3.0, 0.01)
    plain, spec = (Problem(model, obs, "pose", Options()) for _ in range(2))
    for p in (plain, spec):
        p.mode = mode
        p.start(x0)
        p.evaluate(x0)
    step = np.zeros(layout.size)
    step[layout.index("l_elbow.rz")] = 0.02
    step[layout.index("pelvis.tx")] = 0.005

    def same_evaluation(y):
        a, b = spec.evaluate(y), plain.evaluate(y)
        assert a.cost == b.cost
        np.testing.assert_array_equal(a.H, b.H)
        np.testing.assert_array_equal(a.g, b.g)
        for k in ("point_part", "ray_part", "point_residual", "ray_residual", "free_space_counts"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
        for k in a.stats:
            np.testing.assert_array_equal(a.stats[k], b.stats[k])
        return a

    def same_trial(y):  # the grouped pass's sums and logs against points_pass's: to rounding
        assert spec.trial_cost(y, speculate=True) == pytest.approx(plain.trial_cost(y), rel=1e-13)

    y1 = x0 + step  # accepted
    same_trial(y1)
    assert spec._speculation is not None
    ev = same_evaluation(y1)
    assert spec._speculation is None and (ev.point_part >= 0).sum() > 2500 and ev.free_space_counts.sum() > 0
    y2 = y1.copy()  # a large step that moves points to other parts, then rejected
    y2[layout.index("l_shoulder.rz")] += 0.4
    y2[layout.index("l_elbow.rz")] -= 0.6
    same_trial(y2)
    assert (spec._speculation[2] != spec._pt["assign"]).sum() > 10  # the speculation re-segmented
    y3 = y1 + 0.5 * step  # the next trial is judged with y1's segmentation again
    same_trial(y3)
    same_evaluation(y3)


def test_fused_kernels_equal_the_steps_they_replace(tracking_model, known, perturbed):
    """residuals.state_geometry, collision.group_rows (via Collisions.rows), weights.scales and
    weights.normal_equations, lm.scaled_gradient, lm.clip, lm.step_limits (kept per model)
    and problem.same_state give bit for bit what the numpy steps they replaced (written out
    here) give."""
    from metaball_mocap.solver import lm, weights
    from metaball_mocap.solver.collision import Collisions, hinge_rows
    from metaball_mocap.solver.field import SQRT_D_SKIN, part_spheres
    from metaball_mocap.solver.kinematics import frames
    from metaball_mocap.solver.problem import same_state
    from metaball_mocap.solver.residuals import _pack, state_geometry

    model, layout = tracking_model, StateLayout(tracking_model)
    x = perturbed(model, known, np.random.default_rng(8), 40.0, 0.01)  # far enough to collide
    problem = Problem(model, make_observations(np.zeros((1, 3))), "pose")
    fr = frames(model, x, layout)
    reach = fr.prim_l.max(axis=1) * SQRT_D_SKIN
    geo, dofg = np.empty((model.n_primitives, 18)), np.empty((model.n_dof, 12))
    _pack(fr.prim_R, fr.prim_c, fr.prim_l, fr.prim_c1, fr.w, fr.p, fr.tdir, geo, dofg)
    sphere = part_spheres(fr.prim_c, reach, problem.terms.part_ptr, problem.terms.part_prims)
    fused = state_geometry(model, x, layout, problem.terms.part_ptr, problem.terms.part_prims)
    for name in fr.__slots__:
        np.testing.assert_array_equal(getattr(fused[0], name), getattr(fr, name))
    for a, b in zip(fused[1:], (reach, geo, dofg, sphere), strict=True):
        np.testing.assert_array_equal(a, b)

    col = Collisions(model, frames(model, layout.default_state(), layout), 1.0)
    free = problem.free
    dofs = np.where(free < col.kind.shape[0], free, -1).astype(np.int64)
    out_r, out_J = [], []
    for grp in col.groups:
        r, J = np.empty(grp.limb.size), np.zeros((grp.limb.size, free.size))
        m = hinge_rows(fr.prim_R, fr.prim_c, fr.prim_l, grp.limb, grp.trunk, col.bone, col.ancestors,
                       col.kind, fr.w, fr.p, grp.length, col.margin * grp.margin, dofs, r, J)
        out_r.append(r[:m])
        out_J.append(J[:m])
    r, J = col.rows(fr, free)
    assert r.size > 0
    np.testing.assert_array_equal(r, np.concatenate(out_r))
    np.testing.assert_array_equal(J, np.concatenate(out_J))

    rng = np.random.default_rng(9)
    n, k, nf = model.n_parts, problem.terms.max_act, problem.n_free
    sp, sr, sf = (np.column_stack([rng.integers(0, 4, n), rng.random(n), rng.random(n)]).astype(float)
                  for _ in range(3))
    blocks = [(rng.random((n, k, k)), rng.random((n, k))) for _ in range(3)]
    t = problem.terms
    for part_weighting in (True, False):
        Pp, Pr = ((weights.part_weights(s[:, 0]) if part_weighting else (s[:, 0] > 0).astype(float))
                  for s in (sp, sr))
        got = weights.scales(sp, sr, part_weighting, 0.7, 1.3)
        for a, b in zip(got, (Pp * 0.7, Pr * 1.3, Pp, Pr), strict=True):
            np.testing.assert_array_equal(a, b)
        H, g = np.zeros((nf, nf)), np.zeros(nf)
        for (Hb, gb), sc in zip(blocks, (Pp * 0.7, Pr * 1.3, np.full(n, 0.4) if sf[:, 0].any() else None),
                                strict=True):
            if sc is not None:
                weights.assemble(Hb, gb, t.part_cols, t.part_nact, sc, H, g)
        H2, g2, sc = np.zeros((nf, nf)), np.zeros(nf), np.empty((3, n))
        weights.normal_equations(sp, sr, sf, *blocks[0], *blocks[1], *blocks[2], t.part_cols, t.part_nact,
                                 part_weighting, 0.7, 1.3, 0.4, True, H2, g2, sc)
        np.testing.assert_array_equal(sc, [Pp * 0.7, Pr * 1.3, np.full(n, 0.4)])
        np.testing.assert_array_equal(H2, H)
        np.testing.assert_array_equal(g2, g)

    g, D = rng.normal(size=nf), rng.random(nf) + 0.1
    for cost in (0.0, 3.7, -1.0, np.nan):
        want = float(np.max(np.abs(g) / D) / np.sqrt(max(2.0 * cost, 1e-300)))
        np.testing.assert_array_equal(lm.scaled_gradient(g, D, cost), want)
    D[3] = 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        for g3 in (1.0, 0.0):
            g[3] = g3
            np.testing.assert_array_equal(lm.scaled_gradient(g, D, 2.0),
                                          float(np.max(np.abs(g) / D) / np.sqrt(4.0)))

    lo, hi = layout.lower.copy(), layout.upper.copy()
    lo[:4], hi[4:6] = [0.0, -0.0, 0.0, -0.0], [0.0, -0.0]
    for y in (x, -x, 3.0 * x, np.where(x == x[5], np.nan, x), np.zeros_like(x), np.full_like(x, -0.0)):
        got, want = lm.clip(y, lo, hi), np.clip(y, lo, hi)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(np.signbit(got), np.signbit(want))
    opts = Options(max_step_angle=0.2)
    np.testing.assert_array_equal(lm.step_limits(layout, opts), lm._step_limits(layout, opts))
    assert lm.step_limits(layout, opts) is not lm.step_limits(layout, opts)

    from metaball_mocap.solver.problem import _add_identity_rows, _seen_median

    cols, r, w = np.array([3, 0, 7], np.int64), rng.normal(size=3), 0.37
    A, b = rng.random((nf, nf)), rng.random(nf)
    A2, b2 = A.copy(), b.copy()
    b[cols] += w * r
    A[cols, cols] += w
    _add_identity_rows(A2, b2, cols, r, w)
    np.testing.assert_array_equal(A2, A)
    np.testing.assert_array_equal(b2, b)

    for m in (7, 8, 1):
        A = rng.random((nf, nf)) * (rng.random(nf) > 0.2)
        cols = np.arange(m, dtype=np.int64) * 3
        diag = np.diag(A)[cols]
        seen = diag[diag > 1e-9 * max(float(diag.max()), 1e-300)]
        assert _seen_median(A, cols) == (float(np.median(seen)) if seen.size else 0.0)
    assert _seen_median(np.zeros((3, 3)), np.arange(3)) == 0.0

    for y in (x, x + 0.0, -x, x[:-1], np.where(x == 0.0, -0.0, x), np.where(x == x[5], np.nan, x)):
        assert same_state(x, y) == np.array_equal(x, y)
    z = np.where(x == x[5], np.nan, x)
    assert same_state(z, z) == np.array_equal(z, z)


def test_cached_selections_and_layouts_are_not_shared_mutably(tracking_model, known, recovery_data):
    """A Problem's layout is kept per model; its free indices are the caller's own copy
    (Result.free), so changing them does not change the next Problem's."""
    from metaball_mocap.solver import lm

    obs = make_observations(recovery_data)
    a = Problem(tracking_model, obs, "pose")
    assert Problem(tracking_model, obs, "pose").layout is a.layout
    result = lm.solve(tracking_model, obs, known, "pose", Options(max_iterations=1, restarts=0))
    result.free[:] = 0
    np.testing.assert_array_equal(Problem(tracking_model, obs, "pose").free,
                                  StateLayout(tracking_model).select("pose"))
    idx = np.array([40, 3, 7, 3], np.int32)
    np.testing.assert_array_equal(a.layout.select(idx), np.array(sorted(set(idx.tolist())), np.int64))


def test_skin_gradients_follow_the_radii_and_shape(tracking_model, known, recovery_data):
    """Problem.skin_gradients keeps the last radii / shape's per model: other radii or shape
    give their own, the same give the same, and what it returns is the caller's."""
    from metaball_mocap.solver.field import SQRT_D_SKIN
    from metaball_mocap.solver.kinematics import frames

    model, layout = tracking_model, StateLayout(tracking_model)
    problem = Problem(model, make_observations(recovery_data), "pose")

    def plain(x):
        fr = frames(model, x, layout)
        part = model.arrays.prim_part
        mean_l = np.bincount(part, fr.prim_l.mean(axis=1), model.n_parts) / np.maximum(
            np.bincount(part, minlength=model.n_parts), 1)
        return 2.0 * SQRT_D_SKIN / np.maximum(mean_l, 1e-6)

    a = problem.skin_gradients(known)
    np.testing.assert_array_equal(a, plain(known))
    a[:] = 0.0
    np.testing.assert_array_equal(problem.skin_gradients(known), plain(known))
    for entry in ("radii", "shape"):
        y = known.copy()
        y[layout.slices[entry]] *= 1.1
        np.testing.assert_array_equal(problem.skin_gradients(y), plain(y))
        assert not np.array_equal(plain(y), plain(known))
    np.testing.assert_array_equal(problem.skin_gradients(known), plain(known))


def test_tables_kept_per_free_set_stay_bounded(tracking_model, known, recovery_data):
    """The tables kept per model and free set (a tracker holds ever different joints) keep at
    most MAX_KEPT entries, and a Problem whose tables were dropped builds the same ones."""
    from metaball_mocap.solver import problem as problem_module

    model = tracking_model
    obs = make_observations(recovery_data)
    pose = StateLayout(model).select("pose")
    first = Problem(model, obs, pose[:-1], Options(lambda_collision=1.0))
    rows = first._collisions.rows(first._geometry(known)[0], first.free)
    pairs = itertools.combinations(range(6, pose.size - 1), 2)
    for pair in itertools.islice(pairs, problem_module.MAX_KEPT + 10):  # as many distinct free sets
        Problem(model, obs, np.delete(pose, pair), Options(lambda_collision=1.0))
    for table in ("_terms_cache", "_free_tables_cache"):
        assert len(model.__dict__[table]) <= problem_module.MAX_KEPT
    again = Problem(model, obs, pose[:-1], Options(lambda_collision=1.0))
    assert again.terms is not first.terms  # dropped and built again
    np.testing.assert_array_equal(again._idx, first._idx)
    for a, b in zip(again._collisions.rows(again._geometry(known)[0], again.free), rows, strict=True):
        np.testing.assert_array_equal(a, b)


def test_segmentation_with_the_rows_y_equals_the_plain_search(tracking_model, known):
    """points_pass computes a point's row for its previous part first and closest_part_grouped
    then takes that part's d_i from the row's y_i (yfirst): the same part and distance as
    computing them, in every mode and row kind."""
    from metaball_mocap.solver.field import closest_part_grouped
    from metaball_mocap.solver.residuals import MAX_SLOTS, observation_row, state_geometry

    model, layout = tracking_model, StateLayout(tracking_model)
    problem = Problem(model, make_observations(np.zeros((1, 3))), "pose")
    t = problem.terms
    fr, reach, geo, dofg, sphere = state_geometry(model, known, layout, t.part_ptr, t.part_prims)
    radii = np.ascontiguousarray(known[layout.slices["radii"]]).reshape(-1, 3)
    shape = np.ascontiguousarray(known[layout.slices["shape"]])
    maxp = t.max_prims
    work = np.zeros(7 * maxp + 3 * MAX_SLOTS + t.max_act + 3)
    y = np.empty(3)
    rng = np.random.default_rng(11)
    n_same = 0
    for k in range(1500):
        X = fr.prim_c[rng.integers(model.n_primitives)] + rng.normal(0, (0.03, 0.1, 0.3)[k % 3], 3)
        first = int(rng.integers(0, model.n_parts))
        bound = (0.05, 0.3, np.inf)[(k // 3) % 3]
        plain = closest_part_grouped(fr.prim_R, fr.prim_c, fr.prim_l, reach, t.part_ptr, t.part_prims, sphere,
                                     first, *X, y, bound)
        for mode, row_kind in ((0, 0), (0, 1), (1, 2), (2, 2)):
            observation_row(*X, first, geo, dofg, problem._terms, problem._idx, model.n_parts,
                            model.n_primitives, radii, shape, work, maxp, row_kind, mode)
            reused = closest_part_grouped(fr.prim_R, fr.prim_c, fr.prim_l, reach, t.part_ptr, t.part_prims,
                                          sphere, first, *X, y, bound, work, 4 * maxp)
            assert reused == plain
        n_same += plain[0] == first
    assert n_same > 50


def _point_parts(model, obs, rng):
    """Observations with point_parts (appearance.py's 0/1 table): each point barred from a
    third of the parts at random (each keeps one at least)."""
    allowed = (rng.random((obs.points.shape[0], model.n_parts)) > 1 / 3).astype(float)
    allowed[np.arange(allowed.shape[0]), rng.integers(0, model.n_parts, allowed.shape[0])] = 1.0
    return dataclasses.replace(obs, point_parts=allowed)


@pytest.mark.parametrize("mode,parts", [(0, False), (1, False), (2, False), (2, True)])
def test_grouped_points_pass_equals_points_pass(tracking_model, known, recovery_data, perturbed, mode, parts,
                                                monkeypatch):
    """grouped.grouped_points_pass (the points evaluated part by part) gives points_pass's
    segmentation, and its residuals, weights, cost and normal equations to rounding (its sums
    run in another order, its exp and log are vmath's) -- in a plain pass and in a
    speculative trial whose step moves points to other parts; and with the parts each
    point's colour allows (point_parts), which points_pass takes as visibility weights."""
    from metaball_mocap.solver import grouped
    from metaball_mocap.solver import problem as problem_module

    model = tracking_model
    layout = StateLayout(model)
    O, U = synthetic.silhouette_rays(model, known, "l_thigh", [0.5, -3.0, 0.5], 10, spread=0.6)
    obs = make_observations(recovery_data, O, U)
    if parts:
        obs = _point_parts(model, obs, np.random.default_rng(4))
    x = perturbed(model, known, np.random.default_rng(9), 3.0, 0.01)
    y = x.copy()
    y[layout.index("l_shoulder.rz")] += 0.3
    y[layout.index("r_knee.rx")] -= 0.4
    y[layout.index("pelvis.tx")] += 0.01
    calls = _count_calls(monkeypatch, grouped, "grouped_points_pass")
    out = {}
    for on in (False, True):
        monkeypatch.setattr(problem_module, "GROUPED", on)
        p = Problem(model, obs, "pose", Options())
        p.mode = mode
        p.start(x)
        a = p.evaluate(x)
        parts_x = a.point_part.copy()
        trial = p.trial_cost(y, speculate=True)
        b = p.evaluate(y)
        out[on] = (a, trial, b, parts_x)
    assert len(calls) >= 2  # the grouped pass ran at x and in the speculative trial at y
    (a0, t0, b0, _), (a1, t1, b1, s1) = out[False], out[True]
    assert t1 == pytest.approx(t0, rel=1e-13)
    assert ((b1.point_part != s1) & (s1 >= 0)).sum() > 20  # points that changed part at y
    if parts:  # a point stays on a part its colour bars only where no part it may take is
        # near, and weighs nothing there
        def barred(e):
            return (e.point_part >= 0) & (obs.point_parts[np.arange(len(e.point_part)),
                                                          np.maximum(e.point_part, 0)] == 0)

        plain = Problem(model, dataclasses.replace(obs, point_parts=None), "pose", Options())
        plain.mode = mode
        plain.start(x)
        assert barred(a1).sum() < 0.9 * barred(plain.evaluate(x)).sum()
        assert np.all(a1.stats["point_weight"][barred(a1)] == 0.0)
    for e0, e1 in ((a0, a1), (b0, b1)):
        np.testing.assert_array_equal(e0.point_part, e1.point_part)
        assert e1.cost == pytest.approx(e0.cost, rel=1e-13)
        for k in ("point_residual", "H", "g"):
            scale = np.abs(getattr(e0, k)).max()
            np.testing.assert_allclose(getattr(e1, k), getattr(e0, k), rtol=1e-12, atol=1e-13 * scale)
        for k in e0.stats:
            scale = np.abs(e0.stats[k][np.isfinite(e0.stats[k])]).max(initial=1.0)
            np.testing.assert_allclose(e1.stats[k], e0.stats[k], rtol=1e-12, atol=1e-13 * scale)


@pytest.mark.parametrize("options", ["tracking", "tracker", "default", "colours"])
def test_fused_loop_equals_the_python_loop(tracking_model, options, monkeypatch):
    """fused.run (the LM iterations in one kernel) gives levenberg_marquardt's Python loop's
    solve bit for bit -- state, cost, iterations, evaluations, cost history, status and the
    final evaluation -- over the coarse and Eq. 15 stages of bench-solver-like frames, with
    §3.7 weights or without, the collision rows and the neutral prior or without, and with
    the parts the points' colours allow (point_parts)."""
    from metaball_mocap.bench.solver_bench import _frame
    from metaball_mocap.solver import fused, lm
    from metaball_mocap.solver.problem import tracking_options

    model = tracking_model
    layout = StateLayout(model)
    opts = {"tracking": tracking_options(),
            "tracker": tracking_options(part_weighting=False, max_iterations=10),
            "default": Options(coarse_points=500), "colours": tracking_options()}[options]
    rng = np.random.default_rng(3)
    frames = [_frame(model, layout, rng, 1500) for _ in range(3)]
    if options == "colours":
        frames = [(i, _point_parts(model, obs, rng), x0) for i, obs, x0 in frames]
    calls = _count_calls(monkeypatch, fused, "run")
    for _, obs, x0 in frames:
        out = {}
        for on in (False, True):
            monkeypatch.setattr(lm, "FUSED", on)
            out[on] = lm.solve(model, obs, x0, options=opts)
        a, b = out[False], out[True]
        np.testing.assert_array_equal(a.x, b.x)
        assert (a.cost, a.iterations, a.evaluations, a.status, a.history) == \
            (b.cost, b.iterations, b.evaluations, b.status, b.history)
        ea, eb = a.evaluation, b.evaluation
        for k in ("H", "g", "point_part", "point_residual", "point_counts"):
            np.testing.assert_array_equal(getattr(ea, k), getattr(eb, k))
        for k in ea.stats:
            np.testing.assert_array_equal(ea.stats[k], eb.stats[k])
    assert len(calls) >= 2 * len(frames)  # the coarse and the Eq. 15 stages of each


def _count_calls(monkeypatch, module, name):
    """module.name wrapped to count its calls: the list that grows by one per call."""
    calls = []
    real = getattr(module, name)

    def counted(*args):
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(module, name, counted)
    return calls


def test_seeded_segmentation_equals_the_unseeded(tracking_model, known, recovery_data, perturbed):
    """A problem's first pass from guessed parts (Problem.seed_segmentation: the parts of a
    subset's points in the same grid cell, here some of them wrong on purpose) segments the
    points as from none, and evaluates them alike; the guesses are right for most points."""
    from metaball_mocap.solver.field import segmentation_guess

    model = tracking_model
    x = perturbed(model, known, np.random.default_rng(8), 3.0, 0.01)
    obs = make_observations(recovery_data)
    plain = Problem(model, obs, "pose", Options())
    plain.start(x)
    a = plain.evaluate(x)
    subset = np.arange(0, recovery_data.shape[0], 4)
    parts = a.point_part[subset].copy()
    parts[::7] = (parts[::7] + 3) % model.n_parts  # wrong guesses only slow the search down
    guess = np.empty(recovery_data.shape[0], np.int64)
    segmentation_guess(recovery_data, recovery_data[subset], parts, 0.1, guess)
    assert np.mean(guess[a.point_part >= 0] == a.point_part[a.point_part >= 0]) > 0.7
    seeded = Problem(model, obs, "pose", Options())
    seeded.seed_segmentation(recovery_data[subset], parts)
    np.testing.assert_array_equal(seeded._pt["assign"], guess)
    seeded.start(x)
    b = seeded.evaluate(x)
    np.testing.assert_array_equal(b.point_part, a.point_part)
    np.testing.assert_allclose(b.point_residual, a.point_residual, rtol=1e-12, atol=1e-15)
    assert b.cost == pytest.approx(a.cost, rel=1e-12)
    np.testing.assert_allclose(b.H, a.H, rtol=1e-11, atol=1e-12 * np.abs(a.H).max())


def test_segmentation_guess_reads_the_cell():
    """segmentation_guess: a point takes the part of the first point of Y in its grid cell
    (rejected ones, -1, name none), -1 in an empty cell, NaN or far away."""
    from metaball_mocap.solver.field import segmentation_guess

    Y = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.15, 0.01, 0.01], [-0.05, 0.0, 0.0]])
    part_Y = np.array([3, 4, -1, 2], np.int64)
    X = np.array([[0.09, 0.09, 0.09], [0.11, 0.05, 0.05], [-0.01, 0.05, 0.05], [0.5, 0.5, 0.5],
                  [np.nan, 0.0, 0.0], [1e9, 0.0, 0.0]])
    out = np.empty(X.shape[0], np.int64)
    segmentation_guess(X, Y, part_Y, 0.1, out)
    assert out.tolist() == [3, -1, 2, -1, -1, -1]


def test_spd_solve_equals_lu():
    """damped_step's Cholesky solve agrees with np.linalg.solve on a positive definite system
    and falls back to it on an indefinite one."""
    from metaball_mocap.solver.steps import _spd_solve

    rng = np.random.default_rng(3)
    J = rng.normal(size=(80, 44))
    A = J.T @ J + 1e-3 * np.eye(44)
    b = rng.normal(size=44)
    np.testing.assert_allclose(_spd_solve(A.copy(), b, 44), np.linalg.solve(A, b), rtol=1e-9)
    m = 10  # the leading block only (A is scratch of the full size)
    np.testing.assert_allclose(_spd_solve(A.copy(), b, m), np.linalg.solve(A[:m, :m], b[:m]), rtol=1e-9)
    S = np.array([[4.0, 1.0, 0.5], [1.0, -2.0, 1.0], [0.5, 1.0, 3.0]])  # the second pivot < 0
    np.testing.assert_allclose(_spd_solve(S.copy(), np.ones(3), 3), np.linalg.solve(S, np.ones(3)),
                               rtol=1e-12)


def test_step_tolerance_stops_when_the_body_stops_moving(tracking_model):
    """Options.step_tolerance: a solve stops (Status.STEP) at the first accepted step that
    moves no primitive's centre more than the tolerance, sooner than the cost test alone on
    some frames, and ends where the solve run on ends to a fraction of the 5 mm noise -- with
    the cost tolerance it was made for (1e-4); with tracking_options' own (3e-3, session 30)
    the cost test stops these solves first, within 1 mm of the run-on solve but for a wrist
    3.0 mm off in the last frame (14 iterations instead of 19)."""
    from metaball_mocap.bench.solver_bench import _frame
    from metaball_mocap.solver import lm
    from metaball_mocap.solver.kinematics import named_joint_positions
    from metaball_mocap.solver.problem import tracking_options

    model = tracking_model
    layout = StateLayout(model)
    rng = np.random.default_rng(5)
    sooner = 0
    for _ in range(4):
        _, obs, x0 = _frame(model, layout, rng, 2000)
        on = lm.solve(model, obs, x0, options=tracking_options(step_tolerance=1e-3, ftol=1e-4))
        off = lm.solve(model, obs, x0, options=tracking_options(step_tolerance=0.0, ftol=1e-4))
        shipped = lm.solve(model, obs, x0, options=tracking_options())
        run_on = lm.solve(model, obs, x0, options=tracking_options(step_tolerance=0.0, ftol=1e-9,
                                                                   max_iterations=60))
        assert on.converged and on.iterations <= off.iterations
        assert shipped.converged and shipped.iterations <= on.iterations
        sooner += on.iterations < off.iterations and on.status == lm.Status.STEP
        joints = named_joint_positions(model, run_on.x)
        gap = np.linalg.norm(named_joint_positions(model, on.x) - joints, axis=1)
        assert gap.max() < 2e-3, gap.max()
        gap = np.linalg.norm(named_joint_positions(model, shipped.x) - joints, axis=1)
        assert gap.max() < 4e-3, gap.max()
    assert sooner >= 1
