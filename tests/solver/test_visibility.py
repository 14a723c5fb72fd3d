"""Visibility weights (solver/visibility.py, Options.visibility_floor).

- seen from the subject's left, the right arm and right thigh are hidden behind the torso
  and the left limbs, the left hand (nearest the camera) never is;
- silhouette rays on the true outline of the true pose are all visible: at the right state
  nothing is discounted;
- with visibility on, a point the closest-part rule would give to a hidden part goes to the
  closest visible part when one is within the rejection distance, the rows left on hidden
  parts are scaled by exactly visibility_floor, and visibility off leaves every weight and
  assignment as without viewpoints.
"""

import numpy as np
import pytest

from metaball_mocap.solver import field, synthetic, visibility
from metaball_mocap.solver.problem import Options, Problem, make_observations
from metaball_mocap.solver.state import StateLayout

SIDE = np.array([3.0, 0.0, 1.0])  # on the subject's left (+X), at pelvis height


@pytest.fixture(scope="module")
def t_pose(tracking_model):
    return StateLayout(tracking_model).default_state()


def own_part_weights(model, x, points, camera, floor=0.1):
    V = np.repeat(camera[None], len(points), axis=0)
    vis = visibility.visibility(model, x, *visibility.point_lines(points, V), 0.03, floor)
    own = np.argmax(field.part_fields(model, x, points), axis=1)
    return vis[np.arange(len(points)), own], own


def test_side_camera_hides_the_far_limbs(tracking_model, t_pose):
    rng = np.random.default_rng(0)
    names = tracking_model.part_names
    for part, hidden in (("r_upper_arm", 1.0), ("r_lower_arm", 1.0), ("r_hand", 1.0), ("r_thigh", 1.0),
                         ("l_hand", 0.0), ("l_thigh", 0.0), ("l_foot", 0.0)):
        X = synthetic.surface_points(tracking_model, t_pose, 300, rng, parts=[part])
        w, own = own_part_weights(tracking_model, t_pose, X, SIDE)
        w = w[own == names.index(part)]
        assert w.size > 100
        fraction = float(np.mean(w < 1.0))
        assert abs(fraction - hidden) <= 0.05, (part, fraction)


def test_outline_rays_of_the_true_pose_are_visible(tracking_model, known):
    rng = np.random.default_rng(0)
    camera = np.array([2.0, -2.5, 1.2])
    O, U = [], []
    for part in tracking_model.part_names:
        o, u = synthetic.silhouette_rays(tracking_model, known, part, camera, 40, rng)
        O.append(o)
        U.append(u)
    O, U = np.vstack(O), np.vstack(U)
    t = np.linspace(0.0, 6.0, 2000)
    f = field.field(tracking_model, known, (O[:, None] + t[None, :, None] * U[:, None]).reshape(-1, 3))
    outline = f.reshape(len(O), -1).max(axis=1) < 0.52  # tangent rays no other part crosses
    assert outline.sum() > 150
    obs = make_observations(ray_origins=O[outline], ray_directions=U[outline])
    problem = Problem(tracking_model, obs, "pose", Options(visibility=True, visibility_floor=0.1))
    problem.start(known)
    ev = problem.evaluate(known)
    used = ev.ray_part >= 0
    w = problem._vis_r[np.flatnonzero(used), ev.ray_part[used]]
    assert np.mean(w < 1.0) <= 0.01


def test_visible_parts_preferred_and_hidden_rows_scaled_by_the_floor(tracking_model, t_pose):
    rng = np.random.default_rng(1)
    X = synthetic.surface_points(tracking_model, t_pose, 1500, rng, noise=0.003)
    obs = make_observations(X, point_viewpoints=np.repeat(SIDE[None], len(X), axis=0))
    runs = {}
    for name, options in (("off", Options()), ("on", Options(visibility=True, visibility_floor=0.25)),
                          ("no floor", Options(visibility=True))):
        problem = Problem(tracking_model, obs, "pose", options)
        problem.start(t_pose)
        ev = problem.evaluate(t_pose)
        runs[name] = (ev.stats["point_weight"], ev.point_part, problem._vis_p, ev.stats["point_distance"])
    w_off, part_off, _, _ = runs["off"]
    w_on, part_on, vis, distance_on = runs["on"]
    reject = Options().reject_distance
    # reassigned: the off-run part is hidden there, the new one visible
    moved = (part_on != part_off) & (part_off >= 0)
    assert moved.sum() > 20
    assert np.all(vis[np.flatnonzero(moved), part_off[moved]] < 1.0)
    assert np.all(vis[np.flatnonzero(moved), part_on[moved]] == 1.0)
    assert np.all(distance_on[moved] <= reject)
    # rows left on a hidden part (no visible part near enough) carry exactly the floor
    same = (part_on == part_off) & (part_on >= 0)
    hidden = np.zeros(len(X), bool)
    hidden[same] = vis[np.flatnonzero(same), part_on[same]] < 1.0
    assert hidden.sum() > 20
    np.testing.assert_allclose(w_on[hidden], 0.25 * w_off[hidden], rtol=1e-12)
    visible = same & ~hidden
    np.testing.assert_allclose(w_on[visible], w_off[visible], rtol=1e-12)
    # without a floor the assignment still prefers visible parts, the weights stay ~1x
    w_nf, part_nf, _, _ = runs["no floor"]
    assert np.array_equal(part_nf, part_on)
    np.testing.assert_allclose(w_nf[same], w_off[same], rtol=1e-8)
    plain = Problem(tracking_model, make_observations(X), "pose", Options())
    plain.start(t_pose)
    ev = plain.evaluate(t_pose)
    np.testing.assert_allclose(ev.stats["point_weight"], w_off, rtol=1e-12)
    assert np.array_equal(ev.point_part, part_off)


def test_joint_visibility_says_which_joints_a_camera_sees(tracking_model, t_pose):
    """solver.visibility.joint_visibility (joints3d.json's "visible"): from the subject's left
    the right elbow, wrist and knee are behind the body and below SEEN while the left ones are
    mostly seen; a camera on the right swaps them, both cameras see all; a camera whose image
    holds none of the body (in_view) sees nothing."""
    names = tracking_model.named_joint_names
    right = SIDE * np.array([-1.0, 1.0, 1.0])

    def seen(centres, in_view=None):
        v = visibility.joint_visibility(tracking_model, t_pose, centres, in_view)
        assert v.shape == (len(names),) and np.all((v >= 0.0) & (v <= 1.0))
        return dict(zip(names, v, strict=True))

    from_left, from_right, both = seen([SIDE]), seen([right]), seen([SIDE, right])
    for joint in ("elbow", "wrist", "knee"):
        assert from_left[f"r_{joint}"] < visibility.SEEN and from_left[f"l_{joint}"] > 0.5, joint
        assert from_right[f"l_{joint}"] < visibility.SEEN and from_right[f"r_{joint}"] > 0.5, joint
        assert min(both[f"l_{joint}"], both[f"r_{joint}"]) > 0.5, joint
    assert from_left["head"] > 0.5 and from_left["pelvis"] > 0.5
    blind = seen([SIDE], in_view=lambda c, X: np.zeros(len(X), bool))
    assert max(blind.values()) == 0.0
    # the parts meeting at a joint: the elbow's are the upper and the lower arm
    parts = visibility.joint_parts(tracking_model)[names.index("l_elbow")]
    assert {tracking_model.part_names[p] for p in np.flatnonzero(parts)} == {"l_upper_arm", "l_lower_arm"}
