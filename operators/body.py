"""`mocap.create_body`: the armature (one bone per articulation) and one ELLIPSOID metaball per
primitive, posed at the initialisation (init file, the sequence's init.json, or automatic)."""

import bpy
from bpy.props import EnumProperty, StringProperty

from .common import MocapError, fail


def initial_state(model, scene, init_file, warnings):
    """(state of `model`, description) at the initialisation."""
    import os

    import numpy as np

    from .. import pipeline
    from ..capture import observations
    from ..solver import body, fit
    from ..solver.state import StateLayout
    from .common import open_sequence

    directory = scene.mocap.sequence.directory
    init_path = bpy.path.abspath(init_file) if init_file else ""
    if not directory:
        if init_path:
            raise MocapError("an init file needs the sequence's calibration: import the sequence first")
        return StateLayout(model).default_state(), "rest pose (no sequence)"
    seq = open_sequence(directory)
    if init_path and not os.path.isfile(init_path):
        raise MocapError(f"init file not found: {init_path}")
    if not init_path and seq.init_path and os.path.isfile(seq.init_path):
        init_path = seq.init_path
    tracking = body.default_body("tracking")
    obs = pipeline.solver_observations(observations.frame_observations(seq, 0))
    x, info = pipeline.initial_state(tracking, seq, obs, init_path, warnings)
    x = np.asarray(x, float)
    if model is not tracking:
        x = fit.transfer_state(tracking, model, x)
    where = info.get("path", "") if info.get("method") == "file" else "frame 0's points"
    return x, f"{info.get('method', 'automatic')} ({os.path.basename(where) or where})"


class MOCAP_OT_create_body(bpy.types.Operator):
    """Create the armature and the metaball body of the chosen model, posed at the
    initialisation (init file, else the sequence's init.json, else automatic from frame 0)"""

    bl_idname = "mocap.create_body"
    bl_label = "Create Body"
    bl_options = {'REGISTER', 'UNDO'}

    model: EnumProperty(
        name="Model", default="SIMPLE",
        items=(("SIMPLE", "Simple", "The 54-primitive tracking model"),
               ("DETAILED", "Detailed", "The ~230-primitive shape model")))
    init_file: StringProperty(name="Init File", subtype='FILE_PATH', default="")

    def invoke(self, context, event):
        settings = context.scene.mocap.body
        self.model, self.init_file = settings.model, settings.init_file
        return self.execute(context)

    def execute(self, context):
        from ..scene import build

        scene = context.scene
        warnings = []
        try:
            model = build.load_model(self.model)
            x, how = initial_state(model, scene, self.init_file, warnings)
            arm = build.build_armature(model, x, scene=scene, level=model.level)
            build.build_body(arm, model, x, scene=scene)
            build.set_pose(arm, model, x)
            arm["mocap_init_state"] = [float(v) for v in x]
            build.set_markers(scene, [], [])
        except MocapError as err:
            return fail(self, err)
        b = scene.mocap.body
        b.model, b.init_file, b.level, b.init_method = self.model, self.init_file, model.level, how
        t = scene.mocap.track
        t.frames_tracked = t.frames_recovered = t.frames_lost = 0
        t.last_residual = 0.0
        scene.mocap.fit.fitted = False
        scene.mocap.fit.status = ""
        for w in warnings:
            self.report({'WARNING'}, w)
        self.report({'INFO'}, f"{model.name}: {len(model.articulations)} bones, "
                              f"{model.n_primitives} metaballs, initialised from {how}")
        return {'FINISHED'}


classes = (
    MOCAP_OT_create_body,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
