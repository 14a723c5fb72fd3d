"""Background rays (capture.silhouette.background_rays): through pixels outside the person
mask, within a band around it, and exactly through those pixels."""

import numpy as np

from metaball_mocap.capture.calibration import make_camera
from metaball_mocap.capture.silhouette import background_pixels, background_rays


def _mask():
    m = np.zeros((240, 320), bool)
    yy, xx = np.mgrid[:240, :320]
    m[((xx - 160) / 40.0) ** 2 + ((yy - 120) / 80.0) ** 2 <= 1.0] = True
    return m


def test_background_pixels_lie_in_the_band_outside_the_mask():
    import cv2

    mask = _mask()
    px = background_pixels(mask, count=400, band=(3, 30), seed=1)
    assert len(px) == 400
    x, y = px[:, 0].astype(int), px[:, 1].astype(int)
    assert not mask[y, x].any()
    dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
    assert dist[y, x].min() >= 3.0 - 0.5 and dist[y, x].max() <= 30.0 + 1.0
    assert len(background_pixels(np.zeros((50, 50), bool))) == 0


def test_background_rays_go_through_their_pixels():
    camera = make_camera("c", (320, 240), np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]]),
                         np.array([-0.2, 0.05, 0.001, 0.0, 0.0]), np.eye(3), np.zeros(3))
    rays = background_rays(camera, _mask(), count=100, band=(3, 30), seed=2)
    assert len(rays) == 100
    X = rays.origins + 2.5 * rays.directions
    uv = camera.project(X)
    assert np.abs(uv - rays.pixels).max() < 1e-6


def test_depth_cameras_can_be_switched_off(tmp_path):
    """depth_cameras = false: SEQ/depth is not used as input (a synthetic sequence's truth)."""
    import cv2

    from metaball_mocap.capture import calibration, observations, sequence

    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    rig = calibration.Rig([make_camera("cam", (320, 240), K, np.zeros(5), np.eye(3), np.zeros(3))])
    calibration.save(rig, tmp_path / "calibration.toml")
    for kind, image in (("images", np.full((240, 320, 3), 128, np.uint8)), ("masks", _mask() * np.uint8(255)),
                        ("depth", np.where(_mask(), 2500, 0).astype(np.uint16))):
        (tmp_path / kind / "cam").mkdir(parents=True)
        cv2.imwrite(str(tmp_path / kind / "cam" / "000000.png"), image)
    seq = sequence.open(tmp_path, min_cameras=1)
    with_depth = observations.frame_observations(seq, 0, observations.Params(), cache=False)
    without = observations.frame_observations(seq, 0, observations.Params(depth_cameras=False), cache=False)
    assert len(with_depth.points) > 100 and with_depth.sources == ["depth:cam"]
    assert len(without.points) == 0 and without.sources == []
    assert len(without.rays["cam"]) > 0 and len(without.background_rays["cam"]) > 0
