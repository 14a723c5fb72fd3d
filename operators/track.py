"""`mocap.track`: frame-by-frame tracking with solver.track.Tracker (§3.1, §3.5).

`TrackSession` is the whole run as plain Python over the scene (no events): `step()` tracks one
frame, `pause()` shows the last tracked frame's pose for a hand correction, `resume()` reads the
pose bones back (scene.build.pose_to_state) and restarts the tracker from the corrected pose (the
paper's interactive correction), `finish()` / `cancel()` key the frames computed so far.  The
operator is a thin driver over it: headless (`bpy.app.background`, `EXEC_DEFAULT`, no window) it
steps the session to the end; from the UI (`invoke`) `ModalDriver` maps the window manager's
events onto it — a TIMER event tracks one frame (progress in `wm.progress_*` and the status bar,
the armature following), Esc or the panel's Stop button cancels (frames tracked so far kept and
keyed), P or the panel's Pause / Resume button pauses and resumes.

Frames: `frame_start` / `frame_end` are scene frames (inclusive; -1 = the scene's range),
scene frame f = sequence frame f - 1.  At the end every bone's rotation and the root's
location are keyed in bulk, the per-frame full states are stored on the armature (ID
properties, see scene.build.store_states) for mocap.fit, and lost / recovered frames become
timeline markers "lost 12" / "recovered 12" (sequence index).
"""

import bpy
from bpy.props import IntProperty

from .common import MocapError, fail, require_armature

#: the running modal track run's TrackSession (empty when idle); not saved with the file
ACTIVE = []

#: a hand correction counts when it changes a pose parameter by more than this (rad, m);
#: below it the pose read back is the shown state (pose_to_state round trip: ~1e-8)
CORRECTION_TOLERANCE = 1e-5
#: a re-tracked sub-range relearns the parts' colours from at most this many of the earlier
#: run's tracked frames before it (the last ones; 50 frames give most parts their full sample
#: of appearance.Appearance.capacity), not from a long sequence's every frame
APPEARANCE_FRAMES = 50


def is_running():
    return bool(ACTIVE)


def _pose_change(model, x, y):
    """Largest change of a pose parameter (root position m, angles rad) between states."""
    import numpy as np

    from ..solver.state import StateLayout

    n = StateLayout(model).n_pose
    return float(np.abs(np.asarray(x, float)[:n] - np.asarray(y, float)[:n]).max())


class TrackSession:
    """One tracking run over a frame range: the controller `mocap.track` drives.

    `start_state` (a full state of the armature's model) overrides where the run starts;
    otherwise it continues an earlier run from the frame before the range (its keyed pose, so
    hand edits of those keys count, else its stored state), or starts at the initialised frame
    (forwards to the end, then backwards to the start).  `follow`: pose the armature at each
    tracked frame (viewport feedback of the modal run)."""

    def __init__(self, context, frame_start=-1, frame_end=-1, start_state=None, follow=False):
        import numpy as np

        from .. import pipeline
        from ..scene import build
        from ..solver import body, track
        from .common import open_sequence

        scene = context.scene
        self.scene = scene
        self.view_layer = context.view_layer
        self.follow = follow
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
        # an earlier run (tracking level): its frames are kept unless this run replaces them
        # (a cancelled run replaces only the frames it computed)
        self.previous = {}
        stored = build.stored_states(self.arm)
        if stored is not None and stored[0] == "tracking":
            _level, indices, S, status = stored
            distances = build.stored_distances(self.arm)
            ratios = build.stored_ratios(self.arm)
            held = build.stored_held(self.arm)
            self.previous = {i: (np.array(x, float), c, d, r, h) for i, x, c, d, r, h
                             in zip(indices, S, status, distances, ratios, held, strict=True)}
        settings = scene.mocap.track
        # the tracker of ./mocap track, with the panel's weights of the two observation types
        # (lambda_type of Eq. 13)
        options = pipeline.track_options({"lambda_points": settings.stereo_weight,
                                          "lambda_rays": settings.silhouette_weight})
        # the earlier run's good frames before this range, in order: the prediction history
        # (§3.5) and the typical distance / inlier ratio the lost-frame test compares with, so
        # that a re-tracked sub-range continues exactly as the earlier run did
        before = [i for i in sorted(self.previous) if i < a
                  and build.STATUS_NAMES.get(self.previous[i][1]) != "lost"]
        history = []
        if a - 1 in self.previous and before:             # continue: the tracker's history then
            history = [self.previous[i][0].copy() for i in before[-max(options.history, 2):]]
        self.switch = len(self.indices)
        self.from_init = False
        if start_state is not None:
            init = self._to_tracking(np.array(start_state, float))
            history = []
        elif history:
            init = history[-1]
            keyed = self._keyed_state(a - 1, init)
            if keyed is not None:                            # the previous frame's keys were edited
                init = history[-1] = keyed
        else:
            init = np.array(self.arm.get("mocap_init_state", self.arm["mocap_body_state"]), float)
            init = self._to_tracking(init)
            self.from_init = True
            f = int(self.arm.get("mocap_init_frame", a))
            if a < f <= b:
                self.indices = list(range(f, b + 1)) + list(range(f - 1, a - 1, -1))
                self.switch = b + 1 - f
        self.tracker = track.Tracker(self.tracking, init, options)
        if history:
            self.tracker.history = history
            rows = [self.previous[i] for i in before]
            self.tracker.distances = [float(r[2]) for r in rows if r[2] >= 0]
            self.tracker.inlier_ratios = [float(r[3]) for r in rows if r[3] >= 0]
            # and the parts' colours it had learnt by then (TrackOptions.appearance)
            tracked = [i for i in before if build.STATUS_NAMES.get(self.previous[i][1]) == "tracked"]
            self._replay_appearance(tracked[-APPEARANCE_FRAMES:])
        self.results = []
        self.starts = []          # the tracker's start state (tracking model) of each step
        self.corrections = []     # (sequence index or None before the first frame, corrected state)
        self.paused = False
        self.ended = False
        self.summary = None
        # the pose bones must not be driven by an old action while tracking / correcting (it
        # is put back if nothing gets tracked, e.g. Esc at once)
        self.old_action = None
        if self.arm.animation_data is not None:
            self.old_action = self.arm.animation_data.action
            self.arm.animation_data.action = None
            if self.old_action is not None:
                self.old_action.use_fake_user = True     # kept (e.g. in a save) while detached

    @classmethod
    def start(cls, context, frame_start=-1, frame_end=-1, start_state=None, follow=False):
        """A new session (the same as the constructor)."""
        return cls(context, frame_start, frame_end, start_state, follow)

    def _replay_appearance(self, indices):
        """The tracker learns the parts' colours from the earlier run's tracked frames
        `indices` (in order) at their stored states, as that run's tracker did."""
        from .. import pipeline
        from ..capture import observations

        if self.tracker.appearance is None:
            return
        for i in indices:
            obs = pipeline.solver_observations(observations.frame_observations(self.seq, i), self.seq.rig)
            self.tracker.learn_appearance(obs, self.previous[i][0])

    # ----------------------------------------------------------------- model conversions

    def _to_tracking(self, x):
        from ..solver import fit

        return x if self.model is self.tracking else fit.transfer_state(self.model, self.tracking, x)

    def armature_state(self, x):
        from ..solver import fit

        return x if self.model is self.tracking else fit.transfer_state(self.tracking, self.model, x)

    def _keyed_state(self, i, x):
        """The tracking state keyed at sequence frame `i` when it differs from `x` (its stored
        state, i.e. the keys were edited by hand), else None."""
        from ..scene import build

        anim = self.arm.animation_data
        if anim is None or anim.action is None:
            return None
        self.scene.frame_set(build.scene_frame(i))
        keyed = self._to_tracking(build.pose_to_state(self.arm, self.model, self.armature_state(x)))
        return keyed if _pose_change(self.tracking, keyed, x) > CORRECTION_TOLERANCE else None

    # ----------------------------------------------------------------- the run

    @property
    def done(self):
        return len(self.results) >= len(self.indices)

    def step(self):
        """Track the next frame; returns its FrameTrack (None when paused, ended or done)."""
        from .. import pipeline
        from ..capture import observations

        if self.paused or self.ended or self.done:
            return None
        k = len(self.results)
        if k == self.switch:         # backwards from the initialised frame
            self.tracker.reset(self.results[0].state)
        i = self.indices[k]
        obs = pipeline.solver_observations(observations.frame_observations(self.seq, i), self.seq.rig)
        self.starts.append(self.tracker.state.copy())
        result = self.tracker.step(i, obs)
        if k == 0 and self.from_init and result.status != "lost":
            # the initialisation is an estimate of this same frame, not the frame before: it
            # must not make a velocity for the prediction
            self.tracker.history = self.tracker.history[-1:]
        self.results.append(result)
        self._status()
        if self.follow:
            self.show_last()
        return result

    def _shown(self):
        """(scene frame, tracking state) the armature shows while paused: the last tracked
        frame, or the start state before the first one."""
        from ..scene import build

        if self.results:
            r = self.results[-1]
            return build.scene_frame(r.index), r.state
        return build.scene_frame(self.indices[0]), self.tracker.state

    def show_last(self):
        """Scene at the last tracked frame, armature posed there (viewport feedback)."""
        from ..scene import build

        frame, x = self._shown()
        self.scene.frame_set(frame)
        build.set_pose(self.arm, self.model, self.armature_state(x))
        if self.view_layer is not None:
            self.view_layer.update()          # the evaluated pose (bone heads, metaballs) follows

    def pause(self):
        """Stop stepping and show the last tracked frame's pose for the artist to correct."""
        if self.ended or self.paused:
            return
        self.paused = True
        self.show_last()

    def resume(self):
        """Read the (possibly corrected) pose bones and continue; returns the corrected
        tracking state, or None when the pose was left as shown (the run then continues as if
        never paused)."""
        if not self.paused:
            return None
        x = self.correct_last()
        self.paused = False
        return x

    def correct_last(self):
        """The hand-corrected pose of the last tracked frame (or of the start): it replaces that
        frame's state and the tracker restarts from it.  None when the pose is unchanged."""
        from ..scene import build

        _frame, shown = self._shown()
        x = self._to_tracking(build.pose_to_state(self.arm, self.model, self.armature_state(shown)))
        if _pose_change(self.tracking, x, shown) <= CORRECTION_TOLERANCE:
            return None
        if self.results:
            self.results[-1].state = x
        self.tracker.reset(x)
        self.corrections.append((self.results[-1].index if self.results else None, x.copy()))
        return x

    def _merged(self):
        """(indices, states, statuses, distances, ratios, held DoFs) of the earlier run's frames
        and this run's (which replace them), in order."""
        from ..scene import build

        rows = {i: (x, build.STATUS_NAMES.get(c, "lost"), d, r, h)
                for i, (x, c, d, r, h) in self.previous.items()}
        rows.update({r.index: (r.state, r.status, r.distance, r.inlier_ratio, list(r.held))
                     for r in self.results})
        indices = sorted(rows)
        return (indices,) + tuple([rows[i][k] for i in indices] for k in range(5))

    def _status(self):
        import math

        s = self.scene.mocap.track
        statuses = self._merged()[2]
        s.frames_tracked = statuses.count("tracked")
        s.frames_recovered = statuses.count("recovered")
        s.frames_lost = statuses.count("lost")
        d = self.results[-1].distance
        s.last_residual = d if math.isfinite(d) else -1.0
        s.progress_text = f"frame {self.results[-1].index} ({len(self.results)}/{len(self.indices)})"

    def finish(self, cancelled=False):
        """Key the tracked frames (with the earlier run's others), store the states, set the
        markers; returns a summary.  Ends the session (later calls return the same summary)."""
        from ..scene import build

        if self.ended:
            return self.summary
        if self.paused:
            self.correct_last()          # a correction made before stopping is kept
            self.paused = False
        self.ended = True
        if self.old_action is not None:
            self.old_action.use_fake_user = False
        if not self.results:
            if self.old_action is not None:
                from ..scene import animation

                animation.assign_action(self.arm, self.old_action)
            self.summary = "no frame tracked"
            return self.summary
        indices, states, statuses, distances, ratios, held = self._merged()
        frames = [build.scene_frame(i) for i in indices]
        build.write_states(self.arm, self.model, frames, [self.armature_state(x) for x in states])
        build.store_states(self.arm, self.tracking, indices, states, level="tracking", statuses=statuses,
                           distances=distances, ratios=ratios, held=held)
        build.set_markers(self.scene, indices, statuses)
        self.scene.frame_set(build.scene_frame(indices[0]))
        s = self.scene.mocap.track
        self.summary = (f"{len(self.results)} frames tracked ({len(indices)} in all: {s.frames_tracked} "
                        f"tracked, {s.frames_recovered} recovered, {s.frames_lost} lost)"
                        + (" (stopped)" if cancelled else ""))
        return self.summary

    def cancel(self):
        """Stop: the frames computed so far are keyed, the earlier run's others kept."""
        return self.finish(cancelled=True)


#: the name the earlier releases used
TrackRun = TrackSession


class ModalDriver:
    """The modal run's event handling over a TrackSession (what `MOCAP_OT_track.modal` does):

    * Esc (press) or the Stop button (`scene.mocap.track.stop`): cancel, frames kept;
    * P (press) or the Pause / Resume button (`scene.mocap.track.paused`): pause / resume;
    * TIMER: track one frame (not while paused), then progress, status bar and redraw;
    * anything else passes through (the viewport stays usable, e.g. to rotate bones)."""

    RUNNING = "tracking... Esc: stop, P: pause"
    PAUSED = "PAUSED: correct the pose, then P / Resume"

    def __init__(self, session, report):
        self.session = session
        self.report = report          # the operator's report(type, message)
        self.timer = None

    @property
    def settings(self):
        return self.session.scene.mocap.track

    def begin(self, context):
        s = self.settings
        s.running, s.paused, s.stop = True, False, False
        ACTIVE.append(self.session)
        wm = context.window_manager
        if context.window is not None:
            self.timer = wm.event_timer_add(0.01, window=context.window)
        wm.progress_begin(0, len(self.session.indices))
        self.status(context, self.RUNNING)
        return {'RUNNING_MODAL'}

    def status(self, context, text):
        if context.workspace is not None:
            progress = self.settings.progress_text
            context.workspace.status_text_set(f"Mocap track: {progress}  {text}")
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()

    def end(self, context, cancelled=False):
        wm = context.window_manager
        if self.timer is not None:
            wm.event_timer_remove(self.timer)
            self.timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        s = self.settings
        s.running = s.paused = s.stop = False
        if self.session in ACTIVE:
            ACTIVE.remove(self.session)
        try:
            summary = self.session.finish(cancelled=cancelled)
        except MocapError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        s.progress_text = summary
        self.report({'INFO'}, summary)
        return {'FINISHED'}          # keys written: an undo step even when stopped

    def modal(self, context, event):
        s = self.settings
        session = self.session
        if (event.type == 'ESC' and event.value == 'PRESS') or s.stop:
            return self.end(context, cancelled=True)
        if event.type == 'P' and event.value == 'PRESS':
            s.paused = not s.paused
        if s.paused != session.paused:
            try:
                if s.paused:
                    session.pause()
                else:
                    session.resume()
            except MocapError as err:
                self.report({'ERROR'}, str(err))
                session.paused = False
            self.status(context, self.PAUSED if session.paused else self.RUNNING)
            return {'RUNNING_MODAL'} if event.type == 'P' else {'PASS_THROUGH'}
        if event.type != 'TIMER' or session.paused:
            return {'PASS_THROUGH'}
        if session.done:
            return self.end(context)
        try:
            session.step()
        except MocapError as err:
            self.report({'ERROR'}, str(err))
            return self.end(context, cancelled=True)
        except Exception:
            self.end(context, cancelled=True)     # never leave a timer or a stale "running"
            raise
        context.window_manager.progress_update(len(session.results))
        self.status(context, "Esc: stop, P: pause")
        return {'RUNNING_MODAL'}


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

    _driver = None

    @classmethod
    def poll(cls, context):
        return _poll(context) and not is_running()

    def execute(self, context):
        try:
            session = TrackSession(context, self.frame_start, self.frame_end)
        except MocapError as err:
            return fail(self, err)
        try:
            while not session.done:
                session.step()
        except MocapError as err:
            session.cancel()          # the frames computed so far are kept, the scene is whole
            self.report({'ERROR'}, str(err))
            return {'FINISHED'} if session.results else {'CANCELLED'}
        except BaseException:
            session.cancel()
            raise
        summary = session.finish()
        context.scene.mocap.track.progress_text = summary
        self.report({'INFO'}, summary)
        return {'FINISHED'}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            session = TrackSession(context, self.frame_start, self.frame_end, follow=True)
        except MocapError as err:
            return fail(self, err)
        self._driver = ModalDriver(session, self.report)
        self._driver.begin(context)
        context.window_manager.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        return self._driver.modal(context, event)

    def cancel(self, context):
        if self._driver is not None and not self._driver.session.ended:
            self._driver.end(context, cancelled=True)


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
register, _unregister_classes = bpy.utils.register_classes_factory(classes)


def unregister():
    ACTIVE.clear()                    # a run cut short by disabling the add-on is not running
    _unregister_classes()
