"""`mocap.retarget`: bake the tracked motion onto another armature (Rigify metarig, Mixamo,
CMU/BVH naming, or an automatic / edited bone mapping); `mocap.retarget_fill` fills the
editable mapping list without baking.

The mapping list is ``Object.mocap_retarget_pairs`` (a CollectionProperty of
`MOCAP_PG_bone_pair` (source, target) on the *target* armature, active index
``Object.mocap_retarget_index``), shown with the UI list ``MOCAP_UL_bone_pairs``; the
sidebar's choices (target armature, mapping) are ``Scene.mocap_retarget``
(`MOCAP_PG_retarget`).  Every run writes the mapping it used into the list, so
mapping='CUSTOM' re-runs the edited list.  `draw_panel(layout, context)` draws the section.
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


def _is_armature(_self, obj):
    return obj.type == 'ARMATURE'


class MOCAP_PG_retarget(bpy.types.PropertyGroup):
    """Retarget settings of the sidebar (Scene.mocap_retarget)."""

    target: PointerProperty(type=bpy.types.Object, name="Target", poll=_is_armature,
                            description="Armature that mocap.retarget bakes the tracked motion onto")
    mapping: EnumProperty(name="Mapping", items=MAPPING_ITEMS, default="AUTO")


def _from_settings(self, context):
    settings = getattr(context.scene, "mocap_retarget", None)
    if settings is None:
        return
    if not self.target and settings.target is not None:
        self.target = settings.target.name


class MOCAP_OT_retarget(bpy.types.Operator):
    """Transfer the tracked motion onto another armature and bake it as keyframes (limbs point
    the same way as the tracked ones; root motion scaled by leg length)"""

    bl_idname = "mocap.retarget"
    bl_label = "Retarget"
    bl_options = {'REGISTER', 'UNDO'}

    target: StringProperty(name="Target", description="Name of the target armature object")
    mapping: EnumProperty(name="Mapping", items=MAPPING_ITEMS, default="AUTO")

    @classmethod
    def poll(cls, context):
        from .common import armature_of

        return armature_of(context.scene) is not None

    def invoke(self, context, event):
        _from_settings(self, context)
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
        _from_settings(self, context)
        return self.execute(context)

    def execute(self, context):
        try:
            _source, target, mapping = _mapping(context.scene, self.target, self.mapping)
        except MocapError as err:
            return fail(self, err)
        _store(target, mapping)
        self.report({'INFO'}, f"{len(mapping)} bone pairs")
        return {'FINISHED'}


def draw_panel(layout, context):
    """The sidebar's Retarget section (ui/panels.py: ``retarget.draw_panel(self.layout, context)``)."""
    from .common import armature_of

    settings = context.scene.mocap_retarget
    col = layout.column()
    col.prop(settings, "target")
    col.prop(settings, "mapping")
    target = settings.target
    ok = armature_of(context.scene) is not None and target is not None
    row = col.row(align=True)
    row.enabled = ok and settings.mapping != "CUSTOM"
    op = row.operator("mocap.retarget_fill", icon="BONE_DATA")
    if target is not None:
        op.target = target.name
    if settings.mapping != "CUSTOM":
        op.mapping = settings.mapping
    if target is not None:
        col.template_list("MOCAP_UL_bone_pairs", "", target, "mocap_retarget_pairs", target,
                          "mocap_retarget_index", rows=4)
    row = col.row()
    row.enabled = ok and (settings.mapping != "CUSTOM" or len(target.mocap_retarget_pairs) > 0)
    op = row.operator("mocap.retarget", icon="ARMATURE_DATA")
    if target is not None:
        op.target = target.name
    op.mapping = settings.mapping


classes = (
    MOCAP_PG_bone_pair,
    MOCAP_PG_retarget,
    MOCAP_UL_bone_pairs,
    MOCAP_OT_retarget,
    MOCAP_OT_retarget_fill,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Object.mocap_retarget_pairs = CollectionProperty(type=MOCAP_PG_bone_pair)
    bpy.types.Object.mocap_retarget_index = IntProperty(name="Active Pair", default=0, min=0)
    bpy.types.Scene.mocap_retarget = PointerProperty(type=MOCAP_PG_retarget)


def unregister():
    props = ((bpy.types.Scene, "mocap_retarget"), (bpy.types.Object, "mocap_retarget_index"),
             (bpy.types.Object, "mocap_retarget_pairs"))
    for owner, attr in props:
        if hasattr(owner, attr):
            delattr(owner, attr)
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
