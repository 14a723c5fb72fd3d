"""scene.export: glTF / FBX / BVH round trips through Blender's own exporters and importers
keep every frame's joint positions within 1 mm."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender

# name, parent, head, tail, roll (rad), connected: a chain plus two branches, odd rolls.
BONES = [
    ("hips", None, (0.0, 0.0, 1.0), (0.0, 0.02, 1.2), 0.3, False),
    ("spine", "hips", (0.0, 0.02, 1.2), (0.0, 0.0, 1.5), -0.7, True),
    ("neck", "spine", (0.0, 0.0, 1.5), (0.0, -0.03, 1.65), 1.1, True),
    ("arm.L", "spine", (0.15, 0.0, 1.45), (0.45, 0.05, 1.4), 0.9, False),
    ("forearm.L", "arm.L", (0.45, 0.05, 1.4), (0.7, 0.1, 1.3), -1.3, True),
    ("leg R", "hips", (-0.1, 0.0, 0.95), (-0.12, 0.05, 0.5), 2.0, False),
]
FRAMES = np.arange(3, 13)          # not starting at 1: frame numbers must survive too
TOL_MM = 1.0


def build_rig(bpy):
    """An animated armature (quaternion rotations + root motion) with a skinned mesh."""
    from metaball_mocap.scene import animation, collection

    arm = bpy.data.armatures.new("Skeleton")
    obj = collection.new_object("Skeleton", arm, "armature")
    obj.location = (0.3, -0.2, 0.1)
    obj.rotation_euler = (0.2, 0.0, 0.4)
    obj.scale = (1.5, 1.5, 1.5)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode='EDIT')
    for name, parent, head, tail, roll, connect in BONES:
        bone = arm.edit_bones.new(name)
        bone.head, bone.tail, bone.roll = head, tail, roll
        if parent:
            bone.parent = arm.edit_bones[parent]
            bone.use_connect = connect
    bpy.ops.object.mode_set(mode='OBJECT')

    rng = np.random.default_rng(7)
    rotations = {}
    for name, *_ in BONES:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.linspace(0.0, rng.uniform(0.4, 1.2), len(FRAMES))
        rotations[name] = np.column_stack([np.cos(angle / 2), np.sin(angle / 2)[:, None] * axis])
    root = np.column_stack([np.linspace(0, 0.5, len(FRAMES)), np.linspace(0, -0.3, len(FRAMES)),
                            1.0 + 0.05 * np.sin(FRAMES)])
    animation.write_pose_keyframes(obj, FRAMES, rotations, root, action_name="Take")

    # A small mesh, one vertex per bone head, skinned rigidly to its bone.
    mesh = bpy.data.meshes.new("Body")
    heads = [b[2] for b in BONES]
    mesh.from_pydata(heads + [(0.0, 0.1, 1.0)], [], [(0, 1, 6)])
    body = collection.new_object("Body", mesh, "body")
    body.parent = obj
    body.matrix_parent_inverse = obj.matrix_world.inverted()
    for i, (name, *_) in enumerate(BONES):
        body.vertex_groups.new(name=name).add([i], 1.0, 'REPLACE')
    body.vertex_groups["hips"].add([6], 1.0, 'REPLACE')
    body.modifiers.new("Armature", 'ARMATURE').object = obj

    # Something of the user's that must not be exported.
    bpy.context.scene.collection.objects.link(bpy.data.objects.new("UserEmpty", None))
    return obj, body


def wipe(bpy):
    """An empty file: every object and data-block the round trip could leave behind."""
    for pool in (bpy.data.objects, bpy.data.armatures, bpy.data.meshes, bpy.data.actions,
                 bpy.data.collections, bpy.data.materials, bpy.data.images):
        for block in list(pool):
            pool.remove(block)


CASES = {
    # id: (file name, export options, import options)
    "gltf": ("rig.glb", {}, {}),
    "fbx": ("rig.fbx", {}, {}),
    "fbx-leaf-bones": ("leaf.fbx", {"add_leaf_bones": True}, {"ignore_leaf_bones": True}),
    "bvh": ("rig.bvh", {}, {}),
}


def test_export_round_trips_keep_joint_positions(blender, tmp_path):
    bpy = blender
    from metaball_mocap.scene import export

    obj, body = build_rig(bpy)
    names = [b[0] for b in BONES]
    reference, got_names = export.joint_positions(obj, FRAMES)
    assert got_names == names
    # The root really moves and the pose really changes.
    assert np.ptp(reference[:, 0], axis=0).max() > 0.4
    for name, (filename, options, _) in CASES.items():
        meshes = () if name == "bvh" else (body,)
        path = export.export_animation(tmp_path / filename, obj, meshes=meshes, **options)
        assert path.stat().st_size > 0, name
    assert bpy.context.scene.frame_current == 1      # exporters' frame changes undone

    errors = {}
    for name, (filename, _, import_options) in CASES.items():
        wipe(bpy)
        armatures = export.import_armature(tmp_path / filename, frame_start=FRAMES[0], **import_options)
        assert len(armatures) == 1, name
        imported = armatures[0]
        assert "UserEmpty" not in bpy.data.objects, name
        matched = export.match_bones(names, imported)
        assert sorted(matched) == sorted(names), (name, [b.name for b in imported.data.bones])
        got, _ = export.joint_positions(imported, FRAMES, [matched[n] for n in names])
        errors[name] = 1000 * np.linalg.norm(got - reference, axis=2).max()
    print("round-trip max joint error (mm):", {k: round(v, 4) for k, v in errors.items()})
    assert all(err < TOL_MM for err in errors.values()), errors


def test_fbx_leaf_bones_are_added_and_recognised(blender, tmp_path):
    bpy = blender
    from metaball_mocap.scene import export

    obj, _ = build_rig(bpy)
    export.export_fbx(tmp_path / "leaf.fbx", obj, add_leaf_bones=True)
    wipe(bpy)
    imported = export.import_armature(tmp_path / "leaf.fbx", ignore_leaf_bones=False)[0]
    names = [n for n, *_ in BONES]
    extra = sorted(b.name for b in imported.data.bones if b.name not in names)
    assert extra and all(n.endswith("_end") for n in extra)
    assert sorted(export.match_bones(names, imported).values()) == sorted(names)


def test_bvh_is_y_up_in_world_coordinates(blender, tmp_path):
    bpy = blender
    from metaball_mocap.scene import export

    obj, _ = build_rig(bpy)
    path = export.export_bvh(tmp_path / "rig.bvh", obj, frame_range=(FRAMES[0], FRAMES[0]))
    offset = [float(v) for v in path.read_text().split("OFFSET", 1)[1].split()[:3]]
    head = obj.matrix_world @ obj.data.bones["hips"].head_local          # Blender Z-up world
    np.testing.assert_allclose(offset, [head.x, head.z, -head.y], atol=1e-5)
    # The temporary world-space copy is gone.
    assert [o.name for o in bpy.data.objects if o.type == 'ARMATURE'] == ["Skeleton"]
    assert len(bpy.data.armatures) == 1


def test_export_rejects_unknown_format(blender, tmp_path):
    from metaball_mocap.errors import InputError
    from metaball_mocap.scene import export

    obj, _ = build_rig(blender)
    with pytest.raises(InputError):
        export.export_animation(tmp_path / "rig.obj", obj)


def test_export_from_pose_mode(blender, tmp_path):
    bpy = blender
    from metaball_mocap.scene import export

    obj, _ = build_rig(bpy)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode='POSE')
    for name in ("rig.bvh", "rig.fbx", "rig.glb"):
        assert export.export_animation(tmp_path / name, obj).stat().st_size > 0
    assert bpy.context.mode == 'OBJECT'


def test_constrained_pose_is_baked(blender, tmp_path):
    """A bone driven by a world-space constraint exports as it looks (visual pose)."""
    bpy = blender
    from metaball_mocap.scene import export

    obj, _ = build_rig(bpy)
    target = bpy.data.objects["UserEmpty"]
    target.location = (2.0, 1.0, 3.0)
    track = obj.pose.bones["neck"].constraints.new('DAMPED_TRACK')
    track.target = target
    names = [b[0] for b in BONES]
    reference, _ = export.joint_positions(obj, FRAMES, ["neck"], which="tail")
    heads, _ = export.joint_positions(obj, FRAMES)
    for filename in ("c.bvh", "c.fbx", "c.glb"):
        export.export_animation(tmp_path / filename, obj)
    errors = {}
    for filename in ("c.bvh", "c.fbx", "c.glb"):
        wipe(bpy)
        imported = export.import_armature(tmp_path / filename, frame_start=FRAMES[0])[0]
        matched = export.match_bones(names, imported)
        got, _ = export.joint_positions(imported, FRAMES, [matched[n] for n in names])
        errors[filename] = 1000 * np.linalg.norm(got - heads, axis=2).max()
        if filename.endswith(".bvh"):        # BVH: tails come from End Site, checks the neck's direction
            tail, _ = export.joint_positions(imported, FRAMES, ["neck"], which="tail")
            errors["c.bvh tail"] = 1000 * np.linalg.norm(tail - reference, axis=2).max()
    assert all(err < TOL_MM for err in errors.values()), errors
