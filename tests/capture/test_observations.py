import argparse
import json
import os
import shutil

import cv2
import numpy as np
import pytest

from metaball_mocap.bench import capture_bench
from metaball_mocap.bench.capture_bench import VOLUME
from metaball_mocap.capture import commands, observations, sequence
from metaball_mocap.errors import InputError

PARAMS = observations.Params(volume=VOLUME)


def _depth_error(obs, depth):
    return np.abs(obs.points[:, 2] - depth)


def test_points_with_clean_plate(synthetic_seq):
    path, depth = synthetic_seq
    seq = sequence.open(path)
    obs = observations.frame_observations(seq, 3, PARAMS, cache=False)
    assert obs.points.dtype == np.float64 and obs.points.shape[1] == 3 and len(obs.points) > 1000
    assert obs.colours.shape == obs.points.shape and obs.colours.dtype == np.uint8
    assert obs.sources == ["left-right"] and np.all(obs.source_pair == 0)
    error = _depth_error(obs, depth)
    assert np.median(error) < 0.01 and np.mean(error < 0.03) > 0.95
    assert set(obs.rays) == {"left", "right"} and obs.flags == []


def test_points_with_median_background(tmp_path):
    # the person must uncover each pixel in most frames for the median to be the background
    depth = capture_bench.synthetic_sequence(str(tmp_path), 320, 240, 8, plate=False, sweep=(0.1, 0.9))
    seq = sequence.open(tmp_path)
    obs = observations.frame_observations(seq, 5, PARAMS, cache=False)
    error = _depth_error(obs, depth)
    assert len(obs.points) > 1000 and np.mean(error < 0.03) > 0.95


def test_target_count_and_no_volume(synthetic_seq):
    path, depth = synthetic_seq
    seq = sequence.open(path)
    params = observations.Params(target_points=500)
    obs = observations.frame_observations(seq, 0, params, cache=False)
    assert len(obs.points) == 500 and np.mean(_depth_error(obs, depth) < 0.03) > 0.95


def test_frame_without_foreground_is_empty_with_a_flag(synthetic_seq):
    path, _ = synthetic_seq
    for cam in ("left", "right"):          # frame 2 shows the empty scene
        shutil.copy(path / "background" / f"{cam}.png", path / "images" / cam / "000002.png")
    obs = observations.frame_observations(sequence.open(path), 2, PARAMS)
    assert obs.empty and obs.points.shape == (0, 3) and "no_points" in obs.flags
    again = observations.frame_observations(sequence.open(path), 2, PARAMS)      # through the cache
    assert again.empty and again.flags == obs.flags


def test_cache_makes_a_rerun_instant_and_follows_the_inputs(synthetic_seq, monkeypatch):
    path, _ = synthetic_seq
    first = observations.frame_observations(sequence.open(path), 4, PARAMS)
    entry = observations.cache_path(sequence.open(path), 4, PARAMS)
    cache = os.path.dirname(entry)
    assert os.path.exists(entry) and os.listdir(cache) == [os.path.basename(entry)]

    def no_compute(self, i):
        raise AssertionError("recomputed a cached frame")

    monkeypatch.setattr(observations.Extractor, "frame", no_compute)
    again = observations.frame_observations(sequence.open(path), 4, PARAMS)
    np.testing.assert_array_equal(again.points, first.points)
    np.testing.assert_array_equal(again.colours, first.colours)
    for cam in first.rays:
        np.testing.assert_array_equal(again.rays[cam].directions, first.rays[cam].directions)
        np.testing.assert_array_equal(again.rays[cam].origins, first.rays[cam].origins)
    monkeypatch.undo()
    # other parameters: their own entry, beside the first
    other_params = observations.Params(volume=VOLUME, target_points=100)
    other = observations.frame_observations(sequence.open(path), 4, other_params)
    assert len(other.points) == 100 and os.path.exists(entry)
    assert os.path.dirname(observations.cache_path(sequence.open(path), 4, other_params)) != cache
    # a changed input file: a new key, recomputed, and the stale entry replaced
    image = path / "images" / "left" / "000004.png"
    os.utime(image, ns=(os.stat(image).st_atime_ns, os.stat(image).st_mtime_ns + 10 ** 9))
    new_entry = observations.cache_path(sequence.open(path), 4, PARAMS)
    assert new_entry != entry and not os.path.exists(new_entry)
    observations.frame_observations(sequence.open(path), 4, PARAMS)
    assert os.listdir(cache) == [os.path.basename(new_entry)]


def test_given_masks_give_silhouette_rays(synthetic_seq):
    path, _ = synthetic_seq
    seq = sequence.open(path)
    masks = {}
    for cam in ("left", "right"):
        os.makedirs(path / "masks" / cam)
        for i in range(len(seq)):
            mask = np.zeros((240, 320), np.uint8)
            cv2.circle(mask, (160, 120), 50 + i, 255, -1)
            cv2.imwrite(str(path / "masks" / cam / f"{i:06d}.png"), mask)
            masks[cam, i] = mask
    seq = sequence.open(path)
    obs = observations.frame_observations(seq, 1, observations.Params(rays_per_camera=100), cache=False)
    rays = obs.rays["left"]
    assert 80 <= len(rays) <= 120
    np.testing.assert_allclose(np.linalg.norm(rays.pixels - [160, 120], axis=1), 51, atol=1.5)
    np.testing.assert_allclose(np.linalg.norm(rays.directions, axis=1), 1)
    camera = seq.rig["left"]
    np.testing.assert_allclose(camera.project(rays.origins + 3 * rays.directions), rays.pixels, atol=1e-6)


def test_depth_camera_frames_become_points(synthetic_seq):
    path, depth = synthetic_seq
    seq = sequence.open(path)
    os.makedirs(path / "depth" / "left")
    for i in range(len(seq)):     # the person in front of the wall, from the left image's own foreground
        image = seq.image("left", i).astype(int)
        person = np.abs(image - seq.background("left").astype(int)).max(axis=2) > 30
        z = np.where(person, depth, 5.0)
        cv2.imwrite(str(path / "depth" / "left" / f"{i:06d}.png"), np.round(z * 1000).astype(np.uint16))
    seq = sequence.open(path)
    obs = observations.frame_observations(seq, 2, observations.Params(volume=VOLUME, pairs=[]), cache=False)
    assert obs.sources == ["depth:left"] and len(obs.points) > 1000
    assert np.median(_depth_error(obs, depth)) < 0.002


def test_points_command_writes_ply_and_rays(synthetic_seq, tmp_path):
    path, depth = synthetic_seq
    (path / "capture.toml").write_text("volume = [[-1.5, -1.5, 2.0], [1.5, 1.5, 4.0]]\n"
                                       "target_points = 2000\n")
    out = tmp_path / "out"
    args = argparse.Namespace(sequence=str(path), out=str(out), frames="2:5", quiet=True)
    assert commands.points_main(args) == 0
    assert sorted(os.listdir(out / "points")) == ["000002.ply", "000003.ply", "000004.ply"]
    points, colours = observations.read_ply(out / "points" / "000003.ply")
    assert points.shape == (2000, 3) and colours.shape == (2000, 3)
    assert np.mean(np.abs(points[:, 2] - depth) < 0.03) > 0.95
    rays = json.loads((out / "rays" / "000003.json").read_text())
    assert set(rays["cameras"]) == {"left", "right"} and len(rays["cameras"]["left"]["directions"]) > 50


def test_bad_parameters_file(synthetic_seq):
    path, _ = synthetic_seq
    (path / "capture.toml").write_text("volumen = 3\n")
    with pytest.raises(Exception, match="unknown capture parameter"):
        observations.frame_observations(sequence.open(path), 0)


def test_frame_ranges():
    assert list(commands.parse_frames("", 5)) == [0, 1, 2, 3, 4]
    assert list(commands.parse_frames("1:3", 5)) == [1, 2]
    assert list(commands.parse_frames("3:", 5)) == [3, 4]
    assert list(commands.parse_frames("-2:", 5)) == [3, 4]
    with pytest.raises(Exception, match="selects no frame"):
        commands.parse_frames("7:9", 5)


@pytest.mark.parametrize("text,match", [
    ("volume = [1, 2]", "volume"),
    ("floor = 'maybe'", "floor"),
    ("depth_range = [5.0, 1.0]", "depth_range"),
    ("pairs = [['left']]", "pairs"),
])
def test_bad_parameter_values(synthetic_seq, text, match):
    path, _ = synthetic_seq
    (path / "capture.toml").write_text(text + "\n")
    with pytest.raises(InputError, match=match):
        observations.frame_observations(sequence.open(path), 0)
    assert not (path / ".cache").exists()


def test_three_cameras_merge_three_pairs(tmp_path):
    depth = capture_bench.synthetic_sequence(str(tmp_path), 320, 240, 4, n_cameras=3)
    seq = sequence.open(tmp_path)
    obs = observations.frame_observations(seq, 1, PARAMS, cache=False)
    assert obs.sources == ["left-right", "left-right2", "right-right2"]
    for k in range(3):
        mine = obs.source_pair == k
        assert mine.sum() > 300, obs.sources[k]
        assert np.mean(_depth_error(obs, depth)[mine] < 0.03) > 0.95, obs.sources[k]
    assert set(obs.rays) == {"left", "right", "right2"}


def test_without_background_model_the_volume_still_selects(tmp_path):
    depth = capture_bench.synthetic_sequence(str(tmp_path), 320, 240, 4, plate=False)   # too short a median
    obs = observations.frame_observations(sequence.open(tmp_path), 2, PARAMS, cache=False)
    assert "no_background_model" in obs.flags and "no_silhouettes" in obs.flags and not obs.rays
    assert len(obs.points) > 1000 and np.mean(_depth_error(obs, depth) < 0.03) > 0.95


def test_points_command_line(synthetic_seq, tmp_path):
    import subprocess
    import sys

    path, _ = synthetic_seq
    root = os.path.join(os.path.dirname(__file__), "..", "..")
    command = [sys.executable, "-m", "metaball_mocap.cli", "points", str(path), "--out", str(tmp_path / "o"),
               "--frames", "0:2", "--quiet"]
    run = subprocess.run(command, capture_output=True, text=True, cwd=root)
    assert run.returncode == 0, run.stderr
    assert sorted(os.listdir(tmp_path / "o" / "points")) == ["000000.ply", "000001.ply"]
    shutil.rmtree(path / "images" / "right")
    run = subprocess.run(command, capture_output=True, text=True, cwd=root)
    assert run.returncode == 2 and "missing camera folder" in run.stderr and "right" in run.stderr
