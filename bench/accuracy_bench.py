"""`./mocap bench accuracy`: the whole pipeline against ground truth on rendered sequences.

Sequences (rendered once by synth/ with Cycles, cached in .cache/bench_sequences keyed by
their parameters): a walk with crossing legs, upper-body arm motion like the paper's
Fig. 10, and a fast motion (the CMU jumps at three times their speed), 640x480, two cameras
(stereo), and the ring4 rig of issue 9 (16 frames of the walk, 4 portrait 540x960 cameras
60 deg apart -- three verged stereo pairs -- with lens distortion, a second person behind,
no clean plate; and the same rendered at the issue's 1080x1920, run at working_scale 0.5);
the detailed (~230-primitive) body with perturbed proportions as the
truth.  The rendered depth maps are ground truth and never used (CAPTURE).

Runs (RUNS): every sequence; the walk with points only and silhouettes only (what each
observation type is worth); the ring with its true masks (all observations, points from
its 60-degree pairs only, silhouettes only) and without them (silhouettes refined by the
model), and without them with the visibility weighting of solver/visibility.py (off by
default: this run shows why).  Per run: MPJPE over the 12 limb joints, PA-MPJPE,
worst-frame error, bone-length error of the fitted body, lost frames and stage timings;
for tracking alone and after the fit.  seed_spread: the stereo sequences and the ring again
with other capture samples (single runs depend strongly on the sample).

Per run also the fit started at the truth (fit_from_truth: the true poses and body, the
run's own observations and fit options): the floor of the fitted MPJPE, what the capture
and the fit's terms allow with a perfect tracking.

Automatic initialisation (no init.json, pipeline.automatic_state): on every sequence, from
several start frames, the state it finds for the start frame is scored against the truth
(mean error of the 12 limb joints, and the facing direction); a trial succeeds when the
error is below AUTO_INIT_MAX_ERROR and the facing within AUTO_INIT_MAX_FACING.
"""

import contextlib
import hashlib
import json
import os
import sys
import tempfile
import time

import numpy as np

from .. import accuracy, pipeline
from ..solver import body

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.path.join(ROOT, ".cache", "bench_sequences")
SEQUENCES = {
    "walk": dict(motion="walk", frames=(0, 30)),
    "arms": dict(motion="arms", frames=(0, 30)),
    "fast": dict(motion="fast", frames=(0, 24)),
    # issue 9: 4 portrait cameras 60 deg apart (no stereo pair), lens distortion, a second
    # person walking behind, no clean plate
    "ring4": dict(motion="walk", frames=(0, 16), rig="ring4", resolution=(540, 960)),
    # the same at the full 1080x1920, run at working_scale 0.5 (capture/sequence.py);
    # 2 samples per pixel = the 8 of "ring4" per working pixel
    "ring4_hd": dict(motion="walk", frames=(0, 16), rig="ring4", resolution=(1080, 1920), samples=2),
}
# bumped when synth/ changes what a motion generates, so that cached sequences are rendered
# again: 2 = the CMU file's leading T-pose skipped (synth.motions.reference_frames)
MOTION_VERSION = {"fast": 2}
# sequences run at a working resolution: SEQ/capture.toml gets this working_scale
WORKING_SCALE = {"ring4_hd": 0.5}
# what each run uses: the depth maps synth/ writes are ground truth, never input
CAPTURE = {"depth_cameras": False}
# (label, sequence, pipeline options, without the true masks): the value of each observation
# type side by side, and the ring without its true masks (silhouettes refined by the model)
RUNS = (
    ("walk", "walk", {}, False),
    ("walk_points_only", "walk", {"observations": "points"}, False),
    ("walk_silhouettes_only", "walk", {"observations": "silhouettes"}, False),
    ("arms", "arms", {}, False),
    ("fast", "fast", {}, False),
    ("ring4_true_masks", "ring4", {}, False),
    ("ring4_points_only", "ring4", {"observations": "points"}, False),
    ("ring4_silhouettes_only", "ring4", {"observations": "silhouettes"}, False),
    ("ring4", "ring4", {"keep_silhouettes": True}, True),
    # the 1080x1920 images, run at half resolution (SEQ/capture.toml working_scale)
    ("ring4_hd", "ring4_hd", {"keep_silhouettes": True}, True),
    # visibility weighting (solver/visibility.py), off by default: what it does to the ring
    ("ring4_visibility", "ring4", {"tracking": {"visibility": True, "visibility_floor": 0.1}}, True),
)
# capture seeds (which points and rays each frame samples) of the repeat runs: single runs
# of these sequences depend strongly on the sample (the far arm's fate, the ring's refined
# silhouettes), so they are also run with these seeds and their spread reported
SPREAD_SEEDS = (1, 2, 3)
AUTO_INIT_STARTS = (0, 12)             # start frames of the automatic-initialisation trials
AUTO_INIT_MAX_ERROR = 0.10            # m, mean over the 12 limb joints at the start frame
AUTO_INIT_MAX_FACING = 45.0           # degrees between the found and the true facing direction
BONES = ("upper_arm_length", "lower_arm_length", "thigh_length", "shin_length", "shoulder_width", "hip_width")


def sequence_folder(name, quick):
    """(cache folder, synth.generate parameters) of sequence `name`: the folder is keyed by
    the parameters."""
    params = dict(samples=8, level="shape", seed=1)
    params.update(SEQUENCES[name])
    params.setdefault("resolution", (640, 480))
    if quick:
        params["resolution"] = tuple(v // 2 for v in params["resolution"])
        params["frames"] = (params["frames"][0], params["frames"][0] + 8)
    keyed = dict(params)
    # the subject is made from the bundled body model: a changed model renders them again
    with open(body.DATA_DIR / body.LEVELS[params["level"]], "rb") as f:
        keyed["body_sha1"] = hashlib.sha1(f.read()).hexdigest()
    if params["motion"] in MOTION_VERSION:
        keyed["motion_version"] = MOTION_VERSION[params["motion"]]
    key = hashlib.sha1(json.dumps(keyed, sort_keys=True).encode()).hexdigest()[:12]
    return os.path.join(CACHE, f"{name}-{key}"), params


def sequence(name, quick):
    """The cached sequence folder of `name` (rendered if missing)."""
    from ..synth.generate import generate

    folder, params = sequence_folder(name, quick)
    if not os.path.isfile(os.path.join(folder, "ground_truth", "joints3d.json")):
        os.makedirs(CACHE, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=f"{name}-", dir=CACHE)
        with _stdout_to_stderr():  # Blender prints "Saved: ..." per render; keep --json clean
            generate(tmp, **params)
        os.replace(tmp, folder)
    settings = os.path.join(folder, "capture.toml")
    if name in WORKING_SCALE and not os.path.isfile(settings):
        with open(settings, "w") as f:
            f.write(f"working_scale = {WORKING_SCALE[name]}\n")
    return folder


@contextlib.contextmanager
def _stdout_to_stderr():
    """Route file descriptor 1 (where Blender's C code prints) to stderr for a while."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def bone_errors(result, truth_body):
    """Relative error of the fitted skeleton parameters against the true body's."""
    with open(truth_body, encoding="utf-8") as f:
        truth = {p["name"]: p["value"] for p in json.load(f)["skeleton_parameters"]}
    from ..solver.state import StateLayout

    layout = StateLayout(result.model)
    x = result.states[0]
    return {b: abs(x[layout.index(f"skeleton.{b}")] / truth[b] - 1) for b in BONES if b in truth}


def _mm(value):
    return None if value is None else 1000 * value


def truth_seen(folder, rig):
    """{frame index: bool per accuracy.LIMB_JOINTS}: which limb joints a camera of `rig` sees
    at the true pose (ground_truth/body.json and motion.npz; pipeline.joint_visibility), or
    None."""
    from ..solver.visibility import SEEN

    motion = os.path.join(folder, "ground_truth", "motion.npz")
    if rig is None or not os.path.exists(motion):
        return None
    model = body.load_body(os.path.join(folder, "ground_truth", "body.json"))
    data = np.load(motion)
    idx = [model.named_joint_names.index(j) for j in accuracy.LIMB_JOINTS]
    seen = pipeline.joint_visibility(model, data["states"], rig)
    if seen is None:
        return None
    return {int(i): v[idx] >= SEEN for i, v in zip(data["frames"], seen, strict=True)}


def truth_joints(folder):
    """{frame index: [16, 3]} and the joint names of a sequence's ground truth."""
    with open(os.path.join(folder, "ground_truth", "joints3d.json"), encoding="utf-8") as f:
        data = json.load(f)
    return {int(fr["index"]): np.asarray(fr["joints"], float) for fr in data["frames"]}, data["joint_names"]


def forward_direction(joints, names):
    """Horizontal forward direction from named joints: the body's left (l_hip - r_hip) x up
    (the model faces -Y with its left along +X: X x Z = -Y)."""
    left = joints[names.index("l_hip")] - joints[names.index("r_hip")]
    f = np.cross(left, [0.0, 0.0, 1.0])[:2]
    return f / max(np.linalg.norm(f), 1e-12)


def initialisation_error(model, x, truth, names):
    """(mean limb-joint error m, facing error degrees) of state x against truth joints [16, 3]."""
    from ..solver.kinematics import named_joint_positions

    J = named_joint_positions(model, x)
    own = list(model.named_joint_names)
    ip, it = [own.index(j) for j in accuracy.LIMB_JOINTS], [names.index(j) for j in accuracy.LIMB_JOINTS]
    error = float(np.linalg.norm(J[ip] - truth[it], axis=1).mean())
    cos = float(np.clip(forward_direction(J, own) @ forward_direction(truth, names), -1.0, 1.0))
    return error, float(np.degrees(np.arccos(cos)))


def auto_init_trials(result, folder, starts=AUTO_INIT_STARTS):
    """Automatic initialisation from each start frame of a pipeline result's observations."""
    truth, names = truth_joints(folder)
    trials = []
    for k in starts:
        if k + 2 > len(result.frames):
            continue
        t = time.perf_counter()
        x = pipeline.automatic_state(result.tracking_model, result.observations[k:])
        error, facing = initialisation_error(result.tracking_model, x, truth[result.frames[k]], names)
        trials.append({
            "frame": int(result.frames[k]),
            "limb_error_mm": 1000 * error,
            "facing_error_deg": facing,
            "succeeded": bool(error < AUTO_INIT_MAX_ERROR and facing < AUTO_INIT_MAX_FACING),
            "seconds": time.perf_counter() - t,
        })
    return trials


def without_masks(folder):
    """A copy of a sequence without its true masks and depth (what a user would have), made once."""
    import shutil

    bare = folder + "-no-masks"
    if not os.path.isfile(os.path.join(bare, "ground_truth", "joints3d.json")):
        tmp = bare + ".tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(folder, tmp, ignore=shutil.ignore_patterns("masks", "depth", ".cache"))
        os.replace(tmp, bare)
    return bare


def silhouette_iou(silhouettes, bare_folder):
    """Per camera: mean and worst IoU of the refined masks against the true masks of the
    sequence `bare_folder` was copied from."""
    from ..capture import segmentation, sequence

    truth = sequence.open(bare_folder[:-len("-no-masks")])
    per_camera = {}
    for i, masks in silhouettes.items():
        for cam, m in masks.items():
            per_camera.setdefault(cam, []).append(segmentation.iou(m, truth.mask(cam, i)))
    return {cam: {"mean": float(np.mean(v)), "worst": float(np.min(v))} for cam, v in per_camera.items()}


def evaluate(folder, options=None, capture=None):
    """Scores of tracking alone and after the fit, from one run of the pipeline (and the
    pipeline's Result); `capture` adds capture parameters to CAPTURE."""
    import dataclasses

    t = time.perf_counter()
    fitted = pipeline.run(folder, pipeline.Options(fit=True, capture=dict(CAPTURE, **(capture or {})),
                                                   **(options or {})))
    seconds = time.perf_counter() - t
    tracked = dataclasses.replace(
        fitted, model=fitted.tracking_model, states=[t.state for t in fitted.tracks], fit=None
    )
    out = {}
    seen = truth_seen(folder, fitted.rig)
    for stage, result in (("tracking", tracked), ("fitted", fitted)):
        scores = joint_scores(result, folder, seen)
        bones = bone_errors(result, os.path.join(folder, "ground_truth", "body.json"))
        out[stage] = {
            "mpjpe_mm": 1000 * scores["mpjpe"],
            "pa_mpjpe_mm": 1000 * scores["pa_mpjpe"],
            "worst_frame_mm": 1000 * scores["worst_frame"],
            "worst_frame": scores["worst_frame_index"],
            # over the joints the true pose shows to a camera, and the hidden ones
            "seen_mpjpe_mm": _mm(scores.get("mpjpe_seen")),
            "unseen_mpjpe_mm": _mm(scores.get("mpjpe_unseen")),
            "seen_fraction": scores.get("seen_fraction"),
            # the same split by the result's own "visible" flags (what a user gets)
            "flagged_seen_mpjpe_mm": _mm(scores.get("flagged_mpjpe_seen")),
            "flagged_seen_fraction": scores.get("flagged_seen_fraction"),
            "bone_length_error_max": max(bones.values()),
            "bone_length_errors": bones,
            "lost_frames": sum(t.status == "lost" for t in result.tracks),
            "frames": len(result.frames),
        }
    if fitted.silhouettes:  # the masks the model refined, against the true ones (issue 9)
        out["silhouette_iou"] = silhouette_iou(fitted.silhouettes, folder)
    out["timings"] = {k: round(v, 3) for k, v in fitted.timings.items()}
    out["seconds"] = seconds
    out["options"] = dict(options or {})
    return out, fitted


def joint_scores(result, folder, seen):
    """accuracy.compare_joints of pipeline result `result`'s joints3d.json against the
    sequence's ground truth (`seen`: truth_seen)."""
    truth = os.path.join(folder, "ground_truth", "joints3d.json")
    with tempfile.TemporaryDirectory() as tmp:
        return accuracy.compare_joints(pipeline.write(result, tmp, overlays=False)["joints3d.json"], truth,
                                       seen=seen)


def fit_from_truth(folder, result, options=None):
    """The global fit started at the truth: every frame's true pose and the true body
    (SEQ/ground_truth/), fitted to the observations of pipeline result `result` (the same
    per-frame subsample the pipeline's fit draws) with the pipeline's fit options (`options`:
    pipeline.Options fields) and its tracker's held DoFs (fit.fit_sequence's `unseen`).  The
    tracking can at best hand the fit the truth, so its MPJPE
    is the floor of the fitted MPJPE: what the capture and the fit's terms allow (README
    "Results", session 22).  {"mpjpe_mm", "seen_mpjpe_mm", "unseen_mpjpe_mm",
    "start_mpjpe_mm" (the truth itself: 0), "per_joint_mm", "seconds"}."""
    import dataclasses

    from ..solver import fit
    from ..solver.kinematics import named_joint_positions

    t = time.perf_counter()
    o = pipeline.Options(**(options or {}))
    model = body.load_body(os.path.join(folder, "ground_truth", "body.json"))
    data = np.load(os.path.join(folder, "ground_truth", "motion.npz"))
    row = {int(i): k for k, i in enumerate(data["frames"])}
    start = [np.asarray(data["states"][row[i]], float) for i in result.frames]
    # the pipeline's own points, their parts' colours learnt at the true states
    observations = pipeline.fit_observations(result.observations, o.fit_points, model, start)
    # the limbs the run's tracker held take no silhouette rays, as in the run's own fit
    fitted = fit.fit_sequence(model, observations, start, pipeline.fit_options(o, len(result.frames)),
                              unseen=[t.held for t in result.tracks])
    s = joint_scores(dataclasses.replace(result, model=model, states=fitted.states, fit=None), folder,
                     truth_seen(folder, result.rig))
    joints, names = truth_joints(folder)
    own = list(model.named_joint_names)
    ip, it = [own.index(j) for j in accuracy.LIMB_JOINTS], [names.index(j) for j in accuracy.LIMB_JOINTS]

    def errors(states):  # [frames, limb joints], metres
        return np.array([np.linalg.norm(named_joint_positions(model, x)[ip] - joints[i][it], axis=1)
                         for i, x in zip(result.frames, states, strict=True)])

    by_joint = dict(zip(accuracy.LIMB_JOINTS, np.round(1000 * errors(fitted.states).mean(axis=0), 1).tolist(),
                        strict=True))
    return {"mpjpe_mm": 1000 * s["mpjpe"], "seen_mpjpe_mm": _mm(s.get("mpjpe_seen")),
            "unseen_mpjpe_mm": _mm(s.get("mpjpe_unseen")), "start_mpjpe_mm": 1000 * errors(start).mean(),
            "per_joint_mm": by_joint, "seconds": time.perf_counter() - t}


def seed_spread(results, labels=("walk", "arms", "fast", "ring4_true_masks", "ring4", "ring4_hd")):
    """Fitted MPJPE of runs (RUNS labels) with the default sample (seed 0, from `results`)
    and with each of SPREAD_SEEDS: {label: {"seeds", "fitted_mm", "mean", "min", "max"}}."""
    runs = {r[0]: r for r in RUNS}
    spread = {}
    for label in labels:
        _, name, options, bare = runs[label]
        folder = sequence(name, False)
        seeds, values = [0], [results[label]["fitted"]["mpjpe_mm"]]
        for seed in SPREAD_SEEDS:
            scores, _ = evaluate(without_masks(folder) if bare else folder, options, capture={"seed": seed})
            seeds.append(seed)
            values.append(scores["fitted"]["mpjpe_mm"])
        spread[label] = {"seeds": seeds, "fitted_mm": [round(v, 1) for v in values],
                         "mean": round(float(np.mean(values)), 1), "min": round(min(values), 1),
                         "max": round(max(values), 1)}
    return spread


def run(quick=False):
    results, auto = {}, {}
    for label, name, options, bare in RUNS[:1] if quick else RUNS:
        folder = sequence(name, quick)
        used = without_masks(folder) if bare else folder
        results[label], fitted = evaluate(used, options)
        # the same observations fitted from the truth: the floor of the fitted MPJPE
        results[label]["fit_from_truth"] = fit_from_truth(used, fitted, options)
        if label in ("walk", "arms", "fast"):  # the stereo sequences: automatic initialisation
            auto[label] = auto_init_trials(fitted, folder)
    results["summary"] = {
        name: {
            "mpjpe_mm_fitted": r["fitted"]["mpjpe_mm"],
            "mpjpe_mm_tracking": r["tracking"]["mpjpe_mm"],
            # over the joint-frames a camera sees at the true pose, and their share
            "seen_mpjpe_mm_fitted": r["fitted"]["seen_mpjpe_mm"],
            "seen_fraction": r["fitted"]["seen_fraction"],
            "lost_frames": r["fitted"]["lost_frames"],
            # the fit started at the true poses and body (fit_from_truth): what the data allow
            "mpjpe_mm_fit_from_truth": r["fit_from_truth"]["mpjpe_mm"],
        }
        for name, r in results.items()
    }
    results["summary"]["mean_mpjpe_mm_fitted"] = float(
        np.mean([v["mpjpe_mm_fitted"] for v in results["summary"].values()])
    )
    if not quick:
        results["seed_spread"] = seed_spread(results)
    trials = [dict(t, sequence=name) for name, ts in auto.items() for t in ts]
    results["auto_init"] = {
        "trials": len(trials),
        "succeeded": sum(t["succeeded"] for t in trials),
        "rate": sum(t["succeeded"] for t in trials) / max(len(trials), 1),
        "criteria": {"limb_error_mm_below": 1000 * AUTO_INIT_MAX_ERROR,
                     "facing_error_deg_below": AUTO_INIT_MAX_FACING},
        "failed": [t for t in trials if not t["succeeded"]],
    }
    return results
