"""The initialisation file of §3.1: `SEQ/init.json` (or `--init FILE`).

    {"frame": 0,
     "clicks":   {"<cam>": {"<joint>": [u, v], ...}, ...},
     "points3d": {"<joint>": [x, y, z], ...}}

Pixel clicks of named joints in two or more cameras are triangulated (undistorted, linear
DLT over every camera that saw the joint); 3-D positions are taken as they are (world
frame, metres) and win over clicks of the same joint.  Any subset of the named joints;
either key may be absent.  A joint clicked in one camera only cannot be triangulated: it
is skipped with a warning.  Unknown joints or cameras and clicks outside the image are
errors naming the file.
"""

import json
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError


@dataclass
class Initialisation:
    """What an init file yields: world positions of named joints at one frame."""

    path: str
    frame: int
    joints: dict                                    # joint name -> (3,) world position, metres
    warnings: list = field(default_factory=list)    # human-readable, each names the joint


def triangulate(cameras, uvs):
    """World point seen at distorted pixels `uvs[k]` by `cameras[k]` (two or more): linear
    triangulation (DLT) on undistorted normalised coordinates."""
    rows = []
    for camera, uv in zip(cameras, uvs, strict=True):
        x, y = camera.normalized(np.asarray(uv, float).reshape(1, 2))[0]
        P = np.hstack([camera.R, camera.t.reshape(3, 1)])
        rows += [x * P[2] - P[0], y * P[2] - P[1]]
    _, _, vt = np.linalg.svd(np.asarray(rows))
    X = vt[-1]
    return X[:3] / X[3]


def _finite(values, n, what, path):
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise InputError(f"{path}: {what} must be {n} finite numbers, got {values!r}", path=path)
    return arr


def load(path, rig, joint_names, n_frames=None):
    """Read and check an init file against the calibration `rig` and the body model's
    `joint_names`; returns an `Initialisation`."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise InputError(f"initialisation file not found: {path}", path=path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"{path}: not a readable JSON initialisation file ({err})", path=path) from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object with 'frame', 'clicks', 'points3d'", path=path)
    unknown_keys = set(data) - {"frame", "clicks", "points3d"}
    if unknown_keys:
        raise InputError(f"{path}: unknown key(s) {sorted(unknown_keys)}", path=path)
    frame = data.get("frame", 0)
    if not isinstance(frame, int) or frame < 0 or (n_frames is not None and frame >= n_frames):
        raise InputError(f"{path}: 'frame' must be a frame of the sequence (0..{(n_frames or 1) - 1}), "
                         f"got {frame!r}", path=path, frame=frame if isinstance(frame, int) else None)
    known = set(joint_names)

    def check_joint(name, where):
        if name not in known:
            raise InputError(f"{path}: unknown joint {name!r} in {where}; known joints: "
                             f"{', '.join(joint_names)}", path=path)

    joints, warnings = {}, []
    clicks = data.get("clicks", {}) or {}
    if not isinstance(clicks, dict):
        raise InputError(f"{path}: 'clicks' must map camera names to {{joint: [u, v]}}", path=path)
    seen = {}
    for cam, cam_clicks in clicks.items():
        if cam not in rig.names:
            raise InputError(f"{path}: unknown camera {cam!r} in 'clicks'; the calibration has "
                             f"{', '.join(rig.names)}", path=path)
        if not isinstance(cam_clicks, dict):
            raise InputError(f"{path}: clicks of camera {cam!r} must map joints to [u, v]", path=path)
        camera = rig[cam]
        w, h = camera.size
        for joint, uv in cam_clicks.items():
            check_joint(joint, f"clicks of camera {cam!r}")
            uv = _finite(uv, 2, f"click of {joint!r} in camera {cam!r}", path)
            if not (0 <= uv[0] < w and 0 <= uv[1] < h):
                raise InputError(f"{path}: click of {joint!r} in camera {cam!r} at ({uv[0]:g}, {uv[1]:g}) "
                                 f"is outside the {w}x{h} image", path=path)
            seen.setdefault(joint, []).append((camera, uv))
    for joint, views in seen.items():
        if len(views) < 2:
            warnings.append(f"joint {joint!r} clicked in camera {views[0][0].name!r} only: "
                            "it needs two cameras to be triangulated, skipped")
            continue
        X = triangulate([v[0] for v in views], [v[1] for v in views])
        if not np.all(np.isfinite(X)) or any((cam.to_camera(X)[0, 2] <= 0) for cam, _ in views):
            warnings.append(f"joint {joint!r}: the clicks do not meet in front of the cameras, skipped")
            continue
        joints[joint] = X
    points3d = data.get("points3d", {}) or {}
    if not isinstance(points3d, dict):
        raise InputError(f"{path}: 'points3d' must map joints to [x, y, z]", path=path)
    for joint, xyz in points3d.items():
        check_joint(joint, "'points3d'")
        joints[joint] = _finite(xyz, 3, f"3-D position of {joint!r}", path)
    if not joints:
        warnings.append("no usable joint in the initialisation file")
    return Initialisation(path=str(path), frame=frame, joints=joints, warnings=warnings)

