"""The initialisation file (§3.1): clicks triangulated, 3-D points, bad input."""

import json

import numpy as np
import pytest

from metaball_mocap.capture import calibration, init_file
from metaball_mocap.errors import InputError

JOINTS = ["pelvis", "l_knee", "r_knee", "head"]


def rig():
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    dist = np.array([-0.2, 0.05, 0.001, -0.001, 0.0])
    cams = []
    for name, x, yaw in (("left", -0.3, 0.08), ("right", 0.3, -0.08)):
        # cameras at y = -3 looking along +Y (world Z up); OpenCV: +Z forward, +Y down
        R0 = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ R0
        center = np.array([x, -3.0, 1.0])
        cams.append(calibration.make_camera(name, (640, 480), K, dist, R, -R @ center))
    return calibration.Rig(cams)


def write(tmp_path, data):
    path = tmp_path / "init.json"
    path.write_text(json.dumps(data))
    return path


def test_clicks_are_triangulated_through_lens_distortion(tmp_path):
    r = rig()
    truth = {"pelvis": [0.05, 0.1, 0.95], "l_knee": [0.12, 0.0, 0.5], "head": [0.0, 0.05, 1.7]}
    clicks = {cam.name: {j: cam.project(np.array(X))[0].tolist() for j, X in truth.items()} for cam in r}
    init = init_file.load(write(tmp_path, {"frame": 0, "clicks": clicks}), r, JOINTS, n_frames=5)
    assert init.warnings == []
    for joint, X in truth.items():
        assert np.linalg.norm(init.joints[joint] - X) < 1e-6


def test_points3d_win_and_single_camera_clicks_are_skipped_with_a_warning(tmp_path):
    r = rig()
    data = {"frame": 2, "clicks": {"left": {"r_knee": [300, 300]}},
            "points3d": {"pelvis": [0, 0, 1.0]}}
    init = init_file.load(write(tmp_path, data), r, JOINTS, n_frames=5)
    assert init.frame == 2 and set(init.joints) == {"pelvis"}
    assert len(init.warnings) == 1 and "'r_knee'" in init.warnings[0] and "'left'" in init.warnings[0]


@pytest.mark.parametrize("data, message", [
    ({"points3d": {"l_toe": [0, 0, 0]}}, "unknown joint 'l_toe'"),
    ({"clicks": {"top": {"head": [1, 1]}}}, "unknown camera 'top'"),
    ({"clicks": {"left": {"head": [700, 10]}, "right": {"head": [10, 10]}}}, "outside the 640x480 image"),
    ({"points3d": {"head": [0, float("nan"), 1]}}, "finite numbers"),
    ({"frame": 9}, "'frame' must be a frame"),
    ({"joints": {}}, "unknown key"),
])
def test_bad_init_files_name_the_file_and_the_problem(tmp_path, data, message):
    path = write(tmp_path, data)
    with pytest.raises(InputError) as err:
        init_file.load(path, rig(), JOINTS, n_frames=5)
    assert message in str(err.value) and str(path) in str(err.value)


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        init_file.load(tmp_path / "nope.json", rig(), JOINTS)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="bad.json"):
        init_file.load(bad, rig(), JOINTS)
