"""Bad input: each a clear error naming the file, raised before anything is computed or cached."""

import argparse
import os
import shutil

import cv2
import numpy as np
import pytest

from metaball_mocap.bench import capture_bench
from metaball_mocap.capture import commands, sequence
from metaball_mocap.errors import CalibrationError, InputError


def _points(path, out):
    return commands.points_main(argparse.Namespace(sequence=str(path), out=str(out), frames="", quiet=True))


def _fails(path, tmp_path, error=InputError, match=None):
    out = tmp_path / "out"
    with pytest.raises(error, match=match) as err:
        _points(path, out)
    assert not out.exists(), "no output folder for bad input"
    assert not (path / ".cache").exists(), "no cache for bad input"
    return str(err.value)


def test_good_sequence_opens(synthetic_seq):
    path, _ = synthetic_seq
    seq = sequence.open(path)
    assert seq.cameras == ["left", "right"] and len(seq) == 8 and seq.fps == 25.0
    assert seq.image("left", 3).shape == (240, 320, 3) and seq.mask("left", 0) is None
    assert seq.background("right").shape == (240, 320, 3)


def test_missing_camera_folder(synthetic_seq, tmp_path):
    path, _ = synthetic_seq
    shutil.rmtree(path / "images" / "right")
    message = _fails(path, tmp_path, match="missing camera folder")
    assert os.path.join("images", "right") in message and "found: left" in message


def test_uncalibrated_camera_is_ignored_with_a_named_warning(synthetic_seq, tmp_path):
    path, _ = synthetic_seq
    shutil.copytree(path / "images" / "right", path / "images" / "extra")
    with pytest.warns(sequence.CaptureWarning, match="camera 'extra' is not in") as record:
        seq = sequence.open(path)
    assert seq.cameras == ["left", "right"] and "extra" not in seq.images
    assert "calibration.toml" in str(record[0].message) and seq.warnings == [str(record[0].message)]


def test_uncalibrated_camera_alone_is_an_error(synthetic_seq, tmp_path):
    path, _ = synthetic_seq
    shutil.move(path / "images" / "right", path / "images" / "extra")
    message = _fails(path, tmp_path, match="missing camera folder")
    assert "extra" in message and "calibration.toml" in message and "2 needed" in message


def test_calibrated_camera_without_frames_is_dropped(tmp_path):
    capture_bench.synthetic_sequence(str(tmp_path), 160, 120, n_frames=3, n_cameras=3)
    shutil.rmtree(tmp_path / "images" / "right2")
    with pytest.warns(sequence.CaptureWarning, match="camera 'right2' of .*calibration.toml has no frames"):
        seq = sequence.open(tmp_path)
    assert seq.cameras == ["left", "right"] and len(seq.rig) == 2
    with pytest.raises(InputError, match="3 needed"):        # unless too few cameras are left
        sequence.open(tmp_path, min_cameras=3)


def test_different_image_counts_are_an_error(synthetic_seq, tmp_path):
    # an image folder may lack a file anywhere: every later frame would shift, so it is an error
    path, _ = synthetic_seq
    os.remove(path / "images" / "right" / "000007.png")
    message = _fails(path, tmp_path, match="different frame counts")
    assert "left: 8" in message and "right: 7" in message


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_truncated_image(synthetic_seq, tmp_path, ext):
    path, _ = synthetic_seq
    bad = path / "images" / "left" / f"000005{ext}"
    if ext == ".jpg":          # an all-JPEG camera
        for p in sorted((path / "images" / "left").glob("*.png")):
            cv2.imwrite(str(p.with_suffix(".jpg")), cv2.imread(str(p)))
            p.unlink()
    data = bad.read_bytes() if ext == ".jpg" else (path / "images" / "left" / "000005.png").read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    message = _fails(path, tmp_path, match="truncated")
    assert str(bad) in message


def test_unreadable_image(synthetic_seq, tmp_path):
    path, _ = synthetic_seq
    bad = path / "images" / "right" / "000002.png"
    bad.write_bytes(b"this is not an image at all")
    with pytest.raises(InputError, match="cannot decode") as err:
        sequence.open(path).image("right", 2)
    assert str(bad) in str(err.value)


@pytest.mark.parametrize("size", [(200, 150), (240, 320)])
def test_image_size_must_match_the_calibration(synthetic_seq, tmp_path, size):
    path, _ = synthetic_seq
    for p in (path / "images" / "left").glob("*.png"):
        cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), size))
    message = _fails(path, tmp_path, match="differs from the calibration")
    assert str(path / "images" / "left" / "000000.png") in message and "'left'" in message
    assert f"{size[0]}x{size[1]}" in message and "320x240" in message
    assert ("rotated" in message) == (size == (240, 320))


def test_images_an_integer_factor_smaller_scale_the_calibration(synthetic_seq):
    path, _ = synthetic_seq
    for cam in ("left", "right"):
        for p in (path / "images" / cam).glob("*.png"):
            cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), (160, 120), interpolation=cv2.INTER_AREA))
    os.remove(path / "background" / "left.png")          # a clean plate must match its camera's frames
    os.remove(path / "background" / "right.png")
    with pytest.warns(sequence.CaptureWarning, match=r"160x120 is 0.5 x the calibration's 320x240"):
        seq = sequence.open(path)
    full = seq.file_rig["left"]
    assert full.size == (160, 120) and seq.rig["left"].size == (160, 120)
    assert full.K[0, 0] == pytest.approx(0.8 * 320 / 2) and full.K[0, 2] == pytest.approx(159.5 / 2 - 0.25)


def test_bad_calibration_in_a_sequence(synthetic_seq, tmp_path):
    path, _ = synthetic_seq
    text = (path / "calibration.toml").read_text()
    scaled = "rotation = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]"
    (path / "calibration.toml").write_text(text.replace("rotation = [ 0.0, 0.0, 0.0,]", scaled, 1))
    message = _fails(path, tmp_path, error=CalibrationError, match="not a rotation")
    assert "calibration.toml" in message and "[left]" in message


def test_masks_must_cover_every_frame(synthetic_seq, tmp_path):
    path, _ = synthetic_seq
    os.makedirs(path / "masks" / "left")
    cv2.imwrite(str(path / "masks" / "left" / "000000.png"), np.zeros((240, 320), np.uint8))
    _fails(path, tmp_path, match="1 masks files for 8 frames")


VIDEO_FORMATS = [("avi", "MJPG"), ("mp4", "mp4v")]


def _to_videos(path, n_frames=8, ext="avi", codec="MJPG"):
    os.makedirs(path / "videos")
    for cam in ("left", "right"):
        writer = cv2.VideoWriter(str(path / "videos" / f"{cam}.{ext}"), cv2.VideoWriter_fourcc(*codec), 25.0,
                                 (320, 240))
        for i in range(n_frames):
            writer.write(cv2.imread(str(path / "images" / cam / f"{i:06d}.png")))
        writer.release()
    shutil.rmtree(path / "images")


def test_video_input(synthetic_seq):
    path, _ = synthetic_seq
    _to_videos(path)
    seq = sequence.open(path)
    assert len(seq) == 8 and seq.fps == 25.0 and set(seq.videos) == {"left", "right"}
    frame = seq.image("right", 6)
    assert frame.shape == (240, 320, 3)
    assert seq.image("right", 2).shape == frame.shape       # seeking back works


@pytest.mark.parametrize("ext,codec", VIDEO_FORMATS)
def test_truncated_video(synthetic_seq, tmp_path, ext, codec):
    path, _ = synthetic_seq
    _to_videos(path, ext=ext, codec=codec)
    video = path / "videos" / f"left.{ext}"
    data = video.read_bytes()
    video.write_bytes(data[: len(data) // 3])
    message = _fails(path, tmp_path)
    assert str(video) in message


@pytest.mark.parametrize("ext,codec", VIDEO_FORMATS)
def test_video_sequence_gives_points(synthetic_seq, ext, codec):
    from metaball_mocap.bench.capture_bench import VOLUME
    from metaball_mocap.capture import observations

    path, depth = synthetic_seq
    _to_videos(path, ext=ext, codec=codec)
    obs = observations.frame_observations(sequence.open(path), 3, observations.Params(volume=VOLUME))
    assert len(obs.points) > 1000 and np.mean(np.abs(obs.points[:, 2] - depth) < 0.03) > 0.95


def test_frames_in_natural_order(synthetic_seq):
    path, _ = synthetic_seq
    for cam in ("left", "right"):
        for p in sorted((path / "images" / cam).glob("*.png")):
            p.rename(p.with_name(f"frame{int(p.stem)}.png"))            # frame0 .. frame7, unpadded
    (path / "images" / "left" / "frame7.png").rename(path / "images" / "left" / "frame10.png")
    (path / "images" / "right" / "frame7.png").rename(path / "images" / "right" / "frame10.png")
    seq = sequence.open(path)
    names = [os.path.basename(p) for p in seq.images["left"]]
    assert names[-3:] == ["frame5.png", "frame6.png", "frame10.png"]


def test_shorter_video_is_missing_beyond_its_end(synthetic_seq):
    from metaball_mocap.capture import observations

    path, _ = synthetic_seq
    _to_videos(path)
    short = path / "videos" / "right.avi"
    writer = cv2.VideoWriter(str(short) + ".tmp.avi", cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (320, 240))
    capture = cv2.VideoCapture(str(short))
    for _ in range(6):
        writer.write(capture.read()[1])
    writer.release()
    capture.release()
    os.replace(str(short) + ".tmp.avi", short)
    with pytest.warns(sequence.CaptureWarning, match=r"camera .right. .*right.avi: 6 frames.*frames 6..7"):
        seq = sequence.open(path)
    assert len(seq) == 8 and seq.available(5) == ["left", "right"] and seq.available(6) == ["left"]
    with pytest.raises(InputError, match="camera 'right' has no frame for sequence frame 7") as err:
        seq.image("right", 7)
    assert str(short) in str(err.value)
    params = observations.Params(volume=capture_bench.VOLUME)
    obs = observations.frame_observations(seq, 7, params, cache=False)
    assert "missing_cameras:right" in obs.flags and "no_points" in obs.flags and list(obs.rays) == ["left"]
    assert len(observations.frame_observations(seq, 5, params, cache=False).points) > 1000
