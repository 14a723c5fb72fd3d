"""The ring4 rig (issue 9): four portrait cameras 60 deg apart with lens distortion, a second
person walking behind the subject, no clean plate.  A tiny render (2 frames, 135x240) checks
the files, the calibration against the distorted images, masks and depth, and that the
second person is in the images but not in the true masks; the lens itself is checked against
Cycles pixels (small spheres at known points, the mask pass only, 540x960)."""

import json

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.blender

SIZE = (135, 240)


@pytest.fixture(scope="module")
def ring_sequence(tmp_path_factory):
    from metaball_mocap.cli import main

    out = tmp_path_factory.mktemp("ring") / "seq"
    rc = main(["synth", "--out", str(out), "--rig", "ring4", "--motion", "walk", "--frames", "6:8",
               "--resolution", f"{SIZE[0]}x{SIZE[1]}", "--samples", "4", "--seed", "1", "--quiet"])
    assert rc == 0
    return out, json.loads((out / "ground_truth" / "render.json").read_text())


def test_ring_files_and_rig(ring_sequence):
    from metaball_mocap.capture import calibration, sequence

    out, info = ring_sequence
    names = ["cam0", "cam1", "cam2", "cam3"]
    for rel in ["calibration.toml", "init.json", "ground_truth/joints3d.json", "ground_truth/body.json",
                "ground_truth/motion.npz", "ground_truth/second_person.npz", "ground_truth/render.json"] + \
            [f"{kind}/{c}/00000{i}.{ext}" for c in names for i in (0, 1)
             for kind, ext in (("images", "jpg"), ("masks", "png"), ("depth", "png"),
                               ("ground_truth/second_person_masks", "png"))] + \
            [f"ground_truth/background/{c}.jpg" for c in names]:
        assert (out / rel).is_file(), rel
    assert not (out / "background").exists()            # no clean plate in the sequence
    rig = calibration.load(out / "calibration.toml")
    assert rig.names == names and rig.metadata["fps"] == 25.0
    seq = sequence.open(out)
    assert len(seq) == 2 and seq.cameras == names
    for cam in rig:
        assert cam.size == SIZE and not cam.fisheye
        assert -0.3 <= cam.dist[0] <= -0.1 and len(cam.dist) == 5
        assert seq.image(cam.name, 0).shape == (SIZE[1], SIZE[0], 3)
        assert np.linalg.norm(cam.center[:2]) == pytest.approx(3.2, abs=1e-6)
    # a ring, not a stereo pair: neighbours 60 deg apart, metres apart
    for a, b in zip(rig.cameras, rig.cameras[1:], strict=False):
        angle = np.degrees(np.arccos(np.clip(a.axis @ b.axis, -1, 1)))
        assert 55 < angle < 65, (a.name, b.name, angle)
        assert np.linalg.norm(a.center - b.center) > 3.0
    assert info["rig"] == "ring4" and info["resolution"] == list(SIZE)
    assert info["seconds_per_image"] > 0 and info["lens_roundtrip_px"] < 1e-3
    assert info["render_canvas"][0] > SIZE[0] and info["render_canvas"][1] > SIZE[1]


def test_lens_maps_agree_with_project_points():
    """Every output pixel's map entry is where cv2.projectPoints' ray meets the pinhole render."""
    from metaball_mocap.synth import rig

    cams, canvas, Kc, maps = rig.ring_rig((270, 480))
    rng = np.random.default_rng(0)
    for name, c, R, K, dist in cams:
        m = maps[name]
        X = np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.8, 0.8, (200, 3))
        t = -R @ c
        uv_d = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, dist)[0].reshape(-1, 2)
        xc = X @ R.T + t
        uv_u = (xc[:, :2] / xc[:, 2:]) * Kc[0, 0] + Kc[:2, 2]
        inside = np.all((uv_d >= 0) & (uv_d <= [269, 479]), axis=1)
        assert inside.sum() > 100
        u, v = uv_d[inside].T
        samp = np.column_stack([cv2.remap(m.map_x, u.astype(np.float32)[None], v.astype(np.float32)[None],
                                          cv2.INTER_LINEAR)[0],
                                cv2.remap(m.map_y, u.astype(np.float32)[None], v.astype(np.float32)[None],
                                          cv2.INTER_LINEAR)[0]])
        assert np.abs(samp - uv_u[inside]).max() < 0.02, name
        assert m.roundtrip_px < 1e-6


def test_distorted_render_matches_calibration_within_half_a_pixel():
    """Spheres rendered by Cycles at known points (true joints of the walk), distorted by the
    lens maps: their centroids sit where cv2.projectPoints puts the centres (< 0.5 px)."""
    import bpy

    from metaball_mocap.capture import calibration
    from metaball_mocap.solver.body import default_body
    from metaball_mocap.solver.kinematics import named_joint_positions
    from metaball_mocap.solver.state import StateLayout
    from metaball_mocap.synth import motions, render, rig

    size = (540, 960)
    cams, canvas, Kc, maps = rig.ring_rig(size)
    lens = Kc[0, 0] * render.SENSOR_MM / canvas[0]
    objs = render.build_scene(canvas[0], canvas[1], samples=1,
                              cameras=[(n, c, R, lens) for n, c, R, _K, _d in cams])
    scene = bpy.context.scene
    model = default_body("tracking")
    layout = StateLayout(model)
    mo = motions.make_motion("walk", model, layout.default_state(), range(0, 1), 25.0)
    J = named_joint_positions(model, mo.states[0], layout)
    points = J[[model.named_joint_names.index(n) for n in ("head", "l_wrist", "r_ankle", "pelvis")]]
    r = render.SubjectRenderer(model, layout.default_state(), samples=1)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=48, ring_count=24, radius=0.04)
    ball = bpy.context.active_object
    ball.pass_index = render.SUBJECT_INDEX
    worst = 0.0
    for (name, _c, R, K, dist), obj in zip(cams, objs.values(), strict=True):
        Kb, Rb, tb, sb = render.opencv_camera(obj, scene)
        assert sb == canvas and np.allclose(Kb, Kc, atol=1e-6) and np.allclose(Rb, R, atol=1e-6)
        cam = calibration.Camera(name=name, size=size, K=K, dist=dist, R=Rb, t=tb)
        for X in points:
            ball.location = tuple(X)
            bpy.context.view_layer.update()
            mask, _z = r.render_aux(obj)
            mask = maps[name].nearest(mask)
            v, u = np.nonzero(mask)
            assert len(u) > 50, (name, X)
            uv = cam.project(X)[0]
            err = np.hypot(u.mean() - uv[0], v.mean() - uv[1])
            worst = max(worst, err)
            assert err < 0.5, (name, X, err)
    print(f"ring4 lens check: worst sphere-centre error {worst:.3f} px")


def test_second_person_in_images_not_in_masks(ring_sequence):
    from metaball_mocap.capture import sequence

    out, info = ring_sequence
    seq = sequence.open(out)
    seen = 0
    for cam in seq.cameras:
        plate = cv2.imread(str(out / "ground_truth" / "background" / f"{cam}.jpg")).astype(int)
        cam_seen = False
        for i in range(len(seq)):
            other = cv2.imread(str(out / "ground_truth/second_person_masks" / cam / f"{i:06d}.png"), 0) > 0
            mask = seq.mask(cam, i)
            assert mask.sum() > 200
            assert not np.any(other & mask)
            if other.sum() < 50:
                continue
            cam_seen = True
            img = seq.image(cam, i).astype(int)
            diff = np.abs(img - plate).max(axis=2)
            core = cv2.erode(other.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            far = ~cv2.dilate((other | mask).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
            assert np.median(diff[core]) > 25 > np.median(diff[far]), cam        # really in the image
            assert info["second_person"]["pixels"][cam][i] == other.sum()
        seen += cam_seen
    assert seen >= 2


def test_ring_truth_is_consistent_with_the_distorted_calibration(ring_sequence):
    from metaball_mocap.capture import sequence
    from metaball_mocap.solver.body import load_body
    from metaball_mocap.solver.field import field

    out, _info = ring_sequence
    seq = sequence.open(out)
    body = load_body(out / "ground_truth/body.json")
    motion = np.load(out / "ground_truth/motion.npz")
    names = list(motion["joint_names"])
    for i in range(len(seq)):
        x = motion["states"][i]
        J = motion["joints"][i]
        for cam in seq.rig:
            mask, depth = seq.mask(cam.name, i), seq.depth(cam.name, i)
            pu, pv = np.round(cam.project(J[names.index("pelvis")])[0]).astype(int)
            assert mask[pv, pu], cam.name
            assert np.all(depth[mask] > 0)
            v, u = np.nonzero(mask)
            xy = cam.normalized(np.column_stack([u, v]))
            z = depth[v, u]
            P = (np.column_stack([xy * z[:, None], z]) - cam.t) @ cam.R
            assert np.median(np.abs(field(body, x, P) - 0.5)) < 0.08, cam.name
