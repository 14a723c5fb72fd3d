"""`mocap.retarget`: bake the tracked motion onto another armature (Rigify metarig, Mixamo,
CMU/BVH naming, or an automatic / edited bone mapping); `mocap.retarget_fill` fills the
editable mapping list without baking.

The mapping list is ``Object.mocap_retarget_pairs`` (a CollectionProperty of
`MOCAP_PG_bone_pair` (source, target) on the *target* armature, active index
``Object.mocap_retarget_index``), shown with the UI list ``MOCAP_UL_bone_pairs``; the scene
keeps the chosen target in ``Scene.mocap_retarget_target`` (armature objects only).  Every
run writes the mapping it used into the list, so mapping='CUSTOM' re-runs the edited list.
"""

import bpy
from bpy.props import CollectionProperty, EnumProperty, IntProperty, PointerProperty, StringProperty

from .common import MocapError, fail, require_armature

MAPPING_ITEMS = (
    ("AUTO", "Automatic", "Match bones by names (side + role) and hierarchy"),
    ("RIGIFY", "Rigify", "Rigify human metarig (spine, shoulder.L, upper_arm.L, thigh.L, ...)"),
    ("MIXAMO", "Mixamo", "Mixamo rigs (mixamorig:Hips, mixamorig:LeftArm, ...)"),
    ("CMU", "CMU / BVH", "CMU motion-capture BVH naming (Hips, LeftUpLeg, LeftArm, ...)"),
    ("CUSTOM", "Custom List", "The target armature's (edited) mapping list"),
)


class MOCAP_PG_bone_pair(bpy.types.PropertyGroup):
    source: StringProperty(name="Source", description="Bone of the Metaball Mocap armature")
    target: StringProperty(name="Target", description="Bone of the target armature")


class MOCAP_UL_bone_pairs(bpy.types.UIList):
    """Editable (source -> target) bone pairs of a retarget mapping."""

    bl_idname = "MOCAP_UL_bone_pairs"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.prop(item, "source", text="", emboss=False)
        if isinstance(data, bpy.types.Object) and data.type == 'ARMATURE':
            row.prop_search(item, "target", data.data, "bones", text="")
        else:
            row.prop(item, "target", text="")


def _target(name):
    obj = bpy.data.objects.get(name) if name else None
    if obj is None:
        raise MocapError(f"target armature {name!r} not found")
    if obj.type != 'ARMATURE':
        raise MocapError(f"target {name!r} is not an armature")
    return obj


def _store(target, mapping):
    pairs = target.mocap_retarget_pairs
    pairs.clear()
    for s, t in mapping.items():
        p = pairs.add()
        p.source, p.target = s, t
    target.mocap_retarget_index = 0


def _mapping(scene, target_name, mode):
    from ..scene import retarget

    source = require_armature(scene)
    target = _target(target_name)
    if target == source:
        raise MocapError("the target must be another armature than the Metaball Mocap armature")
    pairs = [(p.source, p.target) for p in target.mocap_retarget_pairs]
    if mode == "CUSTOM" and not pairs:
        raise MocapError(f"{target.name!r} has no mapping list yet: fill it (mocap.retarget_fill) first")
    return source, target, retarget.mapping_for(mode, source, target, pairs)


def _target_name(self, context):
    if not self.target:
        obj = getattr(context.scene, "mocap_retarget_target", None)
        if obj is not None:
            self.target = obj.name


class MOCAP_OT_retarget(bpy.types.Operator):
    """Transfer the tracked motion onto another armature and bake it as keyframes (limbs point
    the same way as the tracked ones; root motion scaled by leg length)"""

    bl_idname = "mocap.retarget"
    bl_label = "Retarget"
    bl_options = {'REGISTER', 'UNDO'}

    target: StringProperty(name="Target", description="Name of the target armature object")
    mapping: EnumProperty(name="Mapping", items=MAPPING_ITEMS, default="AUTO")

    def invoke(self, context, event):
        _target_name(self, context)
        return self.execute(context)

    def execute(self, context):
        from ..scene import retarget

        scene = context.scene
        try:
            source, target, mapping = _mapping(scene, self.target, self.mapping)
            if context.object is not None and context.object.mode != 'OBJECT':
                bpy.ops.object.mode_set(mode='OBJECT')
            _action, info = retarget.retarget(source, target, mapping, scene=scene)
        except MocapError as err:
            return fail(self, err)
        _store(target, mapping)
        self.report({'INFO'}, f"retargeted {len(info['frames'])} frames onto {target.name!r} "
                              f"({len(mapping)} bones, root motion x{info['scale']:.3f})")
        return {'FINISHED'}


class MOCAP_OT_retarget_fill(bpy.types.Operator):
    """Fill the target armature's editable bone mapping list (automatic or a preset)"""

    bl_idname = "mocap.retarget_fill"
    bl_label = "Fill Mapping"
    bl_options = {'REGISTER', 'UNDO'}

    target: StringProperty(name="Target", description="Name of the target armature object")
    mapping: EnumProperty(name="Mapping", items=MAPPING_ITEMS[:-1], default="AUTO")

    def invoke(self, context, event):
        _target_name(self, context)
        return self.execute(context)

    def execute(self, context):
        try:
            _source, target, mapping = _mapping(context.scene, self.target, self.mapping)
        except MocapError as err:
            return fail(self, err)
        _store(target, mapping)
        self.report({'INFO'}, f"{len(mapping)} bone pairs")
        return {'FINISHED'}


def _is_armature(_self, obj):
    return obj.type == 'ARMATURE'


classes = (
    MOCAP_PG_bone_pair,
    MOCAP_UL_bone_pairs,
    MOCAP_OT_retarget,
    MOCAP_OT_retarget_fill,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Object.mocap_retarget_pairs = CollectionProperty(type=MOCAP_PG_bone_pair)
    bpy.types.Object.mocap_retarget_index = IntProperty(name="Active Pair", default=0, min=0)
    bpy.types.Scene.mocap_retarget_target = PointerProperty(
        type=bpy.types.Object, name="Retarget Target", poll=_is_armature,
        description="Armature that mocap.retarget bakes the tracked motion onto")


def unregister():
    props = ((bpy.types.Scene, "mocap_retarget_target"), (bpy.types.Object, "mocap_retarget_index"),
             (bpy.types.Object, "mocap_retarget_pairs"))
    for owner, attr in props:
        if hasattr(owner, attr):
            delattr(owner, attr)
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
