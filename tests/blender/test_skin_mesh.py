"""mocap.build_skin: the skinned mesh of the armature follows the animation and stays on the
model's true isosurface f = 0.5 at every tracked pose (deformed mesh from the depsgraph)."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender

N_TRACKED = 25                                   # tracked frames 1..25 (a walk, 2 motion frames apart)
FRAMES = list(range(1, N_TRACKED + 1))
RMS_TOL = 0.01          # m


@pytest.fixture
def blender(blender):
    """The add-on registered; operators/skin.py too until operators/__init__.py lists it."""
    from metaball_mocap.operators import skin

    mine = not hasattr(blender.types, "MOCAP_OT_build_skin")
    if mine:
        skin.register()
    try:
        yield blender
    finally:
        if mine:
            skin.unregister()


def _walk(model, x0):
    from metaball_mocap.synth import motions

    return motions.make_motion("walk", model, x0, [2 * i for i in range(N_TRACKED)]).states


def _animated_body(bpy, level="SIMPLE"):
    from metaball_mocap.scene import build
    from metaball_mocap.solver.state import StateLayout

    model = build.load_model(level)
    layout = StateLayout(model)
    x0 = layout.default_state()
    x0[layout.slices["skeleton"]] *= 1.04                       # a non-default skeleton
    states = _walk(model, x0)
    arm = build.build_armature(model, x0, level=model.level)
    build.write_states(arm, model, FRAMES, states)
    build.store_states(arm, model, [build.sequence_index(f) for f in FRAMES], states)
    return model, arm, states


def test_build_skin_follows_the_animation_on_the_isosurface(blender):
    from metaball_mocap.scene import skin as scene_skin
    from metaball_mocap.solver import skin

    bpy = blender
    model, arm, states = _animated_body(bpy)
    res = bpy.ops.mocap.build_skin(max_faces=20000)
    assert res == {'FINISHED'}
    obj = scene_skin.skin_of()
    assert obj is not None and obj.parent == arm
    mesh = obj.data
    nf, nv = len(mesh.polygons), len(mesh.vertices)
    assert 10000 < nf <= 20000
    assert obj.modifiers[0].type == 'ARMATURE' and obj.modifiers[0].object == arm
    assert "UVMap" in mesh.uv_layers
    uv = np.empty(2 * len(mesh.loops))
    mesh.uv_layers["UVMap"].data.foreach_get("uv", uv)
    assert 0.0 <= uv.min() and uv.max() <= 1.0
    # weights: <= 4 influences, sum 1, every group a bone
    assert {g.name for g in obj.vertex_groups} <= set(arm.data.bones.keys())
    counts, sums = np.zeros(nv, int), np.zeros(nv)
    for v in mesh.vertices:
        counts[v.index] = len(v.groups)
        sums[v.index] = sum(g.weight for g in v.groups)
    assert counts.max() <= 4 and counts.min() >= 1
    assert np.allclose(sums, 1.0, atol=1e-5)

    scene = bpy.context.scene
    fitted = set(skin.fit_frames(N_TRACKED, scene_skin.FIT_FRAMES).tolist())
    held_out = [i for i in range(N_TRACKED) if i not in fitted]
    assert len(held_out) >= 6
    check = sorted(set(held_out[::2]) | {0, 12, 24})
    rms = []
    for i in check:
        scene.frame_set(FRAMES[i])
        V = scene_skin.evaluated_vertices(obj)
        d = skin.distance_to_skin(model, states[i], V)
        rms.append(float(np.sqrt(np.mean(d ** 2))))
        kind = "held out" if i in held_out else "fitted"
        print(f"frame {FRAMES[i]} ({kind}): RMS {1000 * rms[-1]:.2f} mm, "
              f"95% {1000 * np.percentile(d, 95):.2f} mm, max {1000 * d.max():.1f} mm")
    print("faces", nf, "vertices", nv, "info", dict(obj["mocap_skin_info"]))
    # normals point out of the body (down the field) on the deformed mesh
    scene.frame_set(FRAMES[1])
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    n = np.empty(3 * len(me.polygons))
    c = np.empty(3 * len(me.polygons))
    me.polygons.foreach_get("normal", n)
    me.polygons.foreach_get("center", c)
    ev.to_mesh_clear()
    _f, g = skin.field_and_gradient(skin._frames(model, states[FRAMES.index(scene.frame_current)]),
                                    c.reshape(-1, 3))
    assert np.mean(np.sum(n.reshape(-1, 3) * g, axis=1) < 0) > 0.98
    # the skin really moves with the armature (not just the rest pose)
    scene.frame_set(FRAMES[0])
    a = scene_skin.evaluated_vertices(obj)
    scene.frame_set(FRAMES[8])
    assert np.linalg.norm(scene_skin.evaluated_vertices(obj) - a, axis=1).max() > 0.05
    assert max(rms) < RMS_TOL, rms


def test_build_skin_replaces_itself_and_reports_errors(blender):
    from metaball_mocap.scene import skin as scene_skin

    bpy = blender
    with pytest.raises(RuntimeError):                # no armature yet: CANCELLED with an error
        bpy.ops.mocap.build_skin()
    _animated_body(bpy)
    assert bpy.ops.mocap.build_skin(resolution=0.0, max_faces=4000) == {'FINISHED'}
    assert bpy.ops.mocap.build_skin(resolution=0.0, max_faces=4000) == {'FINISHED'}
    skins = [o for o in bpy.data.objects if o.get("metaball_mocap_skin")]
    assert len(skins) == 1 and skins[0] == scene_skin.skin_of()
    assert len(skins[0].data.polygons) <= 4000
    # a moved armature carries the skin along (vertices in armature space)
    arm = skins[0].parent
    rest = scene_skin.evaluated_vertices(skins[0])
    arm.location = (1.0, -2.0, 0.5)
    bpy.context.view_layer.update()
    moved = scene_skin.evaluated_vertices(skins[0])
    assert np.allclose(moved - rest, (1.0, -2.0, 0.5), atol=1e-6)
    assert bpy.ops.mocap.build_skin(resolution=0.0, max_faces=4000) == {'FINISHED'}
    assert np.allclose(scene_skin.evaluated_vertices(scene_skin.skin_of()), moved, atol=1e-6)


def test_given_resolution_is_decimated_to_max_faces(blender):
    from metaball_mocap.scene import skin as scene_skin
    from metaball_mocap.solver import skin

    bpy = blender
    model, arm, _states = _animated_body(bpy)
    obj = scene_skin.build_skin(arm, resolution=0.01, max_faces=8000, bind="REST")
    info = dict(obj["mocap_skin_info"])
    assert info["decimated"] and info["faces"] <= 8000
    auto = scene_skin.compute_skin(arm, 0.0, 8000, bind="REST")
    from metaball_mocap.scene import build

    rest = build.rest_state(model, np.array(arm["mocap_body_state"]))
    co = np.empty(3 * len(obj.data.vertices))
    obj.data.vertices.foreach_get("co", co)
    tri = np.array([p.vertices[:] for p in obj.data.polygons])
    dec = skin.chord_error(model, rest, co.reshape(-1, 3), tri)
    mc = skin.chord_error(model, rest, auto.vertices, auto.faces)
    print(f"8000 faces: decimated 1 cm grid chord RMS {1000 * dec[0]:.2f} mm max {1000 * dec[1]:.1f} mm; "
          f"marching cubes at {auto.step * 1000:.1f} mm RMS {1000 * mc[0]:.2f} mm max {1000 * mc[1]:.1f} mm")
    assert dec[0] < 0.005 and mc[0] < 0.005


def test_panel_section_draws(blender):
    from metaball_mocap.operators import skin

    bpy = blender
    _animated_body(bpy)
    log = []

    class Fake:
        enabled = True

        def __getattr__(self, name):
            def call(*args, **kwargs):
                log.append((name, args))
                return Fake()
            return call

    assert bpy.context.scene.mocap_skin.max_faces == 20000
    assert bpy.ops.mocap.build_skin(resolution=0.0, max_faces=3000) == {'FINISHED'}
    skin.draw_panel(Fake(), bpy.context)
    assert ("operator", ("mocap.build_skin",)) in log
    assert any(name == "label" for name, _a in log)
    from metaball_mocap.scene import skin as scene_skin

    assert len(scene_skin.skin_of().data.polygons) <= 3000
