"""The character (skin mesh + armature + animation) through FBX and glTF and back with
Blender's importers: same vertex count, every vertex's weights sum to 1 (<= 4 influences),
joint positions within 1 mm at every frame, the deformed skin within 1 mm."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender

FRAMES = [1, 2, 3, 4, 5]
TOL_MM = 1.0


def _character(bpy):
    from metaball_mocap.scene import build, skin
    from metaball_mocap.solver.state import StateLayout
    from metaball_mocap.synth import motions

    model = build.load_model("SIMPLE")
    layout = StateLayout(model)
    x0 = layout.default_state()
    states = motions.make_motion("walk", model, x0, [5 * i for i in range(len(FRAMES))]).states
    arm = build.build_armature(model, x0, level=model.level)
    build.write_states(arm, model, FRAMES, states)
    build.store_states(arm, model, [build.sequence_index(f) for f in FRAMES], states)
    obj = skin.build_skin(arm, max_faces=6000)
    return arm, obj


def _wipe(bpy):
    for pool in (bpy.data.objects, bpy.data.armatures, bpy.data.meshes, bpy.data.actions,
                 bpy.data.collections, bpy.data.materials, bpy.data.images):
        for block in list(pool):
            pool.remove(block)


def _weights(obj):
    names = [g.name for g in obj.vertex_groups]
    sums = np.zeros(len(obj.data.vertices))
    count = np.zeros(len(obj.data.vertices), int)
    for v in obj.data.vertices:
        for g in v.groups:
            if g.weight > 0.0:
                sums[v.index] += g.weight
                count[v.index] += 1
    return sums, count, names


def _skin_at(bpy, obj, frames):
    from metaball_mocap.scene import skin

    out = []
    for f in frames:
        bpy.context.scene.frame_set(f)
        out.append(skin.evaluated_vertices(obj))
    return out


@pytest.mark.parametrize("filename", ["character.fbx", "character.glb"])
def test_character_round_trip(blender, tmp_path, filename):
    from scipy.spatial import cKDTree

    from metaball_mocap.scene import export

    bpy = blender
    arm, obj = _character(bpy)
    nv = len(obj.data.vertices)
    names = [b.name for b in arm.data.bones]
    reference, _ = export.joint_positions(arm, FRAMES)
    skins = _skin_at(bpy, obj, FRAMES)
    path = export.export_animation(tmp_path / filename, arm, meshes=(obj,))
    assert path.stat().st_size > 0

    _wipe(bpy)
    options = {"merge_vertices": True} if filename.endswith(".glb") else {}
    armatures = export.import_armature(path, frame_start=FRAMES[0], **options)
    assert len(armatures) == 1
    imported = armatures[0]
    meshes = [o for o in bpy.data.objects if o.type == 'MESH']
    assert len(meshes) == 1
    mesh = meshes[0]
    assert any(m.type == 'ARMATURE' and m.object == imported for m in mesh.modifiers)
    # geometry and weights
    assert len(mesh.data.vertices) == nv, (len(mesh.data.vertices), nv)
    sums, count, groups = _weights(mesh)
    matched = export.match_bones(names, imported)
    assert sorted(matched) == sorted(names)
    assert set(groups) <= set(b.name for b in imported.data.bones)
    print(filename, "weights: sum in", sums.min(), sums.max(), "influences <=", count.max())
    assert np.abs(sums - 1.0).max() < 1e-3 and count.max() <= 4 and count.min() >= 1
    # animation: joints and the deformed skin
    got, _ = export.joint_positions(imported, FRAMES, [matched[n] for n in names])
    joint_err = 1000 * np.linalg.norm(got - reference, axis=2).max()
    skin_err = 0.0
    for V, ref in zip(_skin_at(bpy, mesh, FRAMES), skins, strict=True):
        d, _i = cKDTree(ref).query(V)
        skin_err = max(skin_err, 1000 * d.max())
    print(f"{filename}: {nv} vertices, max joint error {joint_err:.4f} mm, "
          f"max skin vertex error {skin_err:.4f} mm")
    assert joint_err < TOL_MM
    assert skin_err < TOL_MM
