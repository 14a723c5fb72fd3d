"""Write a synthetic calibrated sequence with ground truth (the standard sequence layout):

    SEQ/calibration.toml                 Anipose TOML (capture.calibration.save), metadata fps
    SEQ/images/<cam>/000000.jpg ...      Cycles renders (or .png)
    SEQ/masks/<cam>/000000.png           255 = person
    SEQ/depth/<cam>/000000.png           uint16 mm along the optical axis, 0 = none (optional)
    SEQ/background/<cam>.jpg             the empty room (clean plate), same format as the images
    SEQ/init.json                        {"frame": 0, "points3d": {joint: [x, y, z]}} (+ noise)
    SEQ/ground_truth/joints3d.json       true named joints per frame
    SEQ/ground_truth/body.json           the true body (solver.body.save_body, fitted values)
    SEQ/ground_truth/motion.npz          true states [F, size], state_names, joints, frames
    SEQ/ground_truth/render.json         parameters and timings

Frame files are numbered 0..F-1 (sequence index); the motion's own frame numbers are in
render.json ("frames") and motion.npz.
"""

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from ..capture import calibration
from ..errors import InputError
from ..progress import call
from ..solver.body import default_body, save_body
from ..solver.state import StateLayout
from . import motions

INIT_NOISE_M = 0.004


def true_body_state(model, seed=0, skeleton_sigma=0.03, shape_sigma=0.05):
    """The subject's true body: the model's default state with skeleton lengths and shape
    parameters perturbed by a few % (seeded), within their bounds.  seed < 0: unperturbed."""
    layout = StateLayout(model)
    x = layout.default_state()
    if seed < 0:
        return x
    rng = np.random.default_rng(seed)
    sk, sh = layout.slices["skeleton"], layout.slices["shape"]
    x[sk] *= 1.0 + np.clip(rng.normal(0.0, skeleton_sigma, sk.stop - sk.start), -2 * skeleton_sigma,
                           2 * skeleton_sigma)
    x[sh] *= 1.0 + np.clip(rng.normal(0.0, shape_sigma, sh.stop - sh.start), -2 * shape_sigma,
                           2 * shape_sigma)
    return np.clip(x, layout.lower, layout.upper)


def parse_range(text, default=(0, 40)):
    if not text:
        return default
    a, sep, b = str(text).partition(":")
    try:
        a, b = int(a or 0), int(b)
    except ValueError:
        raise InputError(f"--frames must be A:B (integers), got {text!r}") from None
    if not sep or b <= a or a < 0:
        raise InputError(f"--frames must be A:B with 0 <= A < B, got {text!r}")
    return a, b


def parse_resolution(text):
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise InputError(f"--resolution must be WxH, got {text!r}") from None
    if w < 16 or h < 16:
        raise InputError(f"--resolution too small: {text!r}")
    return w, h


def _write_json(path, data):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def generate(out, motion="walk", frames=(0, 40), fps=25.0, resolution=(640, 480), n_cameras=2, baseline=0.4,
             distance=3.5, noise=0.0, samples=16, seed=0, depth=True, image_ext=".jpg", jpeg_quality=90,
             voxel=0.01, level="tracking", background=True, progress=None):
    """Render a sequence into folder `out`; returns the render.json dictionary."""
    import cv2

    from . import render

    t_start = time.perf_counter()
    out = Path(out)
    if n_cameras not in (2, 3):
        raise InputError("--cameras must be 2 or 3")
    if image_ext not in (".jpg", ".png"):
        raise InputError("image format must be .jpg or .png")
    if distance <= 0.5 or baseline <= 0:
        raise InputError("--distance must be > 0.5 m and --baseline > 0")
    if samples < 1:
        raise InputError("--samples must be >= 1")
    motions.parse_motion(motion)          # fail early on a bad motion / missing BVH
    a, b = frames
    width, height = resolution
    model = default_body(level)
    layout = StateLayout(model)
    body_state = true_body_state(model, seed)

    call(progress, 0.0, "motion")
    t0 = time.perf_counter()
    mo = motions.make_motion(motion, model, body_state, range(a, b), fps,
                             progress=lambda f, m="": call(progress, 0.1 * f, m))
    motion_seconds = time.perf_counter() - t0

    for kind in ("images", "masks", "depth", "background", "ground_truth"):
        shutil.rmtree(out / kind, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)

    cams = render.build_scene(width, height, samples, n_cameras, baseline, distance, seed=seed)
    scene = render.bpy.context.scene
    rig = []
    for name, obj in cams.items():
        K, R, t, size = render.opencv_camera(obj, scene)
        rig.append(calibration.Camera(name=name, size=size, K=K, dist=np.zeros(5), R=R, t=t))
    rig = calibration.Rig(rig, {"fps": float(fps), "source": "metaball_mocap synth"})
    calibration.save(rig, out / "calibration.toml")

    rng = np.random.default_rng(seed + 1000)
    renderer = render.SubjectRenderer(model, body_state, voxel=voxel, samples=samples)
    tmp_png = os.path.join(renderer.tmpdir, "image.png")

    def write_image(path, img):
        if noise > 0:
            img = np.clip(img.astype(np.float64) + rng.normal(0.0, noise, img.shape), 0, 255).astype(np.uint8)
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if path.suffix == ".jpg" else []
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(os.fspath(path), img, params):
            raise InputError(f"cannot write {path}", path=str(path))

    if background:
        renderer.hide_subject(True)
        for name, obj in cams.items():
            renderer.render_image(obj, tmp_png)
            write_image(out / "background" / f"{name}{image_ext}", cv2.imread(tmp_png))
        renderer.hide_subject(False)
    renderer.render_seconds = 0.0
    renderer.n_images = 0

    n = len(mo.states)
    tris = []
    for i, x in enumerate(mo.states):
        _nv, nf = renderer.set_state(x)
        tris.append(nf)
        for name, obj in cams.items():
            renderer.render_image(obj, tmp_png)
            write_image(out / "images" / name / f"{i:06d}{image_ext}", cv2.imread(tmp_png))
            mask, z = renderer.render_aux(obj)
            (out / "masks" / name).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(os.fspath(out / "masks" / name / f"{i:06d}.png"), mask.astype(np.uint8) * 255)
            if depth:
                mm = np.clip(np.round(z * 1000.0), 0, 65535).astype(np.uint16)
                mm[z <= 0.051] = 0          # background / world: no surface
                (out / "depth" / name).mkdir(parents=True, exist_ok=True)
                cv2.imwrite(os.fspath(out / "depth" / name / f"{i:06d}.png"), mm)
        call(progress, 0.1 + 0.9 * (i + 1) / n, f"frame {i + 1}/{n}")

    # ground truth
    gt = out / "ground_truth"
    gt.mkdir(parents=True, exist_ok=True)
    save_body(model, gt / "body.json", state=body_state)
    np.savez_compressed(gt / "motion.npz", states=mo.states, state_names=np.array(layout.names),
                        joints=mo.joints, joint_names=np.array(mo.joint_names), frames=np.array(mo.frames),
                        fps=mo.fps, fit_rms=mo.fit_rms)
    _write_json(gt / "joints3d.json", {
        "units": "m", "frame_rate": float(fps), "joint_names": mo.joint_names,
        "frames": [{"index": i, "joints": np.round(J, 6).tolist()} for i, J in enumerate(mo.joints)]})
    init_rng = np.random.default_rng(seed + 2000)
    init = {name: (mo.joints[0, k] + init_rng.normal(0.0, INIT_NOISE_M, 3)).round(5).tolist()
            for k, name in enumerate(mo.joint_names)}
    _write_json(out / "init.json", {"frame": 0, "points3d": init})
    n_img = max(renderer.n_images, 1)
    info = {
        "generator": "metaball_mocap synth", "motion": str(motion), "motion_info": mo.info,
        "frames": [a, b], "n_frames": n, "fps": float(fps), "resolution": [width, height],
        "cameras": list(cams), "baseline": baseline, "distance": distance, "noise": noise, "samples": samples,
        "seed": seed, "depth": bool(depth), "image_format": image_ext.lstrip("."), "voxel": voxel,
        "model_level": level, "triangles_mean": int(np.mean(tris)),
        "seconds_per_image": renderer.render_seconds / n_img,
        "seconds_per_mask_depth_pass": renderer.aux_seconds / n_img,
        "seconds_per_mesh": renderer.mesh_seconds / max(n, 1),
        "seconds_motion": motion_seconds, "seconds_total": time.perf_counter() - t_start,
        "render_threads": render.bpy.context.scene.render.threads,
    }
    _write_json(gt / "render.json", info)
    shutil.rmtree(renderer.tmpdir, ignore_errors=True)
    call(progress, 1.0, "done")
    return info
