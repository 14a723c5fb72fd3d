"""`mocap.track`: frame-by-frame tracking with solver.track.Tracker (§3.1, §3.5).

Headless (`bpy.app.background`, or `EXEC_DEFAULT`) it runs synchronously.  From the UI
(`invoke`) it is modal: a window-manager timer tracks one frame per tick, with progress
(`wm.progress_*` + status text) and the armature following; Esc stops (the frames tracked so
far are kept and keyed), P or the panel's Pause button pauses: rotate bones to correct the
pose of the last tracked frame, then resume (P / Resume) and tracking restarts from the
corrected pose (read back with scene.build.pose_to_state; the paper's interactive correction).

Frames: `frame_start` / `frame_end` are scene frames (inclusive; -1 = the scene's range),
scene frame f = sequence frame f - 1.  At the end every bone's rotation and the root's
location are keyed in bulk, the per-frame full states are stored on the armature (ID
properties, see scene.build.store_states) for mocap.fit, and lost / recovered frames become
timeline markers "lost 12" / "recovered 12" (sequence index).
"""

import bpy
from bpy.props import IntProperty

from .common import MocapError, fail, require_armature

#: the running modal track operator's TrackRun (None when idle); not saved with the file
ACTIVE = []


def is_running():
    return bool(ACTIVE)


class TrackRun:
    """One tracking run over a frame range (shared by execute and modal)."""

    def __init__(self, context, frame_start, frame_end):
        import numpy as np

        from ..scene import build
        from ..solver import body, fit, track
        from ..solver.problem import Options
        from .common import open_sequence

        scene = context.scene
        self.scene = scene
        self.arm = require_armature(scene)
        self.model, _body_state = build.armature_model(self.arm)
        self.seq = open_sequence(scene.mocap.sequence.directory)
        start = scene.frame_start if frame_start < 0 else frame_start
        end = scene.frame_end if frame_end < 0 else frame_end
        a, b = build.sequence_index(start), build.sequence_index(end)
        if not 0 <= a <= b < self.seq.n_frames:
            last = build.scene_frame(self.seq.n_frames - 1)
            raise MocapError(f"frames {start}..{end} are outside the sequence {self.seq.path} "
                             f"(scene frames {build.scene_frame(0)}..{last})")
        self.indices = list(range(a, b + 1))
        self.tracking = body.default_body("tracking")
        # frames of an earlier run (tracking level) outside this range are kept; the run starts
        # from the previous frame's tracked state when there is one, else the initialisation
        self.kept = {}
        stored = build.stored_states(self.arm)
        if stored is not None and stored[0] == "tracking":
            _level, indices, S, status = stored
            distances = build.stored_distances(self.arm)
            self.kept = {i: (x, c, d) for i, x, c, d in zip(indices, S, status, distances, strict=True)
                         if i not in self.indices}
        # without an earlier run to continue, start at the initialised frame (create_body's)
        # when it is in the range: forwards to the end, then backwards from it to the start
        self.switch = len(self.indices)
        if a - 1 in self.kept:
            init = self.kept[a - 1][0].copy()
        else:
            init = np.array(self.arm.get("mocap_init_state", self.arm["mocap_body_state"]), float)
            if self.model is not self.tracking:
                init = fit.transfer_state(self.model, self.tracking, init)
            f = int(self.arm.get("mocap_init_frame", a))
            if a < f <= b:
                self.indices = list(range(f, b + 1)) + list(range(f - 1, a - 1, -1))
                self.switch = b + 1 - f
        settings = scene.mocap.track
        options = track.TrackOptions(solver=Options(lambda_points=settings.stereo_weight,
                                                    lambda_rays=settings.silhouette_weight))
        self.tracker = track.Tracker(self.tracking, init, options)
        # continue an earlier run: its last good frames before this range are the history
        # the constant-velocity prediction (§3.5) needs
        history = []
        for i in range(a - 1, a - 1 - options.history, -1):
            if i not in self.kept or build.STATUS_NAMES.get(self.kept[i][1]) == "lost":
                break
            history.insert(0, np.array(self.kept[i][0], float))
        if history:
            self.tracker.history = history
        self.results = []
        # the pose bones must not be driven by an old action while tracking / correcting (it
        # is put back if nothing gets tracked, e.g. Esc at once)
        self.old_action = None
        if self.arm.animation_data is not None:
            self.old_action = self.arm.animation_data.action
            self.arm.animation_data.action = None
            if self.old_action is not None:
                self.old_action.use_fake_user = True     # kept (e.g. in a save) while detached

    @property
    def done(self):
        return len(self.results) >= len(self.indices)

    def step(self):
        """Track the next frame; returns its FrameTrack."""
        from .. import pipeline
        from ..capture import observations

        k = len(self.results)
        if k == self.switch:         # backwards from the initialised frame
            self.tracker.reset(self.results[0].state)
        i = self.indices[k]
        obs = pipeline.solver_observations(observations.frame_observations(self.seq, i))
        result = self.tracker.step(i, obs)
        self.results.append(result)
        self._status()
        return result

    def armature_state(self, x):
        from ..solver import fit

        return x if self.model is self.tracking else fit.transfer_state(self.tracking, self.model, x)

    def show_last(self):
        """Scene at the last tracked frame, armature posed there (viewport feedback)."""
        from ..scene import build

        if not self.results:
            return
        r = self.results[-1]
        self.scene.frame_set(build.scene_frame(r.index))
        build.set_pose(self.arm, self.model, self.armature_state(r.state))

    def correct_last(self):
        """Read the hand-corrected pose of the last tracked frame and restart from it."""
        from ..scene import build
        from ..solver import fit

        if not self.results:
            return
        r = self.results[-1]
        x = build.pose_to_state(self.arm, self.model, self.armature_state(r.state))
        if self.model is not self.tracking:
            x = fit.transfer_state(self.model, self.tracking, x)
        r.state = x
        self.tracker.reset(x)

    def _merged(self):
        """(indices, states, statuses, distances) of the kept frames and this run's, in order."""
        from ..scene import build

        rows = {i: (x, build.STATUS_NAMES.get(c, "lost"), d) for i, (x, c, d) in self.kept.items()}
        rows.update({r.index: (r.state, r.status, r.distance) for r in self.results})
        indices = sorted(rows)
        return (indices, [rows[i][0] for i in indices], [rows[i][1] for i in indices],
                [rows[i][2] for i in indices])

    def _status(self):
        import math

        s = self.scene.mocap.track
        _indices, _states, statuses, _distances = self._merged()
        s.frames_tracked = statuses.count("tracked")
        s.frames_recovered = statuses.count("recovered")
        s.frames_lost = statuses.count("lost")
        d = self.results[-1].distance
        s.last_residual = d if math.isfinite(d) else -1.0
        s.progress_text = f"frame {self.results[-1].index} ({len(self.results)}/{len(self.indices)})"

    def finish(self):
        """Key the tracked frames (with those kept from earlier runs), store the states, set
        the markers; returns a summary."""
        from ..scene import build

        if self.old_action is not None:
            self.old_action.use_fake_user = False
        if not self.results:
            if self.old_action is not None:
                from ..scene import animation

                animation.assign_action(self.arm, self.old_action)
            return "no frame tracked"
        indices, states, statuses, distances = self._merged()
        frames = [build.scene_frame(i) for i in indices]
        build.write_states(self.arm, self.model, frames, [self.armature_state(x) for x in states])
        build.store_states(self.arm, self.tracking, indices, states, level="tracking", statuses=statuses,
                           distances=distances)
        build.set_markers(self.scene, indices, statuses)
        self.scene.frame_set(build.scene_frame(indices[0]))
        s = self.scene.mocap.track
        return (f"{len(self.results)} frames tracked ({len(indices)} in all: {s.frames_tracked} tracked, "
                f"{s.frames_recovered} recovered, {s.frames_lost} lost)")


def _poll(context):
    from .common import armature_of

    return bool(context.scene.mocap.sequence.directory) and armature_of(context.scene) is not None


class MOCAP_OT_track(bpy.types.Operator):
    """Track the body through the frame range (Esc stops, P pauses to correct the pose by hand)"""

    bl_idname = "mocap.track"
    bl_label = "Track"
    bl_options = {'REGISTER', 'UNDO'}

    frame_start: IntProperty(name="Start", default=-1, min=-1,
                             description="First scene frame to track (-1: the scene's start)")
    frame_end: IntProperty(name="End", default=-1, min=-1,
                           description="Last scene frame to track (-1: the scene's end)")

    _run = None
    _timer = None

    @classmethod
    def poll(cls, context):
        return _poll(context) and not is_running()

    def execute(self, context):
        try:
            run = TrackRun(context, self.frame_start, self.frame_end)
            while not run.done:
                run.step()
            summary = run.finish()
        except MocapError as err:
            return fail(self, err)
        context.scene.mocap.track.progress_text = summary
        self.report({'INFO'}, summary)
        return {'FINISHED'}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            self._run = TrackRun(context, self.frame_start, self.frame_end)
        except MocapError as err:
            return fail(self, err)
        s = context.scene.mocap.track
        s.running, s.paused, s.stop = True, False, False
        ACTIVE.append(self._run)
        self._was_paused = False
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.01, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, len(self._run.indices))
        self._status(context, "tracking... Esc: stop, P: pause")
        return {'RUNNING_MODAL'}

    def _status(self, context, text):
        if context.workspace is not None:
            progress = context.scene.mocap.track.progress_text
            context.workspace.status_text_set(f"Mocap track: {progress}  {text}")
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()

    def _end(self, context, cancelled=False):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        s = self._run.scene.mocap.track
        s.running = s.paused = s.stop = False
        ACTIVE.clear()
        try:
            summary = self._run.finish()
        except MocapError as err:
            return fail(self, err)
        s.progress_text = summary + (" (stopped)" if cancelled else "")
        self.report({'INFO'}, s.progress_text)
        self._run = None
        return {'FINISHED'}

    def modal(self, context, event):
        s = self._run.scene.mocap.track
        if (event.type == 'ESC' and event.value == 'PRESS') or s.stop:
            return self._end(context, cancelled=True)
        if event.type == 'P' and event.value == 'PRESS':
            s.paused = not s.paused
        if s.paused != self._was_paused:
            self._was_paused = s.paused
            if s.paused:
                self._status(context, "PAUSED: correct the pose, then P / Resume")
            else:
                try:
                    self._run.correct_last()
                except MocapError as err:
                    self.report({'ERROR'}, str(err))
                self._status(context, "tracking... Esc: stop, P: pause")
            return {'RUNNING_MODAL'} if event.type == 'P' else {'PASS_THROUGH'}
        if event.type != 'TIMER' or s.paused:
            return {'PASS_THROUGH'}
        if self._run.done:
            return self._end(context)
        try:
            self._run.step()
            self._run.show_last()
        except MocapError as err:
            self.report({'ERROR'}, str(err))
            return self._end(context, cancelled=True)
        except Exception:
            self._end(context, cancelled=True)     # never leave a timer or a stale "running"
            raise
        context.window_manager.progress_update(len(self._run.results))
        self._status(context, "Esc: stop, P: pause")
        return {'RUNNING_MODAL'}

    def cancel(self, context):
        if self._run is not None:
            self._end(context, cancelled=True)


class MOCAP_OT_track_pause(bpy.types.Operator):
    """Pause tracking to correct the pose by hand, or resume from the corrected pose"""

    bl_idname = "mocap.track_pause"
    bl_label = "Pause / Resume"
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        return is_running()

    def execute(self, context):
        s = context.scene.mocap.track
        s.paused = not s.paused
        return {'FINISHED'}


class MOCAP_OT_track_stop(bpy.types.Operator):
    """Stop tracking (the frames tracked so far are kept)"""

    bl_idname = "mocap.track_stop"
    bl_label = "Stop"
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        return is_running()

    def execute(self, context):
        context.scene.mocap.track.stop = True
        return {'FINISHED'}


classes = (
    MOCAP_OT_track,
    MOCAP_OT_track_pause,
    MOCAP_OT_track_stop,
)


# registered in order, unregistered in reverse
register, unregister = bpy.utils.register_classes_factory(classes)
