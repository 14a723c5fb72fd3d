"""Shared fixtures of the Blender tier."""

import pytest


@pytest.fixture(scope="session")
def sequence(tmp_path_factory):
    """A small synthetic walk (4 frames, two 160x120 cameras) rendered once for every module
    that uses it; modules needing another sequence define their own `sequence` fixture."""
    from metaball_mocap.synth.generate import generate

    out = tmp_path_factory.mktemp("mocap_seq") / "seq"
    generate(out, motion="walk", frames=(0, 4), resolution=(160, 120), samples=4, n_cameras=2, seed=1)
    return out
