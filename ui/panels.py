"""The "Mocap" sidebar tab of the 3-D viewport, in workflow order: Sequence, Body, Track,
Fit, Skin (a later issue), Export.  Buttons are disabled until their inputs exist."""

import bpy


def _armature(context):
    from ..operators.common import armature_of

    return armature_of(context.scene)


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Mocap"


class MOCAP_PT_main(_Panel, bpy.types.Panel):
    bl_label = "Metaball Mocap"
    bl_idname = "MOCAP_PT_main"

    def draw(self, context):
        layout = self.layout
        layout.operator("mocap.check_dependencies", icon="CHECKMARK")


class MOCAP_PT_sequence(_Panel, bpy.types.Panel):
    bl_label = "1. Sequence"
    bl_idname = "MOCAP_PT_sequence"
    bl_parent_id = "MOCAP_PT_main"

    def draw(self, context):
        s = context.scene.mocap.sequence
        layout = self.layout
        layout.prop(s, "directory")
        row = layout.row()
        row.enabled = bool(s.directory)
        op = row.operator("mocap.import_sequence", icon="IMPORT")
        op.directory = s.directory
        if s.loaded:
            layout.label(text=f"{s.n_frames} frames, {s.n_cameras} cameras, {s.fps:g} fps "
                              f"(scene frames 1..{s.n_frames})")


class MOCAP_PT_body(_Panel, bpy.types.Panel):
    bl_label = "2. Body"
    bl_idname = "MOCAP_PT_body"
    bl_parent_id = "MOCAP_PT_main"

    def draw(self, context):
        b = context.scene.mocap.body
        layout = self.layout
        layout.prop(b, "model")
        layout.prop(b, "init_file")
        row = layout.row()
        row.enabled = context.scene.mocap.sequence.loaded or not b.init_file
        op = row.operator("mocap.create_body", icon="OUTLINER_OB_META")
        op.model, op.init_file = b.model, b.init_file
        if _armature(context) is not None and b.init_method:
            layout.label(text=f"{b.level} model, initialised: {b.init_method}")


class MOCAP_PT_track(_Panel, bpy.types.Panel):
    bl_label = "3. Track"
    bl_idname = "MOCAP_PT_track"
    bl_parent_id = "MOCAP_PT_main"

    def draw(self, context):
        from ..operators.track import is_running

        scene = context.scene
        settings = scene.mocap.track
        col = self.layout.column()
        col.prop(settings, "stereo_weight")
        col.prop(settings, "silhouette_weight")
        running = is_running()
        if running:
            row = col.row(align=True)
            row.operator("mocap.track_pause", text="Resume" if settings.paused else "Pause",
                         icon="PLAY" if settings.paused else "PAUSE")
            row.operator("mocap.track_stop", icon="CANCEL")
            col.label(text=settings.progress_text)
            if settings.paused:
                col.label(text="Rotate bones to correct the pose, then Resume", icon="INFO")
        else:
            row = col.row()
            row.enabled = scene.mocap.sequence.loaded and _armature(context) is not None
            row.operator_context = 'INVOKE_DEFAULT'
            op = row.operator("mocap.track", icon="TRACKING")
            op.frame_start, op.frame_end = scene.frame_start, scene.frame_end
        n = settings.frames_tracked + settings.frames_recovered + settings.frames_lost
        if n:
            box = col.box()
            box.label(text=f"{n} frames: {settings.frames_tracked} tracked, "
                           f"{settings.frames_recovered} recovered, {settings.frames_lost} lost")
            box.label(text=f"last residual {1000 * settings.last_residual:.1f} mm")
            if settings.frames_recovered or settings.frames_lost:
                box.label(text="lost / recovered frames are timeline markers", icon="MARKER")


class MOCAP_PT_fit(_Panel, bpy.types.Panel):
    bl_label = "4. Fit"
    bl_idname = "MOCAP_PT_fit"
    bl_parent_id = "MOCAP_PT_main"

    def draw(self, context):
        from ..scene import build

        settings = context.scene.mocap.fit
        col = self.layout.column()
        col.prop(settings, "iterations")
        col.prop(settings, "smoothness")
        col.prop(settings, "points_per_frame")
        row = col.row()
        row.enabled = build.stored_states(_armature(context)) is not None
        row.operator("mocap.fit", icon="MOD_ARMATURE")
        if settings.fitted:
            col.label(text=f"{settings.status}: cost {settings.initial_cost:.4g} -> {settings.cost:.4g}")


class MOCAP_PT_skin(_Panel, bpy.types.Panel):
    bl_label = "5. Skin"
    bl_idname = "MOCAP_PT_skin"
    bl_parent_id = "MOCAP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        from ..operators import skin

        skin.draw_panel(self.layout, context)


class MOCAP_PT_retarget(_Panel, bpy.types.Panel):
    bl_label = "6. Retarget"
    bl_idname = "MOCAP_PT_retarget"
    bl_parent_id = "MOCAP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        from ..operators import retarget

        retarget.draw_panel(self.layout, context)


class MOCAP_PT_export(_Panel, bpy.types.Panel):
    bl_label = "7. Export"
    bl_idname = "MOCAP_PT_export"
    bl_parent_id = "MOCAP_PT_main"

    def draw(self, context):
        settings = context.scene.mocap.export
        col = self.layout.column()
        col.prop(settings, "format")
        col.prop(settings, "filepath")
        arm = _armature(context)
        row = col.row()
        row.enabled = bool(arm and arm.animation_data and arm.animation_data.action)
        op = row.operator("mocap.export", icon="EXPORT")
        op.filepath, op.format = settings.filepath, settings.format


classes = (
    MOCAP_PT_main,
    MOCAP_PT_sequence,
    MOCAP_PT_body,
    MOCAP_PT_track,
    MOCAP_PT_fit,
    MOCAP_PT_skin,
    MOCAP_PT_retarget,
    MOCAP_PT_export,
)


# registered in order, unregistered in reverse
register, unregister = bpy.utils.register_classes_factory(classes)
