"""`mocap.build_skin`: the body's skin f = 0.5 as a skinned mesh (UVs, vertex groups from each
bone's share of the field, Armature modifier) that follows the armature's animation."""

import bpy
from bpy.props import EnumProperty, FloatProperty, IntProperty

from .common import MocapError, fail, require_armature


class MOCAP_OT_build_skin(bpy.types.Operator):
    """Polygonise the body model's skin at the rest pose into a mesh skinned to the armature"""

    bl_idname = "mocap.build_skin"
    bl_label = "Build Skin"
    bl_options = {'REGISTER', 'UNDO'}

    resolution: FloatProperty(
        name="Resolution", default=0.01, min=0.0, soft_max=0.05, subtype='DISTANCE', unit='LENGTH',
        description="Marching-cubes grid step; a mesh with more than Max Faces is decimated to Max Faces. "
                    "0 = no decimation, the grid step is chosen for Max Faces")
    max_faces: IntProperty(name="Max Faces", default=20000, min=100, soft_max=200000,
                           description="Upper bound on the skin's triangle count")
    bind_pose: EnumProperty(
        name="Bind Pose", default="MOTION",
        items=(("MOTION", "Tracked Motion", "Model the skin at the median pose of the tracked frames "
                "(skinning is most accurate over the motion); the rest pose without tracked frames"),
               ("REST", "Rest Pose", "Model the skin at the armature's rest (T) pose")))

    @classmethod
    def poll(cls, context):
        from .common import armature_of

        return armature_of(context.scene) is not None

    def execute(self, context):
        from ..scene import skin

        scene = context.scene
        try:
            arm = require_armature(scene)
            if context.object is not None and context.object.mode != 'OBJECT':
                bpy.ops.object.mode_set(mode='OBJECT')
            obj = skin.build_skin(arm, resolution=self.resolution, max_faces=self.max_faces, scene=scene,
                                   bind=self.bind_pose)
        except MocapError as err:
            return fail(self, err)
        info = obj["mocap_skin_info"]
        self.report({'INFO'}, f"skin: {int(info['faces'])} faces, {int(info['vertices'])} vertices "
                              f"(grid {1000 * info['step']:.1f} mm)")
        return {'FINISHED'}


classes = (
    MOCAP_OT_build_skin,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
