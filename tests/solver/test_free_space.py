"""The free-space term (residuals.free_space_pass): the segment from a stereo point's camera
to the point crosses no skin, so a limb in front of the observed surface is pushed out of it.

- its analytic gradient matches central differences of the cost;
- a limb with no data of its own, started in front of observed surfaces, is moved out of
  the free space with the term and stays there without it;
- with every point's viewpoint known, recovering a known pose from visible points is as
  accurate as without the term (it adds no bias where the model is right);
- a part may not hold points it would itself hide from their camera (Options.free_space_own):
  the points a camera sees of a limb cost nothing, those on its far side do.
"""

import numpy as np
import pytest

from metaball_mocap.solver import field, lm, synthetic
from metaball_mocap.solver.kinematics import named_joint_positions
from metaball_mocap.solver.problem import Options, Problem, make_observations
from metaball_mocap.solver.state import StateLayout

CAMERA = np.array([0.4, -3.0, 1.3])
ARM = ("l_upper_arm", "l_lower_arm", "l_hand")
OPTIONS = Options(free_space_rays=10000)


def seen_from(model, x, X, camera=CAMERA):
    """Which of the points X `camera` sees: no skin on the segment camera -> point (1 cm short)."""
    D = X - camera
    L = np.linalg.norm(D, axis=1)
    t = np.linspace(0.0, 1.0, 60)[None, :, None]
    S = camera + t * (D * ((L - 0.01) / L)[:, None])[:, None, :]
    return field.field(model, x, S.reshape(-1, 3)).reshape(len(X), -1).max(axis=1) < 0.5


def visible_points(model, x, n, rng, parts=None, camera=CAMERA, noise=0.0):
    """Points on the skin that `camera` sees."""
    X = synthetic.surface_points(model, x, 3 * n, rng, parts=parts, camera=camera)
    seen = X[seen_from(model, x, X, camera)][:n]
    if noise > 0:
        seen = seen + rng.normal(0.0, noise, seen.shape)
    return seen


def observations(points, camera=CAMERA):
    return make_observations(points, point_viewpoints=np.repeat(camera[None], len(points), axis=0))


def violations(model, obs, x, options=OPTIONS):
    problem = Problem(model, obs, "pose", options)
    problem.start(x)
    return int(problem.evaluate(x).free_space_counts.sum())


def arm_in_front(model, x, obs):
    """x with the left arm swung (shoulder DoFs) to where it crosses the most free space."""
    layout = StateLayout(model)
    best, worst = x, -1
    rz, ry = layout.index("l_shoulder.rz"), layout.index("l_shoulder.ry")
    for a in np.linspace(layout.lower[rz], layout.upper[rz], 7):
        for b in np.linspace(layout.lower[ry], layout.upper[ry], 7):
            y = x.copy()
            y[rz], y[ry] = a, b
            v = violations(model, obs, y, OPTIONS)
            if v > worst:
                best, worst = y, v
    return best, worst


@pytest.fixture(scope="module")
def torso_view(tracking_model, known):
    """Visible points of everything but the left arm (as if the arm were hidden)."""
    rng = np.random.default_rng(7)
    parts = [p for p in tracking_model.part_names if p not in ARM]
    return observations(visible_points(tracking_model, known, 2500, rng, parts=parts))


def test_free_space_gradient(tracking_model, known, torso_view, gradient_error):
    x, n_violations = arm_in_front(tracking_model, known, torso_view)
    assert n_violations > 20
    problem = Problem(tracking_model, torso_view, "pose", OPTIONS)
    problem.start(x)
    ev = problem.evaluate(x)
    assert ev.free_space_counts.sum() == n_violations
    assert gradient_error(problem, x, ev.g) < 1e-5


@pytest.mark.parametrize("own", [-1.0, OPTIONS.free_space_own])
def test_hidden_limb_pushed_out_of_free_space(tracking_model, known, torso_view, own):
    """The arm, with no data of its own, swung in front of the trunk's points.  With its own
    part exempt (own < 0) the term pushes it out of the others' free space; with the own
    part counted (the default) also out of the free space of the trunk points it claims, and
    its rows then move the spine more (34 mm against 16, measured): the price of
    Options.free_space_own in this scene (on the captures it lowers the error, README
    "Results", session 18)."""
    options = Options(free_space_rays=10000, free_space_own=own)
    x0, n0 = arm_in_front(tracking_model, known, torso_view)
    with_term = lm.solve(tracking_model, torso_view, x0, options=options)
    without = lm.solve(tracking_model, torso_view, x0, options=Options(lambda_free_space=0.0))
    after_with = violations(tracking_model, torso_view, with_term.x, options)
    after_without = violations(tracking_model, torso_view, without.x, options)
    print(f"free-space violations: start {n0}, solved with the term {after_with}, without {after_without}")
    assert after_with <= 0.2 * n0  # measured 243 -> 34 (own part exempt), 22 (counted)
    assert after_with <= 0.4 * after_without  # measured 113 / 199 without the term
    # the observed parts are recovered (the unobserved arm's clavicle may move with it)
    arm = ("l_shoulder", "l_elbow", "l_wrist")
    keep = [k for k, n in enumerate(tracking_model.named_joint_names) if n not in arm]
    err = np.linalg.norm(named_joint_positions(tracking_model, with_term.x)[keep]
                         - named_joint_positions(tracking_model, known)[keep], axis=1)
    # measured 16 / 34 mm (the spine: the arm's rows move its whole chain)
    assert err.max() < (0.02 if own < 0 else 0.04)


def test_no_bias_when_the_model_is_right(tracking_model, known, perturbed):
    rng = np.random.default_rng(11)
    points = visible_points(tracking_model, known, 3000, rng, noise=0.005)
    start = perturbed(tracking_model, known, np.random.default_rng(5), 5.0, 0.03)
    truth = named_joint_positions(tracking_model, known)
    errors = {}
    for lam in (0.0, 1.0):
        options = Options(lambda_free_space=lam, free_space_rays=10000)
        res = lm.solve(tracking_model, observations(points), start, options=options)
        errors[lam] = np.linalg.norm(named_joint_positions(tracking_model, res.x) - truth, axis=1)
    mm = {lam: 1e3 * e for lam, e in errors.items()}
    print(f"named-joint error (mm) without / with free space: mean {mm[0.0].mean():.1f} / "
          f"{mm[1.0].mean():.1f}, max {mm[0.0].max():.1f} / {mm[1.0].max():.1f}")
    assert errors[1.0].mean() <= errors[0.0].mean() + 0.002


def skin_and_crossing_rays(model, x):
    """800 skin points at pose x and 200 "background" rays from CAMERA aimed within ~3 cm of
    primitive centres (most cross the skin)."""
    from metaball_mocap.solver.kinematics import frames

    rng = np.random.default_rng(0)
    points = synthetic.surface_points(model, x, 800, rng)
    targets = frames(model, x).prim_c[rng.integers(0, model.n_primitives, 200)]
    U = targets + rng.normal(0, 0.03, (200, 3)) - CAMERA
    return make_observations(points, background_origins=np.repeat(CAMERA[None], 200, axis=0),
                             background_directions=U)


@pytest.mark.parametrize("mode", [0, 1, 2])
def test_background_ray_gradient(tracking_model, known, mode, gradient_error):
    """Rays through background pixels (kind 1 segments): analytic gradient = central differences,
    in the Eq. 15 stage (mode 0), the metric coarse stages (mode 1) and Eq. 15's distance form
    (mode 2, the tracker's and the fit's); with points, background rays are used only when
    asked for (Options.background_rays)."""
    obs = skin_and_crossing_rays(tracking_model, known)
    problem = Problem(tracking_model, obs, "pose", Options(background_rays="on"))
    problem.mode = mode
    problem.start(known)
    ev = problem.evaluate(known)
    assert ev.free_space_counts.sum() > 50  # rays that cross the skin
    auto = Problem(tracking_model, obs, "pose", Options())
    auto.start(known)
    assert auto.evaluate(known).free_space_counts.sum() == 0
    assert gradient_error(problem, known, ev.g) < 1e-5


def test_a_part_does_not_hold_points_it_hides(tracking_model, known):
    """Points on the left arm at the true pose, seen from CAMERA (its near side) and hidden
    from it by the arm itself (its far side), all held by the arm (§3.6): with the own part
    exempt, only other parts in front of the far-side points count; with it, most far-side
    points (those more than free_space_margin + free_space_own behind the arm's near skin)
    are violations, and the near side still costs nothing."""
    rng = np.random.default_rng(3)
    everywhere = synthetic.surface_points(tracking_model, known, 3000, rng, parts=list(ARM))
    near = visible_points(tracking_model, known, 600, np.random.default_rng(4), parts=list(ARM))
    far = everywhere[~seen_from(tracking_model, known, everywhere)]
    arm = [tracking_model.part_names.index(p) for p in ARM]
    counts = {}
    for own in (-1.0, OPTIONS.free_space_own):
        options = Options(free_space_rays=10000, free_space_own=own)
        for name, points in (("near", near), ("far", far)):
            problem = Problem(tracking_model, observations(points), "pose", options)
            problem.start(known)
            ev = problem.evaluate(known)
            assert np.isin(ev.point_part, arm).all()  # every point is the arm's
            counts[own, name] = int(ev.free_space_counts.sum())
    print(f"violations of {len(near)} near-side / {len(far)} far-side arm points: own part exempt "
          f"{counts[-1.0, 'near']} / {counts[-1.0, 'far']}, not exempt "
          f"{counts[OPTIONS.free_space_own, 'near']} / {counts[OPTIONS.free_space_own, 'far']}")
    assert counts[-1.0, "near"] == counts[OPTIONS.free_space_own, "near"] == 0
    assert counts[-1.0, "far"] < 0.1 * len(far)  # measured 94 of 1,792 (the trunk in front)
    assert counts[OPTIONS.free_space_own, "far"] > 0.35 * len(far)  # measured 763


def test_sequences_use_background_rays_with_stereo_points(tracking_model, known):
    """The tracker's and the global fit's options (SEQUENCE_TERMS: background_rays "on")
    count rays through background pixels also in frames with stereo points; the defaults
    ("auto") only in frames without.  Fitted MPJPE over capture samples with 2,000 rays a
    camera (capture.observations.Params), against "auto" with 300 (README "Results",
    session 34): the demo 23.87 -> 21.68 mm (10 seeds, all better), walk 14.54 -> 13.34,
    fast 31.22 -> 28.40."""
    from metaball_mocap.solver.problem import fitting_options, tracking_options

    obs = skin_and_crossing_rays(tracking_model, known)
    counts = {}
    for name, options in (("tracking", tracking_options()), ("fitting", fitting_options()),
                          ("default", Options())):
        problem = Problem(tracking_model, obs, "pose", options)
        problem.start(known)
        counts[name] = int(problem.evaluate(known).free_space_counts.sum())
    assert counts["tracking"] > 50 and counts["fitting"] > 50 and counts["default"] == 0
