"""The whole method on a sequence folder (paper Fig. 4): observations -> initialisation ->
tracking (54-primitive model) -> fitting (~230-primitive model) -> results.

`run(sequence_dir, options, progress)` is pure (no bpy) and returns a `Result`; `write(result,
out_dir)` writes joints3d.json, body.json, motion.npz, report.json and the overlays.  The CLI
(`./mocap track`, `./mocap demo`) and the Blender operators call these.  Long stages take
`progress(fraction, message)`, which may raise `Cancelled`; nothing is written then.
"""

import dataclasses
import json
import os
import platform
import time
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .progress import TerminalProgress

ROOT = os.path.dirname(os.path.abspath(__file__))
DEMO_SEQUENCE = os.path.join(ROOT, "demo")
# Options.second_pass on sequences of at least this many frames: fewer determine the body
# too poorly to track with (on the demo's first 5 frames the second pass's data cost is
# lower, its MPJPE 17.7 -> 22.1 mm)
SECOND_PASS_FRAMES = 10
REFINE_PASSES = 2  # model-refined silhouettes: masks from the prediction, then from the body fitted to them
# The skeleton drawn in overlays: pairs of named joints.
BONES = (
    ("pelvis", "spine"),
    ("spine", "neck"),
    ("neck", "head"),
    ("neck", "l_shoulder"),
    ("l_shoulder", "l_elbow"),
    ("l_elbow", "l_wrist"),
    ("neck", "r_shoulder"),
    ("r_shoulder", "r_elbow"),
    ("r_elbow", "r_wrist"),
    ("pelvis", "l_hip"),
    ("l_hip", "l_knee"),
    ("l_knee", "l_ankle"),
    ("pelvis", "r_hip"),
    ("r_hip", "r_knee"),
    ("r_knee", "r_ankle"),
)


@dataclass
class Options:
    frames: str = ""  # "A:B" (B exclusive); empty: all
    init_file: str = ""  # "": SEQ/init.json when present, else automatic; "auto": automatic
    fit: bool = True  # the global fit after tracking
    # LM iterations of the global fit.  Its blended-field rows (problem.fitting_options) leave
    # out the neighbouring parts' motion and take more iterations: fitted MPJPE against 20,
    # means over capture samples (per-sample difference, standard error; session 20):
    #   30: fast 38.14 -> 36.90 (-1.24, 0.19; all 16 better), walk 17.66 -> 17.41 (-0.24, 0.08)
    #   40: fast 36.35 (-1.79), walk 17.22 (-0.44), arms 10.86 (unchanged: converged before)
    #   60 (session 21): fast 36.11 (-0.24 against 40, 0.08; 12 of 16 better), walk 17.07
    #     (-0.16, 0.08), the demo (seeds 0-4) 22.34, the arms and the ring unchanged, with
    #     background-subtraction masks walk 18.70, fast 41.43; fit time up to x1.5 (walk with
    #     those masks 4.7 -> 6.7 s, the demo 4.7 s either way: converged before 40)
    # (without the blend, session 19: 40 iterations walk -0.20, fast +0.48)
    fit_iterations: int = 60
    # stereo points per frame the fit uses (a random subset; every silhouette ray is kept).
    # Eq. 13's coefficient lambda / G, G = sqrt(sum |grad f|^2) / n, lets a type's weight
    # grow with its count (as n^1.5): fewer points give the rays more say against the stereo
    # depth, centimetres off in low-texture regions (one disparity pixel is 4.3 cm at 3.5 m
    # for the bench's 0.4 m pair).  Fitted MPJPE against 1500, means over capture samples,
    # per-sample difference and its standard error (session 19):
    #   400: fast 43.13 -> 38.99 (-4.14, 0.28; 16 of 16 better), walk 18.77 -> 17.78 (-1.00,
    #     0.19; 12 of 12), arms 12.25 -> 11.26 (2), ring 6.93 -> 4.77 and without masks
    #     10.38 -> 6.70 (2 each), the demo (seeds 0-4) 27.43 -> 24.98 (5 of 5); with
    #     background-subtraction masks instead of the true ones: walk 18.61 -> 18.49 (-0.12,
    #     0.44; 6), fast 46.86 -> 43.34 (4 of 4); worst bone 2.1 % (the demo's 3.9 % either
    #     way), no fit above its tracking
    #   200: fast 38.86, walk 17.62, arms 11.51 (as 400, within the spread)
    #   800: fast 40.67, walk 18.28, arms 11.48;  3000: fast 44.79, walk 19.37 (all worse)
    fit_points: int = 400
    # after the fit, the sequence tracked again with the fitted body (its skeleton and shape
    # on the tracking model) and fitted again (§3.1's two steps once more), kept if it
    # explains the data better (data_costs; on SECOND_PASS_FRAMES frames or more).  The
    # tracking body's trunk does not reach the skin where the trunk's parts blend, and a
    # hidden arm takes those points (the fast's, frames 15-21: README "Results", session 21);
    # the fitted body leaves it fewer.  Fitted MPJPE over capture samples, one pass -> the
    # pass chosen by its data cost (per-sample difference, standard error; session 21):
    #   fast 36.11 -> 33.84 (-2.27, 0.78; 9 of 16 better, 2 worse), walk 17.07 -> 15.71
    #   (-1.36, 0.36; 11 of 12 better), the demo (seeds 0-4) 22.34 -> 22.24, ring without
    #   masks 6.80 -> 6.82 (2), arms 10.70 (1; kept the first).  Always the second instead:
    #   fast 33.29, walk 15.71, but the demo 26.00 (4 of 5 worse) and ring without masks
    #   8.76; the cost chose the better pass in 27 of 36 samples (where it chose the worse:
    #   at most +1.98 mm against the other, fast sample 12; it missed fast sample 14's -11.5).
    #   With the blended field in the second tracking too
    #   (problem.Options.blend_field): fast 33.96, walk 19.98 (8 of 8 worse)
    second_pass: bool = True
    informative_frames: int = 40  # longer sequences estimate the body from that many frames
    # relative weight of velocity + acceleration terms in the fit (balanced at the start
    # against the data, so a fast motion gets proportionally less: solver/fit.py)
    smoothness: float = 0.5
    # relative weight pulling each frame's pose towards its tracked one in the fit
    # (solver/fit.py, FitOptions.anchor).  Where the tracking lost a limb the data cannot
    # place (the fast's left arm, behind the body from the stereo pair in frames 15-21), the
    # fit otherwise moved it and the seen shoulder further off.  Fitted MPJPE against none,
    # means over capture samples with the per-sample differences' standard errors, and the
    # fast samples whose fit is worse than their tracking (4 of 16 without):
    #   0.003: fast 51.94 -> 51.48 (-0.46, 0.17; 2 of 16), walk 19.52 -> 19.49 (-0.02, 0.29),
    #     arms 12.12 -> 12.07, ring 6.82 -> 6.61, without masks 8.77 -> 9.17 (2 samples each;
    #     -0.1 and +0.9); the demo over capture seeds 0-4 28.7 -> 27.3 (26.4 -> 25.1 at seed 0)
    #   0.006: fast 51.30 (-0.64, 0.22; 1), walk 19.80 (+0.28, 0.31)
    #   0.01: fast 51.34 (-0.60, 0.26; none), walk 20.16 (+0.64, 0.34)
    #   0.1: fast 52.41 (+0.47, 0.46; none), walk 22.35 (+3.12, 0.39; 10 samples)
    pose_anchor: float = 0.003
    # relative weight keeping the body near its start (solver/fit.py), and its factor for
    # the joint spacings across the trunk (hip and shoulder width), which the surface barely
    # tells apart from the trunk's own width (a shape group) over the 24-30 frames of the
    # accuracy bench.  Fitted MPJPE (mm) / largest bone error, means over capture samples
    # (walk 12, arms 2, fast 16, ring 2, ring without masks 2; fewer where shown), with the
    # fit's data terms of problem.fitting_options, before the legs' collision rows
    # (collision.py; with them: walk 18.9, fast 48.7):
    #   0.1, widths x10: walk 19.0 / 1.5 %, arms 12.1 / 1.4 %, fast 51.4 / 2.7 %, ring 6.8 /
    #     2.2 %, without masks 9.6 / 1.5 %.  Where the tracking is right (the walk) the
    #     freer shape moves towards the truth (arm widths 1.006 -> 1.041 / 1.045, truth
    #     1.065 / 1.050; the upper arm's length +2.2 -> +0.4 %); where it is not (the fast's
    #     lost arm and leg) it takes up some of the error (hand size 1.01 -> 1.09, truth 0.90)
    #   0.1 alone (walk 6): walk 18.9 / 1.2 %, arms 12.2 / 3.2 % (hip width)
    #   0.1 on the lengths only (walk 6): walk 20.3, arms 12.0
    #   0.2, widths x5 (walk 6, fast 8): walk 20.0, fast 49.4; 0.1 with shape x3: 20.0, 49.3
    #   0.3: walk 20.4 (6) / 1.4 %, arms 12.6 / 2.0 %, fast 51.6 / 4.5 % (shoulder width)
    #   1.0 (session 10): walk 21.2 / 2.3 %, arms 13.4 / 1.8 %, fast 50.5 / 2.5 %, ring 6.5
    #     / 1.7 %, without masks 9.7 / 2.2 %
    #   3.0: walk 21.1 (6) / 2.6 %, arms 14.0 / 2.8 %, fast 50.3 / 2.7 %, ring 6.9 / 2.4 %
    body_prior: float = 0.1
    body_prior_widths: float = 10.0
    # silhouettes refined by the body model (issue 9): for cameras with neither given masks
    # nor a clean plate, each frame's predicted body projected into the camera seeds GrabCut
    # (capture.segmentation.refine_with_prior) and blobs no body explains (other people,
    # shadows) are dropped; the frame is tracked on those silhouettes.  (A second pass over
    # a median background that excludes the tracked body was measured worse: 62 vs 27 mm
    # on the 540x960 ring.)  "auto": when such a camera exists; "on"; "off"
    refine_silhouettes: str = "auto"
    capture: dict = None  # capture parameters overriding SEQ/capture.toml (observations.Params)
    # solver.problem.Options overrides for frame-to-frame tracking, e.g. {"visibility": True}
    tracking: dict = None
    observations: str = "all"  # "all"; "points" (no silhouettes); "silhouettes" (no stereo points)
    keep_silhouettes: bool = False  # keep the refined masks in Result.silhouettes (for measuring)


@dataclass
class Result:
    sequence: str
    frames: list  # frame indices
    fps: float
    tracking_model: object
    model: object  # the model of `states` (shape model after the fit)
    states: list  # full state per frame
    tracks: list  # solver.track.FrameTrack per frame
    fit: object = None  # solver.fit.FitResult or None
    # with Options.second_pass: the first tracking and fit, and which pass `tracks` and `fit`
    # are ({"kept": bool, "first_data_cost", "second_data_cost"}: run() says how it chooses)
    first_tracks: list = None
    first_fit: object = None
    second_pass: dict = None
    initialisation: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    rig: object = None
    observations: list = None
    silhouettes: dict = None  # {frame: {camera: bool mask}} refined by the model (keep_silhouettes)


def frame_range(text, n_frames):
    """`--frames A:B` checked against the sequence: out of range is an error, not a clip."""
    from .capture.commands import parse_frames

    if text:
        a, sep, b = text.partition(":")
        for value in (a, b) if sep else (a,):
            value = value.strip()
            if value and value.lstrip("-").isdigit() and not -n_frames <= int(value) <= n_frames:
                raise InputError(
                    f"--frames {text}: frame {value} is outside the sequence (0..{n_frames - 1})"
                )
    return list(parse_frames(text, n_frames))


def solver_observations(obs, rig=None):
    """capture.Observations -> solver Observations (points + every camera's silhouette and
    background rays; with the rig, also each point's viewpoint, the centre of the camera it
    was seen from, for the solver's free-space term)."""
    from .solver.problem import make_observations

    origins, directions = _stacked_rays(obs.rays)
    background_origins, background_directions = _stacked_rays(obs.background_rays)
    return make_observations(points=obs.points, ray_origins=origins, ray_directions=directions,
                             point_viewpoints=point_viewpoints(obs, rig) if rig is not None else None,
                             background_origins=background_origins,
                             background_directions=background_directions, point_colours=obs.colours)


def _stacked_rays(per_camera):
    """{camera: silhouette.Rays} -> (origins, directions) of all cameras, or (None, None)."""
    rays = [r for r in per_camera.values() if len(r)]
    if not rays:
        return None, None
    return np.concatenate([r.origins for r in rays]), np.concatenate([r.directions for r in rays])


def only(observations, kinds):
    """Solver observations restricted to `kinds` ("all", "points": stereo points and their
    free space, "silhouettes": silhouette and background rays) -- to measure what each
    observation type is worth (./mocap bench accuracy)."""
    none = np.zeros((0, 3))
    if kinds == "points":
        return dataclasses.replace(observations, ray_origins=none, ray_directions=none, dropped_rays=0,
                                   background_origins=None, background_directions=None)
    if kinds == "silhouettes":
        return dataclasses.replace(observations.point_subset(np.zeros(0, np.int64)), point_viewpoints=None,
                                   dropped_points=0)
    return observations


def source_camera(source, rig):
    """The camera a point source looks from: the left camera of pair "<left>-<right>", the
    camera of "depth:<cam>"; None if unknown."""
    names = list(rig.names)
    if source.startswith("depth:"):
        return rig[source[len("depth:"):]] if source[len("depth:"):] in names else None
    for name in names:
        if source.startswith(name + "-") and source[len(name) + 1:] in names:
            return rig[name]
    return None


def point_viewpoints(obs, rig):
    """[n, 3] camera centre of each point of capture Observations `obs` (NaN if unknown)."""
    V = np.full((len(obs.points), 3), np.nan)
    for k, source in enumerate(obs.sources):
        camera = source_camera(str(source), rig)
        if camera is not None:
            V[np.asarray(obs.source_pair) == k] = np.asarray(camera.center, float)
    return V


def fit_observations(observations, n, model=None, states=None):
    """The global fit's observations (Options.fit_points): each frame's stereo points
    subsampled to at most `n` by one seeded draw over the frames in order, so every caller
    (run, the Blender fit operator, bench.accuracy_bench.fit_from_truth) fits the same
    points; every silhouette ray is kept.  Given a `model` and each frame's state in it
    (`states`: the tracking's), each point also gets the body parts its colour allows
    (solver.appearance, learnt from every frame's points at those states).  `observations`
    may be a generator: it is read once."""
    from .solver import appearance

    rng = np.random.default_rng(0)
    learnt = None if model is None or states is None else appearance.Appearance(model.n_parts)
    subsampled = []
    for k, obs in enumerate(observations):
        if learnt is not None:
            appearance.learn(model, [states[k]], [obs], appearance=learnt)
        subsampled.append(_subsample(obs, n, rng))
    if learnt is None:
        return subsampled
    return [appearance.with_point_parts(obs, learnt) for obs in subsampled]


def _subsample(observations, n, rng):
    if observations.points.shape[0] <= n:
        return observations
    return observations.point_subset(np.sort(rng.choice(observations.points.shape[0], n, replace=False)))


# ----------------------------------------------------------------------------- initialisation


def initial_state(model, seq, frame_obs, init_path, warnings):
    """Start state: from the init file (clicks / 3-D joints: rough skeleton scale and
    posture, §3.1; from 4 joints on also the segments they measure,
    joint_fit.fit_pose_and_proportions) at the file's frame, or automatic at the first
    frame for a subject who starts upright.  `frame_obs`: solver Observations of the
    tracked frames, first first.
    Returns (state, info) with info["frame"] the sequence frame the state belongs to (None:
    the first tracked frame)."""
    from .capture import init_file
    from .solver import joint_fit
    from .solver.state import StateLayout

    layout = StateLayout(model)
    x0 = layout.default_state()
    if init_path:
        init = init_file.load(init_path, seq.rig, model.named_joint_names, seq.n_frames)
        warnings.extend(f"{init_path}: {w}" for w in init.warnings)
        if init.joints:
            if len(init.joints) >= 4:
                x, rms = joint_fit.fit_pose_and_proportions(model, x0, init.joints)
            else:
                x, rms = joint_fit.fit_pose_to_joints(model, x0, init.joints, free="pose", init_root=True)
            return x, {
                "method": "file",
                "frame": init.frame,
                "path": init_path,
                "joints": sorted(init.joints),
                "residual_m": float(rms),
            }
    return automatic_state(model, frame_obs), {"method": "automatic", "frame": None}


def automatic_candidates(model, observations, yaws=8):
    """Upright subject: root over the cloud's centre, skeleton scaled to the cloud's height,
    `yaws` facing directions each refined by a pose fit; returns [(score, state)] best first."""
    from .solver import lm, track
    from .solver.kinematics import named_joint_positions
    from .solver.problem import Options
    from .solver.state import StateLayout

    layout = StateLayout(model)
    x0 = layout.default_state()
    P = observations.points
    if P.shape[0] < 50:
        return [(np.inf, x0)]
    lo, hi = np.percentile(P, 2, axis=0), np.percentile(P, 98, axis=0)
    joints = named_joint_positions(model, x0, layout)
    model_height = joints[:, 2].max() - joints[:, 2].min()
    height = hi[2] - lo[2]
    # head top is above the head joint and soles below the ankles: compare like with like
    rest_height = model_height * 1.12
    scale = np.clip(height / rest_height, 0.8, 1.2)
    x0[layout.slices["skeleton"]] *= scale
    x0 = np.clip(x0, layout.lower, layout.upper)
    pelvis = named_joint_positions(model, x0, layout)[list(model.named_joint_names).index("pelvis")]
    centre = np.median(P, axis=0)
    x0[0:2] += centre[:2] - pelvis[:2]
    x0[2] += (lo[2] + 0.53 * height) - pelvis[2]
    candidates = []
    for k in range(yaws):
        x = x0.copy()
        x[3] = -np.pi + 2 * np.pi * k / yaws
        x = np.clip(x, layout.lower, layout.upper)
        result = lm.solve(model, observations, x, "pose", Options(restart_keep="score"))
        candidates.append((track.frame_score(result, 0.15)[0], result.x))
    return sorted(candidates, key=lambda c: c[0])


def facing(x):
    """The subject's forward direction (world, horizontal) at state x: the model faces -Y at
    zero root rotation, and the root's first rotation is about the world Z axis."""
    return np.array([np.sin(x[3]), -np.cos(x[3])])


def automatic_state(model, observations, lookahead=6):
    """Automatic initialisation (§3.1 without clicks) from the first frames: the best facing
    directions of frame 0, each tracked over the next frames; front/back is the ambiguity a
    single frame leaves (a silhouette seen from the side looks alike either way), so the
    candidate kept explains the frames best and, for a subject who walks, faces the way it
    moves.  `observations`: solver Observations of the first frames (frame 0 first)."""
    from .solver import track

    candidates = automatic_candidates(model, observations[0])
    best_score = candidates[0][0]
    # the best facing direction and every other that fits frame 0 almost as well
    close = [c for c in candidates if c[0] <= 1.5 * best_score + 1e-12][:4]
    trials = []
    # crude starts: the solve around held joints gets the whole schedule too (the short one of
    # TrackOptions.held_solver assumes a converged first solve; with it the demo's trials
    # picked a start whose frame 0 is 10.2 cm off instead of 5.7)
    options = track.TrackOptions(held_solver={})
    for _score, x in close:
        results = track.track(model, list(enumerate(observations[:lookahead])), x, options)
        score = float(np.mean([r.score for r in results]))
        moved = results[-1].state[:2] - results[0].state[:2]
        forward = float(facing(results[0].state) @ moved) if np.linalg.norm(moved) > 0.15 else 0.0
        trials.append((score, forward, x))
    best = min(t[0] for t in trials)
    # among the candidates that explain the data about as well, prefer walking forwards
    plausible = [t for t in trials if t[0] <= 1.2 * best + 1e-12]
    return max(plausible, key=lambda t: (t[1] >= 0, -t[0]))[2]


# ----------------------------------------------------------------------------- run


def run(sequence_dir, options=None, progress=None):
    """Track (and fit) a sequence folder; returns a Result (nothing written)."""
    from .capture import observations as capture_observations
    from .capture import sequence
    from .solver import body, fit

    o = options or Options()
    timings, warnings = {}, []
    t0 = time.perf_counter()
    seq = sequence.open(sequence_dir)
    frames = frame_range(o.frames, seq.n_frames)
    second_pass = o.fit and o.second_pass and len(frames) >= SECOND_PASS_FRAMES
    if not o.fit:
        weights = {"capture": 0.6, "track": 0.4}
    elif second_pass:
        weights = {"capture": 0.35, "track": 0.15, "fit": 0.2, "track again": 0.1, "fit again": 0.2}
    else:
        weights = {"capture": 0.45, "track": 0.25, "fit": 0.30}
    stage = _stages(progress, weights)
    params = capture_observations.params_for(seq)
    if o.capture:
        params = capture_observations.Params.from_dict({**dataclasses.asdict(params), **o.capture},
                                                       "pipeline.Options.capture")
    if o.observations not in ("all", "points", "silhouettes"):
        raise InputError(f"observations = {o.observations!r}: expected 'all', 'points' or 'silhouettes'")
    captured = list(
        capture_observations.sequence_observations(seq, frames, params, progress=stage("capture"))
    )
    timings["capture_ms_per_frame"] = 1000 * (time.perf_counter() - t0) / len(frames)
    observations = [only(solver_observations(c, seq.rig), o.observations) for c in captured]
    for c in captured:
        if c.flags:
            warnings.append(f"frame {c.frame}: {', '.join(c.flags)}")

    tracking_model = body.default_body("tracking")
    if o.init_file == "auto":
        init_path = ""
    else:
        init_path = o.init_file or (seq.init_path if seq.init_path and os.path.isfile(seq.init_path) else "")
    t1 = time.perf_counter()
    start, init_info = initial_state(tracking_model, seq, observations, init_path, warnings)
    pairs = list(zip(frames, observations, strict=True))
    at = frames.index(init_info["frame"]) if init_info.get("frame") in frames else 0
    if init_info.get("frame") is not None and init_info["frame"] not in frames:
        warnings.append(
            f"{init_path}: the initialisation is of frame {init_info['frame']}, outside the "
            f"tracked frames {frames[0]}..{frames[-1]}; used for frame {frames[0]}"
        )
    tracker_options = track_options(o.tracking)
    refine = refined_cameras(seq, o.refine_silhouettes)
    kept = None
    if refine:  # every frame's silhouettes refined from the predicted body, then tracked
        t_refine = time.perf_counter()
        kept = {} if o.keep_silhouettes else None
        tracks, observations = _track_refining(seq, frames, params, tracking_model, start, at, refine,
                                               stage("track"), o.observations, kept, tracker_options)
        timings["refine_s"] = time.perf_counter() - t_refine
    else:
        tracks = _track_sequence(tracking_model, pairs, start, at, stage("track"), tracker_options)
    from .solver.state import StateLayout
    from .solver.track import bridge_held

    tracks = bridge_held(tracks, StateLayout(tracking_model))  # hidden limbs: seen before and after
    timings["tracking_ms_per_frame"] = 1000 * (time.perf_counter() - t1) / len(frames)
    result = Result(
        sequence=str(sequence_dir),
        frames=frames,
        fps=float(seq.fps or 25.0),
        tracking_model=tracking_model,
        model=tracking_model,
        states=[t.state for t in tracks],
        tracks=tracks,
        initialisation=init_info,
        timings=timings,
        warnings=warnings,
        rig=seq.rig,
        observations=observations,
        silhouettes=kept if refine else None,
    )
    if o.fit:
        t2 = time.perf_counter()
        shape_model = body.default_body("shape")
        states = [fit.transfer_state(tracking_model, shape_model, t.state) for t in tracks]
        subsampled = fit_observations(observations, o.fit_points, tracking_model, [t.state for t in tracks])
        result.fit = fit.fit_sequence(shape_model, subsampled, states, fit_options(o, len(frames)),
                                      progress=stage("fit"), unseen=[t.held for t in tracks])
        result.model, result.states = shape_model, result.fit.states
        timings["fitting_s"] = time.perf_counter() - t2
        if second_pass:
            # §3.1 once more: the sequence tracked again with the fitted body (its skeleton and
            # shape parameters on the tracking model) from the fitted initial frame, then fitted
            # again from that tracking (Options.second_pass)
            t3 = time.perf_counter()
            start = fit.transfer_state(shape_model, tracking_model, result.states[at])
            again = _track_sequence(tracking_model, list(zip(frames, observations, strict=True)), start, at,
                                    stage("track again"), tracker_options)
            again = bridge_held(again, StateLayout(tracking_model))
            timings["second_tracking_ms_per_frame"] = 1000 * (time.perf_counter() - t3) / len(frames)
            t4 = time.perf_counter()
            states = [fit.transfer_state(tracking_model, shape_model, t.state) for t in again]
            second = fit.fit_sequence(shape_model, subsampled, states, fit_options(o, len(frames)),
                                      progress=stage("fit again"), unseen=[t.held for t in again])
            timings["second_fitting_s"] = time.perf_counter() - t4
            # kept if it explains the data better (the paper's choice by residual, §3.5, for a
            # whole pass): both fits' data costs with the first's weights (data_costs)
            costs = data_costs(shape_model, subsampled, result.fit.states, second.states,
                               [t.held for t in tracks])
            result.second_pass = {"kept": costs[1] < costs[0], "first_data_cost": costs[0],
                                  "second_data_cost": costs[1]}
            result.first_fit, result.first_tracks = result.fit, result.tracks
            if result.second_pass["kept"]:
                result.fit, result.tracks, result.states = second, again, second.states
    timings["total_s"] = time.perf_counter() - t0
    return result


def data_costs(model, observations, first, second, unseen=None):
    """The global fit's data cost (problem.fitting_options) of two sets of per-frame states
    of `model`, each frame's Eq. 13 coefficients and regulariser weights fixed at `first`,
    and the parts moved by the DoFs unseen[f] taking no silhouette rays (fit.fit_sequence):
    the two fits judged by the same measure."""
    from .solver.fit import unseen_parts
    from .solver.problem import Problem, fitting_options

    options = fitting_options()
    costs = np.zeros(2)
    for obs, a, b, parts in zip(observations, first, second, unseen_parts(model, unseen, len(first)),
                                strict=True):
        problem = Problem(model, obs, "pose", options, parts)
        problem.start(a)  # its pass at `a` is the one evaluate(a) takes (Problem.start)
        costs += [problem.evaluate(a).cost, problem.evaluate(b, want=False).cost]
    return float(costs[0]), float(costs[1])


def fit_options(o, n_frames):
    """solver.fit.FitOptions of the global fit for pipeline Options `o` and `n_frames` frames
    (`./mocap track` and the Blender fit operator)."""
    from .solver import fit

    return fit.FitOptions(
        max_iterations=o.fit_iterations,
        velocity=o.smoothness,
        acceleration=o.smoothness,
        anchor=o.pose_anchor,
        shared_prior=o.body_prior,
        prior_factors={f"skeleton.{w}": o.body_prior_widths for w in ("hip_width", "shoulder_width")},
        informative_frames=o.informative_frames if n_frames > o.informative_frames else 0,
    )


def track_options(overrides):
    """solver.track.TrackOptions whose solver options have `overrides` (a dict or None);
    an unknown name is an InputError."""
    from .solver import track

    options = track.TrackOptions()
    if overrides:
        known = {f.name for f in dataclasses.fields(options.solver)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise InputError(f"pipeline.Options.tracking: unknown solver option(s) {', '.join(unknown)}")
        options.solver = dataclasses.replace(options.solver, **overrides)
    return options


def _track_sequence(model, pairs, start, at, progress, options):
    """From the initialised frame `at` forwards, then backwards to the first frame."""
    from .solver import track
    from .solver.appearance import Appearance

    # the backward pass goes on with the parts' colours the forward pass learnt (as the
    # add-on's track session does, one tracker for both)
    colours = Appearance(model.n_parts)
    forward = track.track(model, pairs[at:], start, options, progress=progress, start_frame=True,
                          appearance=colours)
    backward = track.track(model, pairs[:at][::-1], start, options, appearance=colours) if at else []
    return backward[::-1] + forward


def _track_refining(seq, frames, params, model, start, at, cameras, progress, kinds, kept, options):
    """Track with model-driven silhouettes: at each frame the predicted body, projected into
    each camera of `cameras`, seeds capture.segmentation.refine_with_prior (GrabCut; blobs no
    body explains are dropped); the frame's observations come from those masks.  Returns
    (tracks, solver observations) in frame order; `kept` (a dict) receives the masks."""
    from functools import partial

    from .capture import observations as capture_observations
    from .solver import lm

    observed = {}

    def observe(i, predicted):
        state = predicted
        for k in range(REFINE_PASSES):
            masks = refined_frame_masks(seq, i, model, state, cameras)
            captured = capture_observations.frame_observations(seq, i, params, masks=masks)
            observed[i] = only(solver_observations(captured, seq.rig), kinds)
            if k + 1 < REFINE_PASSES:  # the body fitted to these masks seeds the next ones
                state = lm.solve(model, observed[i], state, "pose", options.solver).x
        if kept is not None:
            kept[i] = masks
        return observed[i]

    tracks = _track_sequence(model, [(i, partial(observe, i)) for i in frames], start, at, progress, options)
    return tracks, [observed[i] for i in frames]


def refined_cameras(seq, mode):
    """Cameras whose silhouettes the body model refines (Options.refine_silhouettes)."""
    if mode == "off":
        return []
    if mode == "on":
        return list(seq.cameras)
    if mode != "auto":
        raise InputError(f"refine_silhouettes = {mode!r}: expected 'auto', 'on' or 'off'")
    return [cam for cam in seq.cameras if cam not in seq.masks and cam not in seq.backgrounds]


def refined_frame_masks(seq, i, model, state, cameras):
    """{camera: bool mask} of frame i: the body at `state` projected into each camera
    (overlay.model_mask) seeds capture.segmentation.refine_with_prior (GrabCut over the
    image; blobs that the body does not explain, e.g. other people, are dropped)."""
    from .capture import segmentation
    from .overlay import model_mask

    return {cam: segmentation.refine_with_prior(seq.image(cam, i), model_mask(model, state, seq.rig[cam]) > 0)
            for cam in cameras if seq.has_frame(cam, i)}


def _stages(progress, weights):
    """Sub-progress callbacks mapping each stage's 0..1 onto its share of the whole."""
    starts, acc = {}, 0.0
    for name, w in weights.items():
        starts[name] = acc
        acc += w

    def stage(name):
        if progress is None:
            return None
        return lambda f, msg="": progress(starts[name] + weights[name] * f, f"{name}: {msg}")

    return stage


# ----------------------------------------------------------------------------- outputs


def in_view(rig):
    """in_view(c, X) -> bool[n]: world points X in front of camera c of `rig` and inside its
    image (solver.visibility.part_visible_fractions)."""
    cameras = list(rig)

    def test(c, X):
        camera = cameras[c]
        front = camera.to_camera(X)[:, 2] > 1e-6
        uv = camera.project(X)
        w, h = camera.size
        return front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)

    return test


def joint_visibility(model, states, rig):
    """[n_states, n_named]: how much of the parts meeting at each named joint a camera of
    `rig` sees at each of `model`'s `states` (solver.visibility.joint_visibility), or None
    without a rig.  Below solver.visibility.SEEN the joint is the model's guess: a limb hidden
    behind the body (the walk's far arm from a stereo pair on one side) or out of view."""
    from .solver.visibility import joint_visibility as visibility

    if rig is None or not len(rig):
        return None
    centres = [camera.center for camera in rig]
    test = in_view(rig)
    return np.array([visibility(model, x, centres, test) for x in states]).reshape(
        len(states), len(model.named_joint_names))


def joints3d(result, seen=None):
    """The joints3d.json document: every frame's named joints in the calibration's world frame,
    with, given the rig, the visibility of each joint (`seen`, else joint_visibility)."""
    from .solver.kinematics import named_joint_positions

    seen = joint_visibility(result.model, result.states, result.rig) if seen is None else seen
    frames = []
    for k, (i, t, x) in enumerate(zip(result.frames, result.tracks, result.states, strict=True)):
        frame = {"index": int(i), "status": t.status,
                 "joints": np.round(named_joint_positions(result.model, x), 5).tolist()}
        if seen is not None:
            frame["visible"] = np.round(seen[k], 2).tolist()
        frames.append(frame)
    return {"units": "m", "frame_rate": result.fps, "joint_names": list(result.model.named_joint_names),
            "frames": frames}


def package_version():
    """The extension's version, from blender_manifest.toml (the one place it is written)."""
    import tomllib

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "blender_manifest.toml")
    try:
        with open(path, "rb") as f:
            return str(tomllib.load(f)["version"])
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return "unknown"


def library_versions():
    """Python's and the libraries' versions the results were computed with (Blender's only
    if it is loaded: the pipeline itself never imports bpy)."""
    import sys

    versions = {"python": platform.python_version(), "numpy": np.__version__}
    for name, module in (("numba", "numba"), ("scipy", "scipy"), ("opencv", "cv2")):
        try:
            versions[name] = __import__(module).__version__
        except ImportError:
            pass
    if "bpy" in sys.modules:
        versions["blender"] = sys.modules["bpy"].app.version_string
    return versions


def report(result, seen=None):
    """The report.json document; `seen` (joint_visibility) lists per frame the joints no camera
    sees."""
    from . import __name__ as package
    from .solver.visibility import SEEN

    statuses = [t.status for t in result.tracks]
    rep = {
        "sequence": result.sequence,
        "package": package,
        "version": package_version(),
        "versions": library_versions(),
        "frames": len(result.frames),
        "timings": result.timings,
        "initialisation": result.initialisation,
        "status_counts": {s: statuses.count(s) for s in ("tracked", "recovered", "lost")},
        "warnings": result.warnings,
        "per_frame": [
            {
                "index": int(t.index),
                "status": t.status,
                "start": t.start,
                "bridged": t.bridged,
                # DoFs no observation saw (held by the tracker), and those of them interpolated
                # between the frames that saw them (solver.track.bridge_held)
                "held": list(t.held),
                "interpolated": list(t.interpolated),
                # named joints no camera sees at the result (joints3d.json "visible" < SEEN)
                "hidden": [] if seen is None else [
                    n for n, v in zip(result.model.named_joint_names, seen[k], strict=True) if v < SEEN],
                "distance_m": round(t.distance, 5) if np.isfinite(t.distance) else None,
                "inlier_ratio": round(t.inlier_ratio, 4),
                "iterations": t.iterations,
                "points": t.n_points,
                "rays": t.n_rays,
                "ms": round(1000 * t.seconds, 2),
            }
            for k, t in enumerate(result.tracks)
        ],
    }
    if result.fit is not None:
        f = result.fit
        rep["fit"] = {
            "status": f.status.name,
            "iterations": f.iterations,
            "initial_cost": f.initial_cost,
            "cost": f.cost,
            "informative_frames": [int(result.frames[k]) for k in f.informative_frames],
        }
        if result.second_pass is not None:
            rep["fit"]["second_pass"] = result.second_pass
    return rep


def write(result, out_dir, progress=None, overlays=True):
    """Write every result file into `out_dir`; returns {name: path}."""
    from .solver import body

    os.makedirs(out_dir, exist_ok=True)
    paths = {}

    def dump(name, data):
        path = os.path.join(out_dir, name)
        tmp = path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=1)
        os.replace(tmp, path)
        paths[name] = path

    seen = joint_visibility(result.model, result.states, result.rig)
    if seen is not None:  # as joints3d.json has it, so that its flags and report.json's agree
        seen = np.round(seen, 2)
    dump("joints3d.json", joints3d(result, seen))
    paths["body.json"] = str(
        body.save_body(result.model, os.path.join(out_dir, "body.json"), result.states[0])
    )
    from .solver.state import StateLayout

    layout = StateLayout(result.model)
    motion = os.path.join(out_dir, "motion.npz")
    np.savez(
        motion,
        frames=np.array(result.frames),
        state_names=np.array(layout.names[: layout.n_pose]),
        pose=np.array([x[: layout.n_pose] for x in result.states]),
        status=np.array([t.status for t in result.tracks]),
    )
    paths["motion.npz"] = motion
    if overlays and result.rig is not None:
        from . import overlay

        paths.update(overlay.write_overlays(result, out_dir, progress=progress, seen=seen))
    dump("report.json", report(result, seen))
    return paths


# ----------------------------------------------------------------------------- CLI


def write_blender_results(result, out_dir):
    """OUT/result.blend, result.glb, result.fbx through Blender (bpy: ./mocap's Blender as a
    Python module, or the running Blender of `blender --command mocap`)."""
    from .scene import build

    return build.save_results(result, out_dir)


def track_main(args):
    options = Options(frames=args.frames, init_file=args.init, fit=not args.no_fit)
    progress = TerminalProgress("track", args.quiet)
    result = run(args.sequence, options, progress)
    paths = write(result, args.out, progress=TerminalProgress("overlays", args.quiet))
    paths.update(write_blender_results(result, args.out))
    _print_summary(result, args.out, paths, args.quiet)
    return 0


def demo_main(args):
    """The whole pipeline on the bundled demo sequence (demo/)."""
    if not os.path.isdir(DEMO_SEQUENCE):
        raise InputError(f"the bundled demo sequence is missing: {DEMO_SEQUENCE}", path=DEMO_SEQUENCE)
    progress = TerminalProgress("demo", args.quiet)
    result = run(DEMO_SEQUENCE, Options(), progress)
    paths = write(result, args.out, progress=TerminalProgress("overlays", args.quiet))
    paths.update(write_blender_results(result, args.out))
    _print_summary(result, args.out, paths, args.quiet)
    truth = os.path.join(DEMO_SEQUENCE, "ground_truth", "joints3d.json")
    if os.path.isfile(truth):
        from .accuracy import compare_joints

        scores = compare_joints(paths["joints3d.json"], truth)
        print(
            f"accuracy against the demo's ground truth: MPJPE {1000 * scores['mpjpe']:.1f} mm over the "
            f"12 limb joints, PA-MPJPE {1000 * scores['pa_mpjpe']:.1f} mm, worst frame "
            f"{1000 * scores['worst_frame']:.1f} mm"
        )
    return 0


def _print_summary(result, out_dir, paths, quiet):
    statuses = [t.status for t in result.tracks]
    print(
        f"{len(result.frames)} frames: {statuses.count('tracked')} tracked, {statuses.count('recovered')} "
        f"recovered, {statuses.count('lost')} lost"
    )
    for w in result.warnings[:10]:
        print(f"warning: {w}")
    for name in sorted(paths):
        print(f"  {name}: {paths[name]}")
    print(f"results in {out_dir}")
