"""The body parts' colours (solver/appearance.py): a hidden limb does not take the points of
another part whose colour is not its own."""

import dataclasses

import numpy as np
import pytest

from metaball_mocap.errors import InputError, SolverError
from metaball_mocap.solver import appearance, body, lm, synthetic, track
from metaball_mocap.solver.joint_fit import fit_pose_to_joints
from metaball_mocap.solver.problem import Problem, make_observations, tracking_options
from metaball_mocap.solver.state import StateLayout

# RGB (0-255) of the clothes, as on the rendered captures: trousers, shirt, skin, shoes
CLOTHES = {"pelvis": (40, 50, 110), "thigh": (40, 50, 110), "shin": (40, 50, 110), "torso": (170, 40, 35),
           "upper_arm": (170, 40, 35), "lower_arm": (220, 170, 140), "hand": (220, 170, 140),
           "head": (220, 170, 140), "foot": (25, 20, 18)}
HIDDEN = ("l_lower_arm", "l_hand")


@pytest.fixture(scope="module")
def model():
    return body.default_body("tracking")


def colours(model, parts, rng):
    """Each point its part's clothing colour, shaded by 0.6-1.2 and with 4 levels of noise."""
    names = [model.part_names[p] for p in parts]
    base = np.array([CLOTHES[n[2:] if n[:2] in ("l_", "r_") else n] for n in names], float)
    return np.clip(base * rng.uniform(0.6, 1.2, (len(parts), 1)) + rng.normal(0.0, 4.0, base.shape), 0, 255)


def hand_on_thigh(model, wrist=(0.17, -0.06, 0.78)):
    """Both arms hanging, the left hand resting against the front of the left thigh (or
    with its wrist at `wrist`)."""
    layout = StateLayout(model)
    x = layout.default_state()
    x[layout.index("l_shoulder.ry")], x[layout.index("r_shoulder.ry")] = 1.3, -1.3
    x = np.clip(x, layout.lower, layout.upper)
    arm = [layout.index(n) for n in layout.names[6:layout.n_pose]
           if n.split(".")[0] in ("l_shoulder", "l_elbow")]
    x, _ = fit_pose_to_joints(model, x, {"l_wrist": np.array(wrist)}, free=arm, init_root=False)
    return x


def frame(model, x, rng, parts=None):
    """Stereo-like points from two cameras 3.5 m in front (`parts`: those seen), coloured."""
    P, Q = [], []
    for dx in (-0.3, 0.3):
        p, q = synthetic.surface_points(model, x, 1500, rng, noise=0.004, parts=parts, return_parts=True,
                                        camera=x[:3] + np.array([dx, -3.5, 0.2]))
        P.append(p)
        Q.append(q)
    Q = np.concatenate(Q)
    return make_observations(points=np.concatenate(P), point_colours=colours(model, Q, rng)), Q


def test_the_chromaticity_ignores_shading_and_a_part_allows_its_own_colours_only():
    skin, cloth = np.array([[220.0, 170.0, 140.0]]), np.array([[40.0, 50.0, 110.0]])
    assert np.allclose(appearance.chromaticity(0.5 * skin), appearance.chromaticity(skin), atol=2e-3)
    rng = np.random.default_rng(0)
    a = appearance.Appearance(3, min_samples=30)
    assert a.point_parts(skin) is None                        # nothing learnt: no constraint
    a.add(np.vstack([skin * rng.uniform(0.6, 1.2, (40, 1)), cloth * rng.uniform(0.6, 1.2, (40, 1))]),
          np.repeat([0, 1], 40))
    green = np.array([[10.0, 200.0, 10.0]])
    assert a.point_parts(np.vstack([skin, cloth, green])).tolist() == [[1, 0, 1], [0, 1, 1], [0, 0, 1]]
    two = appearance.Appearance(2, min_samples=30)   # every part learnt: a colour none has, any part
    two.samples, two.seen = a.samples[:2], a.seen[:2]
    assert two.point_parts(green).tolist() == [[1, 1]]
    with pytest.raises(SolverError):
        a.add(skin, [0, 1])


def test_a_part_keeps_a_bounded_sample_of_everything_it_was_shown():
    a = appearance.Appearance(1, capacity=200, min_samples=10)
    red, blue = np.array([[200.0, 20.0, 20.0]]), np.array([[20.0, 20.0, 200.0]])
    a.add(np.repeat(red, 500, axis=0), np.zeros(500, np.int64))
    a.add(np.repeat(blue, 1500, axis=0), np.zeros(1500, np.int64))
    assert a.samples[0].shape == (200, 2) and a.seen[0] == 2000
    share = np.mean(a.samples[0][:, 0] > 0.5)   # red's r chromaticity 0.83, blue's 0.09
    assert 0.15 < share < 0.35                                    # a quarter of what it was shown


def test_observations_carry_colours_through_subsets_and_dropped_rows():
    P = np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0], [0.1, 0.0, 1.0]])
    C = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    obs = make_observations(points=P, point_colours=C)
    assert obs.point_colours.tolist() == [[1, 2, 3], [7, 8, 9]]
    assert obs.point_subset([1]).point_colours.tolist() == [[7, 8, 9]]
    with pytest.raises(InputError):
        make_observations(points=P, point_colours=C[:2])


def test_a_hidden_hand_takes_no_points_of_the_thigh_it_rests_on(model):
    """The fast capture's failure (session 36): the left hand, hidden, rests on the thigh;
    closest-part segmentation (§3.6) gives it 40-90 of the thigh's points, and the tracker
    thinks it seen.  With the parts' colours learnt from frames that show it, the hand takes
    none, and the tracker holds its DoFs (TrackOptions.min_support)."""
    x = hand_on_thigh(model)
    rng = np.random.default_rng(1)
    learnt = appearance.Appearance(model.n_parts)
    for _ in range(3):
        obs, parts = frame(model, x, rng)
        learnt.add(obs.point_colours, parts)
    hidden, _ = frame(model, x, rng, [p for p in model.part_names if p not in HIDDEN])
    hand = [model.part_names.index(p) for p in HIDDEN]
    tracker = track.Tracker(model, x)
    options = track.TrackOptions().solver
    for use_colours, taken in ((False, True), (True, False)):
        obs = appearance.with_point_parts(hidden, learnt) if use_colours else hidden
        problem = Problem(model, obs, "pose", tracking_options())
        problem.start(x)
        at_truth = np.isin(problem.evaluate(x).point_part, hand).sum()
        result = lm.solve(model, obs, x, "pose", options)
        solved = result.evaluation.point_counts[hand].sum()
        assert (at_truth >= 25 and solved >= 25) == taken and (at_truth == 0 and solved <= 5) != taken, \
            (use_colours, at_truth, solved)
        held = [model.dof_names[k] for k in tracker._unobserved(result, obs)]
        assert ("l_elbow.rz" in held) != taken, held
    with pytest.raises(InputError):  # a weight table of the wrong shape
        Problem(model, dataclasses.replace(hidden, point_parts=np.ones((3, model.n_parts))), "pose").start(x)


def test_the_tracker_learns_the_colours_of_the_frames_it_tracks(model):
    """Tracked frames teach the tracker every part's colour; a frame where the hand, a few
    centimetres in front of the thigh, is hidden then leaves it held instead of on the
    thigh's points.  (With the hand resting on the thigh from the first frame, closest-part
    segmentation gives the visible hand the thigh's points at once and it learns their
    colour: the tracker can only learn what it tracks.)"""
    x = hand_on_thigh(model, (0.17, -0.12, 0.78))
    rng = np.random.default_rng(2)
    frames = [(i, frame(model, x, rng)[0]) for i in range(3)]
    seen = [p for p in model.part_names if p not in HIDDEN]
    frames += [(i, frame(model, x, rng, seen)[0]) for i in range(3, 5)]
    for use, held in ((True, True), (False, False)):
        tracker = track.Tracker(model, x, track.TrackOptions(appearance=use))
        results = [tracker.step(i, obs) for i, obs in frames]
        assert all(r.status == track.TRACKED for r in results)
        if use:  # the hand's and the thigh's colours learnt
            learnt = tracker.appearance.summary()[2]
            assert learnt[[model.part_names.index(p) for p in ("l_hand", "l_thigh", "pelvis")]].all(), learnt
        else:
            assert tracker.appearance is None
        assert all(("l_elbow.rz" in r.held) == held for r in results[3:]), [r.held for r in results]
        assert not any("l_elbow.rz" in r.held for r in results[:3])
    # track() learns into the colours it is given (the pipeline's forward and backward passes
    # share them): the backward pass over the hidden frames holds the hand from its first frame
    colours = appearance.Appearance(model.n_parts)
    track.track(model, frames[:3], x, appearance=colours)
    assert colours.summary()[2][model.part_names.index("l_hand")]
    backward = track.track(model, frames[3:], x, appearance=colours)
    assert all("l_elbow.rz" in r.held for r in backward), [r.held for r in backward]


def test_learning_at_a_state_skips_where_parts_the_skeleton_does_not_join_touch(model):
    """appearance.learn (the global fit's, from tracked states): with the hand resting on the
    thigh, the points where they touch teach neither, so the hand learns the skin's colour,
    not the trousers'; adjacent parts (the forearm's sleeve edge) are not held apart."""
    adjacent = appearance.adjacent_parts(model)
    names = model.part_names
    assert [names[j] for j in np.flatnonzero(adjacent[names.index("l_hand")])] == ["l_lower_arm", "l_hand"]
    assert adjacent[names.index("pelvis"), names.index("l_thigh")] and adjacent[names.index("torso"),
                                                                                 names.index("head")]
    x = hand_on_thigh(model)
    rng = np.random.default_rng(3)
    frames = [frame(model, x, rng)[0] for _ in range(3)]
    median, _, learnt = appearance.learn(model, [x] * 3, frames).summary()
    skin, jeans = (appearance.chromaticity([CLOTHES[k]])[0] for k in ("hand", "thigh"))
    for part, colour in (("l_hand", skin), ("l_thigh", jeans), ("pelvis", jeans), ("torso", None)):
        p = names.index(part)
        assert learnt[p], part
        if colour is not None:
            assert np.abs(median[p] - colour).max() < 0.01, (part, median[p], colour)
    # every point closest to the hand taken as the hand's (closest-part segmentation alone)
    # would have taught it the trousers' colour
    naive = appearance.Appearance(model.n_parts)
    for obs in frames:
        problem = Problem(model, obs, "pose", tracking_options())
        problem.start(x)
        naive.add(obs.point_colours, problem.evaluate(x).point_part)
    assert np.abs(naive.summary()[0][names.index("l_hand")] - skin).max() > 0.05
