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
before anything is computed, and raises `InputError` naming the offending file.
"""

import glob
import io
import os
import re
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import InputError
from . import calibration

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv")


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
    """Frames of every calibrated camera.  Frame i of a camera is its i-th file in (natural) sorted order."""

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

    def image(self, cam, i):
        """Frame `i` of camera `cam`: BGR uint8 (H, W, 3)."""
        self._check_frame(i)
        if cam in self.videos:
            video = self._open_videos.get(cam)
            if video is None:
                video = self._open_videos[cam] = _Video(self.videos[cam])
            return video.read(i)
        return read_image(self.images[cam][i])

    def mask(self, cam, i):
        """The given silhouette of `cam` in frame `i` (bool, True = person), or None."""
        self._check_frame(i)
        if cam not in self.masks:
            return None
        return read_image(self.masks[cam][i], gray=True) > 0

    def depth(self, cam, i):
        """The depth image of `cam` in frame `i` in metres (float32, 0 = no depth), or None."""
        self._check_frame(i)
        if cam not in self.depths:
            return None
        path = self.depths[cam][i]
        depth = read_image(path, unchanged=True)
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise InputError(f"{path}: depth must be a 16-bit single-channel PNG in millimetres", path=path)
        return depth.astype(np.float32) * 0.001

    def background(self, cam):
        """The clean plate of `cam` (BGR uint8), or None."""
        path = self.backgrounds.get(cam)
        return None if path is None else read_image(path)

    def frame_files(self, i):
        """Every input file that frame `i` depends on (for cache keys)."""
        files = list(self.calibration_files)
        for cam in self.cameras:
            files.append(self.videos[cam] if cam in self.videos else self.images[cam][i])
            for table in (self.masks, self.depths):
                if cam in table:
                    files.append(table[cam][i])
        return files


def open(path):
    """Open and check a sequence folder (layout in the module docstring)."""
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise InputError(f"sequence folder not found: {path}", path=path)
    rig, calibration_files = _load_calibration(path)
    images, videos = _camera_frames(path, rig.names, calibration_files[0])
    open_videos = {cam: _Video(p) for cam, p in videos.items()}
    counts = {cam: len(files) for cam, files in images.items()}
    counts.update({cam: v.count for cam, v in open_videos.items()})
    if len(set(counts.values())) != 1:
        detail = ", ".join(f"{cam}: {n}" for cam, n in counts.items())
        raise InputError(f"{path}: cameras have different frame counts ({detail})", path=path)
    n_frames = next(iter(counts.values()))
    _check_frames(rig, images, open_videos)
    fps = next((v.fps for v in open_videos.values() if v.fps), None) or rig.metadata.get("fps")
    init = os.path.join(path, "init.json")
    params = os.path.join(path, "capture.toml")
    return Sequence(path=path, rig=rig, calibration_files=calibration_files, n_frames=n_frames,
                    images=images, videos=videos,
                    masks=_optional_frames(path, "masks", rig.names, n_frames, rig),
                    depths=_optional_frames(path, "depth", rig.names, n_frames, rig),
                    backgrounds=_clean_plates(path, rig.names),
                    fps=float(fps) if fps else None, init_path=init if os.path.exists(init) else None,
                    params_path=params if os.path.exists(params) else None, _open_videos=open_videos)


def _camera_frames(path, names, calibration_path):
    """{cam: image files} and {cam: video file}: every calibrated camera has one, no other camera."""
    images_dir, videos_dir = os.path.join(path, "images"), os.path.join(path, "videos")
    video_files = {os.path.splitext(os.path.basename(p))[0]: p for p in _files(videos_dir, VIDEO_EXTENSIONS)}
    images, videos = {}, {}
    for cam in names:
        folder = os.path.join(images_dir, cam)
        if os.path.isdir(folder):
            images[cam] = _files(folder, IMAGE_EXTENSIONS)
            if not images[cam]:
                raise InputError(f"{folder}: no .png/.jpg images for camera {cam}", path=folder)
        elif cam in video_files:
            videos[cam] = video_files[cam]
        else:
            found = sorted(_camera_folders(images_dir) | set(video_files))
            raise InputError(f"missing camera folder {folder} (or video {videos_dir}/{cam}.mp4) for camera "
                             f"{cam!r} of {calibration_path}; found: {', '.join(found) or 'nothing'}",
                             path=folder)
    _check_no_stray_cameras(images_dir, names, calibration_path)
    _check_no_stray_cameras(videos_dir, names, calibration_path, videos=True)
    return images, videos


def _check_frames(rig, images, open_videos):
    """Every image file complete; each camera's frame size that of its calibration."""
    for camera in rig:
        cam = camera.name
        if cam in images:
            for p in images[cam]:
                check_complete(p)
            first = read_image(images[cam][0])
            size, where = (first.shape[1], first.shape[0]), images[cam][0]
        else:
            size, where = open_videos[cam].size, open_videos[cam].path
        if tuple(camera.size) != size:
            raise InputError(f"{where}: image size {size[0]}x{size[1]} differs from the calibration's "
                             f"{camera.size[0]}x{camera.size[1]} for camera {cam!r}", path=where)


def _clean_plates(path, names):
    """{cam: SEQ/background/<cam>.<png|jpg>} for the cameras that have one."""
    plates = {os.path.splitext(os.path.basename(p))[0]: p
              for p in _files(os.path.join(path, "background"), IMAGE_EXTENSIONS)}
    found = {cam: plates[cam] for cam in names if cam in plates}
    for p in found.values():
        check_complete(p)
    return found


def _load_calibration(path):
    toml_path = os.path.join(path, "calibration.toml")
    if os.path.exists(toml_path):
        return calibration.load_toml(toml_path), [toml_path]
    intrinsics, extrinsics = os.path.join(path, "intrinsics.yml"), os.path.join(path, "extrinsics.yml")
    if os.path.exists(intrinsics) and os.path.exists(extrinsics):
        rig = calibration.load_opencv(intrinsics, extrinsics, size=_first_image_size(path))
        return rig, [intrinsics, extrinsics]
    raise InputError(f"{path}: no calibration.toml (or intrinsics.yml + extrinsics.yml)", path=toml_path)


def _first_image_size(path):
    """Size of the 'left' camera's first frame (OpenCV YAML files do not store it), or None."""
    files = _files(os.path.join(path, "images", "left"), IMAGE_EXTENSIONS)
    if not files:
        return None
    image = read_image(files[0])
    return image.shape[1], image.shape[0]


def _camera_folders(folder):
    if not os.path.isdir(folder):
        return set()
    return {d for d in os.listdir(folder) if os.path.isdir(os.path.join(folder, d))}


def _check_no_stray_cameras(folder, names, calibration_path, videos=False):
    if not os.path.isdir(folder):
        return
    if videos:
        found = {os.path.splitext(os.path.basename(p))[0] for p in _files(folder, VIDEO_EXTENSIONS)}
    else:
        found = _camera_folders(folder)
    stray = sorted(found - set(names))
    if stray:
        raise InputError(f"{folder}: camera(s) {', '.join(stray)} are not in {calibration_path} "
                         f"(its cameras: {', '.join(names)}); camera names must match", path=folder)


def _optional_frames(path, kind, names, n_frames, rig):
    """masks/<cam>/ or depth/<cam>/ files, checked against the frame count and image size."""
    root = os.path.join(path, kind)
    if not os.path.isdir(root):
        return {}
    _check_no_stray_cameras(root, names, "the calibration")
    found = {}
    for cam in names:
        folder = os.path.join(root, cam)
        if not os.path.isdir(folder):
            continue
        files = _files(folder, (".png",))
        if len(files) != n_frames:
            raise InputError(f"{folder}: {len(files)} {kind} files for {n_frames} frames", path=folder)
        for p in files:
            check_complete(p)
        first = read_image(files[0], unchanged=True)
        if (first.shape[1], first.shape[0]) != tuple(rig[cam].size):
            raise InputError(f"{files[0]}: size {first.shape[1]}x{first.shape[0]} differs from camera "
                             f"{cam!r}'s {rig[cam].size[0]}x{rig[cam].size[1]}", path=files[0])
        found[cam] = files
    return found
