import os

import cv2
import numpy as np
import pytest

from metaball_mocap.capture import calibration, stereo

# Measured with stereo.sgbm_parameters on the full-size pair (1282x1110, block 9, disparities 41-216,
# padded on the left as the pipeline does): 3.2 % of the pixels with a disparity are off by more than
# 2 px; 85 % of the known pixels get one (18 % bad counting the missing ones as bad).  (Block 5 does
# better on this well-textured still life, 2.7 %, but worse on weakly textured clothing.)
ALOE_BAD2 = 0.0318
ALOE_DENSITY = 0.849


def test_aloe_bad_2_rate(opencv_data):
    left = cv2.imread(os.path.join(opencv_data, "aloeL.jpg"))
    right = cv2.imread(os.path.join(opencv_data, "aloeR.jpg"))
    truth = cv2.imread(os.path.join(opencv_data, "aloeGT.png"), cv2.IMREAD_UNCHANGED)
    # the ground truth is 8-bit disparity in pixels at the pair's own resolution, 0 = unknown
    assert truth.dtype == np.uint8 and truth.shape == left.shape[:2] == right.shape[:2]
    truth = truth.astype(np.float32)
    known = truth > 0
    params = stereo.sgbm_parameters(left.shape[1], truth[known].min(), truth[known].max())
    pad = params["minDisparity"] + params["numDisparities"]
    disparity = stereo.compute_disparity(cv2.StereoSGBM_create(**params), left, right, pad)
    valid = known & np.isfinite(disparity)
    bad2 = float(np.mean(np.abs(disparity[valid] - truth[valid]) > 2.0))
    density = valid.sum() / known.sum()
    print(f"Aloe bad-2.0 {bad2:.4f} over {density:.3f} of the known pixels; "
          f"counting missing as bad {np.mean((~valid | (np.abs(disparity - truth) > 2))[known]):.4f}")
    assert bad2 <= ALOE_BAD2 + 0.005
    assert density >= ALOE_DENSITY - 0.02


def _camera(name, center, yaw_deg, size=(640, 480)):
    yaw = np.radians(yaw_deg)
    R = np.array([[np.cos(yaw), 0, -np.sin(yaw)], [0, 1, 0], [np.sin(yaw), 0, np.cos(yaw)]])
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    return calibration.Camera(name, size, K, np.zeros(5), R, -R @ np.asarray(center, float))


def test_choose_pairs_by_angle_and_order():
    rig = calibration.Rig([_camera("b", [0.5, 0, 0], 0), _camera("a", [0, 0, 0], 0),
                           _camera("side", [3, 0, 3], 90), _camera("same", [0, 0, 0], 5)])
    pairs = stereo.choose_pairs(rig)
    assert ("a", "b") in pairs and ("same", "b") in pairs       # left camera first
    assert not any("side" in p for p in pairs)                  # 90 degrees apart
    assert ("a", "same") not in pairs and ("same", "a") not in pairs   # no baseline
    assert stereo.choose_pairs(rig, names=[["b", "a"]]) == [("b", "a")]


def test_rectified_pair_reprojects_exactly():
    left, right = _camera("l", [0, 0, 0], 3), _camera("r", [0.4, 0.02, 0.05], -4)
    pair = stereo.rectify_pair(left, right, depth_range=(1.5, 5))
    X = np.array([[0.1, 0.2, 3.0], [-0.4, -0.3, 2.0], [0.6, 0.1, 4.5]])
    Q = pair.Q
    f, cx, cy = Q[2, 3], -Q[0, 3], -Q[1, 3]
    Xr = (X - left.center) @ pair.to_world          # world -> rectified-left
    u, v = f * Xr[:, 0] / Xr[:, 2] + cx, f * Xr[:, 1] / Xr[:, 2] + cy
    d = f * np.linalg.norm(right.center - left.center) / Xr[:, 2]
    np.testing.assert_allclose(pair.reproject(u, v, d), X, atol=1e-9)
    assert pair.parameters["minDisparity"] <= d.min() and d.max() < (pair.parameters["minDisparity"]
                                                                       + pair.parameters["numDisparities"])


def test_real_chessboard_pairs_reconstruct_the_board_plane(opencv_data, tmp_path):
    """Real input end to end: calibrate, then stereo points on each board lie on the board's plane
    (its pose from solvePnP on the left image), through distortion, rectification and SGBM."""
    from metaball_mocap.capture import calibrate, observations, sequence

    rig = calibrate.calibrate(os.path.join(opencv_data, "stereo_calib.xml"), calibrate.Board())
    calibration.save(rig, tmp_path / "calibration.toml")
    board, planes = calibrate.Board(), []
    for k, view in enumerate((1, 3, 6, 8)):
        for cam in ("left", "right"):
            image = cv2.imread(os.path.join(opencv_data, f"{cam}{view:02d}.jpg"))
            obj, corners, _ = calibrate.detect(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), board)
            mask = np.zeros(image.shape[:2], np.uint8)
            cv2.fillConvexPoly(mask, cv2.convexHull(corners.astype(np.int32)), 255)
            for kind, picture in (("images", image), ("masks", mask)):
                os.makedirs(tmp_path / kind / cam, exist_ok=True)
                cv2.imwrite(str(tmp_path / kind / cam / f"{k:06d}.png"), picture)
            if cam == "left":          # world frame = left camera
                _, rvec, tvec = cv2.solvePnP(obj, corners, rig["left"].K, rig["left"].dist)
                normal = cv2.Rodrigues(rvec)[0][:, 2]
                planes.append((normal, float(normal @ tvec.ravel())))
    seq = sequence.open(tmp_path)
    params = observations.Params(depth_range=[0.2, 2.0], floor="none", target_points=20000)
    medians = []
    for k, (normal, offset) in enumerate(planes):
        obs = observations.frame_observations(seq, k, params, cache=False)
        distance = np.abs(obs.points @ normal - offset)
        medians.append(float(np.median(distance)))
        assert len(obs.points) > 10000 and medians[-1] < 0.01
    print("board plane median distances (mm):", [round(1000 * m, 1) for m in medians])
    assert np.median(medians) < 0.003


@pytest.mark.parametrize("fisheye", [False, True])
def test_rectification_maps_follow_the_distorted_cameras(fisheye):
    left, right = _camera("l", [0, 0, 0], 3), _camera("r", [0.4, 0.02, 0.05], -4)
    for camera, dist in ((left, [-0.2, 0.05, 0.001, -0.001, 0.0]), (right, [-0.15, 0.03, 0.0, 0.002, 0.0])):
        camera.dist = np.array(dist[:4] if fisheye else dist)
        camera.fisheye = fisheye
    pair = stereo.rectify_pair(left, right, depth_range=(1.5, 5))
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(-0.8, 0.8, 50), rng.uniform(-0.6, 0.6, 50), rng.uniform(2, 4, 50)])
    f, cx, cy = pair.Q[2, 3], -pair.Q[0, 3], -pair.Q[1, 3]
    Xr = (X - left.center) @ pair.to_world
    u, v = f * Xr[:, 0] / Xr[:, 2] + cx, f * Xr[:, 1] / Xr[:, 2] + cy
    d = f * np.linalg.norm(right.center - left.center) / Xr[:, 2]
    for camera, (mx, my), uu in ((left, pair.maps[:2], u), (right, pair.maps[2:], u - d)):
        map_x, map_y = cv2.convertMaps(mx, my, cv2.CV_32FC1)
        r, c = np.round(v).astype(int), np.round(uu).astype(int)
        ok = (r >= 0) & (r < 480) & (c >= 0) & (c < 640)
        assert ok.sum() > 30
        original = np.column_stack([map_x[r[ok], c[ok]], map_y[r[ok], c[ok]]])
        np.testing.assert_allclose(original, camera.project(X[ok]), atol=1.0)
