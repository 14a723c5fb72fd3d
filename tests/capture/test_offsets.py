"""Per-camera time offsets (`offset_frames` in the calibration): frame i uses frame i + offset."""

import os
import shutil

import numpy as np
import pytest

from metaball_mocap.bench import capture_bench
from metaball_mocap.capture import calibration, observations, sequence
from metaball_mocap.errors import CalibrationError

PARAMS = observations.Params(volume=capture_bench.VOLUME)


def _rig():
    cams = [calibration.make_camera(n, (320, 240), [[256, 0, 159.5], [0, 256, 119.5], [0, 0, 1]], np.zeros(5),
                                    np.eye(3), [-0.4 * k, 0, 0], offset_frames=o)
            for k, (n, o) in enumerate([("a", 0), ("b", -3)])]
    return calibration.Rig(cams, {"fps": 30.0})


def test_offsets_round_trip_in_toml_and_opencv_yaml(tmp_path):
    rig = _rig()
    calibration.save(rig, tmp_path / "calibration.toml")
    text = (tmp_path / "calibration.toml").read_text()
    assert "offset_frames = -3" in text and text.count("offset_frames") == 1   # zero offsets not written
    assert [c.offset_frames for c in calibration.load(tmp_path / "calibration.toml")] == [0, -3]
    calibration.save_opencv(rig, tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml")
    back = calibration.load_opencv(tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml")
    assert [c.offset_frames for c in back] == [0, -3]
    (tmp_path / "calibration.toml").write_text(text.replace("offset_frames = -3", "offset_frames = 1.5"))
    with pytest.raises(CalibrationError, match=r"\[b\]: offset_frames = 1.5 must be a whole number"):
        calibration.load(tmp_path / "calibration.toml")


def _shifted_sequence(path, shift=2, n=10):
    """The synthetic pair over n frames, 'right' recorded `shift` frames late: its file j shows
    true frame j + shift.  Both cameras keep n - shift files."""
    depth = capture_bench.synthetic_sequence(str(path), 320, 240, n_frames=n)
    left, right = path / "images" / "left", path / "images" / "right"
    for j in range(n):
        if j >= n - shift:
            os.remove(left / f"{j:06d}.png")
        if j < shift:
            os.remove(right / f"{j:06d}.png")
    for j in range(shift, n):
        shutil.move(right / f"{j:06d}.png", right / f"{j - shift:06d}.png")
    return depth


def _set_offset(path, cam, offset):
    rig = calibration.load(path / "calibration.toml")
    rig[cam].offset_frames = offset
    calibration.save(rig, path / "calibration.toml")


def test_a_camera_shifted_by_two_frames(tmp_path):
    depth = _shifted_sequence(tmp_path)
    # without the offset the frames are misaligned by two: stereo puts the moving person elsewhere
    wrong = observations.frame_observations(sequence.open(tmp_path), 4, PARAMS, cache=False)
    _set_offset(tmp_path, "right", -2)                 # sequence frame i = right's frame i - 2
    with pytest.warns(sequence.CaptureWarning) as record:
        seq = sequence.open(tmp_path)
    messages = [str(w.message) for w in record]
    assert len(seq) == 10 and seq.warnings == messages
    assert any("camera 'left'" in m and "frames 8..9" in m for m in messages)
    assert any("camera 'right'" in m and "offset_frames -2" in m and "frames 0..1" in m for m in messages)
    assert seq.available(0) == ["left"] and seq.available(9) == ["right"]
    assert seq.available(5) == ["left", "right"]
    assert seq.images["right"][seq.source_frame("right", 4)].endswith("000002.png")
    good = observations.frame_observations(seq, 4, PARAMS)
    error_good = np.abs(good.points[:, 2] - depth)
    assert len(good.points) > 1000 and np.median(error_good) < 0.01 and np.mean(error_good < 0.03) > 0.95
    assert not wrong.points.size or np.mean(np.abs(wrong.points[:, 2] - depth) < 0.03) < 0.8
    edge = observations.frame_observations(seq, 9, PARAMS)
    assert "missing_cameras:left" in edge.flags and list(edge.rays) == ["right"] and edge.empty
    # the offset is part of the cache key: changing it recomputes
    _set_offset(tmp_path, "right", 0)
    again = observations.frame_observations(sequence.open(tmp_path), 4, PARAMS)
    assert np.mean(np.abs(again.points[:, 2] - depth) < 0.03) < 0.8 if again.points.size else True
