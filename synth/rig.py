"""Camera rigs of the generator beyond the stereo pair: the ``ring4`` rig (issue 9).

``ring4``: four phone-like cameras on a half ring around the subject, 60 deg apart (azimuths
-90, -30, 30, 90 deg from the front, -Y), `radius` from the vertical axis through the
origin, 1.2 m high, looking at (0, 0, 0.95); portrait images (default 1080x1920) with the
focal length of a phone's main camera (26 mm equivalent: f = 1386 px at 1920 px height)
and real-lens distortion (OpenCV k1, k2, p1, p2, k3, barrel, slightly different per camera),
principal points a little off centre.

Cycles renders a pinhole image; the lens is applied afterwards: `LensMap` holds, for every
pixel of the distorted output image, the position of the same ray in the undistorted render
(`cv2.undistortPointsIter`, checked against `cv2.projectPoints` to 1e-3 px), and remaps
images (bilinear), masks and depth (nearest: the value of the ray's closest render pixel;
depth along the optical axis is a property of the surface point, unchanged by the lens).
The render ("canvas") has the output's focal length and is large enough to hold every
output pixel's ray (barrel distortion pulls the field of view inwards: the canvas is larger
than the output).  No bpy here: numpy + OpenCV.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError

RIGS = ("stereo", "ring4")
RING_AZIMUTHS = (-90.0, -30.0, 30.0, 90.0)
RING_NAMES = ("cam0", "cam1", "cam2", "cam3")
RING_RESOLUTION = (1080, 1920)
RING_RADIUS = 3.2
PHONE_F_PER_HEIGHT = 1386.0 / 1920.0          # 26 mm-equivalent main camera, long side
# k1, k2, p1, p2, k3 of a typical phone / action camera (barrel); per camera a few % apart
RING_DISTORTION = np.array([-0.22, 0.06, 0.0006, -0.0004, -0.006])
RING_DISTORTION_SPREAD = np.array([0.08, 0.15, 0.5, 0.5, 0.3])     # relative, uniform +-
PRINCIPAL_OFFSET = ((0.004, -0.003), (-0.003, 0.002), (0.002, 0.004), (-0.004, -0.002))   # x w, y h
UNDISTORT_TOLERANCE_PX = 1e-3


def _look_at_rotation(center, target, up=(0.0, 0.0, 1.0)):
    z = np.asarray(target, float) - np.asarray(center, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    return np.vstack([x, np.cross(z, x), z])


def ring_cameras(radius=RING_RADIUS, height=1.2, look_at=(0.0, 0.0, 0.95), azimuths=RING_AZIMUTHS):
    """[(name, centre, R)]: camera k at azimuth a_k (deg, from -Y towards +X) around the origin."""
    out = []
    for name, a in zip(RING_NAMES, azimuths, strict=True):
        a = np.radians(a)
        c = np.array([radius * np.sin(a), -radius * np.cos(a), height])
        out.append((name, c, _look_at_rotation(c, look_at)))
    return out


def ring_intrinsics(size, seed=0):
    """[(K, dist)] per ring camera for output images of `size` (w, h)."""
    w, h = size
    f = PHONE_F_PER_HEIGHT * max(w, h)
    rng = np.random.default_rng(seed + 77)
    out = []
    for dx, dy in PRINCIPAL_OFFSET:
        K = np.array([[f, 0.0, w / 2 - 0.5 + dx * w], [0.0, f, h / 2 - 0.5 + dy * h], [0.0, 0.0, 1.0]])
        dist = RING_DISTORTION * (1.0 + RING_DISTORTION_SPREAD * rng.uniform(-1.0, 1.0, 5))
        out.append((K, dist))
    return out


def _undistort_pixels(uv, K, dist, P):
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    pts = cv2.undistortPointsIter(np.asarray(uv, np.float64).reshape(-1, 1, 2), K, dist, None, P, criteria)
    return pts.reshape(-1, 2)


def canvas_size(K, dist, size, margin=3):
    """Size (w, h) of a centred pinhole render with focal K[0, 0] holding every output pixel's ray."""
    w, h = size
    n = 64
    us, vs = np.linspace(-0.5, w - 0.5, n), np.linspace(-0.5, h - 0.5, n)
    edge = np.concatenate([np.column_stack([us, np.full(n, y)]) for y in (-0.5, h - 0.5)]
                          + [np.column_stack([np.full(n, x), vs]) for x in (-0.5, w - 0.5)])
    P = np.array([[K[0, 0], 0.0, 0.0], [0.0, K[1, 1], 0.0], [0.0, 0.0, 1.0]])
    xy = np.abs(_undistort_pixels(edge, K, dist, P))
    cw = 2 * int(np.ceil(xy[:, 0].max() + margin))
    ch = 2 * int(np.ceil(xy[:, 1].max() + margin))
    return max(cw, w), max(ch, h)


def canvas_matrix(f, canvas):
    """K of the centred pinhole render (Blender: no shift, pixel centres at +0.5)."""
    cw, ch = canvas
    return np.array([[f, 0.0, cw / 2 - 0.5], [0.0, f, ch / 2 - 0.5], [0.0, 0.0, 1.0]])


@dataclass
class LensMap:
    """Output (distorted) pixel -> position in the undistorted render, per camera."""

    K: np.ndarray                 # output intrinsics
    dist: np.ndarray              # k1 k2 p1 p2 k3
    size: tuple                   # output (w, h)
    K_canvas: np.ndarray          # render intrinsics
    canvas: tuple                 # render (w, h)
    map_x: np.ndarray = None
    map_y: np.ndarray = None
    roundtrip_px: float = 0.0

    def __post_init__(self):
        w, h = self.size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        uv = np.column_stack([u.ravel(), v.ravel()])
        src = _undistort_pixels(uv, self.K, self.dist, self.K_canvas)
        # check: the canvas point, seen through the lens, is the output pixel
        xy = (src - self.K_canvas[:2, 2]) / self.K_canvas[[0, 1], [0, 1]]
        back, _ = cv2.projectPoints(np.column_stack([xy, np.ones(len(xy))]).reshape(-1, 1, 3), np.zeros(3),
                                    np.zeros(3), self.K, self.dist)
        self.roundtrip_px = float(np.abs(back.reshape(-1, 2) - uv).max())
        if not self.roundtrip_px < UNDISTORT_TOLERANCE_PX:
            raise InputError("lens model not invertible over the image "
                             f"(round trip {self.roundtrip_px:.3g} px): distortion {self.dist.tolist()}")
        cw, ch = self.canvas
        if src[:, 0].min() < -0.5 or src[:, 1].min() < -0.5 or src[:, 0].max() > cw - 0.5 \
                or src[:, 1].max() > ch - 0.5:
            raise InputError(f"render canvas {cw}x{ch} does not hold the distorted image's field of view")
        self.map_x = src[:, 0].reshape(h, w).astype(np.float32)
        self.map_y = src[:, 1].reshape(h, w).astype(np.float32)

    def image(self, img):
        """Undistorted render (canvas size) -> distorted output image (bilinear)."""
        return cv2.remap(img, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def nearest(self, a):
        """Masks, depth, object indices: the nearest render pixel's value."""
        a = np.asarray(a)
        dtype = a.dtype
        if dtype.kind == "b":
            a = a.astype(np.uint8)
        out = cv2.remap(a, self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        return out.astype(bool) if dtype.kind == "b" else out


def ring_rig(size, radius=RING_RADIUS, seed=0):
    """The ring's cameras: [(name, centre, R, K, dist)], the shared canvas (w, h), its K, and
    {name: LensMap}.  The canvas is the largest any camera needs (all share one render size)."""
    cams = ring_cameras(radius)
    intr = ring_intrinsics(size, seed)
    canvas = np.max([canvas_size(K, d, size) for K, d in intr], axis=0)
    canvas = (int(canvas[0]), int(canvas[1]))
    f = intr[0][0][0, 0]
    Kc = canvas_matrix(f, canvas)
    maps = {name: LensMap(K, d, tuple(size), Kc, canvas)
            for (name, _c, _R), (K, d) in zip(cams, intr, strict=True)}
    return [(name, c, R, K, d) for (name, c, R), (K, d) in zip(cams, intr, strict=True)], canvas, Kc, maps
