"""Every OpenCV lens model, the same everywhere: projection, rays, rectification, silhouettes.

Points are projected with OpenCV itself (cv2.projectPoints / cv2.fisheye.projectPoints), then
back-projected through capture's ray code; the rays must pass through the points.
"""

import cv2
import numpy as np
import pytest

from metaball_mocap.capture import calibration, silhouette, stereo

W, H = 1080, 1920          # a portrait phone camera
K = np.array([[1300.0, 0.0, 545.0], [0.0, 1310.0, 955.0], [0.0, 0.0, 1.0]])
K_FISHEYE = np.array([[760.0, 0.0, 541.0], [0.0, 762.0, 962.0], [0.0, 0.0, 1.0]])
MODELS = {
    "k1k2p1p2": ([-0.28, 0.09, 0.0012, -0.0008], False),
    "k1k2p1p2k3": ([-0.31, 0.14, 0.0012, -0.0008, -0.035], False),
    "rational": ([0.35, -0.12, 0.0011, -0.0007, 0.02, 0.62, -0.05, 0.06], False),
    "thin_prism": ([0.35, -0.12, 0.0011, -0.0007, 0.02, 0.62, -0.05, 0.06, 0.0015, -0.0004, -0.001, 0.0003],
                   False),
    "tilted": ([0.35, -0.12, 0.0011, -0.0007, 0.02, 0.62, -0.05, 0.06, 0.0015, -0.0004, -0.001, 0.0003,
                0.012, -0.008], False),
    "fisheye": ([0.06, -0.015, 0.004, -0.001], True),
}


def _camera(model, name="cam", R=None, t=None):
    dist, fisheye = MODELS[model]
    R = np.eye(3) if R is None else R
    t = np.array([0.1, -0.2, 0.3]) if t is None else t
    return calibration.make_camera(name, (W, H), K_FISHEYE if fisheye else K, dist, R, t, fisheye=fisheye)


def _rotation(yaw_deg, pitch_deg=0.0, roll_deg=0.0):
    return cv2.Rodrigues(np.radians([pitch_deg, yaw_deg, roll_deg]))[0]


def _points_in_view(camera, n, rng):
    """World points at 1.5-6 m whose projections (by OpenCV) fill the image."""
    w, h = camera.size
    # the fisheye: up to 85 degrees off-axis; the others: where their radial model still grows
    half = np.array([w, h]) / camera.K[0, 0] * (1.6 if camera.fisheye else 0.5)
    xy = rng.uniform(-half, half, (4 * n, 2))
    X_cam = np.column_stack([xy, np.ones(len(xy))]) * rng.uniform(1.5, 6.0, (len(xy), 1))
    X = (X_cam - camera.t) @ camera.R
    uv = _opencv_project(camera, X)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    assert inside.sum() >= n
    return X[inside][:n]


def _opencv_project(camera, X):
    rvec, tvec = cv2.Rodrigues(camera.R)[0], camera.t.reshape(3, 1)
    X = X.reshape(-1, 1, 3)
    if camera.fisheye:
        return cv2.fisheye.projectPoints(X, rvec, tvec, camera.K, camera.dist.reshape(4, 1))[0].reshape(-1, 2)
    return cv2.projectPoints(X, rvec, tvec, camera.K, camera.dist)[0].reshape(-1, 2)


def _ray_distance(origins, directions, X):
    v = X - origins
    return np.linalg.norm(v - np.einsum("ij,ij->i", v, directions)[:, None] * directions, axis=1)


@pytest.mark.parametrize("model", list(MODELS))
def test_rays_pass_through_points_projected_by_opencv(model, rng):
    camera = _camera(model, R=_rotation(25, -10, 90), t=np.array([0.3, 1.1, 2.0]))
    # points spread over the whole image, with a grid of image corners too
    X = _points_in_view(camera, 3000, rng)
    uv = _opencv_project(camera, X)
    np.testing.assert_allclose(camera.project(X), uv, atol=1e-9)
    origins, directions = camera.ray(uv)
    distance = np.linalg.norm(X - origins, axis=1)
    gap = _ray_distance(origins, directions, X)
    assert np.all(np.isfinite(gap)), "every pixel of the image inverts"
    assert np.max(gap / distance) < 1e-6, f"{model}: worst ray gap {np.max(gap / distance):.2e} x distance"
    # the distortion matters: ignoring it misses by many pixels
    pinhole = calibration.make_camera("p", camera.size, camera.K, np.zeros(4), camera.R, camera.t)
    o, d = pinhole.ray(uv)
    assert np.median(_ray_distance(o, d, X) / distance) > 1e-3


def test_pixels_outside_the_invertible_region_are_dropped():
    # strong barrel distortion folds over far outside the image: such pixels give no ray
    camera = calibration.make_camera("c", (W, H), K, [-0.45, 0.0, 0.0, 0.0], np.eye(3), np.zeros(3))
    uv = np.array([[540.0, 960.0], [540.0 + 8000.0, 960.0]])
    _, directions = camera.ray(uv)
    assert np.all(np.isfinite(directions[0])) and np.all(np.isnan(directions[1]))
    mask = np.zeros((H, W), bool)
    mask[600:1300, 300:800] = True
    rays = silhouette.silhouette_rays(camera, mask, 100)
    assert len(rays) > 50 and np.all(np.isfinite(rays.directions))


@pytest.mark.parametrize("model,verge", [("k1k2p1p2k3", 8), ("tilted", 8), ("fisheye", 8), ("rational", 20),
                                         ("fisheye", 20)])
def test_rectified_pair_reprojects_projected_points(model, verge, rng):
    # verge 8: each camera turned 8 degrees inwards, a narrow pair; 20: a verged pair 40 degrees apart
    # (its rectification is shifted: stereo.rectify_pair)
    left = _camera(model, "left", R=_rotation(-verge), t=np.array([0.0, 0.0, 0.0]))
    right_R = _rotation(verge)
    base = 0.6 if verge < 10 else 2.0
    right = _camera(model, "right", R=right_R, t=-right_R @ np.array([base, 0.02, 0.05]))
    volume = [[-0.2, -1.0, 2.0], [0.8, 1.0, 4.0]] if verge < 10 else [[0.6, -0.8, 2.3], [1.4, 0.8, 3.3]]
    pair = stereo.rectify_pair(left, right, depth_range=(2.0, 6.0), volume=volume)
    assert pair.shift != 0 or verge < 10
    # points in front of both cameras
    X = rng.uniform(*volume, (1000, 3))
    inside = np.ones(len(X), bool)
    for camera in (left, right):         # seen by both cameras
        uv = _opencv_project(camera, X)
        inside &= (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    X = X[inside][:400]
    assert len(X) == 400
    ul = pair.rectify_points(_opencv_project(left, X))
    ur = pair.rectify_points(_opencv_project(right, X), right=True)
    assert np.max(np.abs(ul[:, 1] - ur[:, 1])) < 1e-6, "rows are epipolar lines"
    back = pair.reproject(ul[:, 0], ul[:, 1], ul[:, 0] - ur[:, 0])
    assert np.max(np.linalg.norm(back - X, axis=1) / X[:, 2]) < 1e-6
    # the remap tables (what SGBM sees) agree with the point mapping to within their 1/32 px grid
    mx, my = cv2.convertMaps(pair.maps[0], pair.maps[1], cv2.CV_32FC1)
    inside = (ul[:, 0] > 1) & (ul[:, 0] < pair.size[0] - 2) & (ul[:, 1] > 1) & (ul[:, 1] < pair.size[1] - 2)
    assert inside.sum() > 100
    r = np.round(ul[inside]).astype(int)
    original = _opencv_project(left, X[inside])
    moved = original + 0.0        # the map at the rounded rectified pixel vs the point it came from
    source = np.column_stack([mx[r[:, 1], r[:, 0]], my[r[:, 1], r[:, 0]]])
    expected = _opencv_project(left, pair.reproject(r[:, 0], r[:, 1], ul[inside, 0] - ur[inside, 0]))
    assert np.median(np.linalg.norm(source - expected, axis=1)) < 0.05
    assert np.all(np.linalg.norm(source - moved, axis=1) < 2.0)


def _render_sphere_mask(camera, centre, radius, supersample=3):
    """Silhouette of a sphere through the lens model: dense points of the sphere's image disc in
    the ideal pinhole camera, pushed through cv2.projectPoints (OpenCV's forward model only)."""
    w, h = camera.size
    c = camera.to_camera(centre[None])[0]
    # ideal normalised coordinates of the disc: directions within the tangent cone
    cone = np.arcsin(radius / np.linalg.norm(c))
    axis = c / np.linalg.norm(c)
    f = camera.K[0, 0]
    n = int(np.ceil(2 * np.tan(cone) * np.linalg.norm(c) / c[2] * f * supersample * 1.6))
    g = np.linspace(-1, 1, n)
    a, b = np.meshgrid(g, g)
    e1 = np.cross(axis, [0, 1, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    s = np.tan(cone) * 1.02
    d = axis + s * (a.ravel()[:, None] * e1 + b.ravel()[:, None] * e2)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    inside = d @ axis >= np.cos(cone)
    X_cam = d[inside] * 3.0
    zero = np.zeros((3, 1))
    if camera.fisheye:
        uv = cv2.fisheye.projectPoints(X_cam.reshape(-1, 1, 3), zero, zero, camera.K,
                                       camera.dist.reshape(4, 1))[0].reshape(-1, 2)
    else:
        uv = cv2.projectPoints(X_cam.reshape(-1, 1, 3), zero, zero, camera.K, camera.dist)[0].reshape(-1, 2)
    p = np.round(uv).astype(int)
    ok = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
    mask = np.zeros((h, w), np.uint8)
    mask[p[ok, 1], p[ok, 0]] = 1
    return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0


@pytest.mark.parametrize("model", ["rational", "fisheye"])
def test_silhouette_rays_of_a_distorted_render_are_tangent_to_the_object(model):
    camera = _camera(model, R=np.eye(3), t=np.zeros(3))
    # a ball off-centre, where the distortion is strong
    centre, radius = np.array([0.55, 1.0, 2.6]), 0.25
    if model == "fisheye":
        centre = np.array([1.1, 1.9, 2.4])
    mask = _render_sphere_mask(camera, centre, radius)
    rays = silhouette.silhouette_rays(camera, mask, 300)
    assert len(rays) > 200
    distance = np.linalg.norm(centre - camera.center)
    gap = _ray_distance(rays.origins, rays.directions, centre[None]) - radius
    pixel = distance / camera.K[0, 0]          # one pixel at the ball's distance (metres, at the centre)
    assert np.median(np.abs(gap)) < 1.0 * pixel, f"median gap {np.median(np.abs(gap)) * 1000:.2f} mm"
    # ignoring the distortion is far off
    pinhole = calibration.make_camera("p", camera.size, camera.K, np.zeros(4), camera.R, camera.t)
    o, d = pinhole.ray(rays.pixels)
    assert np.median(np.abs(_ray_distance(o, d, centre[None]) - radius)) > 5 * pixel
