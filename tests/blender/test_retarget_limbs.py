"""mocap.retarget: the tracked motion on a Rigify human metarig (A-pose arms, rolled bones,
disconnected shoulders) and on the skeleton of a real CMU BVH imported with Blender's BVH
importer (zero-length bones, different units): per frame, every mapped limb points the
same way as the source's within 5 degrees; root motion scaled by leg length."""

import numpy as np
import pytest

from metaball_mocap.synth.motions import CMU_BVH as BVH  # the bundled CMU 01_01

pytestmark = pytest.mark.blender

FRAMES = [1, 2, 3, 4, 5, 6, 7, 8]
TOL_DEG = 5.0


@pytest.fixture
def blender(blender):
    """The add-on registered; operators/retarget.py too until operators/__init__.py lists it."""
    from metaball_mocap.operators import retarget

    mine = not hasattr(blender.types, "MOCAP_OT_retarget")
    if mine:
        retarget.register()
    try:
        yield blender
    finally:
        if mine:
            retarget.unregister()


def _source(bpy):
    from metaball_mocap.scene import build
    from metaball_mocap.solver.state import StateLayout
    from metaball_mocap.synth import motions

    model = build.load_model("SIMPLE")
    x0 = StateLayout(model).default_state()
    states = motions.make_motion("walk", model, x0, [3 * i for i in range(len(FRAMES))]).states
    # a raised, bent arm too (not only hanging arms)
    states[2, model.dof_names.index("l_shoulder.rz") if "l_shoulder.rz" in model.dof_names else 20] += 0.6
    arm = build.build_armature(model, x0, level=model.level)
    build.write_states(arm, model, FRAMES, states)
    bpy.context.scene.frame_start, bpy.context.scene.frame_end = FRAMES[0], FRAMES[-1]
    return arm


def _metarig(bpy):
    import addon_utils

    addon_utils.enable("rigify", default_set=True)
    bpy.ops.object.armature_human_metarig_add()
    obj = bpy.context.object
    obj.location = (1.5, 0.3, 0.0)                    # somewhere else, rotated
    obj.rotation_euler = (0.0, 0.0, 0.4)
    return obj


def _cmu(bpy):
    before = set(bpy.data.objects)
    bpy.ops.import_anim.bvh(filepath=BVH, global_scale=0.056, update_scene_fps=False,
                            update_scene_duration=False)
    return next(o for o in bpy.data.objects if o not in before and o.type == 'ARMATURE')


def _mixamo(bpy):
    """A Mixamo-style rig as FBX imports bring it: "mixamorig:" names, Y-up bones in
    centimetres under an object rotated +90 degrees about X and scaled 0.01, A-pose arms,
    arbitrary rolls, end bones."""
    import math

    rng = np.random.default_rng(3)
    c, sn = math.cos(math.radians(40)), math.sin(math.radians(40))
    heads = {"Hips": (0, 100, 0), "Spine": (0, 110, 0), "Spine1": (0, 122, 0), "Spine2": (0, 135, 0),
             "Neck": (0, 150, 0), "Head": (0, 160, 0), "HeadTop_End": (0, 180, 0)}
    parents = {"Spine": "Hips", "Spine1": "Spine", "Spine2": "Spine1", "Neck": "Spine2", "Head": "Neck",
               "HeadTop_End": "Head"}
    for side, sx in (("Left", 1), ("Right", -1)):
        arm = np.array([18.0 * sx, 145.0, 0.0])
        fore = arm + [28 * c * sx, -28 * sn, 0]
        hand = fore + [25 * c * sx, -25 * sn, 0]
        heads.update({f"{side}Shoulder": (5 * sx, 145, 0), f"{side}Arm": tuple(arm),
                      f"{side}ForeArm": tuple(fore), f"{side}Hand": tuple(hand),
                      f"{side}HandIndex1": tuple(hand + [8 * c * sx, -8 * sn, 0]),
                      f"{side}UpLeg": (9 * sx, 95, 0), f"{side}Leg": (9 * sx, 52, 1),
                      f"{side}Foot": (9 * sx, 8, 0), f"{side}ToeBase": (9 * sx, 0, 12),
                      f"{side}Toe_End": (9 * sx, 0, 20)})
        parents.update({f"{side}Shoulder": "Spine2", f"{side}Arm": f"{side}Shoulder",
                        f"{side}ForeArm": f"{side}Arm", f"{side}Hand": f"{side}ForeArm",
                        f"{side}HandIndex1": f"{side}Hand", f"{side}UpLeg": "Hips",
                        f"{side}Leg": f"{side}UpLeg",
                        f"{side}Foot": f"{side}Leg", f"{side}ToeBase": f"{side}Foot",
                        f"{side}Toe_End": f"{side}ToeBase"})
    children = {}
    for b, p in parents.items():
        children.setdefault(p, []).append(b)
    data = bpy.data.armatures.new("MixamoRig")
    obj = bpy.data.objects.new("MixamoRig", data)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode='EDIT')
    for name, head in heads.items():
        eb = data.edit_bones.new(f"mixamorig:{name}")
        eb.head = head
        kids = children.get(name)
        if kids and name != "Hips":
            eb.tail = heads[kids[0]]
        else:
            eb.tail = np.array(head) + ([0, 10, 0] if name == "Hips" else [0, 0, 5])
        eb.roll = float(rng.uniform(-math.pi, math.pi))
    for name, p in parents.items():
        data.edit_bones[f"mixamorig:{name}"].parent = data.edit_bones[f"mixamorig:{p}"]
    bpy.ops.object.mode_set(mode='OBJECT')
    obj.rotation_euler = (math.pi / 2, 0.0, 0.0)
    obj.scale = (0.01, 0.01, 0.01)
    bpy.context.view_layer.update()
    return obj


def _errors(bpy, source, target, info):
    from metaball_mocap.scene import retarget

    limbs = retarget.limb_pairs(source, info["mapped"])
    src = retarget.limb_directions(source, [(s, se) for s, se, _t, _te in limbs], FRAMES)
    tgt = retarget.limb_directions(target, [(t, te) for _s, _se, t, te in limbs], FRAMES)
    ang = np.degrees(np.arccos(np.clip(np.sum(src * tgt, axis=2), -1.0, 1.0)))
    return {limbs[j][0]: float(ang[:, j].max()) for j in range(len(limbs))}


@pytest.mark.parametrize("case", ["RIGIFY", "CMU", "MIXAMO"])
def test_retarget_limb_directions(blender, case):
    from metaball_mocap.scene import export, retarget

    bpy = blender
    source = _source(bpy)
    target = {"RIGIFY": _metarig, "CMU": _cmu, "MIXAMO": _mixamo}[case](bpy)
    res = bpy.ops.mocap.retarget(target=target.name, mapping=case)
    assert res == {'FINISHED'}
    mapped = {p.source: p.target for p in target.mocap_retarget_pairs}
    assert len(mapped) == 19, mapped
    root = next(s for s in mapped if source.data.bones[s].parent is None)
    info = {"mapped": mapped}
    err = _errors(bpy, source, target, info)
    print(case, "max limb direction error (deg):", {k: round(v, 3) for k, v in err.items()})
    assert max(v for k, v in err.items() if k != root) < TOL_DEG, err
    # the target really moves (directions change over the frames)
    limbs = [(mapped["l_shoulder"], mapped["l_elbow"]), (mapped["r_hip"], mapped["r_knee"])]
    d = retarget.limb_directions(target, limbs, FRAMES)
    assert np.degrees(np.arccos(np.clip(np.sum(d[0] * d[2], axis=1), -1, 1))).min() > 10.0
    # the automatic mapping finds the same limbs by names and hierarchy
    auto = retarget.auto_mapping(source, target)
    limbs = {k: v for k, v in PRESET_LIMBS(case).items()}
    missing = {k: v for k, v in limbs.items() if auto.get(k, "").split(":")[-1] != v}
    print(case, "AUTO mapping:", auto, "differs from the preset at", missing)
    assert not missing
    # root motion scaled by leg length
    s_root, _ = export.joint_positions(source, FRAMES, [root])
    t_root, _ = export.joint_positions(target, FRAMES, [mapped[root]])
    ds = s_root[-1, 0] - s_root[0, 0]
    dt = t_root[-1, 0] - t_root[0, 0]
    def legs(arm, names):
        return (np.linalg.norm(arm.data.bones[names[0]].head_local - arm.data.bones[names[1]].head_local)
                + np.linalg.norm(arm.data.bones[names[1]].head_local - arm.data.bones[names[2]].head_local))

    ks = legs(source, ["l_hip", "l_knee", "l_ankle"])
    kt = legs(target, [mapped["l_hip"], mapped["l_knee"], mapped["l_ankle"]])
    kt *= target.matrix_world.to_scale()[0]
    assert np.linalg.norm(ds) > 0.05
    ratio = np.linalg.norm(dt) / np.linalg.norm(ds)
    print(case, "root travel ratio", ratio, "leg ratio", kt / ks)
    assert abs(ratio / (kt / ks) - 1.0) < 0.05


def PRESET_LIMBS(case):
    from metaball_mocap.scene import retarget

    limbs = ("spine1", "l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist", "l_hip",
             "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle", "neck", "head", "pelvis", "spine2",
             "l_clavicle", "r_clavicle")
    return {k: retarget.PRESETS[case][k] for k in limbs}


def test_custom_mapping_from_the_list_and_errors(blender):
    bpy = blender
    source = _source(bpy)
    target = _metarig(bpy)
    assert bpy.ops.mocap.retarget_fill(target=target.name, mapping="RIGIFY") == {'FINISHED'}
    pairs = target.mocap_retarget_pairs
    assert len(pairs) == 19
    # drop the right arm from the list: CUSTOM uses exactly the list
    for name in ("r_shoulder", "r_elbow", "r_wrist"):
        idx = next(i for i, p in enumerate(pairs) if p.source == name)
        pairs.remove(idx)
    assert bpy.ops.mocap.retarget(target=target.name, mapping="CUSTOM") == {'FINISHED'}
    assert len(target.mocap_retarget_pairs) == 16
    from metaball_mocap.scene import animation

    fc = {fc.data_path for fc in animation.fcurves_of(target.animation_data.action, target)}
    assert 'pose.bones["upper_arm.L"].rotation_quaternion' in fc
    with pytest.raises(RuntimeError, match="not an armature|no armature|not found"):
        bpy.ops.mocap.retarget(target="NoSuchObject", mapping="AUTO")
    del source


class _FakeLayout:
    """Stands in for UILayout (no UI in background mode): records what a panel draws."""

    def __init__(self, log):
        self.log = log
        self.enabled = True

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.log.append((name, args))
            return _FakeLayout(self.log)
        return call


def test_panel_section_draws(blender):
    from metaball_mocap.operators import retarget

    bpy = blender
    log = []
    _source(bpy)
    target = _metarig(bpy)
    bpy.context.scene.mocap_retarget.target = target
    retarget.draw_panel(_FakeLayout(log), bpy.context)
    assert ("template_list", ("MOCAP_UL_bone_pairs", "", target, "mocap_retarget_pairs", target,
                              "mocap_retarget_index")) in log
    assert bpy.ops.mocap.retarget(target=target.name) == {'FINISHED'}
    assert len(target.mocap_retarget_pairs) == 19
    retarget.draw_panel(_FakeLayout(log), bpy.context)
