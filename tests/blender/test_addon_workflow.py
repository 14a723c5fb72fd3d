"""The operators end to end on a tiny synthetic sequence (metaball_mocap.synth):
import -> create body -> track -> fit -> export, re-runs, errors, save_results."""

import shutil

import numpy as np
import pytest

pytestmark = pytest.mark.blender

FRAMES = 3   # sequence frames 0..2 = scene frames 1..3




def _user_object(bpy):
    """An object of the user's, outside the add-on's collection."""
    mesh = bpy.data.meshes.new("UserMesh")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    obj = bpy.data.objects.new("UserObject", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = (3.0, 2.0, 1.0)
    return obj


def _glb_json(path):
    """The JSON chunk of a binary glTF file."""
    import json
    import struct

    data = path.read_bytes()
    (length,) = struct.unpack("<I", data[12:16])
    return json.loads(data[20:20 + length])


def _snapshot(bpy):
    from metaball_mocap.scene import collection

    return sorted((o.name, o.type) for o in collection.objects_of(None))


def _stored(arm):
    from metaball_mocap.scene import build

    return build.stored_states(arm)


def test_import_body_track_fit_export(blender, sequence, tmp_path):
    from metaball_mocap.scene import animation, build, collection, export
    from metaball_mocap.solver import body
    from metaball_mocap.solver.kinematics import named_joint_positions, pose_transforms
    from metaball_mocap.solver.state import StateLayout

    bpy = blender
    scene = bpy.context.scene
    user = _user_object(bpy)

    # --- sequence
    assert bpy.ops.mocap.import_sequence(directory=str(sequence)) == {'FINISHED'}
    assert scene.mocap.sequence.directory == str(sequence)
    assert (scene.frame_start, scene.frame_end) == (1, FRAMES + 1)     # scene frame = index + 1
    assert scene.render.fps / scene.render.fps_base == pytest.approx(25.0)
    cams = collection.objects_of("cameras")
    assert sorted(c.name for c in cams) == ["left", "right"]
    assert all(c.data.background_images[0].image is not None for c in cams)
    pts = collection.objects_of("points")[0]
    assert len(pts.data.vertices) > 100

    def coords():
        co = np.empty(3 * len(pts.data.vertices))
        pts.data.vertices.foreach_get("co", co)
        return co

    before = coords()
    scene.frame_set(2)
    after = coords()
    assert len(after) > 300 and (len(after) != len(before) or not np.allclose(after, before))   # follows

    # --- body (twice: the second replaces the first)
    assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
    first = _snapshot(bpy)
    assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
    assert _snapshot(bpy) == first
    assert len(bpy.data.armatures) == 1                 # no orphan data left by the replacement
    tracking = body.default_body("tracking")
    assert sum(1 for o in collection.objects_of("body") if o.type == 'META') == tracking.n_primitives
    assert len(bpy.data.metaballs) == tracking.n_primitives
    assert "file" in scene.mocap.body.init_method                  # the sequence's init.json
    arm = collection.objects_of("armature")[0]
    assert len(arm.data.bones) == len(tracking.articulations)

    # --- track (twice over the same range: replaced, not accumulated)
    for _ in range(2):
        assert bpy.ops.mocap.track(frame_start=1, frame_end=FRAMES) == {'FINISHED'}
    arm = collection.objects_of("armature")[0]
    counts = animation.keyframe_counts(arm.animation_data.action, arm)
    assert len(counts) == 4 * len(arm.data.bones) + 3
    assert set(counts.values()) == {FRAMES}
    level, indices, S, status = _stored(arm)
    assert level == "tracking" and indices == list(range(FRAMES)) and S.shape[0] == FRAMES
    held = build.stored_held(arm)  # per frame, the DoFs the tracker held (for the fit)
    assert len(held) == FRAMES and all(set(h) <= set(StateLayout(tracking).names) for h in held)
    t = scene.mocap.track
    assert t.frames_tracked + t.frames_recovered + t.frames_lost == FRAMES
    assert 0 < t.last_residual < 0.05
    markers = sorted(m.name for m in scene.timeline_markers)
    words = ("tracked", "recovered", "lost")
    expected = sorted(f"{words[c]} {i}" for i, c in zip(indices, status, strict=True) if c)
    assert markers == expected
    # keyed pose == the tracked states
    for i, x in zip(indices, S, strict=True):
        scene.frame_set(build.scene_frame(i))
        J = pose_transforms(tracking, x)["joints"]
        err = max(np.linalg.norm(np.array(arm.pose.bones[n].head) - J[n][:3, 3]) for n in J)
        assert err < 1e-4

    # a sub-range re-tracked replaces just those frames, and continues from the earlier run's
    # frame 0 with its prediction history and typical residuals: the same frames come out again
    # (before that history was rebuilt, the initialisation's spurious velocity made the first run
    # differ from the re-track by 0.86 m on this sequence)
    assert bpy.ops.mocap.track(frame_start=2, frame_end=FRAMES) == {'FINISHED'}
    counts = animation.keyframe_counts(arm.animation_data.action, arm)
    assert set(counts.values()) == {FRAMES}
    _level, indices2, S2, _status = _stored(arm)
    assert indices2 == indices and np.array_equal(S2[0], S[0])
    moved = max(np.linalg.norm(named_joint_positions(tracking, x2) - named_joint_positions(tracking, x1),
                               axis=1).max() for x1, x2 in zip(S, S2, strict=True))
    print("re-tracked sub-range: max |d joint| (m)", moved)
    assert moved < 1e-3
    assert t.frames_tracked + t.frames_recovered + t.frames_lost == FRAMES

    # --- fit: bone lengths, DETAILED metaballs, keys rewritten
    lengths = {b.name: b.length for b in arm.data.bones}
    assert bpy.ops.mocap.fit() == {'FINISHED'}
    arm = collection.objects_of("armature")[0]
    shape = body.default_body("shape")
    assert arm["mocap_level"] == "shape"
    assert sum(1 for o in collection.objects_of("body") if o.type == 'META') == shape.n_primitives
    assert len(bpy.data.metaballs) == shape.n_primitives and len(bpy.data.armatures) == 1
    assert any(abs(b.length - lengths[b.name]) > 1e-5 for b in arm.data.bones)
    counts = animation.keyframe_counts(arm.animation_data.action, arm)
    assert set(counts.values()) == {FRAMES}
    level, indices, S, _ = _stored(arm)
    assert level == "shape"
    for i, x in zip(indices, S, strict=True):
        scene.frame_set(build.scene_frame(i))
        J = pose_transforms(shape, x)["joints"]
        assert max(np.linalg.norm(np.array(arm.pose.bones[n].head) - J[n][:3, 3]) for n in J) < 1e-4
    assert len(bpy.data.actions) == 1
    # the metaballs have the fitted sizes and sit on the fitted primitives at every frame
    prims = {p["name"]: p for p in pose_transforms(shape, build.rest_state(shape, S[0]))["primitives"]}
    balls = [o for o in collection.objects_of("body") if o.type == 'META']
    for o in balls:
        el = o.data.elements[0]
        radii = build.lone_surface_radii(el.radius, (el.size_x, el.size_y, el.size_z))
        assert np.allclose(radii, prims[o["mocap_primitive"]]["surface_radii"], rtol=1e-6), o.name
    for i, x in zip(indices, S, strict=True):
        scene.frame_set(build.scene_frame(i))
        posed = {p["name"]: p["matrix"] for p in pose_transforms(shape, x)["primitives"]}
        assert max(np.abs(np.array(o.matrix_world) - posed[o["mocap_primitive"]]).max() for o in balls) < 1e-4

    # --- export, re-import, joints within 1 mm at every frame
    frames = [build.scene_frame(i) for i in indices]
    names = [b.name for b in arm.data.bones]
    reference, _ = export.joint_positions(arm, frames, names)
    for fmt, ext in (("GLTF", ".glb"), ("FBX", ".fbx"), ("BVH", ".bvh")):
        path = tmp_path / f"motion{ext}"
        assert bpy.ops.mocap.export(filepath=str(path), format=fmt) == {'FINISHED'}
        assert path.is_file()
        imported = export.import_armature(path, frame_start=frames[0])[0]
        matched = export.match_bones(names, imported)
        assert len(matched) == len(names), fmt
        got, _ = export.joint_positions(imported, frames, [matched[n] for n in names])
        err = np.linalg.norm(got - reference, axis=2).max()
        print(fmt, "max joint error (mm)", 1000 * err)
        assert err < 1e-3, fmt
        bpy.data.objects.remove(imported)

    # the user's object is untouched
    assert user.name in scene.objects and tuple(user.location) == (3.0, 2.0, 1.0)
    assert not collection.is_owned(user)


def test_errors_are_reported_not_raised_from_the_operator(blender, sequence, tmp_path):
    from metaball_mocap.scene import collection

    bpy = blender
    assert bpy.ops.mocap.import_sequence(directory=str(sequence)) == {'FINISHED'}
    before = _snapshot(bpy)
    missing = tmp_path / "nowhere"
    # the operator reports {'ERROR'} and returns {'CANCELLED'}; bpy.ops turns an ERROR
    # report into RuntimeError carrying the message (no traceback of ours)
    with pytest.raises(RuntimeError, match="nowhere") as info:
        bpy.ops.mocap.import_sequence(directory=str(missing))
    assert "Traceback" not in str(info.value)
    broken = tmp_path / "broken"
    shutil.copytree(sequence, broken)
    (broken / "calibration.toml").write_text("[cam_0]\nname = 'left'\nsize = [160,\n")
    with pytest.raises(RuntimeError, match="calibration.toml"):
        bpy.ops.mocap.import_sequence(directory=str(broken))
    assert _snapshot(bpy) == before                   # the previous import is kept
    # steps whose inputs do not exist yet are disabled
    assert not bpy.ops.mocap.track.poll()
    assert not bpy.ops.mocap.fit.poll()
    assert not bpy.ops.mocap.export.poll()
    with pytest.raises(RuntimeError, match="init file not found"):
        bpy.ops.mocap.create_body(model='SIMPLE', init_file=str(tmp_path / "init.json"))
    assert not collection.objects_of("armature")
    assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
    with pytest.raises(RuntimeError, match="outside the sequence"):
        bpy.ops.mocap.track(frame_start=1, frame_end=99)


def test_hand_correction_restarts_tracking_from_the_corrected_pose(blender, sequence):
    from mathutils import Quaternion

    from metaball_mocap.operators.track import TrackRun
    from metaball_mocap.solver.state import StateLayout

    bpy = blender
    assert bpy.ops.mocap.import_sequence(directory=str(sequence), show_points=False) == {'FINISHED'}
    assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
    run = TrackRun(bpy.context, 1, 2)
    run.step()
    run.show_last()                                   # what the modal run shows while paused
    arm = run.arm
    layout = StateLayout(run.tracking)
    k = layout.index("head.rz")
    old = run.results[-1].state.copy()
    pb = arm.pose.bones["head"]
    # turn the head, away from the nearer limit: the joint's z axis is the bone's Y (bone rest =
    # joint frame @ C, C: +Y -> +Z)
    turn = 0.3 if old[k] + 0.3 <= layout.upper[k] else -0.3
    pb.rotation_quaternion = pb.rotation_quaternion @ Quaternion((0, 1, 0), turn)
    run.correct_last()
    new = run.results[-1].state
    assert new[k] == pytest.approx(old[k] + turn, abs=1e-4)
    assert np.allclose(np.delete(new[:layout.n_pose], k), np.delete(old[:layout.n_pose], k), atol=1e-5)
    assert np.array_equal(run.tracker.state, new)     # the tracker restarts from it
    run.step()
    assert run.done
    run.finish()
    assert len(bpy.context.scene.mocap.track.progress_text) > 0


def test_save_results_writes_blend_glb_fbx(blender, sequence, tmp_path):
    from metaball_mocap import pipeline
    from metaball_mocap.scene import build

    bpy = blender
    user = _user_object(bpy)
    user.select_set(True)  # selected in the user's scene: not part of the results
    versions = bpy.context.preferences.filepaths.save_version
    scenes = set(bpy.data.scenes)
    result = pipeline.run(str(sequence), pipeline.Options(frames=f"0:{FRAMES}", fit=False))
    # as from `blender --background --command mocap track`: no window in the context
    with bpy.context.temp_override(window=None):
        paths = build.save_results(result, tmp_path / "out")
    assert sorted(paths) == ["result.blend", "result.fbx", "result.glb"]
    for p in paths.values():
        assert (tmp_path / "out" / p.split("/")[-1]).stat().st_size > 1000
    gltf = _glb_json(tmp_path / "out" / "result.glb")  # the result's scene only
    assert len(gltf["scenes"]) == 1
    assert [m["name"] for m in gltf.get("meshes", [])] == ["Mocap Skin"]
    assert "UserObject" not in [n.get("name") for n in gltf["nodes"]]
    with bpy.context.temp_override(window=None):  # again into the same folder: replaced, no backup
        build.save_results(result, tmp_path / "out")
    assert sorted(f.name for f in (tmp_path / "out").iterdir()) == sorted(paths)
    assert bpy.context.preferences.filepaths.save_version == versions
    assert set(bpy.data.scenes) == scenes and user.name in bpy.context.scene.objects
    assert not [o for o in bpy.data.objects if o.get("metaball_mocap_armature")]


def test_init_file_of_a_later_frame_tracks_forwards_then_backwards(blender, sequence, tmp_path):
    import json

    from metaball_mocap.scene import animation, collection

    bpy = blender
    truth = json.loads((sequence / "ground_truth" / "joints3d.json").read_text())
    frame1 = next(f for f in truth["frames"] if f["index"] == 1)
    init = tmp_path / "init_frame1.json"
    init.write_text(json.dumps({"frame": 1, "points3d": dict(zip(truth["joint_names"], frame1["joints"],
                                                                 strict=True))}))
    assert bpy.ops.mocap.import_sequence(directory=str(sequence), show_points=False) == {'FINISHED'}
    assert bpy.ops.mocap.create_body(model='SIMPLE', init_file=str(init)) == {'FINISHED'}
    arm = collection.objects_of("armature")[0]
    assert arm["mocap_init_frame"] == 1 and bpy.context.scene.frame_current == 2
    assert "frame 1" in bpy.context.scene.mocap.body.init_method
    assert bpy.ops.mocap.track(frame_start=1, frame_end=FRAMES) == {'FINISHED'}
    _level, indices, S, _status = _stored(arm)
    assert indices == list(range(FRAMES))
    assert set(animation.keyframe_counts(arm.animation_data.action, arm).values()) == {FRAMES}


def test_automatic_initialisation(blender, sequence):
    bpy = blender
    assert bpy.ops.mocap.import_sequence(directory=str(sequence), show_points=False) == {'FINISHED'}
    assert bpy.ops.mocap.create_body(model='SIMPLE', init_file="auto") == {'FINISHED'}
    assert bpy.context.scene.mocap.body.init_method.startswith("automatic")


def test_a_run_stopped_before_any_frame_keeps_the_previous_keys(blender, sequence):
    from metaball_mocap.operators.track import TrackRun
    from metaball_mocap.scene import animation

    bpy = blender
    assert bpy.ops.mocap.import_sequence(directory=str(sequence), show_points=False) == {'FINISHED'}
    assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
    assert bpy.ops.mocap.track(frame_start=1, frame_end=2) == {'FINISHED'}
    run = TrackRun(bpy.context, 1, 2)
    assert run.arm.animation_data.action is None           # detached while tracking / correcting
    assert run.finish() == "no frame tracked"               # Esc at once
    action = run.arm.animation_data.action
    assert action is not None and not action.use_fake_user
    assert set(animation.keyframe_counts(action, run.arm).values()) == {2}


def test_operators_without_a_window_in_the_context(blender, sequence, tmp_path):
    """As in `blender --background --python`: the context has no window."""
    bpy = blender
    with bpy.context.temp_override(window=None):
        assert bpy.context.window is None
        assert bpy.ops.mocap.import_sequence(directory=str(sequence), show_points=False) == {'FINISHED'}
        assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
        assert bpy.ops.mocap.track(frame_start=1, frame_end=2) == {'FINISHED'}
        for fmt, ext in (("GLTF", ".glb"), ("BVH", ".bvh")):
            assert bpy.ops.mocap.export(filepath=str(tmp_path / f"m{ext}"), format=fmt) == {'FINISHED'}
            assert (tmp_path / f"m{ext}").stat().st_size > 1000
