"""Tracking a sequence (§3.1, §3.5): prediction, statuses, bridging, cancellation."""

import numpy as np
import pytest

from metaball_mocap.errors import Cancelled
from metaball_mocap.solver import body, kinematics, synthetic, track
from metaball_mocap.solver.problem import make_observations
from metaball_mocap.solver.state import StateLayout

FPS = 25.0
LIMB_JOINTS = ["l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist",
               "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle"]


@pytest.fixture(scope="module")
def model():
    return body.default_body("tracking")


def walk(model, n, speed=1.0):
    """A walk along -Y (towards the cameras) with legs crossing and arms swinging."""
    layout = StateLayout(model)
    x0 = layout.default_state()
    states = []
    for f in range(n):
        t, w = f / FPS, 2 * np.pi
        x = x0.copy()
        x[layout.index("pelvis.ty")] -= speed * t
        for side, phase in (("l", 0.0), ("r", np.pi)):
            x[layout.index(f"{side}_hip.rx")] = 0.45 * np.sin(w * t + phase)
            x[layout.index(f"{side}_knee.rx")] = 0.35 * (1 - np.cos(w * t + phase))
            x[layout.index(f"{side}_shoulder.rx")] = -0.4 * np.sin(w * t + phase)
            x[layout.index(f"{side}_elbow.rz")] = 0.3 * (1 + np.sin(w * t))
        states.append(np.clip(x, layout.lower, layout.upper))
    return states


def observations(model, state, rng, n=1500, outliers=300):
    """Stereo-like points: the skin seen from two cameras 3.5 m in front, 5 mm noise, outliers."""
    centre = state[:3]
    cams = [centre + np.array([dx, -3.5, 0.2]) for dx in (-0.3, 0.3)]
    P = [synthetic.surface_points(model, state, n // 2, rng, noise=0.005, camera=c) for c in cams]
    P.append(synthetic.outliers(outliers, rng, centre))
    return make_observations(points=np.concatenate(P))


def limb_error(model, state, truth):
    names = list(model.named_joint_names)
    idx = [names.index(j) for j in LIMB_JOINTS]
    d = kinematics.named_joint_positions(model, state) - kinematics.named_joint_positions(model, truth)
    return np.linalg.norm(d[idx], axis=1).mean()


def test_walk_is_tracked_within_a_centimetre_and_prediction_is_used(model):
    rng = np.random.default_rng(0)
    truth = walk(model, 12)
    frames = [(i, observations(model, x, rng)) for i, x in enumerate(truth)]
    results = track.track(model, frames, truth[0])
    assert [r.status for r in results] == [track.TRACKED] * 12
    errors = [limb_error(model, r.state, x) for r, x in zip(results, truth, strict=True)]
    assert max(errors) < 0.01, errors
    assert any(r.start == "predicted" for r in results)


def test_starts_that_agree_after_the_cheap_stages_are_finished_once(model, monkeypatch):
    """The previous and the predicted start go through the cheap stages (lm.subset_stages);
    where those end within TrackOptions.agreement of each other only the better is finished
    on every point, and the track is the one finishing both would give."""
    from metaball_mocap.solver import lm

    rng = np.random.default_rng(0)
    truth = walk(model, 12)
    frames = [(i, observations(model, x, rng)) for i, x in enumerate(truth)]
    finished = []
    real = lm.finish

    def finish(stages, progress=None):
        finished.append(1)
        return real(stages, progress)

    monkeypatch.setattr(lm, "finish", finish)
    runs = {}
    for agreement in (0.02, -1.0):  # -1: never agree, every start finished
        finished.clear()
        runs[agreement] = (track.track(model, frames, truth[0], track.TrackOptions(agreement=agreement)),
                           len(finished))
    (once, n_once), (both, n_both) = runs[0.02], runs[-1.0]
    assert n_once <= n_both - 6, (n_once, n_both)  # half the frames or more finished once
    for a, b, x in zip(once, both, truth, strict=True):
        assert a.status == b.status == track.TRACKED
        assert limb_error(model, a.state, b.state) < 0.002
        assert limb_error(model, a.state, x) < 0.01


def test_a_frame_without_data_is_bridged_by_the_prediction(model):
    rng = np.random.default_rng(1)
    truth = walk(model, 8)
    frames = [(i, observations(model, x, rng)) for i, x in enumerate(truth)]
    frames[6] = (6, make_observations(points=np.full((5, 3), np.nan)))
    results = track.track(model, frames, truth[0])
    bridged = results[6]
    assert bridged.bridged and bridged.status == track.LOST and np.all(np.isfinite(bridged.state))
    # the prediction carries the walk on: better than standing still at frame 5's pose
    assert limb_error(model, bridged.state, truth[6]) < limb_error(model, results[5].state, truth[6])
    assert results[7].status == track.TRACKED and limb_error(model, results[7].state, truth[7]) < 0.01


def test_garbage_frame_is_lost_not_nan_and_tracking_resumes(model):
    rng = np.random.default_rng(2)
    truth = walk(model, 8)
    frames = [(i, observations(model, x, rng)) for i, x in enumerate(truth)]
    frames[5] = (5, make_observations(points=synthetic.outliers(2000, rng, truth[5][:3])))
    results = track.track(model, frames, truth[0], track.TrackOptions(restarts=2))
    assert results[5].status == track.LOST and np.all(np.isfinite(results[5].state))
    assert results[6].status in (track.TRACKED, track.RECOVERED)
    assert limb_error(model, results[7].state, truth[7]) < 0.01


def test_cancel_keeps_the_frames_already_tracked(model):
    rng = np.random.default_rng(3)
    truth = walk(model, 4)
    frames = [(i, observations(model, x, rng, n=600, outliers=0)) for i, x in enumerate(truth)]

    def progress(fraction, message):
        if fraction >= 0.5:
            raise Cancelled("cancelled by the user")

    with pytest.raises(Cancelled) as err:
        track.track(model, frames, truth[0], progress=progress)
    assert [r.index for r in err.value.results] == [0, 1]


def _hidden_arm_frames(model, truth, rng, ray_cameras):
    """Points on every part but the left forearm and hand (two cameras in front); the
    forearm and hand only in silhouette from `ray_cameras` (offsets from the pelvis), if any."""
    seen = [p for p in model.part_names if p not in ("l_lower_arm", "l_hand")]
    frames = []
    for i, x in enumerate(truth):
        cams = [x[:3] + np.array([dx, -3.5, 0.2]) for dx in (-0.3, 0.3)]
        P = np.concatenate([synthetic.surface_points(model, x, 700, rng, noise=0.005, parts=seen, camera=c)
                            for c in cams])
        O = U = None
        if ray_cameras:
            rays = [synthetic.silhouette_rays(model, x, part, x[:3] + np.asarray(c), 20)
                    for part in ("l_lower_arm", "l_hand") for c in ray_cameras]
            O, U = np.vstack([r[0] for r in rays]), np.vstack([r[1] for r in rays])
        frames.append((i, make_observations(points=P, ray_origins=O, ray_directions=U)))
    return frames


def test_joints_without_data_keep_their_last_value(model):
    truth = walk(model, 5)
    frames = _hidden_arm_frames(model, truth, np.random.default_rng(4), ())
    results = track.track(model, frames, truth[0])
    layout = StateLayout(model)
    elbow = layout.index("l_elbow.rz")
    assert all("l_elbow.rz" in r.held for r in results)
    assert all(r.state[elbow] == truth[0][elbow] for r in results)      # never moved without data
    assert all(r.status == track.TRACKED for r in results)
    assert "r_elbow.rz" not in results[-1].held
    # the rest is solved again around the held elbow by the short solve of
    # TrackOptions.held_solver (5 iterations, no coarse stage), as well as by the whole schedule
    assert all(r.iterations <= 5 for r in results)
    whole = track.track(model, frames, truth[0], track.TrackOptions(held_solver={}))
    assert all(r.iterations > 5 for r in whole)
    names = list(model.named_joint_names)
    others = [names.index(j) for j in LIMB_JOINTS if j not in ("l_shoulder", "l_elbow", "l_wrist")]

    def worst(r, x):  # the largest error of the other limbs' joints
        d = kinematics.named_joint_positions(model, r.state) - kinematics.named_joint_positions(model, x)
        return np.linalg.norm(d[others], axis=1).max()

    for short, full, x in zip(results, whole, truth, strict=True):
        assert worst(short, x) < 0.012 and abs(worst(short, x) - worst(full, x)) < 0.001


def test_a_limb_hidden_between_two_sightings_is_interpolated(model):
    """The left forearm and hand are hidden in frames 2-6 of a walk and seen before and
    after: the tracker holds the elbow there, bridge_held moves it linearly from its frame-1
    to its frame-7 value, which follows the bending elbow far better than holding it."""
    layout = StateLayout(model)
    elbow = layout.index("l_elbow.rz")
    truth = walk(model, 9)
    for f, x in enumerate(truth):  # the left elbow bends from 17 to 86 degrees
        x[elbow] = -0.3 - 0.6 * (1 - np.cos(np.pi * f / 8))
    rng = np.random.default_rng(6)
    hidden = dict(_hidden_arm_frames(model, truth, rng, ()))
    frames = [(i, hidden[i] if 2 <= i <= 6 else observations(model, x, rng)) for i, x in enumerate(truth)]
    results = track.track(model, frames, truth[0])
    assert [i for i, r in enumerate(results) if "l_elbow.rz" in r.held] == [2, 3, 4, 5, 6]
    bridged = track.bridge_held(results, layout)
    a, b = bridged[1].state[elbow], bridged[7].state[elbow]
    assert a == results[1].state[elbow] and b == results[7].state[elbow]  # observed frames untouched
    for i in range(2, 7):
        assert bridged[i].state[elbow] == pytest.approx(a + (b - a) * (i - 1) / 6, abs=1e-12)
        assert "l_elbow.rz" in bridged[i].interpolated
        other = np.setdiff1d(np.arange(layout.size), [layout.index(n) for n in bridged[i].interpolated])
        assert np.array_equal(bridged[i].state[other], results[i].state[other])
    held_error = np.mean([abs(results[i].state[elbow] - truth[i][elbow]) for i in range(2, 7)])
    bridged_error = np.mean([abs(bridged[i].state[elbow] - truth[i][elbow]) for i in range(2, 7)])
    assert bridged_error < 0.3 * held_error, (np.degrees(bridged_error), np.degrees(held_error))
    # a run reaching the end of the tracks has nothing to interpolate towards: kept
    cut = track.bridge_held(results[:5], layout)
    assert all(c.state[elbow] == r.state[elbow] and "l_elbow.rz" not in c.interpolated
               for c, r in zip(cut, results[:5], strict=True))


def test_a_jump_beyond_the_prediction_is_followed_by_recentring(model):
    """The body leaps 0.35 m sideways and up between two frames (a jump at 3x speed): the
    constant-velocity prediction is far off, the data's centroid shift brings it back."""
    rng = np.random.default_rng(3)
    layout = StateLayout(model)
    truth = walk(model, 10, speed=0.5)
    for x in truth[6:]:
        x[layout.index("pelvis.tx")] += 0.3
        x[layout.index("pelvis.tz")] += 0.18
    frames = [(i, observations(model, x, rng)) for i, x in enumerate(truth)]
    results = track.track(model, frames, truth[0])
    errors = [limb_error(model, r.state, t) for r, t in zip(results, truth, strict=True)]
    print("limb errors (mm):", [round(1e3 * e, 1) for e in errors], [r.start for r in results])
    assert results[6].start.startswith("recentred")  # either recentred solve (TrackOptions.recentre_coarse)
    assert max(errors) < 0.02
    assert all(r.status == track.TRACKED for r in results)


def test_limbs_that_outrun_the_prediction_too_are_found_by_the_recentred_solves(model):
    """The same leap as a tuck jump: hips and knees flex 57 and 80 degrees and both arms
    drop 70 degrees at once.  The recentred start puts the root back but not the limbs,
    beyond the reach of the tracker's one narrow coarse stage; also solving it with a far
    start's coarse stages (TrackOptions.recentre_coarse) and keeping the better finds them."""
    layout = StateLayout(model)
    truth = walk(model, 9, speed=0.5)
    for x in truth[6:]:
        for name, change in (("pelvis.tx", 0.3), ("pelvis.tz", 0.18), ("l_hip.rx", -1.0), ("r_hip.rx", -1.0),
                             ("l_knee.rx", 1.4), ("r_knee.rx", 1.4), ("l_shoulder.ry", 1.2),
                             ("r_shoulder.ry", -1.2)):
            x[layout.index(name)] += change
    truth = [np.clip(x, layout.lower, layout.upper) for x in truth]
    frames = [(i, observations(model, x, np.random.default_rng(10 + i))) for i, x in enumerate(truth)]
    narrow = track.track(model, frames, truth[0], track.TrackOptions(recentre_coarse=None))
    both = track.track(model, frames, truth[0])
    leap_narrow, leap_both = (limb_error(model, r[6].state, truth[6]) for r in (narrow, both))
    assert leap_narrow > 0.06, leap_narrow
    assert leap_both < 0.5 * leap_narrow, (leap_both, leap_narrow)
    assert all(limb_error(model, r.state, t) < 0.01 for r, t in zip(both[7:], truth[7:], strict=True))
    assert all(r.status == track.TRACKED for r in both)


def test_an_initialisation_of_the_first_frame_leaves_the_history(model):
    """start_frame: the start state estimates frame 0 itself, so it must not make a velocity
    with frame 0's result (the prediction of frame 1 is frame 0's state, not an extrapolation)."""
    rng = np.random.default_rng(4)
    truth = walk(model, 3)
    init = truth[0].copy()
    init[:3] += 0.05  # a rough initialisation, 5 cm off
    tracker = track.Tracker(model, init, start_frame=True)
    first = tracker.step(0, observations(model, truth[0], rng))
    np.testing.assert_array_equal(tracker.predicted(), first.state)
    legacy = track.Tracker(model, init)
    legacy.step(0, observations(model, truth[0], rng))
    assert not np.allclose(legacy.predicted(), legacy.state)  # init -> frame 0 made a velocity


def test_a_limb_in_silhouette_from_one_viewpoint_only_keeps_its_last_value(model):
    """Silhouette rays of a narrow stereo pair fix a limb across the line of sight only (and
    next to the torso's outline they are the torso's): with stereo points in the frame, a
    limb whose only support is such rays keeps its last value; rays from views 60 degrees
    apart support it."""
    layout = StateLayout(model)
    elbow = layout.index("l_elbow.rz")
    truth = walk(model, 5)
    for i, x in enumerate(truth):
        x[elbow] = -0.3 - 0.08 * i  # the forearm bends
    pair = [(-0.3, -3.5, 0.2), (0.3, -3.5, 0.2)]
    results = track.track(model, _hidden_arm_frames(model, truth, np.random.default_rng(4), pair), truth[0])
    assert all("l_elbow.rz" in r.held for r in results)
    assert all(r.state[elbow] == truth[0][elbow] for r in results)
    ring = [(0.0, -3.5, 0.2), (-3.5 * np.sin(np.pi / 3), -3.5 * np.cos(np.pi / 3), 0.2)]
    results = track.track(model, _hidden_arm_frames(model, truth, np.random.default_rng(4), ring), truth[0])
    assert not any("l_elbow.rz" in r.held for r in results)
    assert abs(results[-1].state[elbow] - truth[-1][elbow]) < abs(truth[0][elbow] - truth[-1][elbow])


def test_view_supported_rays_counts_rays_from_views_apart():
    parts = np.array([0, 0, 1, 1, 2])
    X = np.zeros((5, 3))
    near = np.array([[0.0, -3.5, 0.0], [0.0, -3.5, 0.0], [-0.2, -3.5, 0.0], [0.2, -3.5, 0.0], [0, -3.5, 0]])
    assert track.view_supported_rays(parts, near, X, 3, 20.0).tolist() == [0.0, 0.0, 0.0]
    apart = near.copy()
    apart[1] = [3.5, 0.0, 0.0]  # 90 degrees from the first camera, as seen from the origin
    assert track.view_supported_rays(parts, apart, X, 3, 20.0).tolist() == [2.0, 0.0, 0.0]


def test_a_long_hidden_run_is_filled_from_the_rest_of_the_motion(model):
    """bridge_held beyond linear interpolation (Federolf's PCA gap filling): 60 frames of a
    walk with 1 deg of tracking noise, the left arm held over frames 20-34 while it swings
    forward and back (linear interpolation between frames 19 and 35 misses the swing by
    11 deg).  Its principal components with the other limbs, over the frames where it was
    seen, bring the shoulder within a third of the linear fill's error; the observed frames and DoFs are
    untouched.  A DoF moving independently of the rest (a random wander) gets no worse than
    the linear fill."""
    layout = StateLayout(model)
    truth = np.array(walk(model, 60))
    rng = np.random.default_rng(0)
    tracked = truth + np.where(np.arange(layout.size) < layout.n_pose, np.radians(1.0), 0.0) * rng.normal(
        size=truth.shape)
    arm = [layout.index(n) for n in ("l_shoulder.rx", "l_elbow.rz")]
    wander = layout.index("head.rz")  # independent of the gait
    tracked[:, wander] = truth[:, wander] = 0.3 * np.sin(np.linspace(0, 7, 60) ** 1.3)
    held = range(20, 35)
    results = []
    for f in range(60):
        x = tracked[f].copy()
        names = []
        if f in held:
            x[arm] = tracked[19, arm]
            x[wander] = tracked[19, wander]
            names = [layout.names[k] for k in (*arm, wander)]
        results.append(track.FrameTrack(index=f, state=x, status=track.TRACKED, held=names))
    bridged = track.bridge_held(results, layout)
    filled = np.array([b.state for b in bridged])
    hidden = list(held)
    for k in arm:
        linear = tracked[19, k] + (tracked[35, k] - tracked[19, k]) * (np.arange(20, 35) - 19) / 16
        pca_error = np.abs(filled[hidden, k] - truth[hidden, k]).mean()
        linear_error = np.abs(linear - truth[hidden, k]).mean()
        if layout.names[k] == "l_shoulder.rx":  # the swing: 11 deg off linearly
            assert linear_error > np.radians(5) and pca_error < 0.35 * linear_error
        else:  # the elbow bends little over the run: linear is good already
            assert pca_error < linear_error + np.radians(0.5)
    linear = tracked[19, wander] + (tracked[35, wander] - tracked[19, wander]) * (np.arange(20, 35) - 19) / 16
    assert np.abs(filled[hidden, wander] - truth[hidden, wander]).mean() <= 1.05 * np.abs(
        linear - truth[hidden, wander]).mean()
    seen = np.setdiff1d(np.arange(60), hidden)
    assert np.array_equal(filled[seen], tracked[seen])
    others = np.setdiff1d(np.arange(layout.size), [*arm, wander])
    assert np.array_equal(filled[np.ix_(hidden, others)], tracked[np.ix_(hidden, others)])
    assert all(set(bridged[f].interpolated) == {layout.names[k] for k in (*arm, wander)} for f in held)


def _arm_pose(model, **angles):
    """The rest state with the right arm down and the given DoFs ("l_shoulder__rz" = 0.3)."""
    layout = StateLayout(model)
    x = layout.default_state()
    x[layout.index("r_shoulder.ry")] = -1.3
    for name, value in angles.items():
        x[layout.index(name.replace("__", "."))] = value
    return np.clip(x, layout.lower, layout.upper)


def _joint_error(model, state, truth, joint):
    i = list(model.named_joint_names).index(joint)
    return float(np.linalg.norm(kinematics.named_joint_positions(model, state)[i]
                                - kinematics.named_joint_positions(model, truth)[i]))


def test_a_lost_limb_seen_again_is_reacquired(model):
    """The tracker's last state has the left arm down at the hip (lost, as the fast capture's
    hidden arm ends on the pelvis) while the data show it raised in front of the chest: the
    solve from there stays in that minimum (the arm's points left unexplained, 10-30 cm from
    the body), and the re-acquisition puts the wrist on them (TrackOptions.reacquire_points)."""
    truth = _arm_pose(model, l_shoulder__rz=-0.9, l_shoulder__ry=-0.6, l_elbow__rz=-0.8)
    lost = _arm_pose(model, l_shoulder__ry=1.4, l_shoulder__rz=-0.4, l_elbow__rz=-0.3)
    obs = observations(model, truth, np.random.default_rng(1))
    stuck = track.Tracker(model, lost, track.TrackOptions(reacquire_points=0)).step(0, obs)
    assert stuck.status == track.TRACKED and _joint_error(model, stuck.state, truth, "l_wrist") > 0.3
    again = track.Tracker(model, lost).step(0, obs)
    assert again.status == track.RECOVERED and again.start == "reacquired l_wrist"
    for joint in ("l_elbow", "l_wrist"):
        assert _joint_error(model, again.state, truth, joint) < 0.01, joint
    assert limb_error(model, again.state, truth) < 0.005


@pytest.mark.parametrize("where", ["ball", "patch"])
def test_an_object_near_the_body_does_not_take_a_limb(model, where):
    """Points of something else 10-30 cm in front of the belly (a ball, a flat patch) are
    left unexplained; an arm put on them would explain them but leave its own points to the
    trunk, so the frame keeps its arms (TrackOptions.reacquire_rest)."""
    truth = _arm_pose(model, l_shoulder__ry=1.3)
    rng = np.random.default_rng(2)
    obs = observations(model, truth, rng)
    if where == "ball":
        v = rng.normal(size=(250, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        thing = np.array([0.0, -0.28, 1.0]) + 0.08 * v[v[:, 1] < 0.2]  # its side facing the cameras
    else:
        thing = np.array([0.0, -0.3, 1.0]) + np.c_[rng.uniform(-0.1, 0.1, 150), np.zeros(150),
                                                     rng.uniform(-0.1, 0.1, 150)]
    thing += rng.normal(0.0, 0.003, thing.shape)
    both = make_observations(points=np.vstack([obs.points, thing]))
    result = track.Tracker(model, truth).step(0, both)
    assert result.status == track.TRACKED and result.start == "previous"
    assert limb_error(model, result.state, truth) < 0.005
    # without the rest-of-the-frame test an arm would go (what reacquire_rest prevents)
    taken = track.Tracker(model, truth, track.TrackOptions(reacquire_rest=np.inf)).step(0, both)
    assert taken.start == "reacquired l_wrist" and limb_error(model, taken.state, truth) > 0.03


def test_median_kernel_is_numpys():
    """track._median (frame scores, the data centroid) gives np.median's value exactly."""
    from metaball_mocap.solver.track import _median

    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 10, 3201, 4000):
        x = rng.normal(size=n)
        assert _median(x) == np.median(x)
    X = rng.normal(size=(4000, 3))
    assert _median(X[:, 1]) == np.median(X, axis=0)[1]  # a strided column
