"""Wide-baseline rigs: cameras on a ring around the subject, 20-90 degrees apart.

The scene is rendered here with numpy (no Blender): a textured ball (its texture a function of
the 3-D surface point, so every view agrees) in front of per-camera noise, exact masks.
`measure` reports, for one pair at a given angle, the median distance of its stereo points to
the true surface and the fraction of the pixels both cameras see that got a point within 2 cm.
``pytest -s tests/capture/test_wide_baseline.py -k measure`` prints the table.
"""

import os

import cv2
import numpy as np
import pytest

from metaball_mocap.capture import calibration, observations, sequence, stereo

W, H, F = 320, 240, 300.0
RING = 3.0                       # metres from the ball's centre
CENTRE = np.array([0.0, 0.0, 0.0])
RADIUS = 0.45
VOLUME = [[-0.6, -0.6, -0.6], [0.6, 0.6, 0.6]]


def ring_camera(name, angle_deg, size=(W, H), focal=F):
    """A camera on the ring at `angle_deg` (about the world's -Y, 'up'), looking at the centre."""
    a = np.radians(angle_deg)
    position = CENTRE + RING * np.array([np.sin(a), 0.0, -np.cos(a)])
    z = (CENTRE - position) / RING
    x = np.cross([0.0, -1.0, 0.0], z)          # image x to the right, image y down (world -Y up)
    x /= np.linalg.norm(x)
    R = np.array([x, np.cross(z, x), z])
    w, h = size
    K = [[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]]
    return calibration.make_camera(name, size, K, np.zeros(5), R, -R @ position)


def _texture(points, seed=0):
    """A view-independent multi-scale texture of 3-D points (sum of random plane waves), 0-255."""
    rng = np.random.default_rng(seed)
    value = np.zeros(len(points))
    for frequency in (8.0, 17.0, 35.0, 70.0):
        for _ in range(4):
            d = rng.normal(size=3)
            value += np.sin(frequency * points @ (d / np.linalg.norm(d)) + rng.uniform(0, 2 * np.pi))
    value = np.tanh(value / 2.0)
    return np.clip(127.5 + 120 * value, 0, 255)


def render(camera, seed):
    """(BGR image, mask, surface points (H, W, 3) NaN off the ball) of the ball seen by `camera`."""
    w, h = camera.size
    v, u = np.mgrid[0:h, 0:w]
    o, d = camera.ray(np.column_stack([u.ravel(), v.ravel()]))
    oc = o - CENTRE
    b = np.einsum("ij,ij->i", oc, d)
    disc = b * b - (np.einsum("ij,ij->i", oc, oc) - RADIUS ** 2)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    X = o + t[:, None] * d
    grey = np.random.default_rng(seed).integers(0, 256, len(d)).astype(float)   # background noise
    shade = 0.55 + 0.45 * np.clip(-np.einsum("ij,ij->i", (X - CENTRE) / RADIUS, d), 0, 1)
    grey[hit] = _texture(X[hit]) * shade[hit]
    image = np.repeat(grey.reshape(h, w, 1), 3, axis=2).astype(np.uint8)
    X[~hit] = np.nan
    return image, hit.reshape(h, w), X.reshape(h, w, 3)


def write_ring(path, angles, n_frames=1):
    """A sequence folder of cameras on the ring (names cam0, cam1, ...) with exact masks."""
    cameras = [ring_camera(f"cam{k}", a) for k, a in enumerate(angles)]
    calibration.save(calibration.Rig(cameras, {"fps": 25.0}), os.path.join(path, "calibration.toml"))
    truth = {}
    for k, camera in enumerate(cameras):
        image, mask, X = render(camera, seed=k)
        truth[camera.name] = X
        for sub in ("images", "masks"):
            os.makedirs(os.path.join(path, sub, camera.name), exist_ok=True)
        for i in range(n_frames):
            cv2.imwrite(os.path.join(path, "images", camera.name, f"{i:06d}.png"), image)
            cv2.imwrite(os.path.join(path, "masks", camera.name, f"{i:06d}.png"), mask.astype(np.uint8) * 255)
    return cameras, truth


def _surface_error(points):
    return np.abs(np.linalg.norm(points - CENTRE, axis=1) - RADIUS)


def test_no_pair_qualifies_rays_from_every_camera(tmp_path):
    cameras, _ = write_ring(str(tmp_path), [0, 90, 180, 270])
    assert stereo.choose_pairs(calibration.load(tmp_path / "calibration.toml")) == []
    seq = sequence.open(tmp_path)
    obs = observations.frame_observations(seq, 0, cache=False)
    assert "no_stereo_pairs" in obs.flags and obs.empty and obs.sources == []
    assert set(obs.rays) == {c.name for c in cameras}
    for cam, rays in obs.rays.items():
        w = CENTRE - rays.origins
        gap = np.linalg.norm(w - np.einsum("ij,ij->i", w, rays.directions)[:, None] * rays.directions, axis=1)
        # tangent to the ball to within a pixel (1 px = 1 cm at 3 m)
        assert len(rays) > 100 and np.median(np.abs(gap - RADIUS)) < RING / F, cam


def test_only_qualifying_pairs_give_points(tmp_path):
    # 0, 30 (a pair within 65 degrees), 100, 200: one pair
    write_ring(str(tmp_path), [0, 30, 100, 200])
    seq = sequence.open(tmp_path)
    assert stereo.choose_pairs(seq.rig) == [("cam1", "cam0")]      # cam1 is to the left of cam0
    obs = observations.frame_observations(seq, 0, cache=False)
    assert obs.sources == ["cam1-cam0"] and len(obs.rays) == 4
    assert np.median(_surface_error(obs.points)) < 0.01


def measure(tmp_path, angle, volume=VOLUME):
    """Stereo of one pair `angle` degrees apart on the ring: (median error m, fraction of the points
    within 2 cm, coverage: points within 2 cm per co-visible pixel of the rectified left mask, points)."""
    folder = os.path.join(str(tmp_path), f"a{angle}")
    cameras, truth = write_ring(folder, [-angle / 2, angle / 2])
    seq = sequence.open(folder)
    left_name, right_name = stereo.choose_pairs(seq.rig, max_angle=180.0)[0]
    params = observations.Params(pairs=[[left_name, right_name]], target_points=10 ** 7, erode=1,
                                 volume=volume, floor="none")
    extractor = observations.extractor(seq, params)
    obs = observations.frame_observations(seq, 0, params, cache=False)
    pair, right = extractor.pairs[0], seq.rig[right_name]
    # pixels of the rectified left mask whose surface point the right camera sees too
    X = np.stack([pair.rectify_left(np.ascontiguousarray(truth[left_name][..., k]).astype(np.float32),
                                    cv2.INTER_NEAREST) for k in range(3)], axis=-1).reshape(-1, 3)
    X = X[np.all(np.isfinite(X), axis=1)]
    both = np.einsum("ij,ij->i", (X - CENTRE) / RADIUS, right.center - X) > 0
    error = _surface_error(obs.points)
    good = np.count_nonzero(error < 0.02)
    median = float(np.median(error)) if len(error) else np.nan
    return median, good / max(len(error), 1), good / max(np.count_nonzero(both), 1), len(obs.points)


@pytest.mark.parametrize("angle", [20, 30, 45, 60, 75, 90])
def test_measure_pairwise_sgbm_against_the_angle(tmp_path, angle):
    median, precision, coverage, n = measure(tmp_path, angle)
    print(f"\nangle {angle:3d} deg: {n:6d} points, median error {median * 1000:6.1f} mm, "
          f"{100 * precision:5.1f} % within 2 cm, {100 * coverage:5.1f} % of the co-visible pixels")
    if angle <= 45:
        assert median < 0.008 and precision > 0.7 and coverage > 0.35
    if angle == 60:                     # what choose_pairs' 65 degree limit rests on
        assert median < 0.015 and precision > 0.5
    if angle >= 90:
        assert precision < 0.3


def test_wide_volume_verged_pair_searches_what_the_masks_allow(tmp_path):
    # a working volume much larger than the subject: at 60 degrees its disparity range is
    # wider than the image, more than SGBM can search (this failed inside OpenCV before);
    # the person masks bound it per frame.  Measured: 40 mm median, 42 % within 2 cm -- the
    # masks allow a wider search than the ball's own box (10.9 mm, 57 %), so a tight
    # working volume still pays
    median, precision, coverage, n = measure(tmp_path, 60, volume=[[-2.5, -2.5, -2.5], [2.5, 2.5, 2.5]])
    assert n > 2000 and median < 0.06 and precision > 0.35, (median, precision, n)
