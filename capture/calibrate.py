"""Calibrating a rig from chessboard or ChArUco views: intrinsics per camera, then stereo extrinsics.

The first camera defines the world frame.  Every other camera is calibrated against it from
the views in which both see the board (``cv2.stereoCalibrate``, refining the intrinsics found
by ``cv2.calibrateCamera``); the reported error is the stereo RMS reprojection error in pixels.
"""

import glob
import os
import re
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import CalibrationError, InputError
from ..progress import call
from . import calibration
from .sequence import IMAGE_EXTENSIONS, read_image

_SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
_STEREO = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-6)


@dataclass
class Board:
    """A calibration target.  `cols` x `rows` inner corners; ChArUco when `dictionary` is set."""

    cols: int = 9
    rows: int = 6
    square: float = 0.025          # metres
    dictionary: str = ""           # e.g. "DICT_5X5_100": a ChArUco board of (cols+1) x (rows+1) squares
    marker: float = 0.0            # ChArUco marker side in metres (default 0.7 * square)

    @classmethod
    def parse(cls, text, square=0.025, dictionary="", marker=0.0):
        m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
        if not m or min(int(m.group(1)), int(m.group(2))) < 2:
            raise InputError(f"--board must be COLSxROWS inner corners, e.g. 9x6 (got {text!r})")
        if square <= 0:
            raise InputError(f"--square must be positive (got {square})")
        return cls(int(m.group(1)), int(m.group(2)), float(square), dictionary, float(marker))

    def object_points(self):
        """The inner corners in board coordinates (metres), row by row, as OpenCV orders them."""
        grid = np.zeros((self.rows * self.cols, 3), np.float32)
        grid[:, :2] = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2) * self.square
        return grid

    def charuco(self):
        """The cv2.aruco.CharucoBoard, or None for a chessboard."""
        if not self.dictionary:
            return None
        name = self.dictionary.upper()
        if not hasattr(cv2.aruco, name):
            raise InputError(f"unknown ChArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100)")
        marker = self.marker or 0.7 * self.square
        if not 0 < marker < self.square:
            raise InputError(f"--marker must be between 0 and the square size {self.square} (got {marker})")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        return cv2.aruco.CharucoBoard((self.cols + 1, self.rows + 1), self.square, marker, dictionary)


# ----------------------------------------------------------------------------- finding the views


def find_views(images, names):
    """Board images of each camera, paired by view: {name: [path or None, ...]} (same length each).

    `images` is an OpenCV image list (stereo_calib.xml: the cameras' images alternate), a folder
    with one sub-folder per camera, or a folder of files whose names start with the camera name
    (``left01.jpg``, ``right01.jpg``: paired by the rest of the name).
    """
    if os.path.isfile(images):
        return _views_from_list(images, names)
    if not os.path.isdir(images):
        raise InputError(f"calibration images not found: {images}", path=images)
    if all(os.path.isdir(os.path.join(images, n)) for n in names):
        per_camera = {n: _image_files(os.path.join(images, n)) for n in names}
        keys = {n: {os.path.splitext(os.path.basename(p))[0]: p for p in files}
                for n, files in per_camera.items()}
    else:
        files = _image_files(images)
        keys = {n: {} for n in names}
        for path in files:
            base = os.path.splitext(os.path.basename(path))[0]
            for n in sorted(names, key=len, reverse=True):
                if base.lower().startswith(n.lower()):
                    keys[n][base[len(n):].lstrip("_-.")] = path
                    break
    empty = [n for n in names if not keys[n]]
    if empty:
        raise InputError(f"{images}: no board images for camera(s) {', '.join(empty)} "
                         f"(expected {names[0]}*.png|jpg files or a {names[0]}/ folder)", path=images)
    all_keys = sorted(set().union(*[set(k) for k in keys.values()]))
    return {n: [keys[n].get(k) for k in all_keys] for n in names}


def _image_files(folder):
    return sorted(p for p in glob.glob(os.path.join(glob.escape(folder), "*"))
                  if p.lower().endswith(IMAGE_EXTENSIONS))


def _views_from_list(path, names):
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    node = fs.getFirstTopLevelNode() if fs.isOpened() else None
    if node is None or not node.isSeq():
        raise InputError(f"{path}: not an OpenCV image list (<imagelist> of file names)", path=path)
    files = [node.at(i).string() for i in range(node.size())]
    fs.release()
    if len(files) % len(names):
        raise InputError(f"{path}: {len(files)} images is not a multiple of {len(names)} cameras", path=path)
    folder = os.path.dirname(os.path.abspath(path))
    files = [f if os.path.isabs(f) else os.path.join(folder, f) for f in files]
    return {n: files[i::len(names)] for i, n in enumerate(names)}


# ----------------------------------------------------------------------------- detection


def detect(gray, board):
    """Board corners in one image: (object points (N, 3), image points (N, 2), corner ids) or None."""
    charuco = board.charuco()
    if charuco is None:
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags)
        if ok:
            corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), _SUBPIX)
        else:
            ok, corners = cv2.findChessboardCornersSB(gray, (board.cols, board.rows),
                                                      cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
        if not ok:
            return None
        return board.object_points(), corners.reshape(-1, 2), np.arange(board.cols * board.rows)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(charuco).detectBoard(gray)
    if ids is None or len(ids) < 6:
        return None
    ids = ids.ravel()
    corners = cv2.cornerSubPix(gray, corners.astype(np.float32), (5, 5), (-1, -1), _SUBPIX)
    corners3d = np.asarray(charuco.getChessboardCorners(), np.float32).reshape(-1, 3)
    return corners3d[ids], corners.reshape(-1, 2).astype(np.float32), ids


# ----------------------------------------------------------------------------- calibration


def calibrate(images, board, names=("left", "right"), progress=None):
    """Board images -> `calibration.Rig` (first camera = world).  `images` as in `find_views`.

    ``rig.metadata["error"]`` is the largest stereo RMS reprojection error (pixels).
    """
    names = list(names)
    if len(names) < 2 or len(set(names)) != len(names):
        raise InputError(f"--cameras needs two or more distinct names (got {','.join(names)})")
    views = find_views(images, names)
    n_views = len(views[names[0]])
    detections = {n: [] for n in names}
    sizes = {}
    for v in range(n_views):
        for n in names:
            path = views[n][v]
            found = None
            if path is not None:
                gray = read_image(path, gray=True)
                size = (gray.shape[1], gray.shape[0])
                if sizes.setdefault(n, size) != size:
                    raise InputError(f"{path}: image size {size} differs from camera {n}'s other images "
                                     f"{sizes[n]}", path=path)
                found = detect(gray, board)
            detections[n].append(found)
        call(progress, 0.7 * (v + 1) / n_views, f"board view {v + 1}/{n_views}")
    intrinsics = {}
    for n in names:
        used = [d for d in detections[n] if d is not None]
        if len(used) < 3:
            raise CalibrationError(f"{images}: the board was found in only {len(used)} image(s) of camera "
                                   f"{n}; need 3 or more", path=images)
        rms, K, dist, _, _ = cv2.calibrateCamera([d[0] for d in used], [d[1] for d in used], sizes[n],
                                                 None, None)
        intrinsics[n] = (K, dist.ravel(), float(rms))
    call(progress, 0.8, "stereo")
    cameras = [calibration.Camera(names[0], sizes[names[0]], intrinsics[names[0]][0],
                                  intrinsics[names[0]][1], np.eye(3), np.zeros(3))]
    errors = {}
    for n in names[1:]:
        K0, D0 = cameras[0].K, cameras[0].dist
        K1, D1, _ = intrinsics[n]
        obj, pts0, pts1 = _common_views(detections[names[0]], detections[n], chessboard=not board.dictionary)
        if len(obj) < 3:
            raise CalibrationError(f"{images}: cameras {names[0]} and {n} see the board together in only "
                                   f"{len(obj)} view(s); need 3 or more", path=images)
        rms, K0r, D0r, K1r, D1r, R, T, _, _ = cv2.stereoCalibrate(
            obj, pts0, pts1, K0, D0, K1, D1, sizes[names[0]], flags=cv2.CALIB_USE_INTRINSIC_GUESS,
            criteria=_STEREO)
        if n == names[1]:          # the first pair also refines the reference camera
            cameras[0].K, cameras[0].dist = K0r, D0r.ravel()
        cameras.append(calibration.Camera(n, sizes[n], K1r, D1r.ravel(), R, T.ravel()))
        errors[n] = float(rms)
    call(progress, 1.0, "done")
    metadata = {"error": max(errors.values()), "board": f"{board.cols}x{board.rows}", "square": board.square,
                "views": n_views, "created_by": "metaball_mocap calibrate"}
    metadata.update({f"error_{names[0]}_{n}": e for n, e in errors.items()})
    metadata.update({f"error_intrinsics_{n}": intrinsics[n][2] for n in names})
    return calibration.Rig(cameras, metadata)


def _common_views(a, b, chessboard=True):
    """Object and image points of the corners both cameras detected, view by view.

    A chessboard's corners are found in one of two opposite orders; when the two cameras
    disagree (first-to-last corner pointing opposite ways), the second view is reversed.
    """
    obj, pa, pb = [], [], []
    for da, db in zip(a, b, strict=True):
        if da is None or db is None:
            continue
        if chessboard and (da[1][-1] - da[1][0]) @ (db[1][-1] - db[1][0]) < 0:
            db = (db[0], db[1][::-1].copy(), db[2])
        common, ia, ib = np.intersect1d(da[2], db[2], return_indices=True)
        if len(common) < 6:
            continue
        obj.append(da[0][ia])
        pa.append(da[1][ia].reshape(-1, 1, 2))
        pb.append(db[1][ib].reshape(-1, 1, 2))
    return obj, pa, pb
