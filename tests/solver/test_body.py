"""The default body models (§2): structure, named joints, limits, transforms for Blender."""

import numpy as np

from metaball_mocap.solver import body, field, kinematics
from metaball_mocap.solver.state import StateLayout


def test_default_models_structure(tracking_model, shape_model):
    for model in (tracking_model, shape_model):
        rot = [n for n, k in zip(model.dof_names, model.arrays.dof_kind, strict=True) if k == body.ROTATION]
        assert len(rot) >= 30
        assert set(body.NAMED_JOINTS) <= set(model.named_joint_names)
        assert np.all(model.dof_lower < model.dof_upper)
        assert len(model.part_names) == 15
        for art in ("spine1", "spine2", "neck", "head", "l_clavicle", "r_clavicle"):
            model.bone_of(art)
        for side in "lr":
            assert len(StateLayout(model).joint_indices([f"{side}_shoulder"])) == 3
            assert len(StateLayout(model).joint_indices([f"{side}_hip"])) == 3
            assert len(StateLayout(model).joint_indices([f"{side}_elbow"])) == 1
    assert tracking_model.n_primitives == 54
    assert 215 <= shape_model.n_primitives <= 245
    assert tracking_model.skeleton_names == shape_model.skeleton_names


def test_rest_pose_proportions(tracking_model):
    """T-pose standing at the default root: joint heights follow Winter's fractions of H=1.75."""
    x = StateLayout(tracking_model).default_state()
    J = dict(zip(tracking_model.named_joint_names, kinematics.named_joint_positions(tracking_model, x),
                 strict=True))
    H = 1.75
    assert abs(J["l_ankle"][2] - 0.039 * H) < 0.01
    assert abs(J["l_knee"][2] - 0.285 * H) < 0.02
    assert abs(J["l_shoulder"][2] - 0.818 * H) < 0.04
    assert J["l_shoulder"][0] > 0 > J["r_shoulder"][0]  # subject's left = +X
    assert abs(np.linalg.norm(J["l_elbow"] - J["l_shoulder"]) - 0.186 * H) < 1e-9
    # skin: the torso centre is inside (f > 1/2), a point 1 m in front is outside
    f = field.field(tracking_model, x, np.array([[0, 0, 1.2], [0, -1.0, 1.2]]))
    assert f[0] > 0.5 > f[1]


def test_pose_transforms_for_blender(tracking_model, known):
    out = kinematics.pose_transforms(tracking_model, known)
    assert len(out["primitives"]) == 54 and set(out["named_joints"]) >= set(body.NAMED_JOINTS)
    assert out["parents"]["pelvis"] is None and out["parents"]["l_elbow"] == "l_shoulder"
    for prim in out["primitives"]:
        R = prim["matrix"][:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.all(prim["radii"] > 0)
        # the ellipsoid's centre is inside the skin of its own part
        f = field.part_fields(tracking_model, known, prim["matrix"][:3, 3])[0]
        assert f[tracking_model.part_names.index(prim["part"])] > 0.5
    elbow = out["joints"]["l_elbow"][:3, 3]
    np.testing.assert_allclose(elbow, out["named_joints"]["l_elbow"])
