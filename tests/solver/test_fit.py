"""The global fit over all frames (§3.1): block-arrow Schur solve, skeleton recovery,
temporal smoothness, most informative frames."""

import numpy as np
import pytest

from metaball_mocap.errors import SolverError
from metaball_mocap.solver import body, fit, kinematics, lm, synthetic
from metaball_mocap.solver.problem import Options, make_observations
from metaball_mocap.solver.state import StateLayout

LIMBS = ("upper_arm_length", "lower_arm_length", "thigh_length", "shin_length")


def _block(H, n, f, f2):
    return H[f * n:(f + 1) * n, f2 * n:(f2 + 1) * n]


def test_block_arrow_schur_solve_matches_a_dense_solve_with_frame_couplings():
    rng = np.random.default_rng(0)
    for F, n, ns in ((7, 4, 3), (1, 4, 3), (2, 5, 2), (30, 6, 0)):
        N = F * n + ns
        M = rng.normal(size=(N, N))
        H = M @ M.T + N * np.eye(N)
        for f in range(F):
            for f2 in range(F):
                if abs(f - f2) > 2:
                    H[f * n:(f + 1) * n, f2 * n:(f2 + 1) * n] = 0.0
        g = rng.normal(size=N)
        A = np.array([_block(H, n, f, f) for f in range(F)])
        B = np.ascontiguousarray([H[f * n:(f + 1) * n, F * n:] for f in range(F)])
        C1 = np.array([_block(H, n, f + 1, f) for f in range(F - 1)] or [np.zeros((n, n))])
        C2 = np.array([_block(H, n, f + 2, f) for f in range(F - 2)] or [np.zeros((n, n))])
        dx, ds = fit.solve_banded_arrow(A, C1, C2, B, g[:F * n].reshape(F, n),
                                        np.ascontiguousarray(H[F * n:, F * n:]), g[F * n:].copy())
        np.testing.assert_allclose(np.concatenate([dx.ravel(), ds]), np.linalg.solve(H, -g), atol=1e-10)


@pytest.fixture(scope="module")
def sequence(limb_sequence):
    """A person with skeleton lengths 4-6 % off the default model, 8 frames of arm and leg
    motion (conftest.limb_motion_sequence) seen by two cameras (points on the blended skin,
    5 mm noise); the start, as tracking gives it: the default skeleton, each frame's pose
    fitted to its own data (from a noisy guess; test_blend_field.py has the skeleton
    recovered from the true poses)."""
    model, layout, _person, truth, rng = limb_sequence(8)
    sk = layout.slices["skeleton"]
    observations = []
    for x in truth:
        cams = [x[:3] + np.array([dx, -3.5, 0.2]) for dx in (-1.5, 1.5)]
        P = np.concatenate([synthetic.blended_surface_points(model, x, 900, rng, noise=0.005, camera=c)
                            for c in cams])
        observations.append(make_observations(points=P))
    start = []
    for x in truth:
        s = x.copy()
        s[sk] = layout.default_state()[sk]
        s[:layout.n_pose] += rng.normal(0, 0.02, layout.n_pose)
        start.append(np.clip(s, layout.lower, layout.upper))
    start = [lm.solve(model, o, s, "pose", Options(blend_field=True)).x
             for o, s in zip(observations, start, strict=True)]
    return model, layout, truth, observations, start


def mpjpe(model, states, truth):
    return np.mean([np.linalg.norm(kinematics.named_joint_positions(model, s)
                                   - kinematics.named_joint_positions(model, x), axis=1).mean()
                    for s, x in zip(states, truth, strict=True)])


def limb_errors(model, layout, state, truth):
    return {n: abs(state[layout.index(f"skeleton.{n}")] / truth[layout.index(f"skeleton.{n}")] - 1)
            for n in LIMBS}


def test_fit_recovers_the_skeleton_and_improves_every_pose(sequence):
    model, layout, truth, observations, start = sequence
    result = fit.fit_sequence(model, observations, start, fit.FitOptions(max_iterations=40))
    assert result.cost < result.initial_cost and result.data_cost < result.initial_data_cost
    assert mpjpe(model, result.states, truth) < 0.8 * mpjpe(model, start, truth)
    before = limb_errors(model, layout, start[0], truth[0])
    after = limb_errors(model, layout, result.states[0], truth[0])
    assert max(after.values()) < 0.05, after
    assert sum(after.values()) < 0.7 * sum(before.values())
    # one shared set: every frame carries the same skeleton
    shared = layout.select(["skeleton", "shape"])
    assert all(np.array_equal(s[shared], result.states[0][shared]) for s in result.states)


def test_a_prior_factor_holds_one_shared_parameter_and_frees_the_rest(sequence):
    """FitOptions.prior_factors: the body prior of one named entry multiplied (pipeline's
    stiffer hip and shoulder widths); an unknown name is an error, not silently ignored."""
    model, layout, truth, observations, start = sequence
    held = "skeleton.upper_arm_length"
    opts = dict(max_iterations=12, shared_prior=0.02)
    result = fit.fit_sequence(model, observations, start,
                              fit.FitOptions(prior_factors={held: 1e6}, **opts))
    k, thigh = layout.index(held), layout.index("skeleton.thigh_length")
    assert abs(result.states[0][k] / start[0][k] - 1) < 1e-3
    # the thigh is free: it moves most of the way to the truth, as without the factor
    assert abs(result.states[0][thigh] - truth[0][thigh]) < 0.5 * abs(start[0][thigh] - truth[0][thigh])
    with pytest.raises(SolverError, match="skeleton.arm_span"):
        fit.fit_sequence(model, observations, start,
                         fit.FitOptions(prior_factors={"skeleton.arm_span": 2.0}, **opts))


def test_velocity_smoothness_reduces_jitter(sequence):
    model, layout, truth, observations, start = sequence
    # the terms themselves, at the weights given (no Eq. 13-like balancing, no fallback)
    opts = dict(max_iterations=15, shared=(), balance_smoothness=False, frame_fallback=-1.0)
    rough = fit.fit_sequence(model, observations, start, fit.FitOptions(**opts))
    smooth = fit.fit_sequence(model, observations, start,
                              fit.FitOptions(velocity=5.0, acceleration=5.0, **opts))

    def jitter(states):
        X = np.array([s[6:layout.n_pose] for s in states])
        return np.abs(np.diff(X, n=2, axis=0)).mean()

    assert jitter(smooth.states) < 0.8 * jitter(rough.states)


def test_most_informative_frames_are_chosen_and_used(sequence):
    model, layout, truth, observations, start = sequence
    result = fit.fit_sequence(model, observations, start,
                              fit.FitOptions(max_iterations=25, shared_prior=0.02, informative_frames=4))
    assert len(result.informative_frames) == 4
    assert result.cost < result.initial_cost
    assert mpjpe(model, result.states, truth) < mpjpe(model, start, truth)


def test_transfer_state_keeps_pose_and_skeleton_between_levels_of_detail():
    tracking, shape = body.default_body("tracking"), body.default_body("shape")
    lt, ls = StateLayout(tracking), StateLayout(shape)
    x = lt.default_state()
    x[lt.index("l_elbow.rz")] = -0.7
    x[lt.index("skeleton.thigh_length")] *= 1.05
    y = fit.transfer_state(tracking, shape, x)
    assert y[ls.index("l_elbow.rz")] == -0.7
    assert y[ls.index("skeleton.thigh_length")] == x[lt.index("skeleton.thigh_length")]
    np.testing.assert_allclose(kinematics.named_joint_positions(shape, y),
                               kinematics.named_joint_positions(tracking, x), atol=1e-9)


def test_smoothness_is_balanced_against_the_data_so_a_fast_motion_is_not_flattened(sequence):
    """The fixture moves fast (0.9 rad of phase per frame): unit-weight smoothness, relative
    to the data's curvature alone, outweighs the data ~10^4 to 1 at the start and drags every
    pose off its points (measured: 31 -> 96 mm); balanced at the start like Eq. 13's type
    coefficients it smooths without losing the poses (31 -> 23 mm)."""
    model, layout, truth, observations, start = sequence
    opts = dict(max_iterations=25, velocity=0.5, acceleration=0.5)
    balanced = fit.fit_sequence(model, observations, start, fit.FitOptions(**opts))
    raw = fit.fit_sequence(model, observations, start, fit.FitOptions(balance_smoothness=False, **opts))
    assert balanced.smoothness_factor < 0.01
    assert mpjpe(model, balanced.states, truth) < mpjpe(model, start, truth)
    assert mpjpe(model, balanced.states, truth) < 0.5 * mpjpe(model, raw.states, truth)


def test_the_anchor_holds_the_poses_at_their_start_and_lets_the_body_fit(sequence):
    """FitOptions.anchor: 0.5 a w |X - X_start|^2 over every frame's pose (w the data's mean
    curvature per pose entry).  Its gradient and curvature are exact; a stiff anchor keeps
    every pose at its start while the shared skeleton still fits, a light one moves them
    less than no anchor."""
    model, layout, truth, observations, start = sequence
    n, F = layout.n_pose, len(start)
    X0 = np.array([s[:n] for s in start])
    rng = np.random.default_rng(3)
    w = rng.uniform(0.5, 2.0, n)
    reg = fit._Regularisers(model, layout, fit.FitOptions(anchor=0.3), F, w, X0)
    X = X0 + rng.normal(0, 0.05, X0.shape)
    cost, grads, diag, _, _, _ = reg.evaluate(X)
    np.testing.assert_allclose(cost, 0.5 * np.sum(0.3 * w * (X - X0) ** 2))
    dX = 1e-6 * rng.normal(size=X.shape)
    assert abs(reg.evaluate(X + dX)[0] - reg.evaluate(X - dX)[0] - 2 * np.sum(grads * dX)) < 1e-12
    np.testing.assert_allclose(np.diagonal(diag, axis1=1, axis2=2), np.broadcast_to(0.3 * w, (F, n)))

    opts = dict(max_iterations=8, frame_fallback=-1.0)
    fits = {a: fit.fit_sequence(model, observations, start, fit.FitOptions(anchor=a, **opts))
            for a in (0.0, 0.3, 1e4)}
    moved = {a: np.abs(np.array([s[:n] for s in r.states]) - X0).mean() for a, r in fits.items()}
    assert moved[1e4] < 0.01 * moved[0.0]
    assert moved[0.3] < 0.8 * moved[0.0]
    shared = layout.select(["skeleton", "shape"])
    stiff = fits[1e4]
    assert stiff.data_cost < stiff.initial_data_cost  # the body alone still fits
    assert np.abs(stiff.states[0][shared] - start[0][shared]).max() > 1e-3


def _arm_behind_the_trunk(model, swing):
    """A profile view (camera at the subject's right) of both arms hanging, the left one
    (swung `swing` rad) hidden behind the trunk: stereo points on every other part, and
    silhouette rays tangent to the trunk, the head, the right arm and the legs."""
    layout = StateLayout(model)
    x = layout.default_state()
    for name, value in (("l_shoulder.ry", 1.3), ("r_shoulder.ry", -1.3), ("l_shoulder.rx", swing),
                        ("l_elbow.rz", -0.3)):
        x[layout.index(name)] = value
    x = np.clip(x, layout.lower, layout.upper)
    camera = x[:3] + np.array([-3.5, 0.0, 0.2])
    rng = np.random.default_rng(0)
    arm = ["l_upper_arm", "l_lower_arm", "l_hand"]
    points = synthetic.surface_points(model, x, 3000, rng, noise=0.003, camera=camera,
                                      parts=[p for p in model.part_names if p not in arm])
    rays = [synthetic.silhouette_rays(model, x, p, camera, 40, rng)
            for p in ("torso", "pelvis", "head", "r_upper_arm", "r_lower_arm", "r_thigh", "l_thigh")]
    obs = make_observations(points=points, ray_origins=np.concatenate([o for o, _ in rays]),
                            ray_directions=np.concatenate([u for _, u in rays]))
    held = [n for n in layout.names[6:layout.n_pose]
            if n.split(".")[0] in ("l_shoulder", "l_elbow", "l_wrist")]
    return x, obs, held, [model.part_names.index(p) for p in arm]


def test_a_limb_no_observation_sees_takes_no_silhouette_rays_in_the_fit():
    """The demo's failure (session 35): a limb hidden behind the trunk from every camera is
    the closest part to some of the trunk's outline rays, and Eq. 16 pulls it onto that
    outline.  Fitted from its own true pose, the hidden left arm's wrist moves > 10 cm;
    with the DoFs the tracker held (`unseen`: FrameTrack.held), the parts they move take no
    silhouette rays (problem.Problem.unseen_parts) and it stays within 4 cm (the rest of the
    body moves ~2 cm, the fit's blended field against the lone parts' points)."""
    from metaball_mocap.solver.problem import Problem, fitting_options

    model = body.default_body("tracking")
    x, obs, held, arm = _arm_behind_the_trunk(model, 0.0)
    for unseen, taken in ((False, True), (True, False)):
        problem = Problem(model, obs, "pose", fitting_options(), arm if unseen else ())
        problem.start(x)
        ev = problem.evaluate(x)
        on_arm = np.isin(ev.ray_part, arm) & (ev.stats["ray_weight"] > 0)
        assert (on_arm.sum() >= 10) == taken, on_arm.sum()
    wrist = list(model.named_joint_names).index("l_wrist")
    moved = {}
    for unseen in (None, [held, held]):
        result = fit.fit_sequence(model, [obs, obs], [x, x], fit.FitOptions(max_iterations=30, shared=()),
                                  unseen=unseen)
        moved[unseen is not None] = np.linalg.norm(
            kinematics.named_joint_positions(model, result.states[0])[wrist]
            - kinematics.named_joint_positions(model, x)[wrist])
    assert moved[False] > 0.1 and moved[True] < 0.04, moved
    with pytest.raises(SolverError, match="unseen"):
        fit.fit_sequence(model, [obs, obs], [x, x], unseen=[held])
