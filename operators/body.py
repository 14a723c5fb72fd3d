"""`mocap.create_body`: the armature (one bone per articulation) and one ELLIPSOID metaball per
primitive, posed at the initialisation (init file, the sequence's init.json, or automatic)."""

import bpy
from bpy.props import EnumProperty, StringProperty

from .common import MocapError, fail


class LazyObservations:
    """Solver observations of sequence frames `indices`, computed (or loaded from the
    observation cache) when first indexed: pipeline.initial_state only needs them for the
    automatic initialisation."""

    def __init__(self, seq, indices):
        self.seq, self.indices, self._cache = seq, list(indices), {}

    def __len__(self):
        return len(self.indices)

    def _get(self, k):
        from .. import pipeline
        from ..capture import observations

        if k not in self._cache:
            frame = observations.frame_observations(self.seq, self.indices[k])
            self._cache[k] = pipeline.solver_observations(frame, self.seq.rig)
        return self._cache[k]

    def __getitem__(self, key):
        if isinstance(key, slice):
            return [self._get(k) for k in range(len(self))[key]]
        return self._get(range(len(self))[key])


AUTOMATIC_FRAMES = 6   # first frames the automatic initialisation looks at (front/back)


def initial_state(model, scene, init_file, warnings):
    """(state of `model`, sequence frame it belongs to, description) at the initialisation:
    `init_file` ("auto": automatic), else the sequence's init.json, else automatic from the
    first frames' points (pipeline.initial_state)."""
    import os

    import numpy as np

    from .. import pipeline
    from ..solver import body, fit
    from ..solver.state import StateLayout
    from .common import open_sequence

    directory = scene.mocap.sequence.directory
    init_path = bpy.path.abspath(init_file) if init_file and init_file != "auto" else ""
    if not directory:
        if init_path:
            raise MocapError("an init file needs the sequence's calibration: import the sequence first")
        return StateLayout(model).default_state(), 0, "rest pose (no sequence)"
    seq = open_sequence(directory)
    if init_path and not os.path.isfile(init_path):
        raise MocapError(f"init file not found: {init_path}")
    if not init_path and init_file != "auto" and seq.init_path and os.path.isfile(seq.init_path):
        init_path = seq.init_path
    tracking = body.default_body("tracking")
    obs = LazyObservations(seq, range(min(AUTOMATIC_FRAMES, seq.n_frames)))
    x, info = pipeline.initial_state(tracking, seq, obs, init_path, warnings)
    x = np.asarray(x, float)
    if model is not tracking:
        x = fit.transfer_state(tracking, model, x)
    frame = info.get("frame")
    frame = 0 if frame is None else int(frame)
    if info.get("method") == "file":
        how = f"file {os.path.basename(info.get('path', ''))}, frame {frame}"
    else:
        how = f"{info.get('method', 'automatic')} (frame {frame}'s points)"
    return x, frame, how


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
    init_file: StringProperty(name="Init File", subtype='FILE_PATH', default="",
                              description="Initial joints (JSON); empty: the sequence's init.json, else "
                                          "automatic; 'auto': automatic even with an init.json")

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
            x, frame, how = initial_state(model, scene, self.init_file, warnings)
            arm = build.build_armature(model, x, scene=scene, level=model.level)
            build.build_body(arm, model, x, scene=scene)
            build.set_pose(arm, model, x)
            arm["mocap_init_state"] = [float(v) for v in x]
            arm["mocap_init_frame"] = frame
            if scene.mocap.sequence.directory:
                scene.frame_set(build.scene_frame(frame))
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


# registered in order, unregistered in reverse
register, unregister = bpy.utils.register_classes_factory(classes)
