"""Foreground: keep the person's points, drop the background and the floor.

Three tests, all optional and combined with AND:

- the working volume, an axis-aligned box in world coordinates;
- a static-background model per camera: the clean plate when one is given, else the per-pixel
  median of frames sampled over the sequence (the person moves, the scene does not); a pixel
  is foreground when its colour differs from the model;
- the floor plane, found by RANSAC in the background's own stereo points among planes facing
  the cameras' 'up', and every point closer to it than a margin (or below it) removed.
"""

from dataclasses import dataclass

import cv2
import numpy as np


def inside_volume(points, volume):
    """Boolean (N,): points inside the box ``volume = [[x0, y0, z0], [x1, y1, z1]]`` (None: all)."""
    if volume is None:
        return np.ones(len(points), bool)
    lo, hi = np.asarray(volume, float)
    return np.all((points >= lo) & (points <= hi), axis=1)


# ----------------------------------------------------------------------------- background model


def median_background(frames):
    """Per-pixel median of a few frames (list of BGR images) -> the static-background image."""
    return np.median(np.stack(frames), axis=0).astype(np.uint8)


def difference_mask(image, background, threshold=30, min_area=0.001, shadows=True):
    """Foreground where the colour differs from `background`: bool (H, W), cleaned.

    The largest channel difference above `threshold` (0-255) marks a pixel, unless it looks
    like a cast shadow (`shadow_mask`, colour images, when `shadows`); a morphological opening
    removes noise, a closing fills small gaps, and components smaller than `min_area`
    (fraction of the image) are dropped.
    """
    diff = cv2.absdiff(image, background)
    if diff.ndim == 3:                        # largest channel difference (cv2: numpy's max is slow here)
        channels = cv2.split(diff)
        diff = channels[0]
        for c in channels[1:]:
            diff = cv2.max(diff, c)
    mask = diff > threshold
    if shadows and image.ndim == 3:
        v, u = np.nonzero(mask)                  # only the pixels that differ: cheaper
        shadow = is_shadow(image[v, u], background[v, u])
        mask[v[shadow], u[shadow]] = False
    return clean_mask(mask, min_area)


def clean_mask(mask, min_area=0.001):
    """A raw foreground mask (bool (H, W)) opened, closed (kernels scaled to the width) and
    without components under `min_area` of the image."""
    mask = np.asarray(mask).astype(np.uint8)
    k = max(3, int(round(mask.shape[1] / 320)) | 1)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    closing = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, closing)
    return remove_small(mask, min_area * mask.size) > 0


def is_shadow(colours, background, brightness=(0.5, 0.95), chroma=0.03):
    """Which colours (N, 3) look like their background colours (N, 3) in shadow: darker by a
    factor within `brightness`, same chromaticity (normalised r, g, b within `chroma`), after
    the shadow detectors of background subtraction (e.g. Cucchiara et al., PAMI 2003)."""
    I = colours.astype(np.float32).T + 1.0      # channels first: numpy reduces short rows slowly
    B = background.astype(np.float32).T + 1.0
    sum_i, sum_b = I[0] + I[1] + I[2], B[0] + B[1] + B[2]
    ratio = sum_i / sum_b
    shift = np.abs(I / sum_i - B / sum_b)
    shift = np.maximum(np.maximum(shift[0], shift[1]), shift[2])
    return (ratio > brightness[0]) & (ratio < brightness[1]) & (shift < chroma)


def remove_small(mask, min_pixels):
    """Drop the connected components of `mask` (uint8) smaller than `min_pixels`."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = np.zeros(n, np.uint8)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_pixels
    return keep[labels]


# ----------------------------------------------------------------------------- floor


@dataclass
class Plane:
    """The plane ``normal . X + offset = 0``; `normal` is a unit vector pointing up (to the cameras)."""

    normal: np.ndarray
    offset: float

    def height(self, points):
        """Signed distance of points (N, 3) above the plane."""
        return points @ self.normal + self.offset

    def as_list(self):
        return [*map(float, self.normal), float(self.offset)]


def detect_floor(points, up, max_tilt=30.0, tolerance=0.02, iterations=400, min_inliers=0.05, seed=0):
    """RANSAC: the plane with most inliers (within `tolerance` m) among planes tilted at most
    `max_tilt` degrees from `up`, lying below the bulk of the points.  None if none is convincing.
    """
    points = np.asarray(points, float)
    if len(points) < 50:
        return None
    rng = np.random.default_rng(seed)
    if len(points) > 20000:
        points = points[rng.choice(len(points), 20000, replace=False)]
    up = np.asarray(up, float) / np.linalg.norm(up)
    cos_tilt = np.cos(np.radians(max_tilt))
    best, best_count = None, 0
    for _ in range(iterations):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        if n @ up < 0:
            n = -n
        if n @ up < cos_tilt:
            continue
        count = np.count_nonzero(np.abs((points - a) @ n) < tolerance)
        if count > best_count:
            best, best_count = (n, -float(n @ a)), count
    if best is None or best_count < min_inliers * len(points):
        return None
    n, offset = best
    inliers = points[np.abs(points @ n + offset) < tolerance]       # least-squares refinement
    centroid = inliers.mean(axis=0)
    n = np.linalg.eigh(np.cov((inliers - centroid).T))[1][:, 0]     # least-variance direction
    n = n if n @ up > 0 else -n
    plane = Plane(n, -float(n @ centroid))
    if np.median(plane.height(points)) < -tolerance:      # most of the scene below it: not a floor
        return None
    return plane


def above_floor(points, floor, margin=0.03):
    """Boolean (N,): points more than `margin` m above the floor (all when `floor` is None)."""
    if floor is None:
        return np.ones(len(points), bool)
    return floor.height(points) > margin
