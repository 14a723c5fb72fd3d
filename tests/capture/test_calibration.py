import cv2
import numpy as np
import pytest

from metaball_mocap.capture import calibration
from metaball_mocap.errors import CalibrationError


def _rig(rng):
    cameras = []
    for k, fisheye in enumerate((False, False, True)):
        R = cv2.Rodrigues(rng.normal(0, 0.3, 3))[0]
        K = np.array([[800 + 50 * rng.random(), 0, 320 + rng.random()], [0, 805.5, 240.25], [0, 0, 1]])
        dist = rng.normal(0, 0.05, 4 if fisheye else 5)
        cameras.append(calibration.Camera(f"cam_{k}", (640, 480), K, dist, R, rng.normal(0, 1, 3), fisheye))
    return calibration.Rig(cameras, {"adjusted": False, "error": 0.3, "fps": 25.0,
                                     "board": {"size": [9, 6], "name": "a \"quoted\" board"}})


def _same(a, b):
    assert a.names == b.names and a.metadata == b.metadata
    for ca, cb in zip(a, b, strict=True):
        assert ca.size == cb.size and ca.fisheye == cb.fisheye
        for x, y in ((ca.K, cb.K), (ca.dist, cb.dist), (ca.t, cb.t), (ca.rvec, cb.rvec)):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_allclose(ca.R, cb.R, atol=1e-15)


def test_toml_round_trip_is_identical(tmp_path, rng):
    rig = _rig(rng)
    calibration.save(rig, tmp_path / "a.toml")
    first = calibration.load(tmp_path / "a.toml")
    calibration.save(first, tmp_path / "b.toml")
    second = calibration.load(tmp_path / "b.toml")
    _same(first, second)
    assert (tmp_path / "a.toml").read_text() == (tmp_path / "b.toml").read_text()
    np.testing.assert_allclose(first["cam_1"].R, rig["cam_1"].R, atol=1e-12)


def test_reads_anipose_file(tmp_path):
    (tmp_path / "calibration.toml").write_text('''
[cam_0]
name = "cam_0"
size = [ 1920.0, 1080.0,]
matrix = [ [ 1500.0, 0.0, 959.5,], [ 0.0, 1500.0, 539.5,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.1, 0.01, 0.0, 0.0,]
rotation = [ 0.1, -0.2, 0.05,]
translation = [ 0.5, 1.0, 3.0,]

[metadata]
adjusted = false
error = 0.0
''')
    rig = calibration.load(tmp_path)
    camera = rig["cam_0"]
    assert camera.size == (1920, 1080) and not camera.fisheye and camera.dist.shape == (4,)
    np.testing.assert_allclose(camera.center, -camera.R.T @ np.array([0.5, 1.0, 3.0]))


def test_opencv_yaml_round_trip_is_identical(tmp_path, rng):
    rig = calibration.Rig(_rig(rng).cameras[:2])
    calibration.save_opencv(rig, tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml")
    first = calibration.load(tmp_path / "intrinsics.yml")
    calibration.save_opencv(first, tmp_path / "b" / "intrinsics.yml", tmp_path / "b" / "extrinsics.yml")
    second = calibration.load(tmp_path / "b")
    first.metadata = second.metadata = {}
    _same(first, second)
    assert first.names == ["left", "right"] and first.cameras[0].size == (640, 480)
    # same relative pose as the original rig (camera 1 becomes the world frame)
    for r, f in ((rig, first),):
        R_rel = r.cameras[1].R @ r.cameras[0].R.T
        np.testing.assert_allclose(f.cameras[1].R, R_rel, atol=1e-12)


def test_reads_stereo_calib_sample_output(tmp_path):
    """The files as OpenCV's stereo_calib sample writes them (no image size: estimated or given)."""
    fs = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    K = np.array([[530.0, 0, 319.5], [0, 530.0, 239.5], [0, 0, 1]])
    for key, value in (("M1", K), ("D1", np.zeros((1, 8))), ("M2", K), ("D2", np.full((1, 8), 0.01))):
        fs.write(key, value)
    fs.release()
    fs = cv2.FileStorage(str(tmp_path / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for key, value in (("R", np.eye(3)), ("T", np.array([[-0.08], [0], [0]])), ("R1", np.eye(3)),
                       ("R2", np.eye(3)), ("P1", np.eye(3, 4)), ("P2", np.eye(3, 4)), ("Q", np.eye(4))):
        fs.write(key, value)
    fs.release()
    rig = calibration.load(tmp_path / "extrinsics.yml")
    assert rig.cameras[0].size == (639, 479) or rig.cameras[0].size == (640, 480)
    assert calibration.load(tmp_path, size=(640, 480)).cameras[1].size == (640, 480)
    np.testing.assert_allclose(rig["right"].center, [0.08, 0, 0])


@pytest.mark.parametrize("fisheye", [False, True])
def test_project_matches_opencv(tmp_path, rng, fisheye):
    rig = _rig(rng)
    calibration.save(rig, tmp_path / "c.toml")
    camera = calibration.load(tmp_path / "c.toml").cameras[2 if fisheye else 0]
    X = camera.center + camera.axis * 3 + rng.normal(0, 0.5, (50, 3))
    if fisheye:
        want, _ = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), camera.rvec.reshape(3, 1),
                                            camera.t.reshape(3, 1), camera.K, camera.dist.reshape(4, 1))
    else:
        want, _ = cv2.projectPoints(X, camera.rvec, camera.t, camera.K, camera.dist)
    np.testing.assert_allclose(camera.project(X), want.reshape(-1, 2), atol=1e-9)


@pytest.mark.parametrize("index", [0, 2])
def test_rays_go_through_their_pixels(rng, index):
    camera = _rig(rng).cameras[index]
    uv = rng.uniform([100, 100], [540, 380], (40, 2))
    origins, directions = camera.ray(uv)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1)
    np.testing.assert_allclose(origins, np.repeat(camera.center[None], 40, axis=0))
    np.testing.assert_allclose(camera.project(origins + 2.5 * directions), uv, atol=1e-5)


@pytest.mark.parametrize("field,value,message", [
    ("matrix", "[[1.0, 0.0], [0.0, 1.0]]", "matrix has shape"),
    ("rotation", "[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]]", "not a rotation"),
    ("rotation", "[1.0, 2.0]", "rotation has shape"),
    ("translation", "[1.0, 2.0]", "translation has shape"),
    ("distortions", "[0.1, 0.2, 0.3]", "distortions has 3 values"),
    ("size", "[640]", "size has shape"),
])
def test_bad_calibration_is_a_clear_error(tmp_path, field, value, message):
    values = dict(name='"cam"', size="[640, 480]",
                  matrix="[[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]",
                  distortions="[0.0, 0.0, 0.0, 0.0, 0.0]", rotation="[0.0, 0.0, 0.0]",
                  translation="[0.0, 0.0, 0.0]")
    values[field] = value
    path = tmp_path / "calibration.toml"
    path.write_text("[cam]\n" + "".join(f"{k} = {v}\n" for k, v in values.items()))
    with pytest.raises(CalibrationError, match=message) as err:
        calibration.load(path)
    assert str(path) in str(err.value)


def test_missing_or_garbled_calibration(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        calibration.load(tmp_path / "none.toml")
    (tmp_path / "bad.toml").write_text("[cam\nname=")
    with pytest.raises(CalibrationError, match="bad.toml"):
        calibration.load(tmp_path / "bad.toml")
