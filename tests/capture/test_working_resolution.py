"""Working resolution (calibration scaled, videos decoded once into SEQ/.cache/frames), portrait
and mixed-resolution rigs."""

import os
import shutil

import cv2
import numpy as np
import pytest

from metaball_mocap.bench import capture_bench
from metaball_mocap.capture import calibration, observations, sequence
from metaball_mocap.errors import InputError

PARAMS = observations.Params(volume=capture_bench.VOLUME)


@pytest.mark.parametrize("fisheye", [False, True])
@pytest.mark.parametrize("size", [(960, 540), (640, 360), (333, 187)])
def test_scaled_calibration_projects_exactly(fisheye, size, rng):
    dist = [0.05, -0.01, 0.003, -0.001] if fisheye else [-0.2, 0.05, 0.001, -0.002, 0.01, 0.1, 0.0, 0.02]
    camera = calibration.make_camera("c", (1920, 1080), [[1500, 0, 955.3], [0, 1490, 541.7], [0, 0, 1]], dist,
                                     cv2.Rodrigues(np.array([0.1, -0.4, 0.05]))[0], [0.2, 1.0, 3.0],
                                     fisheye=fisheye, offset_frames=3)
    small = camera.scaled(size)
    assert small.size == size and small.offset_frames == 3 and np.array_equal(small.dist, camera.dist)
    X = camera.ray(rng.uniform([0, 0], [1919, 1079], (500, 2)))[0] + camera.ray(
        rng.uniform([0, 0], [1919, 1079], (500, 2)))[1] * 3.0
    s = np.array(size) / np.array(camera.size)
    # pixel centres at integer coordinates, resize by area: u' = s (u + 0.5) - 0.5
    np.testing.assert_allclose(small.project(X), s * (camera.project(X) + 0.5) - 0.5, atol=1e-9)


def _to_lossless_videos(path, cams=("left", "right")):
    os.makedirs(path / "videos", exist_ok=True)
    for cam in cams:
        files = sorted((path / "images" / cam).glob("*.png"))
        first = cv2.imread(str(files[0]))
        writer = cv2.VideoWriter(str(path / "videos" / f"{cam}.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 25.0,
                                 (first.shape[1], first.shape[0]))
        for p in files:
            writer.write(cv2.imread(str(p)))
        writer.release()
        shutil.rmtree(path / "images" / cam)


def _half_resolution_images(src, dst):
    """The same sequence, images and clean plates resized to half, with the calibration scaled."""
    shutil.copytree(src, dst)
    rig = calibration.load(dst / "calibration.toml")
    calibration.save(calibration.Rig([c.scaled((c.size[0] // 2, c.size[1] // 2)) for c in rig], rig.metadata),
                     dst / "calibration.toml")
    for p in list((dst / "images").rglob("*.png")) + list((dst / "background").glob("*.png")):
        image = cv2.imread(str(p))
        cv2.imwrite(str(p), cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2),
                                       interpolation=cv2.INTER_AREA))


def test_cached_half_resolution_video_matches_half_resolution_images(tmp_path):
    src = tmp_path / "full"
    depth = capture_bench.synthetic_sequence(str(src), 640, 480, n_frames=4)
    _half_resolution_images(src, tmp_path / "half")
    _to_lossless_videos(src)
    (src / "capture.toml").write_text("working_scale = 0.5\n")
    seq = sequence.open(src)
    assert seq.working_scale == 0.5 and seq.rig["left"].size == (320, 240)
    assert seq.file_rig["left"].size == (640, 480)
    images = sequence.open(tmp_path / "half")
    for cam in ("left", "right"):
        np.testing.assert_allclose(seq.rig[cam].K, images.rig[cam].K, atol=1e-9)
        assert seq.image(cam, 2).shape == (240, 320, 3) and seq.background(cam).shape == (240, 320, 3)
    frame = seq.image("left", 2)
    assert np.abs(frame.astype(int) - images.image("left", 2).astype(int)).max() == 0
    cached = os.listdir(seq.frame_cache_dir("left"))
    assert "000002.png" in cached
    params = observations.Params(volume=capture_bench.VOLUME, working_scale=0.5)
    a = observations.frame_observations(seq, 2, params)
    b = observations.frame_observations(images, 2, PARAMS)          # already at half size
    with pytest.raises(InputError, match="opened at working_scale None"):
        observations.frame_observations(images, 2, params)
    for obs in (a, b):
        error = np.abs(obs.points[:, 2] - depth)
        assert len(obs.points) > 1000 and np.median(error) < 0.02 and np.mean(error < 0.05) > 0.95
    assert abs(len(a.points) - len(b.points)) <= 0.02 * len(b.points)
    assert abs(np.median(a.points[:, 2]) - np.median(b.points[:, 2])) < 1e-3
    for cam in ("left", "right"):
        np.testing.assert_allclose(a.rays[cam].directions, b.rays[cam].directions, atol=1e-12)

    # decoded once: a second sequence object reads the cached frames, not the video
    def no_decode(self, i):
        raise AssertionError("decoded a cached frame again")

    again = sequence.open(src)             # (opening decodes each video's last frame, as a check)
    original = sequence._Video.read
    sequence._Video.read = no_decode
    try:
        assert np.array_equal(again.image("left", 2), frame)
    finally:
        sequence._Video.read = original

    # a changed video, or another working scale: decoded again, stale decodes removed
    old = seq.frame_cache_dir("left")
    video = src / "videos" / "left.avi"
    st = os.stat(video)
    os.utime(video, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    seq2 = sequence.open(src)
    assert seq2.frame_cache_dir("left") != old
    seq2.image("left", 1)
    assert not os.path.exists(old) and os.path.exists(seq2.frame_cache_dir("left"))
    seq3 = sequence.open(src, working_scale=0.25)
    assert seq3.image("left", 1).shape == (120, 160, 3)
    assert seq3.frame_cache_dir("left") != seq2.frame_cache_dir("left")


def test_bad_working_scale(synthetic_seq):
    path, _ = synthetic_seq
    with pytest.raises(InputError, match="working_scale = 2"):
        sequence.open(path, working_scale=2)


def _portrait_camera(size=(240, 320)):
    """A portrait camera (camera's x to the world's -y: rolled 90 degrees) looking at +z from 3 m left."""
    R = cv2.Rodrigues(np.array([0.0, 0.0, np.pi / 2]))[0]
    return calibration.make_camera("portrait", size, [[300, 0, 119.5], [0, 300, 159.5], [0, 0, 1]],
                                   [-0.1, 0.02, 0, 0, 0], R, -R @ np.array([0.3, 0.0, 0.0]))


def test_portrait_and_landscape_cameras_in_one_rig(tmp_path):
    """Landscape stereo pair (320x240) + a portrait camera (240x320) with masks; and at half scale."""
    depth = capture_bench.synthetic_sequence(str(tmp_path), 320, 240, n_frames=3)
    rig = calibration.load(tmp_path / "calibration.toml")
    portrait = _portrait_camera()
    calibration.save(calibration.Rig(list(rig) + [portrait], rig.metadata), tmp_path / "calibration.toml")
    # the portrait camera sees a ball of radius 0.3 m at (0, 0, 3): render its mask exactly
    centre, radius = np.array([0.0, 0.0, 3.0]), 0.3
    v, u = np.mgrid[0:320, 0:240]
    o, d = portrait.ray(np.column_stack([u.ravel(), v.ravel()]))
    w = centre - o
    gap = np.linalg.norm(w - np.einsum("ij,ij->i", w, d)[:, None] * d, axis=1)
    mask = (gap < radius).reshape(320, 240)
    for sub in ("images", "masks"):
        os.makedirs(tmp_path / sub / "portrait")
    for i in range(3):
        grey = np.full((320, 240, 3), 90, np.uint8)
        cv2.imwrite(str(tmp_path / "images" / "portrait" / f"{i:06d}.png"), grey)
        cv2.imwrite(str(tmp_path / "masks" / "portrait" / f"{i:06d}.png"), mask.astype(np.uint8) * 255)
    for scale, tolerance in ((None, 0.5), (0.5, 1.0)):
        seq = sequence.open(tmp_path, working_scale=scale)
        s = scale or 1.0
        assert seq.rig["portrait"].size == (round(240 * s), round(320 * s))
        assert seq.rig["left"].size == (round(320 * s), round(240 * s))
        assert seq.image("portrait", 1).shape == (round(320 * s), round(240 * s), 3)
        assert seq.mask("portrait", 1).shape == (round(320 * s), round(240 * s))
        obs = observations.frame_observations(seq, 1, PARAMS, cache=False)
        assert set(obs.rays) == {"left", "right", "portrait"}
        r = obs.rays["portrait"]
        w = centre - r.origins
        gap = np.linalg.norm(w - np.einsum("ij,ij->i", w, r.directions)[:, None] * r.directions, axis=1)
        pixel = 3.0 / seq.rig["portrait"].K[0, 0]
        assert len(r) > 50 and np.median(np.abs(gap - radius)) < tolerance * pixel
        if scale is None:      # stereo at full size (at half size the 320x240 pair's disparities blur)
            assert np.mean(np.abs(obs.points[:, 2] - depth) < 0.03) > 0.95


def test_stereo_pair_of_two_resolutions(tmp_path):
    """The right camera at twice the left's resolution (calibration scaled): points still right."""
    depth = capture_bench.synthetic_sequence(str(tmp_path), 320, 240, n_frames=3)
    rig = calibration.load(tmp_path / "calibration.toml")
    calibration.save(calibration.Rig([rig["left"], rig["right"].scaled((640, 480))], rig.metadata),
                     tmp_path / "calibration.toml")
    for p in list((tmp_path / "images" / "right").glob("*.png")) + [tmp_path / "background" / "right.png"]:
        image = cv2.imread(str(p))
        cv2.imwrite(str(p), cv2.resize(image, (640, 480), interpolation=cv2.INTER_LINEAR))
    seq = sequence.open(tmp_path)
    assert seq.image("right", 0).shape == (480, 640, 3) and seq.image("left", 0).shape == (240, 320, 3)
    obs = observations.frame_observations(seq, 1, PARAMS, cache=False)
    error = np.abs(obs.points[:, 2] - depth)
    assert len(obs.points) > 1000 and np.median(error) < 0.02 and np.mean(error < 0.05) > 0.9
    assert obs.rays["right"].pixels[:, 0].max() > 320        # outline in the right camera's own pixels


def test_opencv_yaml_keeps_each_camera_size(tmp_path):
    left = calibration.make_camera("left", (1920, 1080), [[1500, 0, 959.5], [0, 1500, 539.5], [0, 0, 1]],
                                   np.zeros(5), np.eye(3), np.zeros(3))
    right = calibration.make_camera("right", (1080, 1920), [[1400, 0, 539.5], [0, 1400, 959.5], [0, 0, 1]],
                                    [-0.1, 0.01, 0, 0, 0, 0.05, 0, 0], np.eye(3), [-0.5, 0, 0])
    files = tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml"
    calibration.save_opencv(calibration.Rig([left, right]), *files)
    back = calibration.load_opencv(*files)
    assert [c.size for c in back] == [(1920, 1080), (1080, 1920)]
    np.testing.assert_array_equal(back["right"].dist, right.dist)
