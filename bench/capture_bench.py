"""Capture benchmark: stereo -> foreground points per frame, one pair, at three resolutions.

`./mocap bench capture --json`.  The scene is synthetic and exact (`synthetic_sequence`): a
rectified pair looking at a textured wall with a textured person-sized board moving in front
of it, written to disk as a sequence folder with a clean plate, so the timing covers the
whole per-frame path: reading the images, background subtraction, rectification, SGBM,
reprojection and the foreground tests.  The paper's resolution is 768x288.
"""

import os
import shutil
import tempfile
import time

import cv2
import numpy as np

RESOLUTIONS = ((768, 288), (640, 480), (1280, 720))
BASELINE = 0.4          # metres
WALL_DEPTH = 5.0
PERSON_DEPTH = 3.0
VOLUME = [[-1.5, -1.5, 2.0], [1.5, 1.5, 4.0]]


def _texture(rng, height, width):
    """High-contrast multi-scale noise, BGR uint8."""
    image = np.zeros((height, width, 3), np.float32)
    for scale in (2, 5, 11):
        small = rng.random((height // scale + 2, width // scale + 2, 3)).astype(np.float32)
        image += cv2.resize(small, (width + 2 * scale, height + 2 * scale))[:height, :width]
    image -= image.min()
    return (255 * image / image.max()).astype(np.uint8)


def synthetic_sequence(folder, width=768, height=288, n_frames=8, seed=0, plate=True, sweep=(0.3, 0.7),
                       n_cameras=2):
    """Write a sequence folder; returns the true person depth (metres).

    Cameras 'left' (world frame), 'right', 'right2', ... each BASELINE to the right of the
    previous one, focal 0.8 x width.  The person is a fronto-parallel ellipse at PERSON_DEPTH
    moving left to right (centre from sweep[0] to sweep[1] x width) in front of a wall at
    WALL_DEPTH; disparities are whole pixels, so every image is exact.
    """
    from ..capture import calibration

    rng = np.random.default_rng(seed)
    f = 0.8 * width
    d_wall = int(round(f * BASELINE / WALL_DEPTH))
    d_person = int(round(f * BASELINE / PERSON_DEPTH))
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    names = ["left", "right"] + [f"right{k}" for k in range(2, n_cameras)]
    rig = calibration.Rig([calibration.Camera(name, (width, height), K.copy(), np.zeros(5), np.eye(3),
                                              np.array([-k * BASELINE, 0, 0]))
                           for k, name in enumerate(names)], {"fps": 25.0})
    calibration.save(rig, os.path.join(folder, "calibration.toml"))
    margin = (n_cameras - 1) * d_person + 8
    wall = _texture(rng, height, width + margin)
    person = _texture(rng, height, width + margin)
    v, u = np.mgrid[0:height, 0:width + margin]
    for name in names:
        os.makedirs(os.path.join(folder, "images", name), exist_ok=True)
    if plate:
        os.makedirs(os.path.join(folder, "background"), exist_ok=True)
        for k, name in enumerate(names):
            plate_image = wall[:, k * d_wall:k * d_wall + width]
            cv2.imwrite(os.path.join(folder, "background", f"{name}.png"), plate_image)
    for i in range(n_frames):
        cx = width * (sweep[0] + (sweep[1] - sweep[0]) * i / max(n_frames - 1, 1))
        inside = ((u - cx) / (0.12 * width)) ** 2 + ((v - 0.5 * height) / (0.4 * height)) ** 2 < 1
        for k, name in enumerate(names):
            # pixel u of camera k sees left-coordinate u + k d of each layer; the person occludes the wall
            dp, dw = k * d_person, k * d_wall
            shifted = np.roll(inside, -dp, axis=1)[:, :width]
            image = np.where(shifted[..., None], person[:, dp:dp + width], wall[:, dw:dw + width])
            cv2.imwrite(os.path.join(folder, "images", name, f"{i:06d}.png"), image)
    return f * BASELINE / d_person


def _time_resolution(width, height, n_frames):
    from ..capture import observations, sequence

    folder = tempfile.mkdtemp(prefix=f"capture_bench_{width}x{height}_")
    try:
        true_depth = synthetic_sequence(folder, width, height, n_frames)
        seq = sequence.open(folder)
        params = observations.Params(volume=VOLUME)
        extractor = observations.extractor(seq, params)       # once per sequence, not timed per frame
        extractor.frame(0)                                    # warm-up
        times, cpu, decode, counts, errors = [], [], [], [], []
        for i in range(n_frames):
            start = time.perf_counter()
            for cam in seq.cameras:
                seq.image(cam, i)
            decode.append(time.perf_counter() - start)
            start, start_cpu = time.perf_counter(), time.process_time()
            obs = extractor.frame(i)
            times.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
            counts.append(len(obs.points))
            if len(obs.points):
                errors.append(float(np.median(np.abs(obs.points[:, 2] - true_depth))))
        ms = 1000 * float(np.median(times))
        decode_ms = 1000 * float(np.median(decode))
        return {"ms_per_frame": round(ms, 2), "frames_per_second": round(1000 / ms, 1),
                "of_which_png_decoding_ms": round(decode_ms, 2),
                "cpu_ms_per_frame": round(1000 * float(np.median(cpu)), 2),
                "without_decoding_frames_per_second": round(1000 / max(ms - decode_ms, 1e-3), 1),
                "points_per_frame": int(np.median(counts)),
                "median_depth_error_m": round(float(np.median(errors)), 4) if errors else None,
                "sgbm": {k: extractor.pairs[0].parameters[k] for k in ("minDisparity", "numDisparities",
                                                                      "blockSize")}}
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def run(quick=False):
    """Median ms per frame (stereo -> foreground points, one pair) at each resolution.

    `ms_per_frame` is the whole per-frame path from the PNG files (two images, decoded) to the
    subsampled foreground points and silhouette rays; `of_which_png_decoding_ms` is the time
    reading the two images alone takes.  Wall-clock medians: other load on the machine shows;
    `cpu_ms_per_frame` (this process, all threads) does not, and bounds the unloaded time from
    below by cpu_ms / threads.  `load_average` is the 1-minute load when the run started.
    """
    n_frames = 4 if quick else 12
    result = {"threads": cv2.getNumThreads(), "frames": n_frames,
              "load_average": round(os.getloadavg()[0], 2)}
    for width, height in RESOLUTIONS[:1] if quick else RESOLUTIONS:
        result[f"{width}x{height}"] = _time_resolution(width, height, n_frames)
    result["target_768x288_fps"] = 20
    result["meets_target"] = result["768x288"]["frames_per_second"] >= 20
    return result


def evaluate(seq_dir, frames=None):
    """Accuracy of the stereo points on a rendered sequence with ground truth (``./mocap synth``):
    rendered depth maps and masks of every camera give the true visible surface.

    Runs the pipeline three ways: with the given masks, with background subtraction against the
    clean plate (masks and depth hidden), and with the median background (no clean plate
    either).  Returns, per way, the median distance (m) of the stereo points to the true
    surface and the fraction within 3 cm.  Manual use (not part of `run`):
    ``python -c "from metaball_mocap.bench import capture_bench as b; print(b.evaluate('SEQ'))"``
    """
    from scipy.spatial import cKDTree

    from ..capture import observations, sequence

    truth = sequence.open(seq_dir)
    frames = range(len(truth)) if frames is None else frames

    def surface(i):
        points = []
        for cam in truth.cameras:
            camera, depth, mask = truth.rig[cam], truth.depth(cam, i), truth.mask(cam, i)
            v, u = np.nonzero(mask & (depth > 0))
            xy = camera.normalized(np.column_stack([u, v]))
            points.append((np.column_stack([xy * depth[v, u, None], depth[v, u]]) - camera.t) @ camera.R)
        return cKDTree(np.concatenate(points))

    trees = {i: surface(i) for i in frames}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        hidden = {"given_masks": (), "clean_plate": ("masks", "depth"),
                  "median_background": ("masks", "depth", "background")}
        for way, folders in hidden.items():
            where = seq_dir
            if folders:
                where = os.path.join(tmp, way)
                shutil.copytree(seq_dir, where, ignore=shutil.ignore_patterns(".cache", *folders))
            seq = sequence.open(where)
            distances = []
            for i in frames:
                obs = observations.frame_observations(seq, i, cache=False)
                is_stereo = np.array([not s.startswith("depth:") for s in obs.sources], bool)
                distances.append(trees[i].query(obs.points[is_stereo[obs.source_pair]])[0])
            d = np.concatenate(distances)
            results[way] = {"points": int(len(d)), "median_m": round(float(np.median(d)), 4),
                            "within_3cm": round(float(np.mean(d < 0.03)), 3)}
    return results
