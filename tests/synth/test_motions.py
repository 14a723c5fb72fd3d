"""Motions: per-frame states of the body model within the joint limits, retargeted exactly."""

import os

import numpy as np
import pytest

from metaball_mocap.errors import InputError
from metaball_mocap.solver.body import default_body
from metaball_mocap.solver.kinematics import named_joint_positions
from metaball_mocap.solver.state import StateLayout
from metaball_mocap.synth import motions
from metaball_mocap.synth.generate import true_body_state


@pytest.fixture(scope="module")
def model():
    return default_body("tracking")


def _check(model, mo, n):
    layout = StateLayout(model)
    assert mo.states.shape == (n, layout.size) and mo.joints.shape == (n, 16, 3)
    assert np.all(mo.states >= layout.lower) and np.all(mo.states <= layout.upper)
    for x, J in zip(mo.states, mo.joints, strict=True):
        assert np.allclose(named_joint_positions(model, x, layout), J)
    # smooth: the largest joint step between frames (m) at 25 fps
    return np.linalg.norm(np.diff(mo.joints, axis=0), axis=2).max() if n > 1 else 0.0


def test_walk_crosses_legs_on_the_floor(model):
    body = true_body_state(model, 0)
    mo = motions.make_motion("walk", model, body, range(0, 30), 25.0)
    assert _check(model, mo, 30) < 0.2
    assert mo.fit_rms.max() < 0.005
    names = model.named_joint_names
    la, ra = mo.joints[:, names.index("l_ankle")], mo.joints[:, names.index("r_ankle")]
    # walks along a line, mostly across the cameras' view (x): the ankles swap order along it
    travel = mo.joints[-1, 0] - mo.joints[0, 0]
    assert np.linalg.norm(travel[:2]) > 0.5 and abs(travel[0]) > 2 * abs(travel[1])
    order = np.sign(la[:, 0] - ra[:, 0])
    assert (order > 0).any() and (order < 0).any()
    # the lower foot stays near the floor; the rest-pose soles are at z = 0
    low = np.minimum(la[:, 2], ra[:, 2])
    assert np.ptp(low) < 0.01 and 0.03 < low.mean() < 0.12


def test_arms_moves_upper_body_only(model):
    body = true_body_state(model, 0)
    mo = motions.make_motion("arms", model, body, range(0, 25, 2), 25.0)
    assert _check(model, mo, 13) < 0.3
    assert mo.fit_rms.max() < 0.01
    names = model.named_joint_names
    wrist = mo.joints[:, names.index("l_wrist")]
    ankle = mo.joints[:, names.index("l_ankle")]
    assert np.ptp(wrist, axis=0).max() > 0.2
    assert np.ptp(ankle, axis=0).max() < 0.02


@pytest.mark.skipif(not os.path.exists(motions.CMU_BVH), reason="CMU BVH not available")
def test_cmu_and_fast(model):
    body = true_body_state(model, 0)
    mo = motions.make_motion("cmu", model, body, range(100, 104), 25.0)
    _check(model, mo, 4)
    assert mo.fit_rms.max() < 0.03
    assert mo.info["bvh_frames"] == 2752
    fast = motions.make_motion("fast", model, body, range(100, 102), 25.0)
    _check(model, fast, 2)
    assert fast.info["speed"] == motions.FAST_SPEED


def test_unknown_motion(model):
    with pytest.raises(InputError):
        motions.parse_motion("dance")
    with pytest.raises(InputError):
        motions.parse_motion("cmu:/nonexistent.bvh")
    with pytest.raises(InputError):
        motions.parse_motion("walk:x.bvh")


def test_true_body_is_perturbed_within_bounds(model):
    layout = StateLayout(model)
    x0 = layout.default_state()
    x = true_body_state(model, 3)
    sk = layout.slices["skeleton"]
    rel = x[sk] / x0[sk] - 1
    assert 0.005 < np.abs(rel).max() < 0.07
    assert np.all(x >= layout.lower) and np.all(x <= layout.upper)
    assert np.allclose(true_body_state(model, -1), x0)
    assert np.allclose(true_body_state(model, 3), x)


@pytest.mark.skipif(not os.path.exists(motions.CMU_BVH), reason="CMU BVH not available")
def test_the_bvh_reference_pose_is_skipped(model, tmp_path):
    """cgspeed.com's CMU conversion adds a T-pose as every file's first frame: the motion
    starts at the recording (frame 0 of 'fast' was that T-pose, 70 cm from frame 1)."""
    b = motions.load_bvh(motions.CMU_BVH)
    assert motions.reference_frames(b) == 1
    body = true_body_state(model, 0)
    fast = motions.make_motion("fast", model, body, range(0, 3), 25.0)
    assert _check(model, fast, 3) < 0.15  # m per frame (was 0.76)
    # the same file without its T-pose: nothing more is skipped
    lines = open(motions.CMU_BVH).read().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("Frame Time"))
    n = int(lines[at - 1].split()[1])
    trimmed = lines[:at - 1] + [f"Frames: {n - 1}", lines[at]] + lines[at + 2:]
    path = tmp_path / "no_tpose.bvh"
    path.write_text("\n".join(trimmed) + "\n")
    assert motions.reference_frames(motions.load_bvh(str(path))) == 0
