"""The tracking run's controller (operators.track.TrackSession) and the modal operator's event
handling (ModalDriver, and MOCAP_OT_track.modal itself) on a tiny synthetic sequence, with stand-in
events and the real context: cancel keeps exactly the computed frames, pause -> hand correction ->
resume restarts from the corrected pose, Esc / P / TIMER / the panel's buttons."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender

FRAMES = 3   # sequence frames 0..2 = scene frames 1..3




class Event:
    """Stand-in for bpy.types.Event (what modal() reads)."""

    def __init__(self, type, value='NOTHING'):
        self.type, self.value = type, value


TIMER, ESC, P = Event('TIMER'), Event('ESC', 'PRESS'), Event('P', 'PRESS')


def _setup(bpy, sequence):
    assert bpy.ops.mocap.import_sequence(directory=str(sequence), show_points=False) == {'FINISHED'}
    assert bpy.ops.mocap.create_body(model='SIMPLE') == {'FINISHED'}
    from metaball_mocap.operators.common import armature_of

    return armature_of(bpy.context.scene)


def _objects(bpy):
    from metaball_mocap.scene import collection

    # (posed objects move with the armature; cameras and the point preview must not)
    return sorted((o.name, o.type, o.parent.name if o.parent else "",
                   tuple(round(v, 9) for v in o.matrix_world.col[3]) if o.type != 'META' else ())
                  for o in collection.objects_of(None))


def _keys(arm):
    """(channel -> key count, keyed frames) of the armature's action."""
    from metaball_mocap.scene import animation

    action = arm.animation_data.action if arm.animation_data else None
    if action is None:
        return {}, []
    frames = sorted({round(k.co[0]) for fc in animation.fcurves_of(action, arm) for k in fc.keyframe_points})
    return animation.keyframe_counts(action, arm), frames


def _keyed_state_error(bpy, arm, model, indices, states):
    """Max distance (m) between the keyed pose's bone heads and `states` at each frame."""
    from metaball_mocap.scene import build
    from metaball_mocap.solver.kinematics import pose_transforms

    err = 0.0
    for i, x in zip(indices, states, strict=True):
        bpy.context.scene.frame_set(build.scene_frame(i))
        J = pose_transforms(model, x)["joints"]
        err = max(err, max(np.linalg.norm(np.array(arm.pose.bones[n].head) - J[n][:3, 3]) for n in J))
    return err


def _pose_error(arm, model, x):
    """Max distance (m) between the armature's current bone heads and state `x`'s joints."""
    from metaball_mocap.solver.kinematics import pose_transforms

    J = pose_transforms(model, x)["joints"]
    return max(np.linalg.norm(np.array(arm.pose.bones[n].head) - J[n][:3, 3]) for n in J)


def _turn_head(arm, state, layout, turn=0.3):
    """Rotate the head bone by hand about its joint's z axis (the bone's Y); returns the angle."""
    from mathutils import Quaternion

    k = layout.index("head.rz")
    turn = turn if state[k] + turn <= layout.upper[k] else -turn
    pb = arm.pose.bones["head"]
    pb.rotation_quaternion = pb.rotation_quaternion @ Quaternion((0, 1, 0), turn)
    return k, turn


def test_cancel_keeps_exactly_the_computed_frames(blender, sequence):
    from metaball_mocap.operators.track import TrackSession
    from metaball_mocap.scene import build

    bpy = blender
    arm = _setup(bpy, sequence)
    scene = bpy.context.scene
    objects = _objects(bpy)
    # a fresh run stopped after k = 2 of 3 frames: exactly those 2 frames are keyed and stored
    session = TrackSession.start(bpy.context, 1, FRAMES)
    for _ in range(2):
        assert session.step() is not None
    assert "stopped" in session.cancel() and session.ended
    assert session.step() is None                        # an ended session does nothing
    counts, frames = _keys(arm)
    assert len(counts) == 4 * len(arm.data.bones) + 3 and set(counts.values()) == {2}
    assert frames == [1, 2]
    _level, indices, S, _status = build.stored_states(arm)
    assert indices == [0, 1]
    assert np.array_equal(S, [r.state for r in session.results])
    assert _keyed_state_error(bpy, arm, session.tracking, indices, S) < 1e-4
    assert _objects(bpy) == objects                      # the body, cameras, ... untouched
    t = scene.mocap.track
    assert t.frames_tracked + t.frames_recovered + t.frames_lost == 2

    # a complete run, then another one (from a different start) stopped after 1 frame: frame 0 is
    # replaced, frames 1 and 2 of the complete run are kept as they were
    assert bpy.ops.mocap.track(frame_start=1, frame_end=FRAMES) == {'FINISHED'}
    _level, indices, full, full_status = build.stored_states(arm)
    assert indices == [0, 1, 2]
    start = np.array(arm["mocap_init_state"], float)
    start[:3] += (0.03, -0.02, 0.01)
    session = TrackSession.start(bpy.context, 1, FRAMES, start_state=start)
    assert np.array_equal(session.tracker.state[:3], start[:3])
    session.step()
    session.cancel()
    _level, indices, S, status = build.stored_states(arm)
    assert indices == [0, 1, 2]
    assert np.array_equal(S[0], session.results[0].state) and not np.array_equal(S[0], full[0])
    assert np.array_equal(S[1:], full[1:]) and status[1:] == full_status[1:]
    counts, frames = _keys(arm)
    assert set(counts.values()) == {3} and frames == [1, 2, 3]
    assert _keyed_state_error(bpy, arm, session.tracking, indices, S) < 1e-4
    assert _objects(bpy) == objects
    assert len(bpy.data.actions) == 1                    # the replaced action is gone


def test_stop_before_any_frame_restores_the_previous_keys(blender, sequence):
    from metaball_mocap.operators.track import TrackSession
    from metaball_mocap.scene import build

    bpy = blender
    arm = _setup(bpy, sequence)
    assert bpy.ops.mocap.track(frame_start=1, frame_end=2) == {'FINISHED'}
    before = build.stored_states(arm)
    session = TrackSession(bpy.context, 1, 2)
    assert arm.animation_data.action is None             # detached while tracking / correcting
    assert session.cancel() == "no frame tracked"
    action = arm.animation_data.action
    assert action is not None and not action.use_fake_user
    assert _keys(arm)[1] == [1, 2]
    after = build.stored_states(arm)
    assert after[1] == before[1] and np.array_equal(after[2], before[2])


def test_pause_correct_resume_starts_from_the_corrected_pose(blender, sequence):
    from metaball_mocap.operators.track import TrackSession
    from metaball_mocap.scene import build
    from metaball_mocap.solver.state import StateLayout

    bpy = blender
    arm = _setup(bpy, sequence)
    scene = bpy.context.scene

    # reference: a run never paused
    plain = TrackSession(bpy.context, 1, FRAMES)
    while not plain.done:
        plain.step()
    reference = [r.state.copy() for r in plain.results]
    plain.cancel()

    # paused and resumed without touching the pose: nothing changes
    session = TrackSession(bpy.context, 1, FRAMES)
    session.step()
    session.pause()
    assert session.step() is None and len(session.results) == 1       # no stepping while paused
    assert session.resume() is None and not session.corrections
    while not session.done:
        session.step()
    assert all(np.array_equal(r.state, x) for r, x in zip(session.results, reference, strict=True))
    session.cancel()

    # paused after frame 0, the head turned by hand, resumed
    session = TrackSession(bpy.context, 1, FRAMES)
    session.step()
    session.pause()
    assert scene.frame_current == build.scene_frame(0)                  # shows the last tracked frame
    layout = StateLayout(session.tracking)
    old = session.results[0].state.copy()
    assert _pose_error(arm, session.tracking, old) < 1e-4            # posed there to be corrected
    k, turn = _turn_head(arm, old, layout)
    corrected = session.resume()
    assert corrected is not None and not session.paused
    assert corrected[k] == pytest.approx(old[k] + turn, abs=1e-4)
    others = np.delete(np.arange(layout.n_pose), k)
    assert np.allclose(corrected[others], old[others], atol=1e-5)
    assert [i for i, _x in session.corrections] == [0]
    assert np.array_equal(session.corrections[0][1], corrected)
    assert np.array_equal(session.results[0].state, corrected)         # frame 0 keeps the correction
    session.step()
    assert np.array_equal(session.starts[1], corrected)                # frame 1's solve started there
    assert not np.array_equal(session.results[1].state, reference[1])  # and went elsewhere
    session.step()
    session.finish()
    _level, indices, S, _status = build.stored_states(arm)
    assert indices == [0, 1, 2] and np.array_equal(S[0], corrected)
    assert _keyed_state_error(bpy, arm, session.tracking, indices, S) < 1e-4


def test_correction_before_the_first_frame_sets_the_start(blender, sequence):
    from metaball_mocap.operators.track import TrackSession
    from metaball_mocap.solver.state import StateLayout

    bpy = blender
    arm = _setup(bpy, sequence)
    session = TrackSession(bpy.context, 1, FRAMES)
    start = session.tracker.state.copy()
    session.pause()                                      # before any frame: shows the start pose
    k, turn = _turn_head(arm, start, StateLayout(session.tracking))
    corrected = session.resume()
    assert corrected[k] == pytest.approx(start[k] + turn, abs=1e-4)
    session.step()
    assert np.array_equal(session.starts[0], corrected)
    session.cancel()


def test_retrack_starts_from_edited_keys(blender, sequence):
    """A sub-range continues from the keyed pose of the frame before it: keys edited by hand
    after the earlier run count."""
    from metaball_mocap.operators.track import TrackSession
    from metaball_mocap.scene import build
    from metaball_mocap.solver.state import StateLayout

    bpy = blender
    arm = _setup(bpy, sequence)
    assert bpy.ops.mocap.track(frame_start=1, frame_end=FRAMES) == {'FINISHED'}
    _level, indices, S, _status = build.stored_states(arm)
    model, _ = build.armature_model(arm)
    # unedited keys: the stored state itself
    session = TrackSession(bpy.context, 2, FRAMES)
    assert np.array_equal(session.tracker.state, S[0])
    session.cancel()
    # frame 0's keys rewritten with the head turned
    layout = StateLayout(model)
    edited = S[0].copy()
    k = layout.index("head.rz")
    edited[k] += 0.2 if edited[k] + 0.2 <= layout.upper[k] else -0.2
    build.write_states(arm, model, [build.scene_frame(i) for i in indices], [edited, *S[1:]])
    session = TrackSession(bpy.context, 2, FRAMES)
    assert session.tracker.state[k] == pytest.approx(edited[k], abs=1e-4)
    assert np.allclose(session.tracker.state[:layout.n_pose], edited[:layout.n_pose], atol=1e-4)
    session.step()
    assert np.array_equal(session.starts[0], session.tracker.history[0])
    session.cancel()


def test_modal_events_drive_the_session(blender, sequence):
    from metaball_mocap.operators.track import ACTIVE, MOCAP_OT_track, ModalDriver, TrackSession, is_running
    from metaball_mocap.scene import build
    from metaball_mocap.solver.state import StateLayout

    bpy = blender
    arm = _setup(bpy, sequence)
    ctx = bpy.context
    s = ctx.scene.mocap.track
    reports = []
    session = TrackSession(ctx, 1, FRAMES, follow=True)
    driver = ModalDriver(session, lambda kind, msg: reports.append((kind, msg)))
    # the operator's modal() is the driver's: call it on a stand-in operator
    op = type("Op", (), {"_driver": driver})()

    def modal(event):
        return MOCAP_OT_track.modal(op, ctx, event)

    assert driver.begin(ctx) == {'RUNNING_MODAL'}
    assert driver.timer is not None                      # a window-manager timer on the window
    assert s.running and is_running() and ACTIVE == [driver.session]
    assert not bpy.ops.mocap.track.poll()                # one run at a time
    assert bpy.ops.mocap.track_pause.poll() and bpy.ops.mocap.track_stop.poll()

    assert modal(Event('MOUSEMOVE')) == {'PASS_THROUGH'} and not driver.session.results
    assert modal(TIMER) == {'RUNNING_MODAL'} and len(driver.session.results) == 1
    assert ctx.scene.frame_current == build.scene_frame(0)             # the viewport follows
    assert _pose_error(arm, driver.session.tracking, driver.session.results[0].state) < 1e-4
    assert s.progress_text.startswith("frame 0 (1/3)")
    # P pauses; timer ticks do nothing while paused; the pose is edited by hand
    assert modal(P) == {'RUNNING_MODAL'} and s.paused and driver.session.paused
    assert modal(TIMER) == {'PASS_THROUGH'} and len(driver.session.results) == 1
    old = driver.session.results[0].state.copy()
    k, turn = _turn_head(arm, old, StateLayout(driver.session.tracking))
    # the panel's Resume button flips the flag; the next event resumes from the corrected pose
    assert bpy.ops.mocap.track_pause() == {'FINISHED'} and not s.paused
    assert modal(Event('MOUSEMOVE')) == {'PASS_THROUGH'} and not driver.session.paused
    corrected = driver.session.results[0].state
    assert corrected[k] == pytest.approx(old[k] + turn, abs=1e-4)
    assert modal(TIMER) == {'RUNNING_MODAL'} and len(driver.session.results) == 2
    assert np.array_equal(driver.session.starts[1], corrected)
    # Esc stops: 2 frames keyed, the run's state cleared
    assert modal(ESC) == {'FINISHED'}
    assert driver.timer is None and not s.running and not s.paused and not is_running()
    assert "stopped" in s.progress_text and reports[-1][0] == {'INFO'}
    counts, frames = _keys(arm)
    assert set(counts.values()) == {2} and frames == [1, 2]
    assert np.array_equal(build.stored_states(arm)[2][0], corrected)
    assert bpy.ops.mocap.track.poll()

    # the Stop button, and a run that reaches the end by itself
    driver = ModalDriver(TrackSession(ctx, 1, FRAMES, follow=True), lambda kind, msg: reports.append(msg))
    driver.begin(ctx)
    assert driver.modal(ctx, TIMER) == {'RUNNING_MODAL'}
    assert bpy.ops.mocap.track_stop() == {'FINISHED'}
    assert driver.modal(ctx, TIMER) == {'FINISHED'} and len(driver.session.results) == 1
    assert not is_running() and not s.stop
    driver = ModalDriver(TrackSession(ctx, 1, FRAMES, follow=True), lambda kind, msg: reports.append(msg))
    driver.begin(ctx)
    while driver.modal(ctx, TIMER) == {'RUNNING_MODAL'}:
        pass
    assert len(driver.session.results) == FRAMES and "stopped" not in s.progress_text
    assert _keys(arm)[1] == [1, 2, 3] and not is_running()
    # Blender aborting the modal operator (e.g. a file being loaded) calls its cancel(): the
    # frames so far are kept and nothing is left running
    driver = ModalDriver(TrackSession(ctx, 1, FRAMES, follow=True), lambda kind, msg: reports.append(msg))
    driver.begin(ctx)
    driver.modal(ctx, TIMER)
    op = type("Op", (), {"_driver": driver})()
    MOCAP_OT_track.cancel(op, ctx)
    assert driver.session.ended and not is_running() and driver.timer is None and not s.running
    assert _keys(arm)[1] == [1, 2, 3] and "stopped" in s.progress_text
    MOCAP_OT_track.cancel(op, ctx)                       # a second call does nothing


def test_an_error_during_the_run_keeps_the_frames_and_the_scene(blender, sequence, monkeypatch):
    from metaball_mocap.capture import observations
    from metaball_mocap.errors import InputError
    from metaball_mocap.scene import build

    bpy = blender
    arm = _setup(bpy, sequence)
    assert bpy.ops.mocap.track(frame_start=1, frame_end=FRAMES) == {'FINISHED'}
    _level, _indices, full, _status = build.stored_states(arm)
    real = observations.frame_observations

    def broken(seq, i, *args, **kwargs):
        if i == 1:
            raise InputError(f"{seq.path}/images/left/000001.jpg: truncated image (frame 1)")
        return real(seq, i, *args, **kwargs)

    monkeypatch.setattr(observations, "frame_observations", broken)
    start = np.array(arm["mocap_init_state"], float)
    start[:3] += 0.02
    arm["mocap_init_state"] = start.tolist()             # the new run starts elsewhere
    with pytest.raises(RuntimeError, match=r"000001\.jpg.*frame 1"):
        bpy.ops.mocap.track(frame_start=1, frame_end=FRAMES)
    # frame 0 was tracked before the error and is keyed; the earlier run's frames 1, 2 are kept
    assert arm.animation_data.action is not None and not arm.animation_data.action.use_fake_user
    _level, indices, S, _status = build.stored_states(arm)
    assert indices == [0, 1, 2]
    assert not np.array_equal(S[0], full[0]) and np.array_equal(S[1:], full[1:])
    assert _keys(arm)[1] == [1, 2, 3]
    assert _keyed_state_error(bpy, arm, build.armature_model(arm)[0], indices, S) < 1e-4


def test_a_lost_frame_becomes_a_timeline_marker(blender, sequence, monkeypatch):
    from metaball_mocap import pipeline
    from metaball_mocap.capture import observations
    from metaball_mocap.scene import build

    bpy = blender
    arm = _setup(bpy, sequence)
    scene = bpy.context.scene
    scene.timeline_markers.new("user marker", frame=3)
    real_frame, real_solver = observations.frame_observations, pipeline.solver_observations
    blank = object()                                     # frame 1: no observations at all

    monkeypatch.setattr(observations, "frame_observations",
                        lambda seq, i, *a, **k: blank if i == 1 else real_frame(seq, i, *a, **k))
    monkeypatch.setattr(pipeline, "solver_observations", lambda o, *a, **k: None if o is blank else
                        real_solver(o, *a, **k))
    assert bpy.ops.mocap.track(frame_start=1, frame_end=FRAMES) == {'FINISHED'}
    _level, indices, _S, status = build.stored_states(arm)
    assert [build.STATUS_NAMES[c] for c in status][1] == "lost"
    markers = sorted((m.name, m.frame) for m in scene.timeline_markers)
    assert ("lost 1", build.scene_frame(1)) in markers and ("user marker", 3) in markers
    assert scene.mocap.track.frames_lost == 1
    assert _keys(arm)[1] == [1, 2, 3]                    # the lost frame is keyed (bridged), not a hole


def test_the_session_tracks_like_the_command_line(blender, sequence):
    """The operator's tracker is ./mocap track's (TrackOptions' own solver options: the
    distance form, one coarse stage, 10 iterations, the subset first, no §3.7 weights), with
    only the panel's two observation-type weights (lambda_type of Eq. 13) taken from the
    scene; a frame it tracks is the frame the command line's tracker gives from the same
    start."""
    import dataclasses

    from metaball_mocap import pipeline
    from metaball_mocap.capture import observations
    from metaball_mocap.operators.track import TrackSession
    from metaball_mocap.solver import track

    bpy = blender
    _setup(bpy, sequence)
    settings = bpy.context.scene.mocap.track
    settings.stereo_weight, settings.silhouette_weight = 0.75, 0.5
    session = TrackSession.start(bpy.context, 1, FRAMES)
    want = dataclasses.replace(track.TrackOptions().solver, lambda_points=0.75, lambda_rays=0.5)
    assert session.tracker.options.solver == want
    start = session.tracker.state.copy()
    got = session.step()
    i = session.indices[0]
    obs = pipeline.solver_observations(observations.frame_observations(session.seq, i), session.seq.rig)
    reference = track.Tracker(session.tracking, start, dataclasses.replace(track.TrackOptions(), solver=want))
    np.testing.assert_allclose(got.state, reference.step(i, obs).state, atol=1e-9)
    session.cancel()
