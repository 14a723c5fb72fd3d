"""Body-model prior masks for the model-refined silhouettes (capture/segmentation.py), and the
measurement of those silhouettes on a rendered sequence (issue 9).  No bpy: solver/ +
capture/ + PyMCubes.

`model_silhouette` rasterises the model's skin f = 0.5 (synth/isosurface.py) projected
through a calibrated camera (with its lens distortion, cv2.projectPoints at every vertex).
`perturbed_state` moves the true pose by about 3 cm / 5 deg (a tracker's error).
`evaluate` computes, per camera, the silhouette IoU against the true masks of
(1) the temporal-median background, (2) MOG2, (3) GrabCut refined with the true body as
prior, (4) the same with the perturbed prior; the median for (3)/(4) is taken with the
prior (dilated) excluded per frame.
"""

import json
import time
from pathlib import Path

import cv2
import numpy as np

from ..capture import calibration, segmentation
from ..solver.body import load_body
from ..solver.kinematics import named_joint_positions
from ..solver.state import StateLayout
from .isosurface import skin_mesh


def model_silhouette(model, x, camera, step=0.01, layout=None, mesh=None):
    """bool (h, w): pixels of `camera` (calibration.Camera) covered by the skin of `model` at `x`."""
    V, F = mesh if mesh is not None else skin_mesh(model, x, step, layout)[:2]
    w, h = camera.size
    z = camera.to_camera(V)[:, 2]
    uv = camera.project(V)
    tri = uv[F]                                                     # [F, 3, 2]
    ok = np.all(z[F] > 0.05, axis=1)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    ok &= np.einsum("ij,ij->i", np.cross(b - a, c - a), camera.center - a) > 0   # front faces: their union
    # is the silhouette of the closed skin
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    ok &= (hi[:, 0] >= -1) & (lo[:, 0] <= w) & (hi[:, 1] >= -1) & (lo[:, 1] <= h)
    # fillConvexPoly also sets the pixels its edges touch: fill at `over` x the resolution, then
    # take the covered fraction of each pixel (> 1/2: the pixel centre is inside, up to 1/(2 over) px)
    over, shift = 4, 4                                              # vertices at 1/16 of a fine pixel
    pts = np.round(((tri[ok] + 0.5) * over - 0.5) * (1 << shift)).astype(np.int32)
    fine = np.zeros((h * over, w * over), np.uint8)
    for t in pts:
        cv2.fillConvexPoly(fine, t, 1, lineType=cv2.LINE_8, shift=shift)
    return cv2.resize(fine.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5


def perturbed_state(model, x, translation=0.03, angle_deg=5.0, joint_deg=0.0, seed=0, layout=None):
    """`x` with the root moved by `translation` m in a random direction and turned by
    `angle_deg` about a random axis (a small change of its three angles), and every joint
    angle changed by +-`joint_deg` (random signs), within the joint limits."""
    layout = layout or StateLayout(model)
    rng = np.random.default_rng(seed)
    y = np.array(x, float)
    d = rng.normal(size=3)
    y[0:3] += translation * d / np.linalg.norm(d)
    a = rng.normal(size=3)
    y[3:6] += np.radians(angle_deg) * a / np.linalg.norm(a)
    n = layout.n_pose
    y[6:n] += np.radians(joint_deg) * rng.choice([-1.0, 1.0], n - 6)
    return np.clip(y, layout.lower, layout.upper)


PRIORS = {"true": None, "rigid_3cm_5deg": (0.03, 5.0, 0.0), "rigid_3cm_5deg_joints_5deg": (0.03, 5.0, 5.0)}


def _iou_stats(pred, truth):
    inter = sum(int(np.count_nonzero(p & t)) for p, t in zip(pred, truth, strict=True))
    union = sum(int(np.count_nonzero(p | t)) for p, t in zip(pred, truth, strict=True))
    per = [segmentation.iou(p, t) for p, t in zip(pred, truth, strict=True)]
    return {"iou": inter / max(union, 1), "min_frame": float(min(per)), "mean_frame": float(np.mean(per))}


def evaluate(seq, frames=None, perturb_seed=0, priors=None, dilate_exclude=0.06, progress=print):
    """IoU table {method: {camera: {"iou" (pooled over frames), "min_frame", "mean_frame"}}} on the
    rendered sequence folder `seq` (synth ring4 layout), timings and the priors' joint errors.

    Methods: "median" (temporal median of all frames, difference + shadows), "mog2",
    "prior:<p>" (the projected model alone), "refined:<p>" (GrabCut from the prior, candidate =
    difference to the median with the dilated prior excluded), "refined_no_bg:<p>" (GrabCut
    from the prior alone), for the priors <p> of `priors` (default `PRIORS`: the true state,
    and perturbed by (translation m, root deg, joint deg))."""
    seq = Path(seq)
    rig = calibration.load(seq / "calibration.toml")
    body = load_body(seq / "ground_truth" / "body.json")
    layout = StateLayout(body)
    states = np.load(seq / "ground_truth" / "motion.npz")["states"]
    frames = list(range(len(states))) if frames is None else list(frames)
    priors = PRIORS if priors is None else priors
    meshes, joint_err = {}, {}
    J = [named_joint_positions(body, states[i], layout) for i in frames]
    for key, p in priors.items():
        xs = [states[i] if p is None else
              perturbed_state(body, states[i], *p, seed=perturb_seed + i, layout=layout) for i in frames]
        d = [np.linalg.norm(named_joint_positions(body, x, layout) - j, axis=1)
             for x, j in zip(xs, J, strict=True)]
        joint_err[key] = {"mean_m": float(np.mean(d)), "max_m": float(np.max(d))}
        meshes[key] = [skin_mesh(body, x, 0.01, layout)[:2] for x in xs]
    table = {}
    seconds = {k: 0.0 for k in ("median", "mog2", "refine", "prior")}

    def put(method, cam, pred, truth):
        table.setdefault(method, {})[cam] = _iou_stats(pred, truth)

    for cam in rig:
        images = [cv2.imread(str(seq / "images" / cam.name / f"{i:06d}.jpg")) for i in frames]
        truth = [cv2.imread(str(seq / "masks" / cam.name / f"{i:06d}.png"), 0) > 0 for i in frames]
        t0 = time.perf_counter()
        bg, _ = segmentation.temporal_median(images)
        put("median", cam.name, [segmentation.median_mask(im, bg) for im in images], truth)
        seconds["median"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        mog = segmentation.Mog2(images)
        put("mog2", cam.name, [mog.mask(im) for im in images], truth)
        seconds["mog2"] += time.perf_counter() - t0
        for key in priors:
            t0 = time.perf_counter()
            pm = [model_silhouette(body, None, cam, mesh=m) for m in meshes[key]]
            seconds["prior"] += time.perf_counter() - t0
            put(f"prior:{key}", cam.name, pm, truth)
            t0 = time.perf_counter()
            refined, _bg = segmentation.model_refined_masks(images, pm, exclude_dilate=dilate_exclude)
            put(f"refined:{key}", cam.name, refined, truth)
            seconds["refine"] += time.perf_counter() - t0
            put(f"refined_no_bg:{key}", cam.name,
                [segmentation.refine_with_prior(im, p) for im, p in zip(images, pm, strict=True)], truth)
        if progress:
            progress(cam.name, {k: round(v[cam.name]["iou"], 4) for k, v in table.items()})
    n = len(frames) * len(rig)
    return {"iou": table, "frames": frames, "ms_per_image": {k: 1000 * v / n for k, v in seconds.items()},
            "prior_joint_error": joint_err, "priors": {k: v for k, v in priors.items()}}


def main(argv=None):
    import argparse

    p = argparse.ArgumentParser(description="silhouette IoU without a clean plate on a ring4 render")
    p.add_argument("sequence")
    p.add_argument("--json", default="")
    a = p.parse_args(argv)
    res = evaluate(a.sequence)
    text = json.dumps(res, indent=1)
    if a.json:
        Path(a.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
