"""The Cycles renderer: Blender -> OpenCV cameras checked against rendered pixels, and a tiny
rendered sequence in the standard layout with consistent masks, depth and ground truth."""

import json

import numpy as np
import pytest

pytestmark = pytest.mark.blender


@pytest.fixture(scope="module")
def tiny_sequence(tmp_path_factory):
    from metaball_mocap.cli import main

    out = tmp_path_factory.mktemp("synth") / "seq"
    rc = main(["synth", "--out", str(out), "--motion", "walk", "--frames", "3:5", "--resolution", "160x120",
               "--samples", "4", "--cameras", "2", "--seed", "1", "--noise", "1.5", "--quiet"])
    assert rc == 0
    return out, json.loads((out / "ground_truth" / "render.json").read_text())


def test_opencv_camera_matches_cycles_pixels():
    import bpy
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    from metaball_mocap.solver.body import default_body
    from metaball_mocap.solver.state import StateLayout
    from metaball_mocap.synth import render

    w, h = 320, 240
    cams = render.build_scene(w, h, samples=1, n_cameras=3, baseline=0.5, distance=3.0)
    scene = bpy.context.scene
    model = default_body("tracking")
    r = render.SubjectRenderer(model, StateLayout(model).default_state(), samples=1)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=48, ring_count=24, radius=0.04)
    ball = bpy.context.active_object
    ball.pass_index = render.SUBJECT_INDEX
    points = np.array([[0.0, 0.0, 1.0], [-0.6, 0.3, 0.4], [0.5, -0.4, 1.6], [0.3, 0.6, 0.9]])
    for name, obj in cams.items():
        K, R, t, size = render.opencv_camera(obj, scene)
        assert size == (w, h)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
        for X in points:
            ball.location = tuple(X)
            bpy.context.view_layer.update()
            mask, depth = r.render_aux(obj)
            v, u = np.nonzero(mask)
            assert len(u) > 20, name
            x = R @ X + t
            uv = (K @ x)[:2] / x[2]
            assert np.hypot(u.mean() - uv[0], v.mean() - uv[1]) < 0.25, (name, X)
            ndc = world_to_camera_view(scene, obj, Vector(X))
            assert ndc.x * w - 0.5 == pytest.approx(uv[0], abs=1e-3)
            assert (1 - ndc.y) * h - 0.5 == pytest.approx(uv[1], abs=1e-3)
            # depth along the optical axis: the sphere's front surface
            zc = depth[int(round(uv[1])), int(round(uv[0]))]
            assert zc == pytest.approx(x[2] - 0.04, abs=0.004)


def test_tiny_sequence_layout(tiny_sequence):
    from metaball_mocap.capture import calibration, sequence

    out, info = tiny_sequence
    for rel in ("calibration.toml", "init.json", "ground_truth/joints3d.json", "ground_truth/body.json",
                "ground_truth/render.json", "ground_truth/motion.npz", "images/left/000000.jpg",
                "images/right/000001.jpg", "masks/left/000001.png", "depth/right/000000.png",
                "background/left.jpg"):
        assert (out / rel).is_file(), rel
    rig = calibration.load(out / "calibration.toml")
    assert rig.names == ["left", "right"] and rig.metadata["fps"] == 25.0
    assert np.linalg.norm(rig["left"].center - rig["right"].center) == pytest.approx(0.4, abs=1e-5)
    seq = sequence.open(out)
    assert len(seq) == 2 and seq.fps == 25.0 and seq.init_path is not None
    render_info = json.loads((out / "ground_truth/render.json").read_text())
    assert render_info["frames"] == [3, 5] and render_info["seconds_per_image"] > 0
    assert info["n_frames"] == 2 and info["noise"] == 1.5 and info["motion"] == "walk"


def test_tiny_sequence_truth_is_consistent(tiny_sequence):
    from metaball_mocap.capture import sequence
    from metaball_mocap.solver.body import load_body
    from metaball_mocap.solver.field import field
    from metaball_mocap.solver.kinematics import named_joint_positions
    from metaball_mocap.solver.state import StateLayout

    out, _info = tiny_sequence
    seq = sequence.open(out)
    gt = json.loads((out / "ground_truth/joints3d.json").read_text())
    assert gt["units"] == "m" and gt["frame_rate"] == 25.0 and len(gt["frames"]) == 2
    names = gt["joint_names"]
    motion = np.load(out / "ground_truth/motion.npz")
    body = load_body(out / "ground_truth/body.json")
    layout = StateLayout(body)
    init = json.loads((out / "init.json").read_text())
    assert init["frame"] == 0 and set(init["points3d"]) == set(names)
    for i, frame in enumerate(gt["frames"]):
        J = np.array(frame["joints"])
        x = motion["states"][i]
        # the truth body file + states reproduce the true joints
        assert np.allclose(named_joint_positions(body, x, layout), J, atol=1e-5)
        if i == 0:
            P0 = np.array([init["points3d"][n] for n in names])
            assert np.abs(P0 - J).max() < 0.03
        for cam in seq.rig:
            uv = cam.project(J)
            w, h = cam.size
            assert np.all((uv >= 0) & (uv < [w, h])), cam.name
            mask = seq.mask(cam.name, i)
            depth = seq.depth(cam.name, i)
            pu, pv = np.round(uv[names.index("pelvis")]).astype(int)
            assert mask[pv, pu]
            zp = cam.to_camera(J[names.index("pelvis")])[0, 2]
            assert zp - 0.25 < depth[pv, pu] < zp + 0.01          # the skin in front of the pelvis
            # mask <-> depth: every person pixel has depth; back-projected, it lies on the skin f = 0.5
            assert np.all(depth[mask] > 0)
            v, u = np.nonzero(mask)
            xy = cam.normalized(np.column_stack([u, v]))
            z = depth[v, u]
            P = (np.column_stack([xy * z[:, None], z]) - cam.t) @ cam.R
            f = field(body, x, P)
            assert np.median(np.abs(f - 0.5)) < 0.08
            img = seq.image(cam.name, i)
            assert img.shape[:2] == (h, w) and img.std() > 10
