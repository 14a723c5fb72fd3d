"""Calibrated cameras: intrinsics K and distortion, extrinsics R, t (world -> camera).

A `Camera` follows OpenCV's convention: a world point X (metres) is at
``x_cam = R @ X + t`` in camera coordinates (+Z forward, +Y down, +X right) and projects to
pixels with K and the distortion coefficients (``cv2.projectPoints``; ``cv2.fisheye`` when
`fisheye`).  A `Rig` is the ordered list of cameras of one capture set-up.

Files read: the ``calibration.toml`` Anipose and Pose2Sim write (one table per camera with
``name``, ``size``, ``matrix``, ``distortions``, ``rotation`` (Rodrigues), ``translation``,
``fisheye``; optional ``[metadata]``), and OpenCV's stereo_calib sample output
(``intrinsics.yml`` with M1 D1 M2 D2, ``extrinsics.yml`` with R T).  Files written: the same
TOML (`save`) and the same YAML pair (`save_opencv`).
"""

import math
import os
import tomllib
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import CalibrationError
from .files import write_atomic

_DISTORTION_LENGTHS = (4, 5, 8, 12, 14)


@dataclass(eq=False)
class Camera:
    """One calibrated camera (OpenCV convention, world -> camera ``x = R X + t``)."""

    name: str
    size: tuple            # (width, height) in pixels
    K: np.ndarray          # 3x3 intrinsic matrix
    dist: np.ndarray       # distortion (k1, k2, p1, p2[, k3, ...]); (k1..k4) when fisheye
    R: np.ndarray          # 3x3 rotation, world -> camera
    t: np.ndarray          # (3,) translation in metres, world -> camera
    fisheye: bool = False
    offset_frames: int = 0  # sequence frame i is this camera's frame i + offset_frames
    _rvec: tuple = field(default=None, repr=False)   # (Rodrigues vector read, R it gave)

    @property
    def rvec(self):
        """The Rodrigues vector of R (what the TOML stores); the one read back while R is unchanged."""
        if self._rvec is not None and np.array_equal(self._rvec[1], self.R):
            return self._rvec[0].copy()
        return cv2.Rodrigues(self.R)[0].ravel()

    @property
    def center(self):
        """Optical centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def axis(self):
        """Unit viewing direction (camera +Z) in world coordinates."""
        return self.R[2].copy()

    @property
    def up(self):
        """Unit 'up' of the image (camera -Y) in world coordinates."""
        return -self.R[1]

    def to_camera(self, X):
        """World points (N, 3) -> camera coordinates (N, 3)."""
        return np.asarray(X, float).reshape(-1, 3) @ self.R.T + self.t

    def project(self, X):
        """World points (N, 3) -> distorted pixel coordinates (N, 2), as cv2.projectPoints."""
        X = np.asarray(X, np.float64).reshape(-1, 1, 3)
        if len(X) == 0:
            return np.zeros((0, 2))
        rvec = self.rvec.reshape(3, 1)
        tvec = self.t.reshape(3, 1)
        if self.fisheye:
            uv, _ = cv2.fisheye.projectPoints(X, rvec, tvec, self.K, self.dist.reshape(4, 1))
        else:
            uv, _ = cv2.projectPoints(X, rvec, tvec, self.K, self.dist)
        return uv.reshape(-1, 2)

    def normalized(self, uv, tolerance=1e-3):
        """Distorted pixels (N, 2) -> undistorted normalised image coordinates (N, 2).

        Every OpenCV model: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]] (4, 5, 8,
        12 or 14 values), or the fisheye k1..k4.  The result is checked by projecting it
        again: pixels whose reprojection misses by more than `tolerance` px (the iteration
        did not converge: outside the region where the lens model is invertible) are NaN.
        """
        uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        if self.fisheye:
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            xy = cv2.fisheye.undistortPoints(uv, self.K, self.dist.reshape(4, 1), criteria=criteria)
        else:
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            xy = cv2.undistortPointsIter(uv, self.K, self.dist, None, None, criteria)
        xy = xy.reshape(-1, 2)
        uv = uv.reshape(-1, 2)
        bad = ~(np.linalg.norm(self.project_normalized(xy) - uv, axis=1) <= tolerance)
        if bad.any():         # OpenCV's fixed-point iteration can stall where distortion is strong
            fixed, ok = self._newton(uv[bad], xy[bad], tolerance)
            fixed[~ok] = np.nan
            xy[bad] = fixed
        return xy

    def _newton(self, uv, xy, tolerance, iterations=30):
        """Gauss-Newton on the lens model (finite-difference Jacobian): normalised xy with
        project_normalized(xy) = uv; starts from `xy` (or the undistorted guess where not finite)."""
        start = (uv - self.K[:2, 2]) / np.diag(self.K)[:2]
        xy = np.where(np.isfinite(xy), xy, start)
        h = 1e-7
        for _ in range(iterations):
            r = self.project_normalized(xy) - uv
            jx = (self.project_normalized(xy + [h, 0]) - self.project_normalized(xy - [h, 0])) / (2 * h)
            jy = (self.project_normalized(xy + [0, h]) - self.project_normalized(xy - [0, h])) / (2 * h)
            det = jx[:, 0] * jy[:, 1] - jy[:, 0] * jx[:, 1]
            with np.errstate(invalid="ignore", divide="ignore"):
                step = np.column_stack([jy[:, 1] * r[:, 0] - jy[:, 0] * r[:, 1],
                                        -jx[:, 1] * r[:, 0] + jx[:, 0] * r[:, 1]]) / det[:, None]
            step = np.where(np.isfinite(step), step, 0.0)
            xy = xy - step
        ok = np.linalg.norm(self.project_normalized(xy) - uv, axis=1) <= tolerance
        # a solution beyond the fold of the lens model (where the image starts shrinking again
        # away from the centre) is not the point seen there: the image of the segment from the
        # centre to xy must move steadily outwards
        centre = self.project_normalized(np.zeros((1, 2)))[0]
        previous = np.zeros(len(xy))
        for t in np.linspace(0.0, 1.0, 17)[1:]:
            reach = np.linalg.norm(self.project_normalized(t * xy) - centre, axis=1)
            ok &= reach > previous
            previous = reach
        return xy, ok

    def project_normalized(self, xy):
        """Undistorted normalised coordinates (N, 2) -> distorted pixels (N, 2) (the lens model)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        X = np.column_stack([xy, np.ones(len(xy))]).reshape(-1, 1, 3)
        if len(X) == 0:
            return np.zeros((0, 2))
        zero = np.zeros((3, 1))
        if self.fisheye:
            uv, _ = cv2.fisheye.projectPoints(X, zero, zero, self.K, self.dist.reshape(4, 1))
        else:
            uv, _ = cv2.projectPoints(X, zero, zero, self.K, self.dist)
        return uv.reshape(-1, 2)

    def scaled(self, size):
        """This camera for images resized to `size` (width, height): K scaled, distortion unchanged.

        Convention: pixel centres at integer coordinates, and a resize maps pixel *areas*
        (cv2.resize), so a pixel coordinate u becomes ``s (u + 0.5) - 0.5`` with s the size
        ratio of that axis: fx' = s fx, cx' = s (cx + 0.5) - 0.5 (likewise y), skew scaled by
        s_x.  A projection at the new size is exactly that map of the full-size projection.
        """
        w, h = int(size[0]), int(size[1])
        sx, sy = w / self.size[0], h / self.size[1]
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        K[0, 2] = sx * (self.K[0, 2] + 0.5) - 0.5
        K[1, 2] = sy * (self.K[1, 2] + 0.5) - 0.5
        return Camera(name=self.name, size=(w, h), K=K, dist=self.dist.copy(), R=self.R.copy(),
                      t=self.t.copy(), fisheye=self.fisheye, offset_frames=self.offset_frames,
                      _rvec=self._rvec)

    def ray(self, uv):
        """Pixels (N, 2) -> world camera rays: origins (N, 3) at the centre, unit directions (N, 3).

        These are the silhouette rays of §3.4: through the optical centre and the pixel.
        """
        xy = self.normalized(uv)
        d = np.column_stack([xy, np.ones(len(xy))]) @ self.R   # R^T [x y 1] row by row
        d /= np.linalg.norm(d, axis=1, keepdims=True)        # NaN where the lens model is not invertible
        return np.repeat(self.center[None], len(d), axis=0), d


def blender_camera(camera, sensor_width=36.0):
    """What a Blender camera needs to see as `camera` does (pure numbers; no bpy here).

    Blender cameras look down -Z with +Y up (OpenCV: +Z, +Y down), so the camera-to-world
    rotation gains a diag(1, -1, -1); Blender pixel centres sit at +0.5, and its lens shift is
    in units of the larger image side.  Distortion and skew cannot be represented and fy is
    taken equal to fx: undistort the images for exact overlays.
    Returns ``{"lens", "sensor_width", "sensor_fit", "shift_x", "shift_y", "resolution",
    "matrix_world"}`` (matrix_world a 4x4 nested list).
    """
    w, h = camera.size
    side = max(w, h)
    fit = "HORIZONTAL" if w >= h else "VERTICAL"
    lens = camera.K[0, 0] * sensor_width / (w if fit == "HORIZONTAL" else h)
    matrix = np.eye(4)
    matrix[:3, :3] = camera.R.T @ np.diag([1.0, -1.0, -1.0])
    matrix[:3, 3] = camera.center
    return {"lens": float(lens), "sensor_width": float(sensor_width), "sensor_fit": fit,
            "shift_x": float((w / 2 - 0.5 - camera.K[0, 2]) / side),
            "shift_y": float((camera.K[1, 2] - h / 2 + 0.5) / side),
            "resolution": (int(w), int(h)), "matrix_world": matrix.tolist()}


@dataclass(eq=False)
class Rig:
    """The calibrated cameras of a capture set-up, in a fixed order."""

    cameras: list
    metadata: dict = field(default_factory=dict)

    @property
    def names(self):
        return [c.name for c in self.cameras]

    def __getitem__(self, name):
        for camera in self.cameras:
            if camera.name == name:
                return camera
        raise KeyError(name)

    def __iter__(self):
        return iter(self.cameras)

    def __len__(self):
        return len(self.cameras)


# ----------------------------------------------------------------------------- validation


def _array(value, shape, what, path):
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: {what} is not numeric", path=path) from None
    if shape is not None and a.shape != shape:
        raise CalibrationError(f"{path}: {what} has shape {a.shape}, expected {shape}", path=path)
    if not np.all(np.isfinite(a)):
        raise CalibrationError(f"{path}: {what} has non-finite values", path=path)
    return a


def _rotation(value, what, path):
    """A Rodrigues 3-vector or a 3x3 matrix -> (a checked rotation matrix, the vector or None)."""
    a = _array(value, None, what, path)
    if a.size == 3:
        return cv2.Rodrigues(a.reshape(3, 1))[0], a.ravel()
    if a.shape != (3, 3):
        raise CalibrationError(f"{path}: {what} has shape {a.shape}, expected a Rodrigues vector (3,)"
                               " or a 3x3 matrix", path=path)
    if not np.allclose(a @ a.T, np.eye(3), atol=1e-6) or np.linalg.det(a) < 0:
        raise CalibrationError(f"{path}: {what} is not a rotation (R R^T != I or det R != +1)", path=path)
    return a, None


def make_camera(name, size, K, dist, R, t, fisheye=False, path="calibration", offset_frames=0):
    """Build a `Camera` from loose values, raising `CalibrationError` naming `path` when wrong."""
    where = f"{path} [{name}]"
    K = _array(K, (3, 3), "matrix", where)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise CalibrationError(f"{where}: matrix is not an intrinsic matrix "
                               "[[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", path=path)
    dist = _array(dist, None, "distortions", where).ravel()
    lengths = (4,) if fisheye else _DISTORTION_LENGTHS
    if dist.size not in lengths:
        raise CalibrationError(f"{where}: distortions has {dist.size} values, expected "
                               f"{' or '.join(map(str, lengths))}", path=path)
    size = _array(size, (2,), "size", where)
    if np.any(size < 1) or np.any(size != np.round(size)):
        raise CalibrationError(f"{where}: size must be two positive integers [width, height]", path=path)
    t = _array(t, None, "translation", where)
    if t.size != 3:
        raise CalibrationError(f"{where}: translation has shape {t.shape}, expected (3,)", path=path)
    R, rvec = _rotation(R, "rotation", where)
    offset = _array(offset_frames, None, "offset_frames", where)
    if offset.size != 1 or offset.ravel()[0] != round(float(offset.ravel()[0])):
        raise CalibrationError(f"{where}: offset_frames = {offset_frames!r} must be a whole number of frames",
                               path=path)
    return Camera(name=str(name), size=(int(size[0]), int(size[1])), K=K, dist=dist, R=R, t=t.ravel(),
                  fisheye=bool(fisheye), offset_frames=int(round(float(offset.ravel()[0]))),
                  _rvec=None if rvec is None else (rvec, R.copy()))


# ----------------------------------------------------------------------------- TOML


def load(path, size=None):
    """Read a calibration: ``calibration.toml``, or OpenCV's ``intrinsics.yml`` / ``extrinsics.yml``.

    `path` is a .toml file, either .yml file of the OpenCV pair, or a folder holding one of
    them.  `size` (width, height) is used for OpenCV files, which do not store it.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        toml_path = os.path.join(path, "calibration.toml")
        if os.path.exists(toml_path):
            return load_toml(toml_path)
        return load_opencv(os.path.join(path, "intrinsics.yml"), os.path.join(path, "extrinsics.yml"),
                           size=size)
    if path.endswith((".yml", ".yaml", ".xml")):
        folder = os.path.dirname(path)
        ext = os.path.splitext(path)[1]
        return load_opencv(os.path.join(folder, "intrinsics" + ext), os.path.join(folder, "extrinsics" + ext),
                           size=size)
    return load_toml(path)


def load_toml(path):
    """Read an Anipose / Pose2Sim ``calibration.toml``."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise CalibrationError(f"calibration file not found: {path}", path=path) from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise CalibrationError(f"{path}: cannot read calibration ({err})", path=path) from None
    metadata = data.get("metadata", {})
    cameras = []
    for key, table in data.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        missing = [k for k in ("size", "matrix", "distortions", "rotation", "translation") if k not in table]
        if missing:
            raise CalibrationError(f"{path} [{key}]: missing {', '.join(missing)}", path=path)
        cameras.append(make_camera(table.get("name", key), table["size"], table["matrix"],
                                   table["distortions"], table["rotation"], table["translation"],
                                   table.get("fisheye", False), path=path,
                                   offset_frames=table.get("offset_frames", 0)))
    if not cameras:
        raise CalibrationError(f"{path}: no camera tables", path=path)
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise CalibrationError(f"{path}: duplicate camera names {names}", path=path)
    return Rig(cameras, dict(metadata))


def _toml_value(value):
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)     # shortest repr that round-trips exactly
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return "[ " + ", ".join(_toml_value(v) for v in value) + ",]"
    if isinstance(value, dict):      # e.g. a nested metadata table, written inline
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _toml_key(key):
    return key if key.replace("_", "").replace("-", "").isalnum() else _toml_value(str(key))


def save(rig, path):
    """Write `rig` as an Anipose / Pose2Sim ``calibration.toml`` (atomically)."""
    lines = []
    for camera in rig.cameras:
        lines += [f"[{_toml_key(camera.name)}]",
                  f"name = {_toml_value(camera.name)}",
                  f"size = {_toml_value(list(camera.size))}",
                  f"matrix = {_toml_value(camera.K)}",
                  f"distortions = {_toml_value(camera.dist)}",
                  f"rotation = {_toml_value(camera.rvec)}",
                  f"translation = {_toml_value(camera.t)}",
                  f"fisheye = {_toml_value(camera.fisheye)}"]
        if camera.offset_frames:
            lines.append(f"offset_frames = {int(camera.offset_frames)}")
        lines.append("")
    lines.append("[metadata]")
    for key, value in rig.metadata.items():
        lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    write_atomic(path, "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- OpenCV YAML


def _read_node(fs, key, path, required=True):
    node = fs.getNode(key)
    if node.empty() or node.isNone():
        if required:
            raise CalibrationError(f"{path}: missing {key}", path=path)
        return None
    m = node.mat()
    if m is None:
        if node.isSeq():
            return np.array([node.at(i).real() for i in range(node.size())])
        return np.array(node.real())
    return np.asarray(m, np.float64)


def _open_storage(path):
    if not os.path.exists(path):
        raise CalibrationError(f"calibration file not found: {path}", path=path)
    try:
        fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    except cv2.error as err:
        raise CalibrationError(f"{path}: cannot read OpenCV calibration ({err.msg.strip()})",
                               path=path) from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: cannot read OpenCV calibration", path=path)
    return fs


def load_opencv(intrinsics_path, extrinsics_path, size=None, names=("left", "right")):
    """Read OpenCV stereo_calib output: M1 D1 M2 D2 and R T (camera 2 from camera 1; world = camera 1).

    The files do not store the image size: it comes from `size` ((width, height), or
    {camera name: (width, height)}), else from the ``image_size`` (and ``image_size_2``, for
    a second camera of another size) entries `save_opencv` writes, else it is estimated as
    twice the principal point.
    """
    fs = _open_storage(intrinsics_path)
    M1, D1 = _read_node(fs, "M1", intrinsics_path), _read_node(fs, "D1", intrinsics_path)
    M2, D2 = _read_node(fs, "M2", intrinsics_path), _read_node(fs, "D2", intrinsics_path)
    stored_size = _read_node(fs, "image_size", intrinsics_path, required=False)
    stored_size_2 = _read_node(fs, "image_size_2", intrinsics_path, required=False)
    offsets = _read_node(fs, "offset_frames", intrinsics_path, required=False)
    fs.release()
    offsets = (0, 0) if offsets is None else _array(offsets, None, "offset_frames", intrinsics_path).ravel()
    if len(offsets) != 2:
        raise CalibrationError(f"{intrinsics_path}: offset_frames must hold two values (camera 1, camera 2)",
                               path=intrinsics_path)
    fs = _open_storage(extrinsics_path)
    R, T = _read_node(fs, "R", extrinsics_path), _read_node(fs, "T", extrinsics_path)
    fs.release()
    sizes = dict(size) if isinstance(size, dict) else {n: size for n in names}
    for name, stored in ((names[0], stored_size), (names[1], stored_size_2 if stored_size_2 is not None
                                                              else stored_size)):
        if sizes.get(name) is None and stored is not None:
            sizes[name] = stored.ravel()[:2]
    cameras = []
    for name, K, D, Rc, tc, offset in ((names[0], M1, D1, np.eye(3), np.zeros(3), offsets[0]),
                                       (names[1], M2, D2, R, T, offsets[1])):
        cam_size = sizes.get(name)
        if cam_size is None:
            K_checked = _array(K, (3, 3), "M", intrinsics_path)
            cam_size = (int(round(2 * K_checked[0, 2])), int(round(2 * K_checked[1, 2])))
        where = intrinsics_path if Rc is not R else extrinsics_path
        cameras.append(make_camera(name, cam_size, K, D, Rc, tc, path=where, offset_frames=offset))
    return Rig(cameras, {})


def save_opencv(rig, intrinsics_path, extrinsics_path):
    """Write the first two cameras of `rig` as OpenCV's intrinsics.yml / extrinsics.yml.

    Camera 1 is re-expressed as the world frame, as stereo_calib does.
    """
    if len(rig) < 2:
        raise CalibrationError("save_opencv needs two cameras")
    c1, c2 = rig.cameras[:2]
    R = c2.R @ c1.R.T
    T = c2.t - R @ c1.t
    for path in (intrinsics_path, extrinsics_path):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fs = cv2.FileStorage(os.fspath(intrinsics_path), cv2.FILE_STORAGE_WRITE)
    fs.write("M1", c1.K)
    fs.write("D1", c1.dist.reshape(1, -1))
    fs.write("M2", c2.K)
    fs.write("D2", c2.dist.reshape(1, -1))
    fs.write("image_size", np.array(c1.size, np.float64).reshape(1, 2))
    if tuple(c2.size) != tuple(c1.size):
        fs.write("image_size_2", np.array(c2.size, np.float64).reshape(1, 2))
    if c1.offset_frames or c2.offset_frames:
        fs.write("offset_frames", np.array([c1.offset_frames, c2.offset_frames], np.float64).reshape(1, 2))
    fs.release()
    fs = cv2.FileStorage(os.fspath(extrinsics_path), cv2.FILE_STORAGE_WRITE)
    fs.write("R", R)
    fs.write("T", T.reshape(3, 1))
    fs.release()
