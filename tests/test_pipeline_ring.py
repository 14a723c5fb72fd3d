"""The whole pipeline on a ring of 4 portrait cameras 60 deg apart (no stereo pair), with
lens distortion, a second person walking behind and no clean plate (issue 9): silhouettes
come from the background model refined by the predicted body (pipeline.refine_silhouettes).
A small render (4 frames, 216x384) made by synth/."""

import shutil

import numpy as np
import pytest

from metaball_mocap import accuracy, pipeline

pytestmark = pytest.mark.blender


@pytest.fixture(scope="module")
def ring_without_masks(tmp_path_factory):
    from metaball_mocap.cli import main

    full = tmp_path_factory.mktemp("ring") / "seq"
    rc = main(["synth", "--out", str(full), "--rig", "ring4", "--motion", "walk", "--frames", "4:8",
               "--resolution", "216x384", "--samples", "4", "--seed", "1", "--quiet"])
    assert rc == 0
    bare = full.parent / "bare"  # what a user has: images + calibration + init.json
    shutil.copytree(full, bare, ignore=shutil.ignore_patterns("masks", "depth", ".cache"))
    return full, bare


def _limb_error(result, seq):
    out = seq.parent / f"out-{len(list(seq.parent.iterdir()))}"
    pipeline.write(result, out, overlays=False)
    return accuracy.compare_joints(out / "joints3d.json", seq / "ground_truth" / "joints3d.json")


def test_model_refined_silhouettes_track_the_ring(ring_without_masks):
    from metaball_mocap.capture import segmentation, sequence

    full, bare = ring_without_masks
    seq = sequence.open(bare)
    assert pipeline.refined_cameras(seq, "auto") == ["cam0", "cam1", "cam2", "cam3"]
    refined = pipeline.run(bare, pipeline.Options(fit=False))
    plain = pipeline.run(bare, pipeline.Options(fit=False, refine_silhouettes="off"))
    assert "refine_s" in refined.timings
    e_refined, e_plain = _limb_error(refined, bare), _limb_error(plain, bare)
    print(f"limb MPJPE: refined silhouettes {1e3 * e_refined['mpjpe']:.1f} mm, median background only "
          f"{1e3 * e_plain['mpjpe']:.1f} mm")
    assert e_refined["mpjpe"] < 0.5 * e_plain["mpjpe"]  # measured 19.9 vs 60.3 mm
    assert e_refined["mpjpe"] < 0.03
    # the refined masks against the true ones (the second person is not in them)
    truth = sequence.open(full)
    masks = {i: pipeline.refined_frame_masks(seq, i, refined.tracking_model, x, seq.cameras)
             for i, x in zip(refined.frames, refined.states, strict=True)}
    ious = {cam: np.mean([segmentation.iou(masks[i][cam], truth.mask(cam, i)) for i in refined.frames])
            for cam in seq.cameras}
    print("IoU of the refined masks:", {c: round(v, 3) for c, v in ious.items()})
    # measured 0.86-0.94 at this small size
    assert min(ious.values()) > 0.7 and np.mean(list(ious.values())) > 0.8
