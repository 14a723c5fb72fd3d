"""The character workflow on a really tracked (tiny, synthetic) sequence: import -> create
body -> track -> build skin (on the isosurface at every tracked frame) -> retarget onto a
Rigify metarig -> export the skinned character."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender

FRAMES = 4   # sequence frames 0..3 = scene frames 1..4


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    from metaball_mocap.synth.generate import generate

    out = tmp_path_factory.mktemp("mocap_skin_seq") / "seq"
    generate(out, motion="walk", frames=(0, FRAMES + 1), resolution=(160, 120), samples=4, n_cameras=2,
             seed=2)
    return out


@pytest.fixture
def blender(blender):
    """The add-on registered; operators/skin.py and retarget.py too until operators/__init__.py
    lists them."""
    from metaball_mocap.operators import retarget, skin

    mine = [m for m, cls in ((skin, "MOCAP_OT_build_skin"), (retarget, "MOCAP_OT_retarget"))
            if not hasattr(blender.types, cls)]
    for m in mine:
        m.register()
    try:
        yield blender
    finally:
        for m in reversed(mine):
            m.unregister()


def test_tracked_character(blender, sequence, tmp_path):
    import addon_utils

    from metaball_mocap.scene import build, export, retarget
    from metaball_mocap.scene import skin as scene_skin
    from metaball_mocap.solver import skin

    bpy = blender
    scene = bpy.context.scene
    assert bpy.ops.mocap.import_sequence(directory=str(sequence)) == {'FINISHED'}
    assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
    assert bpy.ops.mocap.track(frame_start=1, frame_end=FRAMES) == {'FINISHED'}
    from metaball_mocap.operators.common import armature_of

    arm = armature_of(scene)
    _level, indices, S, _status = build.stored_states(arm)
    model, _x = build.armature_model(arm)
    assert bpy.ops.mocap.build_skin() == {'FINISHED'}
    obj = scene_skin.skin_of(scene)
    rms = []
    for i, x in zip(indices, S, strict=True):
        scene.frame_set(build.scene_frame(i))
        d = skin.distance_to_skin(model, x, scene_skin.evaluated_vertices(obj))
        rms.append(1000 * float(np.sqrt(np.mean(d ** 2))))
    print("tracked frames: skin RMS to the isosurface (mm)", np.round(rms, 2), "faces",
          len(obj.data.polygons))
    # Tracking 160 x 120 images gives extreme poses here (spine bent to its 45 degree limit,
    # a forearm folded into the torso): the isosurface then fuses limbs with the torso, which
    # a skinned mesh of fixed topology cannot quite follow (measured 4.9-11.1 mm RMS; 6.7-16.9
    # since the tracker's Eq. 15 is in its distance form).  The 1 cm bound on realistic poses
    # is test_skin_mesh.py's; this checks the workflow end to end.
    assert np.median(rms) < 10.0 and max(rms) < 20.0

    addon_utils.enable("rigify", default_set=True)
    bpy.ops.object.armature_human_metarig_add()
    rig = bpy.context.object
    assert bpy.ops.mocap.retarget(target=rig.name, mapping='AUTO') == {'FINISHED'}
    mapped = {p.source: p.target for p in rig.mocap_retarget_pairs}
    limbs = [(s, se, t, te) for s, se, t, te in retarget.limb_pairs(arm, mapped) if arm.data.bones[s].parent]
    frames = [build.scene_frame(i) for i in indices]
    a = retarget.limb_directions(arm, [(s, se) for s, se, _t, _te in limbs], frames)
    b = retarget.limb_directions(rig, [(t, te) for _s, _se, t, te in limbs], frames)
    err = np.degrees(np.arccos(np.clip(np.sum(a * b, axis=2), -1, 1))).max()
    print("Rigify (AUTO) max limb direction error (deg)", err)
    assert err < 5.0

    for name in ("character.glb", "character.fbx"):
        path = export.export_animation(tmp_path / name, arm, meshes=(obj,))
        assert path.stat().st_size > 100000, name
