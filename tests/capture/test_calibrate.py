import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from metaball_mocap.capture import calibrate, calibration
from metaball_mocap.errors import InputError


def test_real_chessboard_pairs_stereo_rms(opencv_data):
    rig = calibrate.calibrate(os.path.join(opencv_data, "stereo_calib.xml"), calibrate.Board(9, 6, 0.025))
    print("stereo RMS", rig.metadata["error"])
    assert rig.metadata["error"] <= 0.5
    assert rig.names == ["left", "right"] and rig["left"].size == (640, 480)
    baseline = np.linalg.norm(rig["right"].center)
    assert 0.07 < baseline < 0.1                     # the sample rig's ~8 cm (25 mm squares assumed)
    assert rig["right"].center[0] > 0                # 'right' is to the right of 'left'


def test_calibrate_command_on_a_folder(opencv_data, tmp_path):
    images = tmp_path / "boards"
    images.mkdir()
    for name in os.listdir(opencv_data):
        if name.startswith(("left", "right")):
            shutil.copy(os.path.join(opencv_data, name), images / name)
    out = tmp_path / "calibration.toml"
    root = os.path.join(os.path.dirname(__file__), "..", "..")
    command = [sys.executable, "-m", "metaball_mocap.cli", "calibrate", str(images), "--out", str(out)]
    run = subprocess.run(command, capture_output=True, text=True, cwd=root)
    assert run.returncode == 0, run.stderr
    rig = calibration.load(out)
    assert rig.metadata["error"] <= 0.5 and "stereo RMS" in run.stdout


def test_too_few_board_views_is_an_error(tmp_path, opencv_data):
    for name in ("left01.jpg", "right01.jpg"):
        shutil.copy(os.path.join(opencv_data, name), tmp_path / name)
    with pytest.raises(InputError, match="only 1 image"):
        calibrate.calibrate(str(tmp_path), calibrate.Board())
    with pytest.raises(InputError, match="no board images for camera"):
        calibrate.calibrate(str(tmp_path), calibrate.Board(), names=("left", "middle"))


def _charuco_views(board, cameras, n_views, rng):
    """Synthetic images of a flat ChArUco board seen by each (K, R, t) camera."""
    charuco = board.charuco()
    px = 80
    image = charuco.generateImage(((board.cols + 1) * px, (board.rows + 1) * px), marginSize=0)
    scale = np.diag([board.square / px, board.square / px, 1.0])
    offset = np.array([(board.cols + 1) * board.square / 2, (board.rows + 1) * board.square / 2, 0])
    views = []
    for _ in range(n_views):
        R_board = cv2.Rodrigues(rng.normal(0, 0.5, 3))[0]
        t_board = np.array([0, 0, 1.2]) + rng.normal(0, 0.1, 3)
        t_board = t_board - R_board @ offset
        pictures = []
        for K, R, t in cameras:
            Rb, tb = R @ R_board, R @ t_board + t          # board -> camera
            H = K @ np.column_stack([Rb[:, 0], Rb[:, 1], tb]) @ scale
            picture = cv2.warpPerspective(image, H, (640, 480), flags=cv2.INTER_AREA, borderValue=160)
            pictures.append(cv2.GaussianBlur(picture, (3, 3), 0.6))
        views.append(pictures)
    return views


def test_charuco_calibration(tmp_path, rng):
    board = calibrate.Board(7, 5, 0.04, "DICT_5X5_100", 0.03)
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    R2 = cv2.Rodrigues(np.array([0, -0.1, 0]))[0]
    cameras = [(K, np.eye(3), np.zeros(3)), (K, R2, R2 @ np.array([-0.2, 0, 0]))]
    for v, pictures in enumerate(_charuco_views(board, cameras, 16, rng)):
        for name, picture in zip(("left", "right"), pictures, strict=True):
            os.makedirs(tmp_path / name, exist_ok=True)
            cv2.imwrite(str(tmp_path / name / f"{v:02d}.png"), picture)
    rig = calibrate.calibrate(str(tmp_path), board)
    assert rig.metadata["error"] < 0.5
    np.testing.assert_allclose(rig["right"].center, [0.2, 0, 0], atol=0.01)
    np.testing.assert_allclose(rig["left"].K[0, 0], 600, rtol=0.02)


def test_three_camera_rig(tmp_path, rng):
    """Every camera is calibrated against the first (the world frame)."""
    board = calibrate.Board(7, 5, 0.04, "DICT_5X5_100", 0.03)
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    centres = {"a": [0, 0, 0], "b": [0.2, 0, 0], "c": [-0.15, 0.05, 0]}
    cameras = []
    for yaw, centre in zip((0.0, -0.1, 0.08), centres.values(), strict=True):
        R = cv2.Rodrigues(np.array([0, yaw, 0]))[0]
        cameras.append((K, R, -R @ np.array(centre)))
    for v, pictures in enumerate(_charuco_views(board, cameras, 16, rng)):
        for name, picture in zip(centres, pictures, strict=True):
            os.makedirs(tmp_path / name, exist_ok=True)
            cv2.imwrite(str(tmp_path / name / f"{v:02d}.png"), picture)
    rig = calibrate.calibrate(str(tmp_path), board, names=list(centres))
    assert rig.names == ["a", "b", "c"] and rig.metadata["error"] < 0.5
    for name, centre in centres.items():
        np.testing.assert_allclose(rig[name].center, centre, atol=0.01)


def test_chessboard_corner_order_is_made_consistent(opencv_data):
    board = calibrate.Board()
    left, right = (calibrate.detect(cv2.imread(os.path.join(opencv_data, f"{cam}03.jpg"), 0), board)
                   for cam in ("left", "right"))
    flipped = (right[0], right[1][::-1].copy(), right[2])         # found from the other end
    _, _, straight = calibrate._common_views([left], [right])
    _, _, fixed = calibrate._common_views([left], [flipped])
    np.testing.assert_array_equal(straight[0], fixed[0])
