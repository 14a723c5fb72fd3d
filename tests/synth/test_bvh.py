"""The BVH reader on the CMU motion 01_01."""

import os

import numpy as np
import pytest

from metaball_mocap.errors import InputError
from metaball_mocap.synth import bvh, motions

CMU = motions.CMU_BVH
needs_cmu = pytest.mark.skipif(not os.path.exists(CMU), reason="CMU BVH not available")


@pytest.fixture(scope="module")
def cmu():
    return bvh.load(CMU)


@needs_cmu
def test_cmu_skeleton(cmu):
    assert len(cmu.names) == 31
    assert cmu.n_frames == 2752
    assert cmu.fps == pytest.approx(120.0, abs=0.01)
    assert cmu.names[0] == "Hips" and cmu.parents[0] == -1
    assert cmu.motion.shape == (2752, sum(len(c) for c in cmu.channels))
    for name in ("LeftUpLeg", "LeftLeg", "LeftFoot", "LeftArm", "LeftForeArm", "LeftHand", "Spine1", "Neck",
                 "Head", "RightUpLeg", "RightHand"):
        assert name in cmu.names


def _length(P, b, a, c):
    return np.linalg.norm(P[..., b.index(a), :] - P[..., b.index(c), :], axis=-1)


@needs_cmu
def test_cmu_bone_lengths_plausible_and_rigid(cmu):
    H = cmu.height()
    rest = cmu.rest_positions()
    thigh = _length(rest, cmu, "LeftUpLeg", "LeftLeg")
    shin = _length(rest, cmu, "LeftLeg", "LeftFoot")
    upper = _length(rest, cmu, "LeftArm", "LeftForeArm")
    fore = _length(rest, cmu, "LeftForeArm", "LeftHand")
    # anthropometric proportions of stature (Winter: thigh 0.245, leg 0.246, upper arm 0.186, forearm 0.146)
    for value, lo, hi in ((thigh, 0.2, 0.32), (shin, 0.2, 0.32), (upper, 0.14, 0.24), (fore, 0.1, 0.2)):
        assert lo < value / H < hi
    assert _length(rest, cmu, "RightUpLeg", "RightLeg") == pytest.approx(thigh, rel=0.05)
    assert _length(rest, cmu, "RightArm", "RightForeArm") == pytest.approx(upper, rel=0.08)
    # forward kinematics is rigid: bone lengths are the same in every frame
    P = cmu.world_positions(slice(0, 2752, 97))
    for a, c in (("LeftUpLeg", "LeftLeg"), ("RightArm", "RightForeArm"), ("Spine", "Spine1")):
        L = _length(P, cmu, a, c)
        assert np.allclose(L, _length(rest, cmu, a, c), rtol=1e-9)
    # the subject stands on a floor: feet well below the hips, head above
    assert np.all(P[:, cmu.index("Head"), 1] > P[:, 0, 1])
    assert np.all(P[:, cmu.index("LeftFoot"), 1] < P[:, 0, 1])


def test_parse_small_and_errors():
    text = """HIERARCHY
ROOT A
{
 OFFSET 0 0 0
 CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
 JOINT B
 {
  OFFSET 0 1 0
  CHANNELS 3 Zrotation Xrotation Yrotation
  End Site
  {
   OFFSET 0 2 0
  }
 }
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 0 0 0 90 0 0
0 0 0 0 90 0 0 0 0
"""
    b = bvh.parse(text)
    assert b.names == ["A", "B"] and b.parents == [-1, 0] and b.fps == 2.0
    P, ends = b.world_positions(end_sites=True)
    assert np.allclose(P[0], [[1, 2, 3], [1, 3, 3]])
    assert np.allclose(ends["B"][0], [-1, 3, 3])           # Z rotation by 90 deg of (0, 2, 0)
    assert np.allclose(P[1, 1], [0, 0, 1])                 # X rotation by 90 deg of (0, 1, 0)
    with pytest.raises(InputError):
        bvh.parse(text.replace("Frames: 2", "Frames: 3"))
    with pytest.raises(InputError):
        bvh.parse("HIERARCHY\nROOT A\n{\n OFFSET 0 0")
