"""`mocap.fit`: the global fit (solver.fit, §3.1 "Fitting") over the tracked frames.

Uses the states `mocap.track` stored on the armature; the DETAILED (shape) model is fitted
(skeleton + shape parameters shared, poses per frame); then the armature is rebuilt with the
fitted bone lengths, the body switches to the DETAILED model's metaballs with the fitted
sizes, and every keyframe is rewritten from the fitted states.
"""

import bpy

from .common import MocapError, fail, require_armature


class MOCAP_OT_fit(bpy.types.Operator):
    """Fit the body (bone lengths, metaball sizes) and the poses to all tracked frames at once"""

    bl_idname = "mocap.fit"
    bl_label = "Fit Body"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        from ..scene import build
        from .common import armature_of

        return build.stored_states(armature_of(context.scene)) is not None

    def execute(self, context):
        import numpy as np

        from .. import pipeline
        from ..capture import observations
        from ..scene import build
        from ..solver import body, fit
        from .common import open_sequence

        scene = context.scene
        settings = scene.mocap.fit
        try:
            arm = require_armature(scene)
            stored = build.stored_states(arm)
            if stored is None:
                raise MocapError("no tracked frames: run Track (mocap.track) first")
            level, indices, S, status = stored
            distances = build.stored_distances(arm)
            ratios = build.stored_ratios(arm)
            held = build.stored_held(arm)  # the limbs no observation saw take no silhouette rays
            seq = open_sequence(scene.mocap.sequence.directory)
            source = body.default_body(level)
            shape = body.default_body("shape")
            states = [x if source is shape else fit.transfer_state(source, shape, x) for x in S]
            frame_obs = (observations.frame_observations(seq, i) for i in indices)
            obs = pipeline.fit_observations((pipeline.solver_observations(f, seq.rig) for f in frame_obs),
                                            settings.points_per_frame, source, S)
            wm = context.window_manager
            wm.progress_begin(0.0, 1.0)
            try:
                # as ./mocap track fits (body prior, pose anchor, informative frames)
                options = pipeline.fit_options(pipeline.Options(fit_iterations=settings.iterations,
                                                                smoothness=settings.smoothness), len(indices))
                result = fit.fit_sequence(shape, obs, states, options,
                                          progress=lambda f, msg="": wm.progress_update(f), unseen=held)
            finally:
                wm.progress_end()
            fitted = [np.asarray(x, float) for x in result.states]
            arm = build.build_armature(shape, fitted[0], scene=scene, name=arm.name, level="shape")
            build.build_body(arm, shape, fitted[0], scene=scene)
            build.write_states(arm, shape, [build.scene_frame(i) for i in indices], fitted)
            build.store_states(arm, shape, indices, fitted, level="shape", statuses=status,
                               distances=distances, ratios=ratios, held=held)
            arm["mocap_init_state"] = fitted[0].tolist()
            build.set_markers(scene, indices, [build.STATUS_NAMES.get(c, "lost") for c in status])
            scene.frame_set(build.scene_frame(indices[0]))
        except MocapError as err:
            return fail(self, err)
        settings.fitted = True
        settings.status = result.status.name
        settings.cost, settings.initial_cost = float(result.cost), float(result.initial_cost)
        scene.mocap.body.model, scene.mocap.body.level = "DETAILED", "shape"
        self.report({'INFO'}, f"fitted {len(indices)} frames: cost {result.initial_cost:.4g} -> "
                              f"{result.cost:.4g} ({result.status.name}, {result.iterations} iterations)")
        return {'FINISHED'}


classes = (
    MOCAP_OT_fit,
)


# registered in order, unregistered in reverse
register, unregister = bpy.utils.register_classes_factory(classes)
