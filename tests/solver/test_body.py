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


def test_a_split_primitive_keeps_its_skin():
    """The detailed level's split (default_model.split_radii): k primitives along the long
    axis whose summed field (Eq. 5) has the lone primitive's skin across its centre and,
    within 1.5 %, at its tip (the old fixed shrink put it 1.2-1.6x further out)."""
    from metaball_mocap.solver import default_model

    radii = np.array([0.2, 0.05, 0.06])
    t = np.linspace(0.0, 0.4, 40001)
    for k in (2, 3, 4, 5):
        split = default_model._split({"name": "p", "center": [0.0, 0.0, 0.0], "radii": radii.tolist()}, k)
        assert len(split) == k
        for axis in range(3):
            X = np.zeros((len(t), 3))
            X[:, axis] = t
            f = sum(np.exp(-2.0 * np.sum(((X - p["center"]) / p["radii"]) ** 2, axis=1)) for p in split)
            skin = t[np.argmax(f < 0.5)] / (radii[axis] * default_model.SURFACE)
            assert abs(skin - 1.0) < (0.015 if axis == 0 else 1e-3), (k, axis, skin)


def _skin_radii(model, x, rays):
    t = np.linspace(0.0, 0.3, 3001)
    return np.array([t[np.argmax(field.field(model, x, o + t[:, None] * d) < 0.5)] for o, d in rays])


def test_both_levels_of_detail_have_the_same_skin(tracking_model, shape_model):
    """The 227-primitive model is the 54-primitive body in more detail, not a fatter one:
    around every limb and the trunk, at the rest state and at a posed one, its skin lies
    where the tracking body's does (median 2.3 mm apart; the old split put it 21 mm out)."""
    from .conftest import known_state

    for pose in ("rest", "known"):
        if pose == "rest":
            xt, xs = StateLayout(tracking_model).default_state(), StateLayout(shape_model).default_state()
        else:
            xt, xs = known_state(tracking_model), known_state(shape_model)
        J = dict(zip(tracking_model.named_joint_names, kinematics.named_joint_positions(tracking_model, xt),
                     strict=True))
        rays = []
        for a, b in (("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"), ("r_shoulder", "r_elbow"),
                     ("r_elbow", "r_wrist"), ("l_hip", "l_knee"), ("l_knee", "l_ankle"), ("r_hip", "r_knee"),
                     ("r_knee", "r_ankle"), ("pelvis", "neck")):
            axis = (J[b] - J[a]) / np.linalg.norm(J[b] - J[a])
            u = np.cross(axis, [0.3, 0.5, 0.8])
            u /= np.linalg.norm(u)
            v = np.cross(axis, u)
            for frac in (0.3, 0.5, 0.7):
                for angle in np.arange(8) * np.pi / 4:
                    rays.append((J[a] + frac * (J[b] - J[a]), np.cos(angle) * u + np.sin(angle) * v))
        apart = np.abs(_skin_radii(shape_model, xs, rays) - _skin_radii(tracking_model, xt, rays))
        assert np.median(apart) < 0.004 and np.percentile(apart, 90) < 0.008, (pose, np.median(apart))
