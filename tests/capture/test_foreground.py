import cv2
import numpy as np

from metaball_mocap.capture import foreground, silhouette


def test_cast_shadows_are_not_foreground(rng):
    background = cv2.GaussianBlur((rng.random((240, 320, 3)) * 200 + 40).astype(np.uint8), (5, 5), 1)
    image = background.copy()
    image[150:230, 40:200] = (image[150:230, 40:200] * 0.65).astype(np.uint8)     # a shadow on the floor
    person = np.zeros((240, 320), bool)
    cv2.ellipse(person.view(np.uint8), (230, 110), (30, 80), 0, 0, 360, 1, -1)
    image[person] = (20, 40, 200)                                                    # a red shirt
    mask = foreground.difference_mask(image, background)
    assert (mask & person).sum() / person.sum() > 0.97
    assert (mask & ~person).sum() < 0.02 * person.sum()
    assert (foreground.difference_mask(image, background, shadows=False) & ~person).sum() > 0.5 * person.sum()


def test_floor_is_found_among_planes(rng):
    floor = np.column_stack([rng.uniform(-3, 3, 4000), rng.uniform(0, 6, 4000), rng.normal(0.1, 0.003, 4000)])
    wall = np.column_stack([rng.uniform(-3, 3, 6000), np.full(6000, 6.0), rng.uniform(0.1, 3, 6000)])
    person = rng.normal([0, 3, 1], [0.2, 0.2, 0.5], (1000, 3))
    plane = foreground.detect_floor(np.concatenate([floor, wall, person]), up=[0, -0.2, 1])
    np.testing.assert_allclose(plane.normal, [0, 0, 1], atol=0.01)
    assert abs(plane.offset + 0.1) < 0.005
    keep = foreground.above_floor(person, plane, margin=0.03)
    assert np.array_equal(keep, person[:, 2] > 0.13)
    assert foreground.detect_floor(wall, up=[0, 0, 1]) is None          # a wall is not a floor


def test_outline_points_are_evenly_spaced_and_off_the_border():
    mask = np.zeros((200, 300), bool)
    cv2.circle(mask.view(np.uint8), (150, 100), 60, 1, -1)
    mask[:, :20] = True                                   # touches the image border
    points = silhouette.outline(mask, count=100)
    assert 80 <= len(points) <= 110
    assert points[:, 0].min() >= 2
    on_circle = np.abs(np.hypot(points[:, 0] - 150, points[:, 1] - 100) - 60) < 1.5
    assert on_circle.sum() > 0.6 * len(points)
