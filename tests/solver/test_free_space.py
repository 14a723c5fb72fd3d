"""The free-space term (residuals.free_space_pass): the segment from a stereo point's camera
to the point crosses no skin, so a limb in front of the observed surface is pushed out of it.

- its analytic gradient matches central differences of the cost;
- a limb with no data of its own, started in front of observed surfaces, is moved out of
  the free space with the term and stays there without it;
- with every point's viewpoint known, recovering a known pose from visible points is as
  accurate as without the term (it adds no bias where the model is right).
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


def visible_points(model, x, n, rng, parts=None, camera=CAMERA, noise=0.0):
    """Points on the skin that `camera` sees: no skin on the segment camera -> point (1 cm short)."""
    X = synthetic.surface_points(model, x, 3 * n, rng, parts=parts, camera=camera)
    D = X - camera
    L = np.linalg.norm(D, axis=1)
    t = np.linspace(0.0, 1.0, 60)[None, :, None]
    S = camera + t * (D * ((L - 0.01) / L)[:, None])[:, None, :]
    f = field.field(model, x, S.reshape(-1, 3)).reshape(len(X), -1)
    seen = X[f.max(axis=1) < 0.5][:n]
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


def test_free_space_gradient(tracking_model, known, torso_view):
    x, n_violations = arm_in_front(tracking_model, known, torso_view)
    assert n_violations > 20
    problem = Problem(tracking_model, torso_view, "pose", OPTIONS)
    problem.start(x)
    ev = problem.evaluate(x)
    assert ev.free_space_counts.sum() == n_violations
    g_all = ev.g
    h = 1e-6
    worst = 0.0
    for c, i in enumerate(problem.free):
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        problem.evaluate(x)  # the segmentation and the violating parts of x
        fd = (problem.evaluate(xp, want=False, segment=False).cost
              - problem.evaluate(xm, want=False, segment=False).cost) / (2 * h)
        worst = max(worst, abs(fd - g_all[c]) / max(np.abs(g_all).max(), 1e-12))
    assert worst < 1e-5


def test_hidden_limb_pushed_out_of_free_space(tracking_model, known, torso_view):
    x0, n0 = arm_in_front(tracking_model, known, torso_view)
    with_term = lm.solve(tracking_model, torso_view, x0, options=OPTIONS)
    without = lm.solve(tracking_model, torso_view, x0, options=Options(lambda_free_space=0.0))
    after_with = violations(tracking_model, torso_view, with_term.x, OPTIONS)
    after_without = violations(tracking_model, torso_view, without.x, OPTIONS)
    print(f"free-space violations: start {n0}, solved with the term {after_with}, without {after_without}")
    assert after_with <= 0.2 * n0  # measured 231 -> 33
    assert after_with <= 0.4 * after_without  # measured 113 without the term
    # the observed parts are recovered (the unobserved arm's clavicle may move with it)
    arm = ("l_shoulder", "l_elbow", "l_wrist")
    keep = [k for k, n in enumerate(tracking_model.named_joint_names) if n not in arm]
    err = np.linalg.norm(named_joint_positions(tracking_model, with_term.x)[keep]
                         - named_joint_positions(tracking_model, known)[keep], axis=1)
    assert err.max() < 0.02  # measured 16 mm (the spine: the arm's rows move its whole chain)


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


@pytest.mark.parametrize("mode", [0, 1])
def test_background_ray_gradient(tracking_model, known, mode):
    """Rays through background pixels (kind 1 segments): analytic gradient = central differences,
    in the Eq. 15 stage (mode 0) and the metric coarse stages (mode 1); with points, background
    rays are used only when asked for (Options.background_rays)."""
    from metaball_mocap.solver.kinematics import frames

    rng = np.random.default_rng(0)
    points = synthetic.surface_points(tracking_model, known, 800, rng)
    targets = frames(tracking_model, known).prim_c[rng.integers(0, tracking_model.n_primitives, 200)]
    targets = targets + rng.normal(0, 0.03, (200, 3))
    U = targets - CAMERA
    obs = make_observations(points, background_origins=np.repeat(CAMERA[None], 200, axis=0),
                            background_directions=U)
    problem = Problem(tracking_model, obs, "pose", Options(background_rays="on"))
    problem.mode = mode
    problem.start(known)
    ev = problem.evaluate(known)
    assert ev.free_space_counts.sum() > 50  # rays that cross the skin
    auto = Problem(tracking_model, obs, "pose", Options())
    auto.start(known)
    assert auto.evaluate(known).free_space_counts.sum() == 0
    h, worst = 1e-6, 0.0
    for c, i in enumerate(problem.free):
        xp, xm = known.copy(), known.copy()
        xp[i] += h
        xm[i] -= h
        problem.evaluate(known)
        fd = (problem.evaluate(xp, want=False, segment=False).cost
              - problem.evaluate(xm, want=False, segment=False).cost) / (2 * h)
        worst = max(worst, abs(fd - ev.g[c]) / np.abs(ev.g).max())
    assert worst < 1e-5
