"""Undo of every operator, for real: run it -> `ed.undo` -> the scene is as before -> `ed.redo` ->
as after.  In background mode Blender creates no undo stack at start-up (`ed.undo`'s poll says
"Undo disabled at startup in background-mode (call `ed.undo_push()` to explicitly initialize
the undo-system)"); one `ed.undo_push` creates it.  Operators called from Python push no undo
step unless asked (`bpy.ops.x.y('EXEC_DEFAULT', True, ...)`, the `undo` argument: what a click
in the UI does); then each operator with 'UNDO' in bl_options pushes its own step.  One without
the flag would make `ed.undo` go back past the operator before it, which these tests catch."""

import hashlib

import numpy as np
import pytest

pytestmark = pytest.mark.blender

FRAMES = 3   # sequence frames 0..2 = scene frames 1..3

DATA = ("objects", "meshes", "armatures", "metaballs", "cameras", "actions", "images", "movieclips",
        "node_groups", "materials", "collections")




def _digest(values):
    return hashlib.sha1(np.asarray(values, float).round(9).tobytes()).hexdigest()[:12]


def _value(v):
    """An ID property's value, comparable (numeric arrays digested)."""
    if isinstance(v, (str, int, float)):
        return v
    if hasattr(v, "to_dict"):
        return repr(v.to_dict())
    if hasattr(v, "to_list"):
        v = v.to_list()
    if isinstance(v, (list, tuple)) and any(hasattr(e, "to_dict") for e in v):
        return repr([_value(e) for e in v])          # e.g. a CollectionProperty's items (4.2)
    try:
        return _digest(v)
    except (TypeError, ValueError):
        return repr(v)


def _props(ob):
    """Settings of a property group as a dict (nested groups flattened)."""
    out = {}
    for p in ob.bl_rna.properties:
        if p.identifier == "rna_type":
            continue
        v = getattr(ob, p.identifier)
        if p.type == 'POINTER':
            v = _props(v) if v is not None and p.fixed_type.identifier.startswith("MOCAP_PG") else \
                getattr(v, "name", None)
        elif p.type == 'COLLECTION':
            v = len(v)
        elif p.type == 'FLOAT':
            v = round(float(v), 9) if not getattr(p, "is_array", False) else tuple(round(x, 9) for x in v)
        out[p.identifier] = v
    return out


def fingerprint(bpy):
    """Everything the add-on's operators may change, read fresh (undo replaces the data)."""
    from metaball_mocap.scene import animation

    scene = bpy.context.scene
    objects = []
    for o in sorted(bpy.data.objects, key=lambda o: o.name):
        entry = [o.name, o.type, o.parent.name if o.parent else "", o.parent_bone,
                 _digest([list(r) for r in o.matrix_world]), sorted(c.name for c in o.users_collection)]
        action = o.animation_data.action if o.animation_data else None
        if action is not None:
            curves = animation.fcurves_of(action, o)
            entry += [action.name, len(curves),
                      _digest([k.co[1] for fc in curves for k in fc.keyframe_points])]
        if o.type == 'ARMATURE':
            entry += [_digest([b.length for b in o.data.bones]), len(o.data.bones)]
            entry += [(k, _value(o[k])) for k in sorted(o.keys()) if k.startswith("mocap_")]
        if o.type == 'META':
            entry += [_digest([list(e.size_x for e in o.data.elements), [e.radius for e in o.data.elements]])]
        if o.type == 'MESH':
            entry += [len(o.data.vertices)]
        objects.append(tuple(map(str, entry)))
    return {
        "objects": objects,
        "data": {k: sorted(x.name for x in getattr(bpy.data, k)) for k in DATA},
        "scene": (scene.frame_start, scene.frame_end, scene.frame_current, scene.render.fps,
                  round(scene.render.fps_base, 9), scene.render.resolution_x, scene.render.resolution_y,
                  scene.camera.name if scene.camera else None),
        "markers": sorted((m.name, m.frame) for m in scene.timeline_markers),
        "mocap": _props(scene.mocap),
    }


def _diff(a, b):
    out = {k: (a[k], b[k]) for k in a if a[k] != b[k] and k != "objects"}
    if a["objects"] != b["objects"]:
        out["objects"] = (sorted(set(a["objects"]) - set(b["objects"])),
                          sorted(set(b["objects"]) - set(a["objects"])))
    return out


def _undoable(bpy, run):
    """Run `run()` (an operator call), then check undo and redo; returns the state after it."""
    before = fingerprint(bpy)
    assert run() == {'FINISHED'}
    after = fingerprint(bpy)
    assert bpy.ops.ed.undo() == {'FINISHED'}
    assert fingerprint(bpy) == before, _diff(fingerprint(bpy), before)
    assert bpy.ops.ed.redo() == {'FINISHED'}
    assert fingerprint(bpy) == after, _diff(fingerprint(bpy), after)
    return before, after


def test_background_mode_has_no_undo_stack_until_pushed(blender):
    bpy = blender
    if bpy.ops.ed.undo.poll():
        pytest.skip("an undo stack exists already (an earlier test pushed one)")
    with pytest.raises(RuntimeError, match="Undo disabled at startup in background-mode"):
        bpy.ops.ed.undo()
    assert bpy.ops.ed.undo_push(message="start") == {'FINISHED'}


def test_every_operator_undoes_and_redoes(blender, sequence, tmp_path):
    from metaball_mocap.operators import retarget, skin

    bpy = blender
    for _module, cls in ((skin, "MOCAP_OT_build_skin"), (retarget, "MOCAP_OT_retarget")):
        assert hasattr(bpy.types, cls), cls                 # registered by the add-on
    assert bpy.ops.ed.undo_push(message="start") == {'FINISHED'}
    ops = bpy.ops.mocap
    ui = ('EXEC_DEFAULT', True)                             # as from the UI: with an undo push
    steps = [
        ("import_sequence", lambda: ops.import_sequence(*ui, directory=str(sequence))),
        ("create_body", lambda: ops.create_body(*ui, model='SIMPLE')),
        ("track", lambda: ops.track(*ui, frame_start=1, frame_end=FRAMES)),
        ("weight", None),
        ("track again", lambda: ops.track(*ui, frame_start=2, frame_end=FRAMES)),
        ("fit", lambda: ops.fit(*ui)),
        ("build_skin", lambda: ops.build_skin(*ui, resolution=0.03, max_faces=2000, fit_motion=False)),
        ("export", lambda: ops.export(*ui, filepath=str(tmp_path / "motion.glb"), format='GLTF')),
    ]
    for name, run in steps:
        if run is None:                                     # a setting changed in the panel
            bpy.context.scene.mocap.track.stereo_weight *= 0.5
            assert bpy.ops.ed.undo_push(message="stereo weight") == {'FINISHED'}
            continue
        before, after = _undoable(bpy, run)
        if name != "export":                                # export only remembers its file name
            assert after["objects"] != before["objects"] or after["data"] != before["data"], name
    assert (tmp_path / "motion.glb").is_file()
    # all the way back: the empty scene of the start
    for _ in steps:
        assert bpy.ops.ed.undo() == {'FINISHED'}
    assert not [o for o in bpy.data.objects] and not bpy.context.scene.mocap.sequence.directory


def test_retarget_undoes_on_the_users_armature(blender, sequence):
    import addon_utils

    bpy = blender
    assert bpy.ops.ed.undo_push(message="start") == {'FINISHED'}
    assert bpy.ops.mocap.import_sequence(directory=str(sequence), show_points=False) == {'FINISHED'}
    assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
    assert bpy.ops.mocap.track(frame_start=1, frame_end=2) == {'FINISHED'}
    addon_utils.enable("rigify", default_set=True)
    assert bpy.ops.object.armature_human_metarig_add() == {'FINISHED'}
    target = bpy.context.object.name
    bpy.ops.object.mode_set(mode='OBJECT')
    bpy.ops.ed.undo_push(message="metarig")
    before, after = _undoable(bpy, lambda: bpy.ops.mocap.retarget('EXEC_DEFAULT', True, target=target,
                                                                  mapping='RIGIFY'))
    assert bpy.data.objects[target].animation_data.action is not None            # after redo
    assert [o for o in before["objects"] if o[0] == target] != [o for o in after["objects"] if o[0] == target]


def test_running_again_replaces_the_previous_result(blender, sequence, tmp_path):
    """Each operator run a second time leaves the same objects and data-blocks (names, no
    `.001` copies, no orphans) and nothing outside the add-on's collections changes."""
    from metaball_mocap.scene import collection

    bpy = blender
    scene = bpy.context.scene
    mesh = bpy.data.meshes.new("UserMesh")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    user = bpy.data.objects.new("UserObject", mesh)
    scene.collection.objects.link(user)
    user.location = (3.0, 2.0, 1.0)
    scene.timeline_markers.new("user marker", frame=2)
    ops = bpy.ops.mocap
    runs = [
        ("import_sequence", lambda: ops.import_sequence(directory=str(sequence))),
        ("create_body", lambda: ops.create_body(model='SIMPLE')),
        ("track", lambda: ops.track(frame_start=1, frame_end=FRAMES)),
        ("fit", lambda: ops.fit()),
        ("build_skin", lambda: ops.build_skin(resolution=0.03, max_faces=2000, fit_motion=False)),
        ("export", lambda: ops.export(filepath=str(tmp_path / "motion.fbx"), format='FBX')),
    ]
    for name, run in runs:
        assert run() == {'FINISHED'}, name
        first = fingerprint(bpy)
        assert run() == {'FINISHED'}, name
        again = fingerprint(bpy)
        assert [o[:4] for o in again["objects"]] == [o[:4] for o in first["objects"]], name
        assert again["data"] == first["data"], (name, _diff(again, first))
        assert again["markers"] == first["markers"] and ("user marker", 2) in again["markers"], name
        assert all(not collection.is_owned(bpy.data.objects[o[0]]) for o in again["objects"]
                   if o[0] == "UserObject"), name
    assert tuple(user.location) == (3.0, 2.0, 1.0) and user.users_collection[0] == scene.collection
    assert len(bpy.data.meshes["UserMesh"].vertices) == 3
