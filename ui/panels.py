"""The "Mocap" sidebar tab of the 3-D viewport, in workflow order."""

import bpy


class MOCAP_PT_main(bpy.types.Panel):
    bl_label = "Metaball Mocap"
    bl_idname = "MOCAP_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Mocap"

    def draw(self, context):
        layout = self.layout
        layout.operator("mocap.check_dependencies", icon="CHECKMARK")


class MOCAP_PT_sequence(bpy.types.Panel):
    bl_label = "Sequence"
    bl_idname = "MOCAP_PT_sequence"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Mocap"
    bl_parent_id = "MOCAP_PT_main"

    def draw(self, context):
        self.layout.prop(context.scene.mocap.sequence, "directory")


class MOCAP_PT_track(bpy.types.Panel):
    bl_label = "Track"
    bl_idname = "MOCAP_PT_track"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Mocap"
    bl_parent_id = "MOCAP_PT_main"

    def draw(self, context):
        settings = context.scene.mocap.track
        col = self.layout.column()
        col.prop(settings, "stereo_weight")
        col.prop(settings, "silhouette_weight")


classes = (
    MOCAP_PT_main,
    MOCAP_PT_sequence,
    MOCAP_PT_track,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
