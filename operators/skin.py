"""`mocap.build_skin`: the body's skin f = 0.5 as a skinned mesh (UVs, vertex groups from each
bone's share of the field, Armature modifier) that follows the armature's animation."""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty

from .common import MocapError, fail, require_armature

BIND_ITEMS = (
    ("MOTION", "Tracked Motion", "Model the skin at the median pose of the tracked frames "
     "(skinning is most accurate over the motion); the rest pose without tracked frames"),
    ("REST", "Rest Pose", "Model the skin at the armature's rest (T) pose"),
)


FIT_DOC = ("Refine weights and rest positions so the skinned mesh lands on the model's skin at "
           "tracked frames (with the Tracked Motion bind pose)")


class _SkinSettings:
    """The skin's settings, shared by the sidebar's property group and the operator."""

    resolution: FloatProperty(
        name="Resolution", default=0.01, min=0.0, soft_max=0.05, subtype='DISTANCE', unit='LENGTH',
        description="Marching-cubes grid step; a mesh with more than Max Faces is decimated to Max Faces. "
                    "0 = no decimation, the grid step is chosen for Max Faces")
    max_faces: IntProperty(name="Max Faces", default=20000, min=100, soft_max=200000,
                           description="Upper bound on the skin's triangle count")
    bind_pose: EnumProperty(name="Bind Pose", default="MOTION", items=BIND_ITEMS)
    fit_motion: BoolProperty(name="Fit to Motion", default=True, description=FIT_DOC)


class MOCAP_PG_skin(_SkinSettings, bpy.types.PropertyGroup):
    """Skin settings of the sidebar (Scene.mocap_skin); the operator's defaults."""


class MOCAP_OT_build_skin(_SkinSettings, bpy.types.Operator):
    """Polygonise the body model's skin at the rest pose into a mesh skinned to the armature"""

    bl_idname = "mocap.build_skin"
    bl_label = "Build Skin"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        from .common import armature_of

        return armature_of(context.scene) is not None

    def invoke(self, context, event):
        settings = getattr(context.scene, "mocap_skin", None)
        if settings is not None:
            self.resolution, self.max_faces = settings.resolution, settings.max_faces
            self.bind_pose, self.fit_motion = settings.bind_pose, settings.fit_motion
        return self.execute(context)

    def execute(self, context):
        from ..scene import skin

        scene = context.scene
        try:
            arm = require_armature(scene)
            if context.object is not None and context.object.mode != 'OBJECT':
                bpy.ops.object.mode_set(mode='OBJECT')
            obj = skin.build_skin(arm, resolution=self.resolution, max_faces=self.max_faces, scene=scene,
                                   bind=self.bind_pose, fit=self.fit_motion)
        except MocapError as err:
            return fail(self, err)
        info = obj["mocap_skin_info"]
        self.report({'INFO'}, f"skin: {int(info['faces'])} faces, {int(info['vertices'])} vertices "
                              f"(grid {1000 * info['step']:.1f} mm)")
        return {'FINISHED'}


def draw_panel(layout, context):
    """The sidebar's Skin section (for ui/panels.py: ``skin.draw_panel(self.layout, context)``)."""
    from ..scene import skin
    from .common import armature_of

    settings = context.scene.mocap_skin
    col = layout.column()
    col.prop(settings, "resolution")
    col.prop(settings, "max_faces")
    col.prop(settings, "bind_pose")
    col.prop(settings, "fit_motion")
    row = col.row()
    row.enabled = armature_of(context.scene) is not None
    row.operator("mocap.build_skin", icon="MOD_SKIN")
    obj = skin.skin_of(context.scene)
    if obj is not None and "mocap_skin_info" in obj:
        info = obj["mocap_skin_info"]
        col.label(text=f"{obj.name}: {int(info['faces'])} faces, {int(info['vertices'])} vertices")


classes = (
    MOCAP_PG_skin,
    MOCAP_OT_build_skin,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.mocap_skin = bpy.props.PointerProperty(type=MOCAP_PG_skin)


def unregister():
    if hasattr(bpy.types.Scene, "mocap_skin"):
        del bpy.types.Scene.mocap_skin
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
