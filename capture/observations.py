"""Per-frame observations (paper §3.3, §3.4): foreground 3-D points and silhouette rays.

``frame_observations(seq, i, params)`` returns an `Observations` for frame `i` of a
`sequence.Sequence`: stereo points of every pair (and depth-camera points) with their colour
and source, restricted to the foreground (foreground.py) and subsampled to
``params.target_points``, plus the silhouette rays of every camera with a mask (given, or
from background subtraction).  Results are cached on disk, keyed by the input files (path,
size, modification time) and the parameters, so a rerun is instant.
"""

import dataclasses
import hashlib
import io
import json
import os
import struct
import tomllib
import warnings
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import InputError
from ..progress import call
from . import foreground, stereo
from .files import write_atomic
from .silhouette import Rays, background_rays, silhouette_rays

CACHE_VERSION = 4  # 2: background rays; 3: their pixels by distance transform; 4: verged search


@dataclass
class Params:
    """Capture parameters; any of them can be set in ``SEQ/capture.toml``."""

    pairs: list = None                 # [[left, right], ...]; None: choose (stereo.choose_pairs)
    max_pair_angle: float = 65.0       # degrees between viewing directions of a pair (measured: README)
    volume: list = None                # working volume [[x0, y0, z0], [x1, y1, z1]] (world, metres)
    depth_range: list = None           # [near, far] metres; None: from the volume (else 1-8 m)
    block_size: int = None             # SGBM block; None: from the resolution
    target_points: int = 3000          # points per frame after subsampling (paper: 2,000-4,000)
    # silhouette rays per camera per frame.  400 against 200 (session 23; Eq. 13 gives a type
    # weight growing as its count^1.5, so the silhouettes weigh 2.8x more against the stereo
    # points, whose depth errs where the legs overlap): fitted MPJPE over capture samples,
    # per-sample difference (standard error): walk 15.71 -> 14.73 (-0.98, 0.45; 12), over the
    # seen joints 9.95 -> 9.03 (all 12 better), fast 33.84 -> 33.93 (+0.09, 1.14; 16), the
    # demo 22.24 -> 22.71 (+0.47, 0.80; 5 seeds: seen joints 12.01 -> 11.07, all better, its
    # hidden arm +17 mm), arms 10.86 -> 10.80, ring 4.16 -> 4.12, without masks 6.82 -> 7.29
    # (2 each); the tracking better on all of them (ring 11.6 -> 8.0, without masks 15.7 ->
    # 11.0, walk 23.1 -> 21.3, fast 41.1 -> 39.9)
    rays_per_camera: int = 400
    # rays through background pixels next to the silhouette (free space: the tracker and the
    # fit keep every part off them, solver.problem.SEQUENCE_TERMS).  Fitted MPJPE over capture
    # samples (session 34), 300 / 1,000 / 2,000 a camera: the demo (10 seeds) 22.21 / 21.54 /
    # 21.68 mm, fast (16) 31.97 / 31.63 / 28.40 (2,000 against 1,000: -3.23, standard error
    # 1.07; 13 better), walk (12) 13.73 / 13.89 / 13.34; the demo's tracking 105 -> 111 ms a
    # frame from 1,000 to 2,000
    background_rays_per_camera: int = 2000
    background_band: list = (3, 150)   # pixels: [min, max] distance of those pixels from the mask
    background: str = "auto"           # "auto" (clean plate, else median), "none"
    background_frames: int = 25        # frames sampled for the median background
    min_background_frames: int = 8     # fewer frames than this: no median background
    background_threshold: float = 30.0 # colour difference (0-255) that makes a pixel foreground
    shadows: bool = True               # darker, same-chromaticity differences are shadows, not person
    background_disparity: float = 1.0  # foreground must be this many pixels closer than the background
    floor: object = "auto"             # "auto" (RANSAC), "none", or [a, b, c, d]: a x + b y + c z + d = 0
    floor_margin: float = 0.03         # metres above the floor that still count as floor
    erode: int = 1                     # pixels trimmed off the mask edge before taking stereo points
    working_scale: float = None        # resize every camera by this (sequence.open reads it); None: 1
    depth_cameras: bool = True         # use SEQ/depth/<cam> as depth-camera (RGB-D) points
    seed: int = 0

    @classmethod
    def load(cls, path):
        """Defaults overridden by the keys of a TOML file (unknown keys are an error)."""
        try:
            with io.open(path, "rb") as f:
                data = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise InputError(f"{path}: cannot read capture parameters ({err})", path=path) from None
        return cls.from_dict(data, path)

    @classmethod
    def from_dict(cls, data, where="parameters"):
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"{where}: unknown capture parameter(s) {', '.join(unknown)}; "
                             f"known: {', '.join(sorted(known))}", path=where)
        return cls(**data)

    def __post_init__(self):
        def bad(name, expected):
            raise InputError(f"capture parameter {name} = {getattr(self, name)!r}: expected {expected}")

        if self.background not in ("auto", "none"):
            bad("background", '"auto" or "none"')
        plane = isinstance(self.floor, (list, tuple)) and len(self.floor) == 4
        if not (plane or self.floor in ("auto", "none")):
            bad("floor", '"auto", "none" or [a, b, c, d]')
        if self.volume is not None and np.shape(self.volume) != (2, 3):
            bad("volume", "[[x0, y0, z0], [x1, y1, z1]]")
        if self.depth_range is not None and (np.shape(self.depth_range) != (2,) or
                                             not 0 < self.depth_range[0] < self.depth_range[1]):
            bad("depth_range", "[near, far] with 0 < near < far")
        if self.pairs is not None and any(np.shape(p) != (2,) for p in self.pairs):
            bad("pairs", '[["left", "right"], ...]')
        if self.target_points < 1 or self.rays_per_camera < 1:
            bad("target_points" if self.target_points < 1 else "rays_per_camera", "a positive count")

    def key(self):
        return json.dumps(dataclasses.asdict(self), sort_keys=True, default=str)


@dataclass
class Observations:
    """What the solver fits in one frame (world frame, metres)."""

    frame: int
    points: np.ndarray                 # (N, 3) float64 stereo / depth points (Eq. 15 attractors)
    colours: np.ndarray                # (N, 3) uint8 RGB
    source_pair: np.ndarray            # (N,) int16 index into `sources`
    sources: list                      # e.g. ["left-right", "depth:kinect"]
    rays: dict                         # camera name -> silhouette.Rays (Eq. 16)
    flags: list = field(default_factory=list)   # e.g. "no_points", "no_silhouettes"
    normals: np.ndarray = None         # (N, 3) unit, facing the camera; NaN where unknown (edges)
    background_rays: dict = field(default_factory=dict)  # camera name -> Rays through background pixels

    @property
    def empty(self):
        return len(self.points) == 0

    def save(self, path):
        """Write as .npz, atomically (a crash never leaves a partial file)."""
        arrays = dict(frame=np.int64(self.frame), points=self.points, colours=self.colours,
                      source_pair=self.source_pair, sources=np.array(self.sources, dtype=str),
                      flags=np.array(self.flags, dtype=str), ray_cameras=np.array(list(self.rays), dtype=str))
        if self.normals is not None:
            arrays["normals"] = self.normals
        for k, r in enumerate(self.rays.values()):
            arrays[f"ray{k}_origins"], arrays[f"ray{k}_directions"] = r.origins, r.directions
            arrays[f"ray{k}_pixels"] = r.pixels
        arrays["background_cameras"] = np.array(list(self.background_rays), dtype=str)
        for k, r in enumerate(self.background_rays.values()):
            arrays[f"bg{k}_origins"], arrays[f"bg{k}_directions"] = r.origins, r.directions
            arrays[f"bg{k}_pixels"] = r.pixels
        write_atomic(path, lambda f: np.savez(f, **arrays))

    @classmethod
    def load(cls, path):
        with np.load(path, allow_pickle=False) as z:
            rays = {str(cam): Rays(z[f"ray{k}_origins"], z[f"ray{k}_directions"], z[f"ray{k}_pixels"])
                    for k, cam in enumerate(z["ray_cameras"])}
            background = {str(cam): Rays(z[f"bg{k}_origins"], z[f"bg{k}_directions"], z[f"bg{k}_pixels"])
                          for k, cam in enumerate(z["background_cameras"])} \
                if "background_cameras" in z.files else {}
            return cls(frame=int(z["frame"]), points=z["points"], colours=z["colours"],
                       source_pair=z["source_pair"], sources=[str(s) for s in z["sources"]], rays=rays,
                       flags=[str(s) for s in z["flags"]],
                       normals=z["normals"] if "normals" in z.files else None, background_rays=background)


# ----------------------------------------------------------------------------- the extractor


class Extractor:
    """Everything computed once per sequence: stereo pairs, background model, floor."""

    def __init__(self, seq, params):
        self.seq, self.params = seq, params
        rig = seq.rig
        if params.working_scale is not None and params.working_scale != seq.working_scale:
            raise InputError(f"capture parameter working_scale = {params.working_scale} but {seq.path} was "
                             f"opened at working_scale {seq.working_scale}: sequence.open reads it (from "
                             "SEQ/capture.toml, or its working_scale argument)", path=seq.path)
        names = stereo.choose_pairs(rig, params.max_pair_angle, params.pairs)
        for a, b in names:
            for cam in (a, b):
                if cam not in rig.names:
                    raise InputError(f"stereo pair {a}-{b}: no camera {cam!r} in the calibration "
                                     f"({', '.join(rig.names)})", path=seq.calibration_files[0])
        self.backgrounds = self._background_images()
        self.pairs = []
        for a, b in names:
            near, far = params.depth_range or stereo.depth_range_of([rig[a], rig[b]], params.volume)
            if a not in seq.masks and a not in self.backgrounds:
                # no person mask: the scene behind the volume is matched too (disparities down to
                # 0), else SGBM aliases it into the volume's disparity range
                far = np.inf
            self.pairs.append(stereo.rectify_pair(rig[a], rig[b], (near, far), params.block_size,
                                                  volume=None if params.depth_range else params.volume))
        # depth cameras (SEQ/depth/<cam>): RGB-D input, unless depth_cameras is off (e.g. the
        # depth maps of a synthetic sequence are its ground truth)
        self.depth_cameras = list(seq.depths) if params.depth_cameras else []
        self.sources = [p.name for p in self.pairs] + [f"depth:{cam}" for cam in self.depth_cameras]
        self.background_disparity, background_points = self._background_stereo()
        self.floor = self._floor(background_points)
        self._pixels = {}

    # -- background model
    def _background_images(self):
        """cam -> static-background image (clean plate, else median of sampled frames) or None."""
        seq, params = self.seq, self.params
        if params.background == "none":
            return {}
        backgrounds = {}
        for cam in seq.cameras:
            plate = seq.background(cam)
            if plate is not None:
                backgrounds[cam] = plate
            elif len(seq.frames_of(cam)) >= params.min_background_frames:
                frames = camera_background_frames(seq, cam, params.background_frames)
                backgrounds[cam] = foreground.median_background([seq.image(cam, i) for i in frames])
        return backgrounds

    def _background_stereo(self):
        """Stereo of the background images: {pair name: disparity}, and all their world points."""
        disparities, points = {}, []
        for pair in self.pairs:
            left, right = (self.backgrounds.get(c.name) for c in (pair.left, pair.right))
            if left is None or right is None:
                continue
            d = disparities[pair.name] = pair.disparity(*pair.rectify(left, right), pad=pair.search_end)
            v, u = np.nonzero(np.isfinite(d))
            points.append(pair.reproject(u, v, d[v, u]))
        return disparities, (np.concatenate(points) if points else np.zeros((0, 3)))

    def _floor(self, points):
        """The floor plane: given, or RANSAC in the background's `points` (None: no floor removal)."""
        floor = self.params.floor
        if isinstance(floor, (list, tuple)):
            n = np.asarray(floor[:3], float)
            scale = np.linalg.norm(n) * (1.0 if n @ self._up() > 0 else -1.0)    # normal up
            return foreground.Plane(n / scale, float(floor[3]) / scale)
        if floor != "auto" or not len(points):
            return None
        points = points[foreground.inside_volume(points, self.params.volume)]
        return foreground.detect_floor(points, self._up(), seed=self.params.seed)

    def _up(self):
        up = np.mean([c.up for c in self.seq.rig], axis=0)
        return up / np.linalg.norm(up)

    # -- one frame
    def person_mask(self, cam, image, i):
        """The person's mask in camera `cam` (given, else background subtraction), or None."""
        mask = self.seq.mask(cam, i)
        if mask is None and cam in self.backgrounds:
            mask = foreground.difference_mask(image, self.backgrounds[cam], self.params.background_threshold,
                                              shadows=self.params.shadows)
        return mask

    def frame(self, i, masks=None):
        """Observations of frame i; `masks` ({camera: bool mask}) override the person masks."""
        seq, params = self.seq, self.params
        masks_given = masks or {}
        used = {c.name for p in self.pairs for c in (p.left, p.right)} | set(self.depth_cameras)
        present = set(seq.available(i))
        missing = [cam for cam in seq.cameras if cam not in present]
        images, masks = {}, {}
        for cam in seq.cameras:
            if cam in present and (cam in used or cam in seq.masks or cam in self.backgrounds
                                   or cam in masks_given):
                images[cam] = seq.image(cam, i)
                masks[cam] = (np.asarray(masks_given[cam], bool) if cam in masks_given
                              else self.person_mask(cam, images[cam], i))
        parts = []             # (points, colours, normals-of-indices function) of each source
        empty = (np.zeros((0, 3)), np.zeros((0, 3), np.uint8), lambda idx: np.zeros((0, 3)))
        for pair in self.pairs:
            if pair.left.name in present and pair.right.name in present:
                parts.append(self._pair_points(pair, images[pair.left.name], images[pair.right.name],
                                               masks[pair.left.name], masks[pair.right.name]))
            else:
                parts.append(empty)
        for cam in self.depth_cameras:
            parts.append(self._depth_points(cam, i, images[cam], masks[cam]) if cam in present else empty)
        points = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 3))
        colours = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, 3), np.uint8)
        sources = np.concatenate([np.full(len(p[0]), k, np.int16) for k, p in enumerate(parts)]
                                 or [np.zeros(0, np.int16)])
        index = np.flatnonzero(self._in_volume_above_floor(points))
        if len(index) > params.target_points:           # subsample (paper: 2,000-4,000 per frame)
            rng = np.random.default_rng((params.seed, i))
            index = np.sort(rng.choice(index, params.target_points, replace=False))
        points, colours, sources = points[index], colours[index], sources[index]
        starts = np.cumsum([0] + [len(p[0]) for p in parts])
        normals = np.zeros((len(points), 3))      # only for the points kept: the costly part
        for k, part in enumerate(parts):
            mine = sources == k
            normals[mine] = part[2](index[mine] - starts[k])
        rays = {cam: silhouette_rays(seq.rig[cam], m, params.rays_per_camera)
                for cam, m in masks.items() if m is not None}
        background = {cam: background_rays(seq.rig[cam], m, params.background_rays_per_camera,
                                           tuple(params.background_band), seed=(params.seed, i, k))
                      for k, (cam, m) in enumerate(masks.items()) if m is not None}
        flags = []
        if len(points) == 0:
            flags.append("no_points")
        if not rays:
            flags.append("no_silhouettes")
        if not self.pairs and not self.depth_cameras:
            flags.append("no_stereo_pairs")
        if not self.backgrounds and not seq.masks:
            flags.append("no_background_model")
        if missing:
            flags.append(f"missing_cameras:{','.join(missing)}")
        return Observations(frame=i, points=points.astype(np.float64), colours=colours.astype(np.uint8),
                            source_pair=sources, sources=list(self.sources), rays=rays, flags=flags,
                            normals=normals.astype(np.float64), background_rays=background)

    def _in_volume_above_floor(self, points):
        """Boolean (N,): inside the working volume and above the floor (found per frame when
        there is no background model to find it in)."""
        params, floor = self.params, self.floor
        keep = foreground.inside_volume(points, params.volume)
        if floor is None and params.floor == "auto" and not self.backgrounds and keep.any():
            floor = foreground.detect_floor(points[keep], self._up(), seed=params.seed)
        return keep & foreground.above_floor(points, floor, params.floor_margin)

    def _pair_points(self, pair, left, right, mask, right_mask=None):
        """Foreground world points, RGB colours and normals of one stereo pair in one frame.

        For a verged pair (stereo.Pair.shift != 0) a match must also land in the right camera's
        person mask (dilated by 2 px): wide-baseline SGBM's wrong matches mostly do not.
        """
        left_rect, right_rect = pair.rectify(left, right)
        if mask is None:
            mask_rect = np.ones(left_rect.shape[:2], bool)
        else:
            mask_rect = pair.rectify_left(mask.astype(np.uint8))
            if self.params.erode > 0:
                k = 2 * self.params.erode + 1
                mask_rect = cv2.erode(mask_rect, np.ones((k, k), np.uint8))
            mask_rect = mask_rect > 0
        rows = np.flatnonzero(mask_rect.any(axis=1))
        if len(rows) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), lambda idx: np.zeros((0, 3))
        other = None
        if pair.shift and right_mask is not None:   # verged: the masks bound the search too
            other = cv2.remap(right_mask.astype(np.uint8), pair.maps[2], pair.maps[3], cv2.INTER_NEAREST)
            other = cv2.dilate(other, np.ones((5, 5), np.uint8)) > 0
        search = self._mask_search(pair, mask_rect, other) if other is not None else None
        d = self._cropped_disparity(pair, left_rect, right_rect, mask_rect, rows, search)
        valid = mask_rect & np.isfinite(d)
        background = self.background_disparity.get(pair.name)
        if background is not None:      # the person stands in front of the static scene
            valid &= ~(background + self.params.background_disparity >= d)
        if other is not None:
            v, u = np.nonzero(valid)
            ur = np.round(u - d[v, u]).astype(int)
            inside = (ur >= 0) & (ur < other.shape[1])
            hit = np.zeros(len(u), bool)
            hit[inside] = other[v[inside], ur[inside]]
            valid[v[~hit], u[~hit]] = False
        d = np.where(valid, d, np.nan)
        v, u = np.nonzero(valid)

        def sample(uu, vv):
            return pair.reproject(uu, vv, _lookup(d, uu, vv))

        points = sample(u, v)
        return (points, left_rect[v, u, ::-1],
                lambda idx: grid_normals(sample, u[idx], v[idx], points[idx], pair.left.center))

    @staticmethod
    def _cropped_disparity(pair, left_rect, right_rect, mask_rect, rows, search=None):
        """SGBM on the bounding box of the mask only (plus the search range), NaN elsewhere.

        After rectification left pixel (x, y) matches right pixels (x - d, y) with d in
        [minDisparity, minDisparity + numDisparities), so the crop keeps every match of the
        masked pixels (the row margin keeps SGBM's vertical smoothing paths around them).
        SGBM gives no disparity in the first minDisparity + numDisparities columns of its
        input: when the mask comes that close to the image's left edge, the crop is padded on
        the left instead; a crop narrower than the search is padded on the right.
        `search` = (minDisparity, numDisparities) replaces the pair's own range.
        """
        h, w = mask_rect.shape
        cols = np.flatnonzero(mask_rect.any(axis=0))
        p = pair.parameters
        low, num = search if search is not None else (p["minDisparity"], p["numDisparities"])
        matcher = pair.matcher
        if search is not None:
            matcher = cv2.StereoSGBM_create(**dict(p, minDisparity=int(low), numDisparities=int(num)))
        margin = p["blockSize"] + 2
        y0, y1 = max(0, rows[0] - margin), min(h, rows[-1] + 1 + margin)
        x0 = cols[0] - max(0, low + num) - margin
        x1 = min(w, cols[-1] + 1 + margin + max(0, -low))     # negative: matches to the right
        pad = max(0, -x0)
        x0 = max(0, x0)
        left, right = left_rect[y0:y1, x0:x1], right_rect[y0:y1, x0:x1]
        short = max(0, num + 2 * margin - (x1 - x0 + pad))     # SGBM needs the search to fit
        if short:
            left, right = (cv2.copyMakeBorder(a, 0, 0, 0, short, cv2.BORDER_CONSTANT, value=0)
                           for a in (left, right))
        d = np.full((h, w), np.nan, np.float32)
        d[y0:y1, x0:x1] = stereo.compute_disparity(matcher, left, right, pad)[:, :x1 - x0]
        return d

    @staticmethod
    def _mask_search(pair, mask_rect, other_rect, margin=8):
        """(minDisparity, numDisparities) that a verged pair's person needs: the left rectified
        mask's columns [a0, a1] can only match the right one's [b0, b1], so d lies in
        [a0 - b1, a1 - b0] (plus a margin), within the working volume's range -- which on its
        own, at 60 degrees, can exceed what SGBM can search; None if a mask is empty."""
        a = np.flatnonzero(mask_rect.any(axis=0))
        b = np.flatnonzero(other_rect.any(axis=0))
        if not len(a) or not len(b):
            return None
        lo = int(a[0] - b[-1]) - margin
        hi = int(a[-1] - b[0]) + margin
        if pair.volume_disparities is not None:
            v_lo, v_hi = pair.volume_disparities
            lo, hi = max(lo, int(np.floor(v_lo)) - 2), min(hi, int(np.ceil(v_hi)) + 2)
        return lo, int(np.ceil(max(hi - lo, 16) / 16.0)) * 16

    def _depth_points(self, cam, i, image, mask):
        """World points, colours and normals of a depth camera's frame (16-bit mm, `cam`'s intrinsics)."""
        camera = self.seq.rig[cam]
        depth = self.seq.depth(cam, i)
        if cam not in self._pixels:        # undistorted normalised coordinates of every pixel
            h, w = depth.shape
            v, u = np.mgrid[0:h, 0:w]
            self._pixels[cam] = camera.normalized(np.column_stack([u.ravel(), v.ravel()])).reshape(h, w, 2)
        valid = (depth > 0) & np.isfinite(self._pixels[cam][..., 0])
        if mask is not None:
            valid &= mask
        z_map = np.where(valid, depth, np.nan)
        pixels = self._pixels[cam]
        v, u = np.nonzero(valid)

        def sample(uu, vv):
            z = _lookup(z_map, uu, vv).astype(np.float64)[:, None]
            inside = np.clip(uu, 0, z_map.shape[1] - 1), np.clip(vv, 0, z_map.shape[0] - 1)
            X_cam = np.column_stack([pixels[inside[1], inside[0]] * z, z])
            return (X_cam - camera.t) @ camera.R

        points = sample(u, v)
        return (points, image[v, u, ::-1],
                lambda idx: grid_normals(sample, u[idx], v[idx], points[idx], camera.center))


def _lookup(image, u, v):
    """image[v, u], NaN outside the image."""
    h, w = image.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.full(len(u), np.nan, np.float32)
    out[inside] = image[v[inside], u[inside]]
    return out


def grid_normals(sample, u, v, points, viewpoint, step=2):
    """Unit surface normals at pixels (u, v) of a point image, facing `viewpoint`.

    `sample(u, v)` gives the points (N, 3) of any pixels (NaN where there is none); the normal
    is the cross product of the central differences along the row and the column, `step`
    pixels apart; NaN where a neighbour is missing (e.g. on the silhouette).
    """
    du = sample(u + step, v) - sample(u - step, v)
    dv = sample(u, v + step) - sample(u, v - step)
    n = np.cross(du, dv)
    with np.errstate(invalid="ignore", divide="ignore"):
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    n[np.einsum("ij,ij->i", n, viewpoint - points) < 0] *= -1
    return n


def background_frames(n_frames, count):
    """Indices of the frames sampled for the median background."""
    return sorted(set(np.linspace(0, n_frames - 1, min(count, n_frames)).round().astype(int).tolist()))


def camera_background_frames(seq, cam, count):
    """The sequence frames sampled for camera `cam`'s median background (among the frames it has)."""
    frames = seq.frames_of(cam)
    return [frames[k] for k in background_frames(len(frames), count)] if len(frames) else []


# ----------------------------------------------------------------------------- cache


def params_for(seq, params=None):
    """`params`, else ``SEQ/capture.toml``, else the defaults."""
    if params is not None:
        return params
    return Params.load(seq.params_path) if seq.params_path else Params()


def cache_path(seq, i, params, cache_dir=None):
    """``CACHE/<parameters hash>/NNNNNN-<inputs hash>.npz``: the inputs hash covers every file
    frame `i` depends on (path, size, modification time), the background model's included."""
    files = list(seq.frame_files(i)) + sorted(seq.backgrounds.values())
    if params.background != "none":
        for cam in seq.cameras:
            if cam not in seq.backgrounds and len(seq.frames_of(cam)) >= params.min_background_frames:
                for f in camera_background_frames(seq, cam, params.background_frames):
                    files += seq.camera_files(cam, f)
    scales = {cam: (seq.rig[cam].size, seq.offsets.get(cam, 0)) for cam in seq.cameras}
    h = hashlib.sha256(f"{i}\n{sorted(scales.items())}\n".encode())
    for path in dict.fromkeys(files):
        st = os.stat(path)
        h.update(f"{os.path.abspath(path)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    params_hash = hashlib.sha256(f"v{CACHE_VERSION}\n{params.key()}".encode()).hexdigest()[:16]
    return os.path.join(cache_dir or default_cache_dir(seq), params_hash, f"{i:06d}-{h.hexdigest()[:24]}.npz")


def default_cache_dir(seq):
    return os.path.join(seq.path, ".cache", "observations")


def extractor(seq, params):
    """The sequence's `Extractor` for `params` (built once, kept on the sequence)."""
    key = params.key()
    if key not in seq._extractors:
        seq._extractors[key] = Extractor(seq, params)
    return seq._extractors[key]


def frame_observations(seq, i, params=None, cache=True, cache_dir=None, masks=None):
    """The `Observations` of frame `i` (from the disk cache when the inputs are unchanged).
    masks: {camera: bool (H, W)} person masks to use instead of the sequence's own or
    background subtraction (e.g. refined by the body model); such frames are not cached."""
    params = params_for(seq, params)
    seq._check_frame(i)
    if masks:
        return extractor(seq, params).frame(i, masks)
    path = None
    if cache:
        path = cache_path(seq, i, params, cache_dir)
        if os.path.exists(path):
            try:
                return Observations.load(path)
            except (OSError, ValueError, KeyError):
                pass           # unreadable cache entry: recompute and overwrite
    obs = extractor(seq, params).frame(i)
    if path is not None:
        try:
            for old in _stale_entries(os.path.dirname(path), i):
                os.remove(old)
            obs.save(path)
        except OSError as err:         # e.g. a read-only sequence folder: carry on uncached
            warnings.warn(f"cannot write the observation cache {path}: {err.strerror}", stacklevel=2)
    return obs


def _stale_entries(folder, i):
    if not os.path.isdir(folder):
        return []
    prefix = f"{i:06d}-"
    return [os.path.join(folder, f) for f in os.listdir(folder)
            if f.startswith(prefix) and f.endswith(".npz")]


def sequence_observations(seq, frames, params=None, cache=True, cache_dir=None, progress=None):
    """Observations of each frame index in `frames`, in order (a generator), reporting progress."""
    frames = list(frames)
    for k, i in enumerate(frames):
        call(progress, k / max(len(frames), 1), f"frame {i}")
        yield frame_observations(seq, i, params, cache, cache_dir)
    call(progress, 1.0, "done")


# ----------------------------------------------------------------------------- PLY


def write_ply(path, points, colours):
    """Binary little-endian PLY: float32 x y z (metres) and uchar red green blue."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    colours = np.asarray(colours, np.uint8).reshape(-1, 3)
    vertex = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                          ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = points.T
    vertex["red"], vertex["green"], vertex["blue"] = colours.T
    header = ("ply\nformat binary_little_endian 1.0\ncomment metaball_mocap capture, world frame, metres\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    write_atomic(path, header.encode("ascii") + vertex.tobytes())


def read_ply(path):
    """Read a PLY written by `write_ply`: (points (N, 3) float64, colours (N, 3) uint8)."""
    with io.open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii")
    n = int(next(line.split()[2] for line in header.splitlines() if line.startswith("element vertex")))
    record = struct.calcsize("<fffBBB")
    raw = np.frombuffer(data[end:end + n * record], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                          ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    points = np.column_stack([raw["x"], raw["y"], raw["z"]]).astype(np.float64)
    return points, np.column_stack([raw["red"], raw["green"], raw["blue"]])
