"""Issue #6's contract items not covered elsewhere: the imported cameras are the calibration's,
the sidebar's panels come in workflow order, and `blender --background --command mocap track`
(cli.blender_command, in this process's Blender) writes result.blend / .glb / .fbx."""

import json

import numpy as np
import pytest

pytestmark = pytest.mark.blender

FRAMES = 2


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    from metaball_mocap.synth.generate import generate

    out = tmp_path_factory.mktemp("mocap_contract_seq") / "seq"
    generate(out, motion="walk", frames=(0, FRAMES + 1), resolution=(160, 120), samples=4, n_cameras=2,
             seed=1)
    return out


def test_imported_cameras_are_the_calibration(blender, sequence):
    from metaball_mocap.capture import sequence as capture_sequence
    from metaball_mocap.scene import cameras, collection

    bpy = blender
    seq = capture_sequence.open(str(sequence))
    assert bpy.ops.mocap.import_sequence(directory=str(sequence), show_points=False) == {'FINISHED'}
    objects = {o.name: o for o in collection.objects_of("cameras")}
    assert sorted(objects) == sorted(seq.rig.names)
    truth = json.loads((sequence / "ground_truth" / "joints3d.json").read_text())
    X = np.array(truth["frames"][0]["joints"], float)            # points the cameras see
    for name in seq.rig.names:
        cam, obj = seq.rig[name], objects[name]
        cameras.use_camera_resolution(obj)
        K, R, t, size = cameras.opencv_from_camera(obj)
        assert tuple(size) == tuple(cam.size)
        assert np.allclose(K, cam.K, rtol=1e-6, atol=1e-4), name            # focal length, sensor, shift
        assert np.allclose(R, cam.R, atol=1e-6) and np.allclose(t, cam.t, atol=1e-6), name   # placement
        x = (cam.K @ (cam.R @ X.T + cam.t[:, None])).T
        err = np.abs(cameras.project_pixels(obj, X, size=cam.size) - x[:, :2] / x[:, 2:]).max()
        print("camera", name, "Blender vs OpenCV projection max error (px)", err)
        assert err < 0.01, (name, err)                                       # pixels
        background = obj.data.background_images[0]
        assert obj.data.show_background_images and f"images/{name}" in bpy.path.abspath(
            background.image.filepath).replace("\\", "/")


def test_panels_follow_the_workflow_order(blender):
    import metaball_mocap.ui.panels as panels

    bpy = blender
    main = [c for c in panels.classes if not getattr(c, "bl_parent_id", "")]
    assert [c.bl_idname for c in main] == ["MOCAP_PT_main"]
    assert (main[0].bl_space_type, main[0].bl_region_type, main[0].bl_category) == ('VIEW_3D', 'UI', "Mocap")
    steps = [c for c in panels.classes if getattr(c, "bl_parent_id", "") == "MOCAP_PT_main"]
    # sub-panels are drawn in registration order (none sets bl_order)
    assert not any(hasattr(c, "bl_order") for c in steps)
    assert [c.bl_label.split(". ", 1)[1] for c in steps] == [
        "Sequence", "Body", "Track", "Fit", "Skin", "Retarget", "Export"]
    assert [c.bl_label.split(".")[0] for c in steps] == [str(k) for k in range(1, len(steps) + 1)]
    assert all(getattr(bpy.types, c.bl_idname).is_registered for c in main + steps)


def test_blender_command_track_writes_the_results(blender, sequence, tmp_path, capsys):
    from metaball_mocap import cli

    bpy = blender
    scenes, objects = set(bpy.data.scenes), set(bpy.data.objects)
    out = tmp_path / "out"
    # what `blender --background --command mocap track SEQ --out OUT` runs
    assert cli.blender_command(["track", str(sequence), "--out", str(out), "--no-fit"]) == 0
    for name in ("result.blend", "result.glb", "result.fbx", "joints3d.json", "body.json"):
        assert (out / name).stat().st_size > 1000, name
    joints = json.loads((out / "joints3d.json").read_text())
    assert len(joints["frames"]) == FRAMES + 1
    assert set(bpy.data.scenes) == scenes and set(bpy.data.objects) == objects    # the session's scene
    capsys.readouterr()
    assert cli.blender_command(["track", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "nowhere" in err and "Traceback" not in err
