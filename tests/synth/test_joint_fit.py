"""solver.joint_fit: retargeting / initialisation from named 3-D joints."""

import numpy as np
import pytest

from metaball_mocap.errors import SolverError
from metaball_mocap.solver import joint_fit as jf
from metaball_mocap.solver.body import default_body
from metaball_mocap.solver.kinematics import frames, named_joint_positions
from metaball_mocap.solver.state import StateLayout


@pytest.fixture(scope="module")
def model():
    return default_body("tracking")


def random_pose(model, seed, spread=0.5):
    layout = StateLayout(model)
    rng = np.random.default_rng(seed)
    x = layout.default_state()
    j = np.arange(6, layout.n_pose)
    mid = 0.5 * (layout.lower[j] + layout.upper[j])
    x[j] = mid + spread * (rng.uniform(layout.lower[j], layout.upper[j]) - mid)
    x[j] = np.clip(x[j], layout.lower[j], layout.upper[j])
    x[0:3] = [rng.uniform(-1, 1), rng.uniform(-1, 1), 0.9 + rng.uniform(-0.1, 0.1)]
    x[3:6] = [rng.uniform(-np.pi, np.pi), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)]
    return x


def test_jacobian_matches_finite_differences(model):
    layout = StateLayout(model)
    x = random_pose(model, 3)
    X, J = jf.named_joint_jacobian(model, x, layout)
    n = layout.slices["radii"].start
    h = 1e-6
    for k in range(n):
        d = x.copy()
        d[k] += h
        num = (named_joint_positions(model, d, layout) - X) / h
        assert np.allclose(J[:, :, k], num, atol=2e-5), layout.names[k]


def test_root_angle_convention(model):
    layout = StateLayout(model)
    x = random_pose(model, 4)
    fr = frames(model, x, layout)
    R = fr.R[5]                                             # the root bone (after its 6 DoFs)
    assert np.allclose(jf._root_rotation(x[3:6]), R, atol=1e-12)
    assert np.allclose(jf.root_angles(R), x[3:6], atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_random_pose_from_all_joints(model, seed):
    layout = StateLayout(model)
    truth = random_pose(model, seed)
    T = named_joint_positions(model, truth, layout)
    x, rms = jf.fit_pose_to_joints(model, layout.default_state(), T)
    err = np.linalg.norm(named_joint_positions(model, x, layout) - T, axis=1)
    assert err.max() < 1e-3 and rms < 1e-3
    assert np.all(x >= layout.lower) and np.all(x <= layout.upper)
    assert np.allclose(x[layout.n_pose:], truth[layout.n_pose:])     # body parameters untouched


def test_recovers_from_a_subset_dict(model):
    layout = StateLayout(model)
    truth = random_pose(model, 5, spread=0.3)
    P = dict(zip(model.named_joint_names, named_joint_positions(model, truth, layout), strict=True))
    subset = {k: P[k] for k in ("pelvis", "l_hip", "r_hip", "neck", "l_shoulder", "r_shoulder", "l_elbow",
                                "l_wrist", "r_knee", "r_ankle")}
    subset["head"] = None                                   # missing entries are ignored
    x, rms = jf.fit_pose_to_joints(model, layout.default_state(), subset)
    X = dict(zip(model.named_joint_names, named_joint_positions(model, x, layout), strict=True))
    err = max(np.linalg.norm(X[k] - v) for k, v in subset.items() if v is not None)
    assert err < 1e-3 and rms < 1e-3


def test_rough_skeleton_scale(model):
    layout = StateLayout(model)
    truth = random_pose(model, 6, spread=0.3)
    sk = layout.slices["skeleton"]
    truth[sk] *= 1.08
    T = named_joint_positions(model, truth, layout)
    x, rms = jf.fit_pose_to_joints(model, layout.default_state(), T, free="pose+scale")
    assert np.allclose(x[sk] / layout.default_state()[sk], 1.08, atol=5e-3)
    assert rms < 2e-3
    # all skeleton parameters free: exact again
    x, rms = jf.fit_pose_to_joints(model, layout.default_state(), T, free="pose+skeleton", prior=1e-6)
    assert rms < 2e-3


def test_proportions_from_noisy_joints(model):
    """Bodies 6 % wider at the hips and with 5 % shorter upper arms than the model's
    proportions, at 1.05 its scale, their 16 joints given with 4 mm noise per axis (the
    demo's init.json; the hip width's own noise is then ~3 %), 8 random poses: one global
    scale leaves those bones 5-6 % off; the MAP estimate from the distances between joints
    (fit_pose_and_proportions) brings them within 1.5 % on average and 3.5 % at worst, and
    keeps what no such distance measures (the spine's split, the shoulder width) at the
    global scale."""
    layout = StateLayout(model)
    sk = layout.slices["skeleton"]
    names = [n.split(".", 1)[1] for n in layout.names[sk]]
    changed = {"hip_width": 1.06, "upper_arm_length": 0.95}
    errors = []
    for seed in range(8):
        truth = random_pose(model, 10 + seed, spread=0.3)
        truth[sk] *= 1.05
        for name, factor in changed.items():
            truth[sk][names.index(name)] *= factor
        rng = np.random.default_rng(seed)
        noise = rng.normal(0.0, 0.004, (len(model.named_joint_names), 3))
        T = named_joint_positions(model, truth, layout) + noise
        start = layout.default_state()
        scaled, _ = jf.fit_pose_to_joints(model, start, T, free="pose+scale", init_root=True)
        x, rms = jf.fit_pose_and_proportions(model, start, T)
        for name in changed:
            k = names.index(name)
            assert abs(scaled[sk][k] / truth[sk][k] - 1) > 0.04, (seed, name)
            errors.append(abs(x[sk][k] / truth[sk][k] - 1))
        for name in ("pelvis_height", "lumbar_length", "shoulder_width"):
            k = names.index(name)
            assert x[sk][k] == pytest.approx(scaled[sk][k], rel=1e-12), (seed, name)
        assert rms < 0.006
        assert np.all(x >= layout.lower) and np.all(x <= layout.upper)
    assert np.mean(errors) < 0.015 and max(errors) < 0.035, errors


def test_rigid_pairs_are_the_segments_and_the_hips(model):
    """The joint pairs whose distance is a skeleton parameter in every pose."""
    layout = StateLayout(model)
    names = model.named_joint_names
    skn = [n.split(".", 1)[1] for n in layout.names[layout.slices["skeleton"]]]
    pairs = {(names[a], names[b]): skn[k] for a, b, k, _c in jf.rigid_pairs(model)}
    assert pairs[("l_shoulder", "l_elbow")] == "upper_arm_length"
    assert pairs[("r_elbow", "r_wrist")] == "lower_arm_length"
    assert pairs[("l_hip", "l_knee")] == "thigh_length"
    assert pairs[("r_knee", "r_ankle")] == "shin_length"
    assert pairs[("l_hip", "r_hip")] == "hip_width"
    assert ("l_shoulder", "r_shoulder") not in pairs  # the clavicles move them
    x = random_pose(model, 3, spread=0.8)
    X = named_joint_positions(model, x, layout)
    for a, b, k, c in jf.rigid_pairs(model):
        assert np.linalg.norm(X[a] - X[b]) == pytest.approx(c * x[layout.slices["skeleton"]][k], rel=1e-9)


def test_robust_loss_rejects_an_outlier(model):
    layout = StateLayout(model)
    truth = random_pose(model, 7, spread=0.3)
    T = named_joint_positions(model, truth, layout)
    T_bad = T.copy()
    T_bad[model.named_joint_names.index("l_wrist")] += [0.4, 0.0, 0.3]
    x, _ = jf.fit_pose_to_joints(model, layout.default_state(), T_bad, loss="soft_l1", f_scale=0.01)
    err = np.linalg.norm(named_joint_positions(model, x, layout) - T, axis=1)
    keep = [i for i, n in enumerate(model.named_joint_names) if n not in ("l_wrist", "l_elbow")]
    assert np.median(err[keep]) < 0.01


def test_errors(model):
    layout = StateLayout(model)
    with pytest.raises(SolverError):
        jf.fit_pose_to_joints(model, layout.default_state(), {"nose": [0, 0, 1]})
    with pytest.raises(SolverError):
        jf.fit_pose_to_joints(model, layout.default_state(), {"head": None})


def test_array_with_mask_and_root_only(model):
    layout = StateLayout(model)
    truth = layout.default_state()
    truth[0:6] = [0.3, -0.2, 1.0, 2.5, 0.1, -0.1]          # a rigid move of the rest pose
    T = named_joint_positions(model, truth, layout)
    mask = np.zeros(len(T), bool)
    mask[[model.named_joint_names.index(n) for n in ("pelvis", "l_hip", "r_hip", "neck", "head")]] = True
    T_masked = np.where(mask[:, None], T, np.nan)
    x, rms = jf.fit_pose_to_joints(model, layout.default_state(), (T_masked, mask), free="root")
    assert rms < 1e-4
    assert np.allclose(x[6:], layout.default_state()[6:])        # only the root moved
    assert np.abs(named_joint_positions(model, x, layout) - T).max() < 1e-3
