"""scene.build: metaball sizing (Blender's tessellated surface vs the model's f = 0.5 skin)
and the pose mapping (bone heads = articulation origins, the inverse back to joint angles)."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender


def _extents(bpy, obj):
    dg = bpy.context.evaluated_depsgraph_get()
    mesh = bpy.data.meshes.new_from_object(obj.evaluated_get(dg))
    try:
        co = np.empty(3 * len(mesh.vertices))
        mesh.vertices.foreach_get("co", co)
    finally:
        bpy.data.meshes.remove(mesh)
    co = co.reshape(-1, 3)
    assert len(co) > 100
    return co


@pytest.mark.parametrize("primitive", ["pelvis_mid", "cranium", "l_biceps", "r_forefoot", "nose"])
def test_lone_metaball_surface_matches_the_models_skin(blender, primitive):
    from mathutils import Euler

    from metaball_mocap.scene import build
    from metaball_mocap.solver.kinematics import pose_transforms
    from metaball_mocap.solver.state import StateLayout

    bpy = blender
    model = build.load_model("SIMPLE")
    x = StateLayout(model).default_state()
    prim = next(p for p in pose_transforms(model, x)["primitives"] if p["name"] == primitive)
    half = np.asarray(prim["surface_radii"])
    assert np.allclose(build.lone_surface_radii(*build.metaball_sizes(half)), half)
    # a rotated, translated primitive (its world matrix); the tessellated mesh is in object
    # space, i.e. along the primitive's own axes
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = np.array(Euler((0.3, -0.7, 1.1)).to_matrix()), (0.4, -1.2, 0.9)
    res = float(half.min()) / 8
    obj = build.new_metaball_object("MocapLoneTest", half, M, resolution=res, render_resolution=res)
    assert np.allclose(np.array(obj.matrix_world), M, atol=1e-6)
    local = _extents(bpy, obj)
    measured = (local.max(axis=0) - local.min(axis=0)) / 2
    err = measured / half - 1
    print(primitive, half, measured, err)
    assert np.all(np.abs(err) < 0.05), (primitive, err)
    assert np.all(np.abs(local.mean(axis=0)) < 0.05 * half)


def _random_states(model, n, seed=0):
    from metaball_mocap.solver.state import StateLayout

    layout = StateLayout(model)
    rng = np.random.default_rng(seed)
    x0 = layout.default_state()
    out = []
    for _ in range(n):
        x = x0.copy()
        lo, hi = model.dof_lower[6:], model.dof_upper[6:]
        x[6:model.n_dof] = lo + (hi - lo) * rng.uniform(0.2, 0.8, len(lo))
        x[0:3] += rng.normal(0, 0.2, 3)
        x[3:6] = rng.uniform(-1.0, 1.0, 3)
        out.append(x)
    return out


@pytest.mark.parametrize("level", ["SIMPLE", "DETAILED"])
def test_keyframed_pose_puts_bone_heads_on_the_model_joints(blender, level):
    from metaball_mocap.scene import animation, build
    from metaball_mocap.solver.kinematics import pose_transforms
    from metaball_mocap.solver.state import StateLayout

    bpy = blender
    scene = bpy.context.scene
    model = build.load_model(level)
    body_state = StateLayout(model).default_state()
    body_state[StateLayout(model).slices["skeleton"]] *= 1.07       # a non-default skeleton
    arm = build.build_armature(model, body_state, level=model.level)
    objs = build.build_body(arm, model, body_state)
    assert len(objs) == model.n_primitives
    assert len(arm.data.bones) == len(model.articulations)
    states = _random_states(model, 4)
    for x in states:
        x[StateLayout(model).slices["skeleton"]] = body_state[StateLayout(model).slices["skeleton"]]
    frames = [5, 6, 7, 8]
    action = build.write_states(arm, model, frames, states)
    counts = animation.keyframe_counts(action, arm)
    assert len(counts) == 4 * len(model.articulations) + 3
    assert set(counts.values()) == {len(frames)}
    worst, worst_named = 0.0, 0.0
    for f, x in zip(frames, states, strict=True):
        scene.frame_set(f)
        pt = pose_transforms(model, x)
        for name, J in pt["joints"].items():
            head = np.array(arm.matrix_world @ arm.pose.bones[name].head)
            worst = max(worst, np.linalg.norm(head - J[:3, 3]))
        # named joints: bone heads, except "head" = the tail of bone "head"
        bone_to_art = {last: n for n, _f, last in model.articulations}
        for i, nj in enumerate(model.named_joint_names):
            bone = bone_to_art[int(model.arrays.named_bone[i])]
            which = "tail" if nj == "head" else "head"
            pos = np.array(arm.matrix_world @ getattr(arm.pose.bones[bone], which))
            worst_named = max(worst_named, np.linalg.norm(pos - pt["named_joints"][nj]))
        # metaballs follow their bones: object origin = primitive centre
        dg = bpy.context.evaluated_depsgraph_get()
        for obj, prim in zip(objs[:20], pt["primitives"][:20], strict=True):
            M = np.array(obj.evaluated_get(dg).matrix_world)
            assert np.allclose(M[:3, 3], prim["matrix"][:3, 3], atol=1e-4)
            assert np.allclose(M[:3, :3], prim["matrix"][:3, :3], atol=1e-4)
    print(level, "max head error (m)", worst, "named", worst_named)
    assert worst < 1e-4 and worst_named < 1e-4


def test_pose_round_trip_through_the_pose_bones(blender):
    from metaball_mocap.scene import build
    from metaball_mocap.solver.state import StateLayout

    model = build.load_model("SIMPLE")
    x0 = StateLayout(model).default_state()
    arm = build.build_armature(model, x0)
    worst = 0.0
    for x in _random_states(model, 3, seed=3):
        build.set_pose(arm, model, x)
        back = build.pose_to_state(arm, model, x0)      # started from the rest angles
        worst = max(worst, np.abs(back[:model.n_dof] - x[:model.n_dof]).max())
        assert np.array_equal(back[model.n_dof:], x0[model.n_dof:])
    print("pose round trip max |d angle| / |d m|", worst)
    assert worst < 1e-5


def test_a_bone_rotation_the_joint_cannot_make_is_projected(blender):
    """The elbow has one DoF: a hand-made rotation about another axis keeps its own part."""
    from mathutils import Quaternion

    from metaball_mocap.scene import build
    from metaball_mocap.solver.state import StateLayout

    model = build.load_model("SIMPLE")
    layout = StateLayout(model)
    x = layout.default_state()
    x[layout.index("l_elbow.rz")] = -0.8
    arm = build.build_armature(model, x)
    build.set_pose(arm, model, x)
    pb = arm.pose.bones["l_elbow"]
    pb.rotation_quaternion = Quaternion((1, 0, 0), 0.2) @ pb.rotation_quaternion   # off-axis nudge
    back = build.pose_to_state(arm, model, x)
    assert abs(back[layout.index("l_elbow.rz")] + 0.8) < 0.05
    assert np.allclose(back[:model.n_dof][np.arange(model.n_dof) != layout.index("l_elbow.rz")],
                       x[:model.n_dof][np.arange(model.n_dof) != layout.index("l_elbow.rz")], atol=1e-6)


def test_markers_replace_only_their_own(blender):
    from metaball_mocap.scene import build

    scene = blender.context.scene
    scene.timeline_markers.new("user marker", frame=7)
    build.set_markers(scene, [0, 1, 2, 3], ["tracked", "lost", "recovered", "lost"])
    assert sorted((m.name, m.frame) for m in scene.timeline_markers) == [
        ("lost 1", 2), ("lost 3", 4), ("recovered 2", 3), ("user marker", 7)]
    build.set_markers(scene, [0, 1], ["lost", "tracked"])
    assert sorted(m.name for m in scene.timeline_markers) == ["lost 0", "user marker"]


def test_operators_declare_undo(blender):
    """Every operator that changes data asks for an undo step (the undo itself is exercised in
    test_addon_undo.py); the modal run's Pause / Stop buttons only flip the running operator's
    flags and must not make undo steps of their own."""
    bpy = blender
    for idname in ("import_sequence", "create_body", "track", "fit", "build_skin", "retarget",
                   "retarget_fill", "export"):
        op = getattr(bpy.types, f"MOCAP_OT_{idname}")
        assert {"REGISTER", "UNDO"} <= set(op.bl_options), idname
    for idname in ("track_pause", "track_stop", "check_dependencies"):
        assert "UNDO" not in getattr(bpy.types, f"MOCAP_OT_{idname}").bl_options, idname
