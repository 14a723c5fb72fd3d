"""Silhouettes (paper §3.4): a person mask -> outline points -> world camera rays.

Each outline point defines the ray through the camera's optical centre that is tangent to
the body: the input of the silhouette constraint, Eq. 16.  Outline points on the image
border are dropped (there the outline is the image edge, not the body's).

Background rays go through pixels just outside the mask (a band around the silhouette):
the whole ray misses the person, so no body part may cross it (the solver's free-space
term; it keeps a limb from sticking out of the silhouette, which Eq. 16's tangent rays
alone do not).
"""

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Rays:
    """Silhouette rays of one camera in one frame (world frame)."""

    origins: np.ndarray        # (N, 3) the optical centre, repeated
    directions: np.ndarray     # (N, 3) unit vectors
    pixels: np.ndarray         # (N, 2) the outline points (distorted image coordinates)

    def __len__(self):
        return len(self.directions)

    @classmethod
    def empty(cls):
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 2)))


def outline(mask, count=200, min_area=0.002, border=2):
    """Outline points of the person mask (bool (H, W)): about `count` points, evenly spaced.

    Outer contours of components covering at least `min_area` of the image; points within
    `border` pixels of the image edge are dropped.
    """
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    min_pixels = min_area * m.size
    h, w = m.shape
    chains = []
    for c in contours:
        if cv2.contourArea(c) < min_pixels:
            continue
        c = c.reshape(-1, 2)
        keep = (c[:, 0] >= border) & (c[:, 0] < w - border) & (c[:, 1] >= border) & (c[:, 1] < h - border)
        chains.append(c[keep])
    total = sum(len(c) for c in chains)
    if total == 0:
        return np.zeros((0, 2))
    step = max(1.0, total / max(count, 1))
    points = []
    for c in chains:
        idx = np.round(np.arange(0, len(c), step)).astype(int)
        points.append(c[idx[idx < len(c)]])
    return np.concatenate(points).astype(np.float64)


def silhouette_rays(camera, mask, count=200):
    """World-frame camera rays through the outline of `mask` (calibration.Camera, bool (H, W))."""
    pixels = outline(mask, count)
    if len(pixels) == 0:
        return Rays.empty()
    origins, directions = camera.ray(pixels)       # undistorted (every OpenCV lens model, fisheye)
    ok = np.all(np.isfinite(directions), axis=1)   # NaN: outside the region where the lens model inverts
    return Rays(origins[ok], directions[ok], pixels[ok])


def background_pixels(mask, count=300, band=(3, 40), border=2, seed=0):
    """About `count` pixels (x, y) outside the person mask (bool (H, W)) but within band[1]
    pixels of it and at least band[0] from it, away from the image border; evenly random."""
    m = np.asarray(mask, dtype=bool)
    if not m.any() or count <= 0:
        return np.zeros((0, 2))
    # Euclidean distance to the mask: one linear-time transform (dilating by a 150 px disk
    # cost ~0.3 s per 640x480 image)
    distance = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    ring = (distance > band[0]) & (distance <= band[1])
    h, w = m.shape
    ring[:border], ring[h - border:], ring[:, :border], ring[:, w - border:] = False, False, False, False
    ys, xs = np.nonzero(ring)
    if len(xs) == 0:
        return np.zeros((0, 2))
    pick = np.random.default_rng(seed).choice(len(xs), min(count, len(xs)), replace=False)
    return np.column_stack([xs[np.sort(pick)], ys[np.sort(pick)]]).astype(np.float64)


def background_rays(camera, mask, count=300, band=(3, 40), seed=0):
    """World-frame camera rays through background pixels next to the silhouette of `mask`."""
    pixels = background_pixels(mask, count, band, seed=seed)
    if len(pixels) == 0:
        return Rays.empty()
    origins, directions = camera.ray(pixels)
    ok = np.all(np.isfinite(directions), axis=1)
    return Rays(origins[ok], directions[ok], pixels[ok])
