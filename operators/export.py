"""`mocap.export`: the armature's animation to glTF / FBX / BVH through scene.export (clean
rest pose = the armature's rest, each format's axis conventions: glTF and FBX Y up, BVH Y up
and -Z forward in world coordinates)."""

import os

import bpy
from bpy.props import EnumProperty, StringProperty

from .common import MocapError, fail, require_armature, window_context

EXTENSIONS = {"GLTF": (".glb", ".gltf"), "FBX": (".fbx",), "BVH": (".bvh",)}


class MOCAP_OT_export(bpy.types.Operator):
    """Export the tracked motion (armature + keyframes) as glTF, FBX or BVH"""

    bl_idname = "mocap.export"
    bl_label = "Export"
    bl_options = {'REGISTER', 'UNDO'}

    filepath: StringProperty(name="File", subtype='FILE_PATH', default="")
    format: EnumProperty(name="Format", default="GLTF",
                         items=(("GLTF", "glTF (.glb)", ""), ("FBX", "FBX", ""), ("BVH", "BVH", "")))

    @classmethod
    def poll(cls, context):
        from .common import armature_of

        arm = armature_of(context.scene)
        return arm is not None and arm.animation_data is not None and arm.animation_data.action is not None

    def invoke(self, context, event):
        settings = context.scene.mocap.export
        if not self.filepath:
            self.filepath, self.format = settings.filepath, settings.format
        return self.execute(context)

    def execute(self, context):
        from ..scene import export

        scene = context.scene
        try:
            arm = require_armature(scene)
            if arm.animation_data is None or arm.animation_data.action is None:
                raise MocapError("nothing to export: run Track (mocap.track) first")
            if not self.filepath:
                raise MocapError("no export file given")
            path = bpy.path.abspath(self.filepath)
            root, ext = os.path.splitext(path)
            if ext.lower() not in EXTENSIONS[self.format]:
                path = root + EXTENSIONS[self.format][0] if ext.lower() in export.FORMATS else \
                    path + EXTENSIONS[self.format][0]
            folder = os.path.dirname(path)
            if folder and not os.path.isdir(folder):
                raise MocapError(f"export folder not found: {folder}")
            from ..scene import skin as scene_skin

            body = scene_skin.skin_of(scene)           # the skinned mesh, when built (BVH ignores it)
            with window_context(context):
                export.export_animation(path, arm, (body,) if body is not None else (), scene=scene)
        except MocapError as err:
            return fail(self, err)
        settings = scene.mocap.export
        settings.filepath, settings.format = self.filepath, self.format
        self.report({'INFO'}, f"exported {path}")
        return {'FINISHED'}


classes = (
    MOCAP_OT_export,
)


# registered in order, unregistered in reverse
register, unregister = bpy.utils.register_classes_factory(classes)
