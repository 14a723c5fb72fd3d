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
