import os

import numpy as np
import pytest

DATA = os.path.join(os.path.dirname(__file__), "..", "data", "opencv_stereo")


@pytest.fixture(scope="session")
def opencv_data():
    return os.path.abspath(DATA)


@pytest.fixture
def synthetic_seq(tmp_path):
    """A small exact two-camera sequence (bench/capture_bench.synthetic_sequence); returns (path, depth)."""
    from metaball_mocap.bench import capture_bench

    path = tmp_path / "seq"
    depth = capture_bench.synthetic_sequence(str(path), 320, 240, n_frames=8)
    return path, depth


@pytest.fixture
def rng():
    return np.random.default_rng(1)
