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

`rig="ring4"` (synth/rig.py): four portrait cameras cam0..cam3 on a half ring, 60 deg apart,
with lens distortion (in calibration.toml; images, masks and depth are distorted), a second
person walking behind the subject (in the images and depth, not in masks/), and no clean
plate in the sequence: the empty room is written only as ground_truth/background/<cam>.jpg,
the second person's masks as ground_truth/second_person_masks/<cam>/NNNNNN.png and its
motion as ground_truth/second_person.npz.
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


def generate(out, motion="walk", frames=(0, 40), fps=25.0, resolution=None, n_cameras=2, baseline=0.4,
             distance=None, noise=0.0, samples=16, seed=0, depth=True, image_ext=".jpg", jpeg_quality=90,
             voxel=0.01, level="tracking", background=True, progress=None, rig="stereo", second_person=None):
    """Render a sequence into folder `out`; returns the render.json dictionary.

    `rig`: "stereo" (the pair, `n_cameras` 2 or 3, `baseline`) or "ring4" (synth/rig.py);
    `resolution` defaults to 640x480 (stereo) / 1080x1920 (ring4), `distance` (the ring's
    radius for ring4) to 3.5 / 3.2 m; `second_person` (default: ring4 only) adds the person
    walking behind."""
    import cv2

    from . import render
    from . import rig as rigs

    t_start = time.perf_counter()
    out = Path(out)
    if rig not in rigs.RIGS:
        raise InputError(f"unknown rig {rig!r}; known: {', '.join(rigs.RIGS)}")
    ring = rig == "ring4"
    if resolution is None:
        resolution = rigs.RING_RESOLUTION if ring else (640, 480)
    if distance is None:
        distance = rigs.RING_RADIUS if ring else 3.5
    if second_person is None:
        second_person = ring
    if ring and background:
        background = "ground_truth"        # no clean plate in the sequence itself
    if not ring and n_cameras not in (2, 3):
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
    other = other_state = None
    if second_person:
        other_state = true_body_state(model, seed + 101)
        other = motions.walk_behind(model, other_state, range(a, b), fps)
    motion_seconds = time.perf_counter() - t0

    for kind in ("images", "masks", "depth", "background", "ground_truth"):
        shutil.rmtree(out / kind, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)

    lens_maps = {}
    t0 = time.perf_counter()
    if ring:
        ring_cams, canvas, K_canvas, lens_maps = rigs.ring_rig((width, height), radius=distance, seed=seed)
        lens = K_canvas[0, 0] * render.SENSOR_MM / canvas[0]
        cams = render.build_scene(canvas[0], canvas[1], samples, seed=seed,
                                  cameras=[(name, c, R, lens) for name, c, R, _K, _d in ring_cams])
    else:
        cams = render.build_scene(width, height, samples, n_cameras, baseline, distance, seed=seed)
    lens_seconds = time.perf_counter() - t0
    scene = render.bpy.context.scene
    cameras = []
    for k, (name, obj) in enumerate(cams.items()):
        K, R, t, size = render.opencv_camera(obj, scene)
        dist = np.zeros(5)
        if ring:
            if not (np.allclose(K, K_canvas, atol=1e-6) and size == canvas):
                raise RuntimeError(f"camera {name}: Blender's camera is not the planned render canvas")
            _n, _c, _R, K, dist = ring_cams[k]
            size = (width, height)
        cameras.append(calibration.Camera(name=name, size=size, K=K, dist=dist, R=R, t=t))
    cal = calibration.Rig(cameras, {"fps": float(fps), "source": "metaball_mocap synth"})
    calibration.save(cal, out / "calibration.toml")

    rng = np.random.default_rng(seed + 1000)
    renderer = render.SubjectRenderer(model, body_state, voxel=voxel, samples=samples)
    other_renderer = None
    if other is not None:
        other_renderer = render.SubjectRenderer(model, other_state, voxel=voxel, samples=samples,
                                                tmpdir=renderer.tmpdir, clothes=render.CLOTHES_OTHER,
                                                pass_index=render.OTHER_INDEX, name="synth_other")
    tmp_png = os.path.join(renderer.tmpdir, "image.png")
    remap_seconds = [0.0]

    def lens(name, img, nearest=False):
        if name not in lens_maps:
            return img
        t = time.perf_counter()
        img = lens_maps[name].nearest(img) if nearest else lens_maps[name].image(img)
        remap_seconds[0] += time.perf_counter() - t
        return img

    def read_render(name):
        img = cv2.imread(tmp_png)
        if img is None:
            raise InputError(f"Cycles wrote no image {tmp_png}", path=tmp_png)
        return lens(name, img)

    def write_image(path, img):
        if noise > 0:
            img = np.clip(img.astype(np.float64) + rng.normal(0.0, noise, img.shape), 0, 255).astype(np.uint8)
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if path.suffix == ".jpg" else []
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(os.fspath(path), img, params):
            raise InputError(f"cannot write {path}", path=str(path))

    if background:
        plate_dir = out / "ground_truth" / "background"
        if background != "ground_truth":
            plate_dir = out / "background"
        renderer.hide_subject(True)
        for name, obj in cams.items():
            renderer.render_image(obj, tmp_png)
            write_image(plate_dir / f"{name}{image_ext}", read_render(name))
        renderer.hide_subject(False)
    renderer.render_seconds = 0.0
    renderer.n_images = 0
    remap_seconds[0] = 0.0

    n = len(mo.states)
    tris = []
    other_pixels = {name: [] for name in cams}
    for i, x in enumerate(mo.states):
        _nv, nf = renderer.set_state(x)
        tris.append(nf)
        if other_renderer is not None:
            other_renderer.set_state(other.states[i])
        for name, obj in cams.items():
            renderer.render_image(obj, tmp_png)
            write_image(out / "images" / name / f"{i:06d}{image_ext}", read_render(name))
            index, z = renderer.render_aux_index(obj)
            index = lens(name, index.astype(np.float32), nearest=True)
            z = lens(name, z.astype(np.float32), nearest=True).astype(np.float64)
            mask = np.abs(index - render.SUBJECT_INDEX) < 0.5
            (out / "masks" / name).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(os.fspath(out / "masks" / name / f"{i:06d}.png"), mask.astype(np.uint8) * 255)
            if other_renderer is not None:
                om = np.abs(index - render.OTHER_INDEX) < 0.5
                other_pixels[name].append(int(om.sum()))
                od = out / "ground_truth" / "second_person_masks" / name
                od.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(os.fspath(od / f"{i:06d}.png"), om.astype(np.uint8) * 255)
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
    if other is not None:
        np.savez_compressed(gt / "second_person.npz", states=other.states, joints=other.joints,
                            joint_names=np.array(other.joint_names), body_state=other_state,
                            frames=np.array(other.frames), fps=other.fps)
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
        "frames": [a, b], "n_frames": n, "fps": float(fps), "resolution": [width, height], "rig": rig,
        "cameras": list(cams), "baseline": None if ring else baseline, "distance": distance, "noise": noise,
        "samples": samples,
        "seed": seed, "depth": bool(depth), "image_format": image_ext.lstrip("."), "voxel": voxel,
        "model_level": level, "triangles_mean": int(np.mean(tris)),
        "seconds_per_image": renderer.render_seconds / n_img,
        "seconds_per_mask_depth_pass": renderer.aux_seconds / n_img,
        "seconds_per_mesh": renderer.mesh_seconds / max(n, 1),
        "seconds_motion": motion_seconds, "seconds_total": time.perf_counter() - t_start,
        "render_threads": render.bpy.context.scene.render.threads,
    }
    if ring:
        info.update({
            "render_canvas": list(canvas), "ring_radius": distance,
            "distortion": {name: m.dist.tolist() for name, m in lens_maps.items()},
            "lens_roundtrip_px": max(m.roundtrip_px for m in lens_maps.values()),
            "seconds_lens_maps": lens_seconds,
            "seconds_per_lens_remap": remap_seconds[0] / n_img,
            "clean_plate": "ground_truth/background" if background else None,
        })
    if other is not None:
        visible = {k: int(np.count_nonzero(v)) for k, v in other_pixels.items()}
        info["second_person"] = {"motion": other.info, "pixels": other_pixels, "frames_visible": visible}
    _write_json(gt / "render.json", info)
    shutil.rmtree(renderer.tmpdir, ignore_errors=True)
    call(progress, 1.0, "done")
    return info
