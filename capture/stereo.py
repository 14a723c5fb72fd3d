"""Dense stereo (paper §3.3): pairs of calibrated cameras -> disparity -> world-frame 3-D points.

The paper used a correlation-based stereo algorithm; here it is OpenCV's semi-global matcher
(``cv2.StereoSGBM``) on rectified pairs, with its left-right consistency check
(``disp12MaxDiff``) and speckle filter, and parameters derived from the resolution, the
baseline and the depth range of the working volume (`matcher_parameters`).
"""

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import CalibrationError

DEFAULT_DEPTH_RANGE = (1.0, 8.0)       # metres, when neither a depth range nor a volume is given


def choose_pairs(rig, max_angle=65.0, names=None):
    """Stereo pairs of the rig: [(left name, right name), ...].

    `names` overrides the choice.  Otherwise every two cameras whose viewing directions are
    within `max_angle` degrees and whose baseline is non-zero and mostly horizontal in the
    first camera's image (SGBM matches along rows) form a pair, ordered left to right; a
    fisheye and a pinhole camera do not.  65 degrees: on a textured ball seen from a ring of
    cameras, pairwise SGBM gives median errors of 3.6 / 4.1 / 5.5 / 10.9 mm and 92 / 87 / 74 /
    57 % of its points within 2 cm at 20 / 30 / 45 / 60 degrees, 50-100 mm beyond
    (tests/capture/test_wide_baseline.py); on the rendered ring4 person at 60 degrees 6.3 mm
    and 89 %.  Wider pairs give silhouettes only.
    """
    if names is not None:
        return [(str(a), str(b)) for a, b in names]
    pairs = []
    for a, b in itertools.combinations(rig.cameras, 2):
        angle = math.degrees(math.acos(np.clip(a.axis @ b.axis, -1.0, 1.0)))
        baseline = b.center - a.center
        if angle > max_angle or np.linalg.norm(baseline) < 1e-3 or a.fisheye != b.fisheye:
            continue
        across, down = a.R[0] @ baseline, a.R[1] @ baseline
        if abs(across) < abs(down):
            continue
        pairs.append((a.name, b.name) if across > 0 else (b.name, a.name))
    return pairs


def matcher_parameters(width, focal, baseline, depth_range, channels=3, block_size=None):
    """SGBM parameters for a rectified pair whose scene lies within `depth_range` (metres).

    Disparity d = f B / Z, so the depth range [z_near, z_far] of the working volume fixes the
    disparity search range.
    """
    z_near, z_far = depth_range
    return sgbm_parameters(width, focal * baseline / z_far, focal * baseline / max(z_near, 1e-3),
                           channels, block_size)


def sgbm_parameters(width, d_min, d_max, channels=3, block_size=None):
    """SGBM parameters for disparities in [d_min, d_max] pixels on images `width` pixels wide.

    The block grows with the resolution; P1, P2 follow OpenCV's recommendation (8 and 32 x
    channels x block^2); uniqueness, the left-right check (disp12MaxDiff) and the speckle
    filter (window growing with the image area) remove unreliable matches.
    """
    low = int(math.floor(d_min)) - 2        # negative for a shifted (verged) pair: see rectify_pair
    if d_min >= 0:
        low = max(0, low)
    num = int(math.ceil(max(math.ceil(d_max) + 2 - low, 16) / 16.0)) * 16
    num = min(num, max(16, (width // 2) // 16 * 16))
    if block_size is None:
        block_size = 5 if width < 560 else 7 if width < 1000 else 9
    area_scale = (width / 640.0) ** 2
    return dict(minDisparity=low, numDisparities=num, blockSize=block_size,
                P1=8 * channels * block_size ** 2, P2=32 * channels * block_size ** 2,
                disp12MaxDiff=1, preFilterCap=63, uniquenessRatio=10,
                speckleWindowSize=int(np.clip(100 * area_scale, 50, 400)), speckleRange=2,
                mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def compute_disparity(matcher, left, right, pad=0):
    """SGBM disparity of the left image in pixels (float32), NaN where invalid or zero.

    SGBM leaves the first minDisparity + numDisparities columns without disparity; `pad`
    black columns added on the left give disparities to as many of them (their matches are
    still inside the right image).
    """
    pad = max(0, int(pad))                      # a verged pair's search can end left of column 0
    if pad:
        left, right = (cv2.copyMakeBorder(a, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
                       for a in (left, right))
    raw = matcher.compute(left, right)[:, pad:]
    disparity = raw.astype(np.float32) * (1.0 / 16.0)
    low = matcher.getMinDisparity()
    invalid = raw < low * 16
    if low >= 0:
        invalid |= raw <= 0                     # 0: at infinity (unshifted pairs)
    disparity[invalid] = np.nan
    return disparity


@dataclass(eq=False)
class Pair:
    """A rectified stereo pair: maps from each original image to the rectified frame, and SGBM."""

    name: str
    left: object                  # calibration.Camera
    right: object
    size: tuple                   # rectified (width, height)
    maps: tuple                   # (left map x, left map y, right map x, right map y)
    Q: np.ndarray                 # 4x4 disparity -> rectified-left 3-D (cv2.stereoRectify)
    to_world: np.ndarray          # 3x3: rectified-left coordinates -> world rotation
    matcher: object               # cv2.StereoSGBM
    parameters: dict
    rectification: tuple = None   # (R1, R2, P1, P2) of cv2.stereoRectify
    volume_disparities: tuple = None  # (lowest, highest) disparity of the working volume (uncapped)

    def rectify_points(self, uv, right=False):
        """Original (distorted) pixels (N, 2) of the left (or right) camera -> rectified pixels (N, 2)."""
        camera = self.right if right else self.left
        R1, R2, P1, P2 = self.rectification
        R, P = (R2, P2) if right else (R1, P1)
        uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
        if camera.fisheye:
            out = cv2.fisheye.undistortPoints(uv, camera.K, camera.dist.reshape(4, 1), R=R, P=P)
        else:
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            out = cv2.undistortPointsIter(uv, camera.K, camera.dist, R, P, criteria)
        return out.reshape(-1, 2)

    def rectify(self, left_image, right_image, interpolation=cv2.INTER_LINEAR):
        """Original images -> rectified images (rows are epipolar lines)."""
        lx, ly, rx, ry = self.maps
        return (cv2.remap(left_image, lx, ly, interpolation),
                cv2.remap(right_image, rx, ry, interpolation))

    def rectify_left(self, image, interpolation=cv2.INTER_NEAREST):
        """An image of the left camera (e.g. a mask) -> rectified left frame."""
        return cv2.remap(image, self.maps[0], self.maps[1], interpolation)

    @property
    def shift(self):
        """cx2 - cx1 of the rectified pair: 0, or the disparity offset of a verged pair (rectify_pair)."""
        if self.rectification is None:
            return 0.0
        return float(self.rectification[3][0, 2] - self.rectification[2][0, 2])

    @property
    def search_end(self):
        """minDisparity + numDisparities: SGBM leaves that many first columns without disparity."""
        return self.parameters["minDisparity"] + self.parameters["numDisparities"]

    def disparity(self, left_rect, right_rect, pad=0):
        """Disparity of the rectified left image (NaN where invalid); `pad` as in compute_disparity."""
        return compute_disparity(self.matcher, left_rect, right_rect, pad)

    def reproject(self, u, v, d):
        """Rectified-left pixels (u, v) with disparities d -> world points (N, 3), via Q."""
        h = np.column_stack([u, v, d, np.ones_like(d)]).astype(np.float64) @ self.Q.T
        X = h[:, :3] / h[:, 3:4]
        return X @ self.to_world.T + self.left.center


def rectify_pair(left, right, depth_range=DEFAULT_DEPTH_RANGE, block_size=None, alpha=0.0, volume=None,
                 max_shift_fraction=0.125):
    """Rectification maps, Q and an SGBM matcher for cameras `left`, `right` (calibration.Camera).

    The disparity search range comes from `depth_range` (camera depths, metres), or, when the
    working `volume` is given, from its corners' depths in the rectified frame (for verged
    cameras that frame's depth differs from each camera's).  A verged pair (the nearest
    disparity above `max_shift_fraction` of the width) has its right principal point shifted
    by the mid-range disparity, so the subject sits at about zero disparity and inside both
    rectified images; Q accounts for the shift (cx1 - cx2 in its last row).
    """
    R = right.R @ left.R.T                 # left camera -> right camera
    T = right.t - R @ left.t
    size = tuple(left.size)
    if left.fisheye and right.fisheye:
        R1, R2, P1, P2, Q = cv2.fisheye.stereoRectify(
            left.K, left.dist.reshape(4, 1), right.K, right.dist.reshape(4, 1), size, R, T.reshape(3, 1),
            cv2.CALIB_ZERO_DISPARITY, size, 0.0, 1.0)
    elif not left.fisheye and not right.fisheye:
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(left.K, left.dist, right.K, right.dist, size,
                                                    R, T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY,
                                                    alpha=alpha)
    else:
        raise CalibrationError(f"stereo pair {left.name}-{right.name}: cannot pair a fisheye with a "
                               "pinhole camera")
    focal, baseline = float(P1[0, 0]), float(np.linalg.norm(T))
    z_near, z_far = depth_range
    if volume is not None:
        lo, hi = np.asarray(volume, float)
        corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
        z = left.to_camera(corners) @ R1[2]
        z_near = max(0.3, float(z.min()))
        z_far = np.inf if np.isinf(depth_range[1]) else max(float(z.max()), z_near + 0.1)
    d_min = focal * baseline / z_far
    if d_min > max_shift_fraction * size[0]:
        # verged: the subject is far off-centre in both rectified images, at a large disparity
        target = _subject_point(left, right, volume)
        if target is not None:
            P1, P2, Q = _centred_projections(left, right, R1, P1, P2, target, size)
            focal = float(P1[0, 0])
    shift = float(P2[0, 2] - P1[0, 2])     # rectified disparity d' = f B / Z - shift
    d_min, d_max = focal * baseline / z_far, focal * baseline / max(z_near, 1e-3)
    if left.fisheye:
        init = cv2.fisheye.initUndistortRectifyMap
        m1 = init(left.K, left.dist.reshape(4, 1), R1, P1, size, cv2.CV_16SC2)
        m2 = init(right.K, right.dist.reshape(4, 1), R2, P2, size, cv2.CV_16SC2)
    else:
        m1 = cv2.initUndistortRectifyMap(left.K, left.dist, R1, P1, size, cv2.CV_16SC2)
        m2 = cv2.initUndistortRectifyMap(right.K, right.dist, R2, P2, size, cv2.CV_16SC2)
    parameters = sgbm_parameters(size[0], d_min - shift, d_max - shift, block_size=block_size)
    matcher = cv2.StereoSGBM_create(**parameters)
    return Pair(name=f"{left.name}-{right.name}", left=left, right=right, size=size,
                maps=(m1[0], m1[1], m2[0], m2[1]), Q=Q, to_world=left.R.T @ R1.T, matcher=matcher,
                parameters=parameters, rectification=(R1, R2, P1, P2),
                volume_disparities=(d_min - shift, d_max - shift))


def _subject_point(left, right, volume):
    """Where a verged pair looks: the working volume's centre, else the point nearest both
    optical axes (None when the axes do not converge in front of the cameras)."""
    if volume is not None:
        return np.mean(np.asarray(volume, float), axis=0)
    a, b = left.axis, right.axis
    w = left.center - right.center
    denom = 1.0 - (a @ b) ** 2
    if denom < 1e-9:
        return None
    s = ((a @ b) * (b @ w) - (a @ w)) / denom
    t = ((b @ w) - (a @ b) * (a @ w)) / denom
    if s <= 0 or t <= 0:
        return None
    return 0.5 * (left.center + s * a + right.center + t * b)


def _centred_projections(left, right, R1, P1, P2, target, size):
    """Rectified projections of a verged pair with the cameras' own focal length (not the
    crop-to-valid zoom) and principal points that put `target` at the centre of both images;
    Q for them (its last row carries cx1 - cx2)."""
    focal = float(np.mean([left.K[0, 0], left.K[1, 1], right.K[0, 0], right.K[1, 1]]))
    Tx = P2[0, 3] / P2[0, 0]                   # right rectified camera at (Tx, 0, 0), metres (negative)
    c = R1 @ left.to_camera(target[None])[0]   # the target in rectified-left coordinates
    w, h = size
    cx1 = (w - 1) / 2 - focal * c[0] / c[2]
    cx2 = (w - 1) / 2 - focal * (c[0] + Tx) / c[2]
    cy = (h - 1) / 2 - focal * c[1] / c[2]
    P1 = np.array([[focal, 0, cx1, 0], [0, focal, cy, 0], [0, 0, 1, 0]])
    P2 = np.array([[focal, 0, cx2, focal * Tx], [0, focal, cy, 0], [0, 0, 1, 0]])
    Q = np.array([[1, 0, 0, -cx1], [0, 1, 0, -cy], [0, 0, 0, focal], [0, 0, -1 / Tx, (cx1 - cx2) / Tx]])
    return P1, P2, Q


def depth_range_of(cameras, volume):
    """Near and far depth of the working volume's corners seen from `cameras` (metres)."""
    if volume is None:
        return DEFAULT_DEPTH_RANGE
    lo, hi = np.asarray(volume, float)
    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    z = np.concatenate([c.to_camera(corners)[:, 2] for c in cameras])
    inside = all(np.all((c.center >= lo) & (c.center <= hi)) for c in cameras)
    z_near = 0.3 if inside else max(0.3, float(z.min()))
    return z_near, max(float(z.max()), z_near + 0.1)
