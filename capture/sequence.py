"""A capture sequence on disk: calibration, per-camera frames (images or video), masks, depth.

Layout (see capture/README.md)::

    SEQ/calibration.toml                 # or SEQ/intrinsics.yml + SEQ/extrinsics.yml (OpenCV)
    SEQ/videos/<cam>.<mp4|avi|mov|mkv>   # or SEQ/images/<cam>/<frame>.<png|jpg>
    SEQ/masks/<cam>/<frame>.png          # optional silhouettes, non-zero = person
    SEQ/depth/<cam>/<frame>.png          # optional depth, 16-bit millimetres
    SEQ/background/<cam>.<png|jpg>       # optional clean plate (the scene without the person)
    SEQ/capture.toml                     # optional capture parameters (observations.Params)
    SEQ/init.json                        # optional initialisation (used by tracking)

`open` checks the whole layout (camera names, frame counts, image sizes, complete files)
before anything is computed, and raises `InputError` naming the offending file.  What can be
used safely is a `CaptureWarning` naming the camera (also kept in `Sequence.warnings`): a
calibrated camera without frames, or frames of an uncalibrated camera (dropped, as long as
`min_cameras` remain); a video shorter than the others, or a camera whose `offset_frames`
(calibration) shifts it out of some frames (that camera is missing in those frames); images
an exact integer factor smaller or larger than the calibrated size (the calibration is
scaled to them).

Frame i of the sequence is frame ``i + offset_frames`` of each camera.  With a working
resolution (`working_scale`, or ``working_scale`` in SEQ/capture.toml) every camera's images,
masks, depth and clean plate are resized and its calibration scaled (`Camera.scaled`); video
frames are then decoded once into ``SEQ/.cache/frames/`` (keyed by the video file and the
size, so a changed video or setting decodes again).
"""

import glob
import hashlib
import io
import os
import re
import shutil
import tomllib
import warnings
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import InputError
from . import calibration
from .files import write_atomic

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv")
FRAME_CACHE_VERSION = 1


class CaptureWarning(UserWarning):
    """Input that is used, but not as given: a camera dropped, missing in some frames, rescaled."""


# ----------------------------------------------------------------------------- reading files


def check_complete(path):
    """Raise `InputError` when a PNG or JPEG file is missing, empty or cut short."""
    try:
        size = os.path.getsize(path)
        with io.open(path, "rb") as f:
            head = f.read(8)
            f.seek(max(0, size - 32))
            tail = f.read()
    except OSError as err:
        raise InputError(f"cannot read {path}: {err.strerror}", path=path) from None
    if head.startswith(b"\x89PNG"):
        if b"IEND" not in tail:
            raise InputError(f"{path}: truncated PNG (no IEND chunk)", path=path)
    elif head.startswith(b"\xff\xd8"):
        if b"\xff\xd9" not in tail:
            raise InputError(f"{path}: truncated JPEG (no end-of-image marker)", path=path)
    elif size == 0:
        raise InputError(f"{path}: empty file", path=path)


def read_image(path, gray=False, unchanged=False):
    """Read an image (BGR uint8, or gray; `unchanged` keeps depth and channels); `InputError` if bad."""
    check_complete(path)
    flags = cv2.IMREAD_UNCHANGED if unchanged else (cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    image = cv2.imread(os.fspath(path), flags)
    if image is None:
        raise InputError(f"cannot decode image {path}", path=path)
    return image


def _files(folder, extensions):
    """Files of `folder` with these extensions in natural order (frame2 before frame10)."""
    return sorted((p for p in glob.glob(os.path.join(glob.escape(folder), "*"))
                   if p.lower().endswith(extensions) and os.path.isfile(p)), key=_natural)


def _natural(path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", os.path.basename(path))]


# ----------------------------------------------------------------------------- video


class _Video:
    """Sequential-friendly frame access to one video file."""

    def __init__(self, path):
        self.path = path
        self.capture = cv2.VideoCapture(path)
        if not self.capture.isOpened():
            raise InputError(f"cannot open video {path} (unreadable or truncated)", path=path)
        self.count = int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT))
        self.fps = float(self.capture.get(cv2.CAP_PROP_FPS)) or None
        self.next = 0
        if self.count <= 0:
            raise InputError(f"video {path} has no frames (unreadable or truncated)", path=path)
        try:
            last = self.read(self.count - 1)     # a cut-short file cannot decode its last frame
        except InputError:
            last = self._recount()
        self.size = (last.shape[1], last.shape[0])

    def _recount(self):
        """Decode the whole file: some containers only estimate their frame count."""
        self.capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
        decoded, last = 0, None
        while True:
            ok, frame = self.capture.read()
            if not ok:
                break
            decoded, last = decoded + 1, frame
        if last is None or decoded < self.count - 1:
            raise InputError(f"video {self.path}: decodes {decoded} of its {self.count} frames "
                             "(truncated or corrupt)", path=self.path)
        self.count, self.next = decoded, decoded
        return last

    def read(self, i):
        if i != self.next:
            self.capture.set(cv2.CAP_PROP_POS_FRAMES, i)
        ok, frame = self.capture.read()
        if not ok or frame is None:
            raise InputError(f"video {self.path}: cannot decode frame {i} of {self.count} "
                             "(unreadable or truncated)", path=self.path, frame=i)
        self.next = i + 1
        return frame


# ----------------------------------------------------------------------------- the sequence


@dataclass(eq=False)
class Sequence:
    """Frames of every calibrated camera.

    Frame i of the sequence is frame ``i + offset_frames`` of each camera (its i-th file in
    natural sorted order, or video frame); a camera without that frame is missing there
    (`available`, `has_frame`).  `rig` is the calibration of the images `image` returns
    (scaled to the working resolution, if any).
    """

    path: str
    rig: calibration.Rig
    calibration_files: list
    n_frames: int
    images: dict                    # cam -> list of image paths, or None for a video camera
    videos: dict                    # cam -> video path (cameras filmed as video)
    masks: dict = field(default_factory=dict)        # cam -> list of mask paths
    depths: dict = field(default_factory=dict)       # cam -> list of depth paths
    backgrounds: dict = field(default_factory=dict)  # cam -> clean-plate path
    fps: float = None
    init_path: str = None
    params_path: str = None
    counts: dict = field(default_factory=dict)       # cam -> frames the camera has (its own numbering)
    offsets: dict = field(default_factory=dict)      # cam -> offset_frames
    working_scale: float = None                      # None: the files' resolution
    file_sizes: dict = field(default_factory=dict)   # cam -> (width, height) of its files
    file_rig: calibration.Rig = None                 # the calibration at the files' resolution
    warnings: list = field(default_factory=list)     # CaptureWarning messages of `open`
    _open_videos: dict = field(default_factory=dict, repr=False)
    _extractors: dict = field(default_factory=dict, repr=False)   # observations.extractor's memo

    @property
    def cameras(self):
        """Camera names, in calibration order."""
        return self.rig.names

    def __len__(self):
        return self.n_frames

    def _check_frame(self, i):
        if not 0 <= i < self.n_frames:
            raise InputError(f"{self.path}: frame {i} out of range (the sequence has {self.n_frames} frames)",
                             path=self.path, frame=i)

    def source_frame(self, cam, i):
        """The camera's own frame index for sequence frame `i` (may be outside its frames)."""
        return i + self.offsets.get(cam, 0)

    def has_frame(self, cam, i):
        """Whether camera `cam` has a frame for sequence frame `i`."""
        return 0 <= self.source_frame(cam, i) < self.counts.get(cam, self.n_frames)

    def available(self, i):
        """The cameras that have sequence frame `i`, in calibration order."""
        return [cam for cam in self.cameras if self.has_frame(cam, i)]

    def frames_of(self, cam):
        """The sequence frames camera `cam` has (a range)."""
        off, count = self.offsets.get(cam, 0), self.counts.get(cam, self.n_frames)
        return range(max(0, -off), min(self.n_frames, count - off))

    def _source(self, cam, i):
        self._check_frame(i)
        j = self.source_frame(cam, i)
        if not 0 <= j < self.counts.get(cam, self.n_frames):
            where = self.videos.get(cam) or os.path.dirname(self.images[cam][0])
            raise InputError(f"camera {cam!r} has no frame for sequence frame {i}: that is its frame {j} "
                             f"(offset_frames {self.offsets.get(cam, 0)}) and {where} has frames "
                             f"0..{self.counts[cam] - 1}", path=where, frame=i)
        return j

    def _resize(self, cam, image, interpolation=cv2.INTER_AREA):
        size = tuple(self.rig[cam].size)
        if (image.shape[1], image.shape[0]) == size:
            return image
        return cv2.resize(image, size, interpolation=interpolation)

    def image(self, cam, i):
        """Frame `i` of camera `cam`: BGR uint8 (H, W, 3) at `rig[cam].size`."""
        j = self._source(cam, i)
        if cam in self.videos:
            if self.working_scale is not None:
                return self._cached_video_frame(cam, j)
            return self._resize(cam, self._video(cam).read(j))
        return self._resize(cam, read_image(self.images[cam][j]))

    def _video(self, cam):
        video = self._open_videos.get(cam)
        if video is None:
            video = self._open_videos[cam] = _Video(self.videos[cam])
        return video

    def frame_cache_dir(self, cam):
        """``SEQ/.cache/frames/<cam>-<key>``: the key covers the video (path, size, mtime) and the size."""
        path = self.videos[cam]
        st = os.stat(path)
        text = (f"v{FRAME_CACHE_VERSION}\0{os.path.abspath(path)}\0{st.st_size}\0{st.st_mtime_ns}"
                f"\0{self.rig[cam].size}")
        key = hashlib.sha256(text.encode()).hexdigest()[:16]
        return os.path.join(self.path, ".cache", "frames", f"{_safe(cam)}-{key}")

    def _cached_video_frame(self, cam, j):
        """Video frame `j` at the working size, decoded once into the frame cache (lossless PNG)."""
        folder = self.frame_cache_dir(cam)
        path = os.path.join(folder, f"{j:06d}.png")
        if os.path.exists(path):
            image = cv2.imread(path, cv2.IMREAD_COLOR)
            if image is not None:
                return image
        if not os.path.isdir(folder):         # a new video or setting: the old decodes are stale
            prefix = f"{_safe(cam)}-"
            root = os.path.dirname(folder)
            for old in (os.listdir(root) if os.path.isdir(root) else []):
                if old.startswith(prefix) and len(old) == len(prefix) + 16:
                    shutil.rmtree(os.path.join(root, old), ignore_errors=True)
        image = self._resize(cam, self._video(cam).read(j))
        try:
            ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            write_atomic(path, data.tobytes())
        except OSError as err:            # e.g. a read-only sequence folder: carry on uncached
            warnings.warn(f"cannot write the frame cache {path}: {err.strerror}", CaptureWarning,
                          stacklevel=2)
        return image

    def mask(self, cam, i):
        """The given silhouette of `cam` in frame `i` (bool, True = person), or None."""
        j = self._source(cam, i)
        if cam not in self.masks:
            return None
        return self._resize(cam, read_image(self.masks[cam][j], gray=True), cv2.INTER_NEAREST) > 0

    def depth(self, cam, i):
        """The depth image of `cam` in frame `i` in metres (float32, 0 = no depth), or None."""
        j = self._source(cam, i)
        if cam not in self.depths:
            return None
        path = self.depths[cam][j]
        depth = read_image(path, unchanged=True)
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise InputError(f"{path}: depth must be a 16-bit single-channel PNG in millimetres", path=path)
        return self._resize(cam, depth, cv2.INTER_NEAREST).astype(np.float32) * 0.001

    def background(self, cam):
        """The clean plate of `cam` (BGR uint8), or None."""
        path = self.backgrounds.get(cam)
        return None if path is None else self._resize(cam, read_image(path))

    def camera_files(self, cam, i):
        """The input files of camera `cam` for sequence frame `i` (none when it is missing there)."""
        if not self.has_frame(cam, i):
            return []
        j = self.source_frame(cam, i)
        files = [self.videos[cam] if cam in self.videos else self.images[cam][j]]
        for table in (self.masks, self.depths):
            if cam in table:
                files.append(table[cam][j])
        return files

    def frame_files(self, i):
        """Every input file that frame `i` depends on (for cache keys)."""
        files = list(self.calibration_files)
        for cam in self.cameras:
            files += self.camera_files(cam, i)
        return files


def _safe(name):
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _warn(messages, message):
    messages.append(message)
    warnings.warn(message, CaptureWarning, stacklevel=3)


def open(path, working_scale=None, min_cameras=2):
    """Open and check a sequence folder (layout in the module docstring).

    `working_scale` (0 < s <= 1; None: ``working_scale`` of SEQ/capture.toml, else the files'
    resolution) resizes every camera to round(s * size).  Cameras are dropped with a
    `CaptureWarning` when their frames or their calibration are missing, as long as
    `min_cameras` remain (else `InputError`).
    """
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise InputError(f"sequence folder not found: {path}", path=path)
    messages = []
    rig, calibration_files = _load_calibration(path)
    if working_scale is None:
        working_scale = _working_scale_setting(path)
    if working_scale is not None and not (isinstance(working_scale, (int, float)) and 0 < working_scale <= 1):
        raise InputError(f"working_scale = {working_scale!r}: expected a number in (0, 1]", path=path)
    images, videos = _camera_frames(path, rig, calibration_files[0], messages, min_cameras)
    rig = calibration.Rig([c for c in rig if c.name in images or c.name in videos], dict(rig.metadata))
    open_videos = {cam: _Video(p) for cam, p in videos.items()}
    counts = {cam: len(files) for cam, files in images.items()}
    image_counts = dict(counts)
    counts.update({cam: v.count for cam, v in open_videos.items()})
    if len(set(image_counts.values())) > 1:
        detail = ", ".join(f"{cam}: {n}" for cam, n in image_counts.items())
        raise InputError(f"{path}: cameras have different frame counts ({detail}); image folders must "
                         "have one file per frame (a missing file would shift every later frame)", path=path)
    offsets = {c.name: c.offset_frames for c in rig}
    n_frames = max(counts[cam] - offsets[cam] for cam in rig.names)
    if n_frames <= 0:
        raise InputError(f"{calibration_files[0]}: offset_frames leave no frame of the sequence "
                         f"({', '.join(f'{c}: {counts[c]} frames, offset {offsets[c]}' for c in rig.names)})",
                         path=calibration_files[0])
    for cam in rig.names:
        first, end = max(0, -offsets[cam]), min(n_frames, counts[cam] - offsets[cam])
        gaps = [(a, b) for a, b in ((0, min(first, n_frames)), (max(end, 0), n_frames)) if b > a]
        if gaps:
            where = videos.get(cam) or os.path.dirname(images[cam][0])
            span = " and ".join(f"{a}..{b - 1}" for a, b in gaps)
            why = f"offset_frames {offsets[cam]}, " if offsets[cam] else ""
            _warn(messages, f"camera {cam!r} ({where}: {counts[cam]} frames, {why}the sequence has "
                            f"{n_frames}) has no frames for sequence frames {span}: it is missing there")
    file_sizes = _check_frames(rig, images, open_videos)
    file_rig = _fit_to_files(rig, file_sizes, images, open_videos, messages)
    work_rig = file_rig
    if working_scale is not None:
        work_rig = calibration.Rig([c.scaled((max(1, round(c.size[0] * working_scale)),
                                              max(1, round(c.size[1] * working_scale)))) for c in file_rig],
                                   dict(file_rig.metadata))
    fps = next((v.fps for v in open_videos.values() if v.fps), None) or rig.metadata.get("fps")
    init = os.path.join(path, "init.json")
    params = os.path.join(path, "capture.toml")
    masks = _optional_frames(path, "masks", counts, file_sizes, messages)
    depths = _optional_frames(path, "depth", counts, file_sizes, messages)
    return Sequence(path=path, rig=work_rig, calibration_files=calibration_files, n_frames=n_frames,
                    images=images, videos=videos, masks=masks, depths=depths,
                    backgrounds=_clean_plates(path, rig.names, file_sizes),
                    fps=float(fps) if fps else None, init_path=init if os.path.exists(init) else None,
                    params_path=params if os.path.exists(params) else None, counts=counts, offsets=offsets,
                    working_scale=None if working_scale is None else float(working_scale),
                    file_sizes=file_sizes, file_rig=file_rig, warnings=messages, _open_videos=open_videos)


def _working_scale_setting(path):
    """``working_scale`` of SEQ/capture.toml, or None (the file is fully checked by observations.Params)."""
    params = os.path.join(path, "capture.toml")
    if not os.path.exists(params):
        return None
    try:
        with io.open(params, "rb") as f:
            return tomllib.load(f).get("working_scale")
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise InputError(f"{params}: cannot read capture parameters ({err})", path=params) from None


def _camera_frames(path, rig, calibration_path, messages, min_cameras):
    """{cam: image files} and {cam: video file} of the calibrated cameras that have frames.

    A calibrated camera without frames and frames of an uncalibrated camera are dropped with a
    warning; fewer than `min_cameras` left is an error.
    """
    names = rig.names
    images_dir, videos_dir = os.path.join(path, "images"), os.path.join(path, "videos")
    video_files = {os.path.splitext(os.path.basename(p))[0]: p for p in _files(videos_dir, VIDEO_EXTENSIONS)}
    images, videos, lacking = {}, {}, []
    for cam in names:
        folder = os.path.join(images_dir, cam)
        if os.path.isdir(folder):
            images[cam] = _files(folder, IMAGE_EXTENSIONS)
            if not images[cam]:
                raise InputError(f"{folder}: no .png/.jpg images for camera {cam}", path=folder)
        elif cam in video_files:
            videos[cam] = video_files[cam]
        else:
            lacking.append(cam)
    found = sorted(_camera_folders(images_dir) | set(video_files))
    stray = sorted(set(found) - set(names))
    kept = len(images) + len(videos)
    if lacking and kept < min_cameras:
        folder = os.path.join(images_dir, lacking[0])
        raise InputError(f"missing camera folder {folder} (or video {videos_dir}/{lacking[0]}.mp4) for "
                         f"camera {lacking[0]!r} of {calibration_path}; "
                         f"found: {', '.join(found) or 'nothing'} ({kept} usable camera(s), "
                         f"{min_cameras} needed)", path=folder)
    if stray and kept < min_cameras:
        raise InputError(f"{images_dir}: camera(s) {', '.join(stray)} are not in {calibration_path} "
                         f"(its cameras: {', '.join(names)}); camera names must match", path=images_dir)
    if kept < min_cameras:
        raise InputError(f"{path}: {kept} camera(s) with frames, {min_cameras} needed", path=path)
    for cam in lacking:
        _warn(messages, f"camera {cam!r} of {calibration_path} has no frames (no "
                        f"{os.path.join(images_dir, cam)} and no {videos_dir}/{cam}.<mp4|avi|mov|mkv>): "
                        "dropped")
    for cam in stray:
        where = os.path.join(images_dir, cam) if cam in _camera_folders(images_dir) else video_files[cam]
        _warn(messages, f"{where}: camera {cam!r} is not in {calibration_path} (its cameras: "
                        f"{', '.join(names)}): ignored")
    return images, videos


def _check_frames(rig, images, open_videos):
    """Every image file complete; {cam: (width, height) of its frames}."""
    sizes = {}
    for camera in rig:
        cam = camera.name
        if cam in images:
            for p in images[cam]:
                check_complete(p)
            first = read_image(images[cam][0])
            sizes[cam] = (first.shape[1], first.shape[0])
        else:
            sizes[cam] = open_videos[cam].size
    return sizes


def integer_ratio(size, calibrated):
    """The factor r (an integer n or 1/n) with size = r x calibrated on both axes, else None."""
    (w, h), (cw, ch) = size, calibrated
    for big, small, inverse in ((w, cw, False), (cw, w, True)):
        if small > 0 and big % small == 0:
            n = big // small
            if (h * n == ch) if inverse else (ch * n == h):
                return 1.0 / n if inverse else float(n)
    return None


def _fit_to_files(rig, sizes, images, open_videos, messages):
    """The calibration at the files' sizes: equal, or an exact integer ratio (scaled, with a
    warning); any other size is an `InputError` naming the file and both sizes."""
    cameras = []
    for camera in rig:
        cam, size = camera.name, sizes[camera.name]
        where = images[cam][0] if cam in images else open_videos[cam].path
        if tuple(camera.size) == size:
            cameras.append(camera)
            continue
        ratio = integer_ratio(size, camera.size)
        if ratio is None:
            hint = " (rotated? width and height are swapped)" if size == tuple(camera.size)[::-1] else ""
            raise InputError(f"{where}: image size {size[0]}x{size[1]} differs from the calibration's "
                             f"{camera.size[0]}x{camera.size[1]} for camera {cam!r}{hint}", path=where)
        _warn(messages, f"{where}: image size {size[0]}x{size[1]} is {ratio:g} x the calibration's "
                        f"{camera.size[0]}x{camera.size[1]} for camera {cam!r}: calibration scaled to it")
        cameras.append(camera.scaled(size))
    return calibration.Rig(cameras, dict(rig.metadata))


def _clean_plates(path, names, sizes):
    """{cam: SEQ/background/<cam>.<png|jpg>} for the cameras that have one."""
    plates = {os.path.splitext(os.path.basename(p))[0]: p
              for p in _files(os.path.join(path, "background"), IMAGE_EXTENSIONS)}
    found = {cam: plates[cam] for cam in names if cam in plates}
    for cam, p in found.items():
        check_complete(p)
        plate = read_image(p)
        if (plate.shape[1], plate.shape[0]) != sizes[cam]:
            raise InputError(f"{p}: clean plate size {plate.shape[1]}x{plate.shape[0]} differs from camera "
                             f"{cam!r}'s frames, {sizes[cam][0]}x{sizes[cam][1]}", path=p)
    return found


def _load_calibration(path):
    toml_path = os.path.join(path, "calibration.toml")
    if os.path.exists(toml_path):
        return calibration.load_toml(toml_path), [toml_path]
    intrinsics, extrinsics = os.path.join(path, "intrinsics.yml"), os.path.join(path, "extrinsics.yml")
    if os.path.exists(intrinsics) and os.path.exists(extrinsics):
        sizes = {cam: _first_image_size(path, cam) for cam in ("left", "right")}
        rig = calibration.load_opencv(intrinsics, extrinsics, size=sizes)
        return rig, [intrinsics, extrinsics]
    raise InputError(f"{path}: no calibration.toml (or intrinsics.yml + extrinsics.yml)", path=toml_path)


def _first_image_size(path, cam):
    """Size of camera `cam`'s first image (OpenCV YAML files do not store it), or None."""
    files = _files(os.path.join(path, "images", cam), IMAGE_EXTENSIONS)
    if not files:
        return None
    image = read_image(files[0])
    return image.shape[1], image.shape[0]


def _camera_folders(folder):
    if not os.path.isdir(folder):
        return set()
    return {d for d in os.listdir(folder) if os.path.isdir(os.path.join(folder, d))}


def _optional_frames(path, kind, counts, sizes, messages):
    """masks/<cam>/ or depth/<cam>/ files: one per frame of the camera, at the size of its frames."""
    root = os.path.join(path, kind)
    if not os.path.isdir(root):
        return {}
    for cam in sorted(_camera_folders(root) - set(counts)):
        _warn(messages, f"{os.path.join(root, cam)}: camera {cam!r} is not a camera of the sequence: ignored")
    found = {}
    for cam in counts:
        folder = os.path.join(root, cam)
        if not os.path.isdir(folder):
            continue
        files = _files(folder, (".png",))
        if len(files) != counts[cam]:
            raise InputError(f"{folder}: {len(files)} {kind} files for {counts[cam]} frames", path=folder)
        for p in files:
            check_complete(p)
        first = read_image(files[0], unchanged=True)
        if (first.shape[1], first.shape[0]) != tuple(sizes[cam]):
            raise InputError(f"{files[0]}: size {first.shape[1]}x{first.shape[0]} differs from camera "
                             f"{cam!r}'s {sizes[cam][0]}x{sizes[cam][1]}", path=files[0])
        found[cam] = files
    return found
