"""`./mocap bench accuracy`: the whole pipeline against ground truth on rendered sequences.

Sequences (rendered once by synth/ with Cycles, cached in .cache/bench_sequences keyed by
their parameters): a walk with crossing legs, upper-body arm motion like the paper's
Fig. 10, and a fast motion (the CMU jumps at three times their speed), 640x480, two cameras,
the detailed (~230-primitive) body with perturbed proportions as the truth.  Per sequence: MPJPE over the 12
limb joints, PA-MPJPE, worst-frame error, bone-length error of the fitted body, lost
frames and stage timings; for tracking alone and after the fit.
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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.path.join(ROOT, ".cache", "bench_sequences")
SEQUENCES = {
    "walk": dict(motion="walk", frames=(0, 30)),
    "arms": dict(motion="arms", frames=(0, 30)),
    "fast": dict(motion="fast", frames=(0, 24)),
}
BONES = ("upper_arm_length", "lower_arm_length", "thigh_length", "shin_length", "shoulder_width", "hip_width")


def sequence(name, quick):
    """The cached sequence folder of `name` (rendered if missing)."""
    from ..synth.generate import generate

    params = dict(
        SEQUENCES[name],
        resolution=(320, 240) if quick else (640, 480),
        samples=8,
        level="shape",
        seed=1,
    )
    if quick:
        params["frames"] = (params["frames"][0], params["frames"][0] + 8)
    key = hashlib.sha1(json.dumps(params, sort_keys=True).encode()).hexdigest()[:12]
    folder = os.path.join(CACHE, f"{name}-{key}")
    if not os.path.isfile(os.path.join(folder, "ground_truth", "joints3d.json")):
        os.makedirs(CACHE, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=f"{name}-", dir=CACHE)
        with _stdout_to_stderr():  # Blender prints "Saved: ..." per render; keep --json clean
            generate(tmp, **params)
        os.replace(tmp, folder)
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


def evaluate(folder):
    """Scores of tracking alone and after the fit, from one run of the pipeline."""
    import dataclasses

    t = time.perf_counter()
    fitted = pipeline.run(folder, pipeline.Options(fit=True))
    seconds = time.perf_counter() - t
    tracked = dataclasses.replace(
        fitted, model=fitted.tracking_model, states=[t.state for t in fitted.tracks], fit=None
    )
    out = {}
    for stage, result in (("tracking", tracked), ("fitted", fitted)):
        with tempfile.TemporaryDirectory() as tmp:
            paths = pipeline.write(result, tmp, overlays=False)
            scores = accuracy.compare_joints(
                paths["joints3d.json"], os.path.join(folder, "ground_truth", "joints3d.json")
            )
        bones = bone_errors(result, os.path.join(folder, "ground_truth", "body.json"))
        out[stage] = {
            "mpjpe_mm": 1000 * scores["mpjpe"],
            "pa_mpjpe_mm": 1000 * scores["pa_mpjpe"],
            "worst_frame_mm": 1000 * scores["worst_frame"],
            "worst_frame": scores["worst_frame_index"],
            "bone_length_error_max": max(bones.values()),
            "bone_length_errors": bones,
            "lost_frames": sum(t.status == "lost" for t in result.tracks),
            "frames": len(result.frames),
        }
    out["timings"] = {k: round(v, 3) for k, v in fitted.timings.items()}
    out["seconds"] = seconds
    return out


def run(quick=False):
    results = {}
    for name in ["walk"] if quick else list(SEQUENCES):
        results[name] = evaluate(sequence(name, quick))
    results["summary"] = {
        name: {
            "mpjpe_mm_fitted": r["fitted"]["mpjpe_mm"],
            "mpjpe_mm_tracking": r["tracking"]["mpjpe_mm"],
            "lost_frames": r["fitted"]["lost_frames"],
        }
        for name, r in results.items()
    }
    results["summary"]["mean_mpjpe_mm_fitted"] = float(
        np.mean([v["mpjpe_mm_fitted"] for v in results["summary"].values()])
    )
    return results
