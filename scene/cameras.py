"""Blender cameras from calibrated OpenCV cameras, and back.

OpenCV: ``x_cam = R @ X + t``; the camera looks down +Z with +Y down and +X right;
``u = fx x/z + cx``, ``v = fy y/z + cy`` in pixels from the top-left corner.
Blender: the camera looks down its local -Z with +Y up and +X right, so its world matrix
is ``[R^T @ diag(1, -1, -1) | -R^T @ t]``.

Intrinsics: the sensor is fitted to the longer side of the image (HORIZONTAL for landscape,
VERTICAL for portrait) with `sensor_size` millimetres; ``lens = f_px * sensor / side_px``;
the principal point becomes ``shift_x, shift_y`` (in units of the fitted side); fx != fy
becomes the scene's pixel aspect ratio.

**One render resolution per scene.**  Blender keeps the image size (and pixel aspect) on
the scene, not on the camera.  `camera_from_opencv` stores each camera's own size and pixel
aspect on its data (``camera.data["mocap_size"]``, ``["mocap_pixel_aspect"]``) and, when
`set_render`, sets the scene to them.  With several cameras of different sizes, the scene
is set for the last one created with `set_render=True` (`cameras_from_rig` uses the first
camera); call `use_camera_resolution(cam_obj)` when switching the view to another camera
(lens and shift are relative to the frame, so cameras with the same aspect ratio as the
scene's are exact at any resolution; others are exact only after that call).

Blender cameras have no lens distortion: ``dist`` is stored in ``camera.data["mocap_dist"]``
only; background frames are shown as recorded, so for an exact overlay use undistorted images.
"""

import os
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from ..errors import InputError
from . import collection

#: OpenCV camera axes expressed in Blender camera axes (and its own inverse).
CV_TO_BLENDER = np.diag([1.0, -1.0, -1.0])
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr")
MOVIE_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


def _as_camera_arrays(cam):
    """Validated (name, (w, h), K, R, t) of an OpenCV-style camera object."""
    name = str(getattr(cam, "name", "Camera"))
    try:
        w, h = (int(v) for v in cam.size)
        K = np.asarray(cam.K, dtype=np.float64).reshape(3, 3)
        R = np.asarray(cam.R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(cam.t, dtype=np.float64).reshape(3)
    except (AttributeError, TypeError, ValueError) as err:
        raise InputError(f"camera {name!r}: needs size (w, h), K 3x3, R 3x3, t 3 ({err})") from err
    if w < 1 or h < 1:
        raise InputError(f"camera {name!r}: size must be positive, got {(w, h)}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"camera {name!r}: focal lengths must be positive")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise InputError(f"camera {name!r}: R is not a rotation matrix")
    return name, (w, h), K, R, t


def world_matrix_from_opencv(R, t):
    """Blender camera object world matrix (4x4 numpy) from OpenCV world->camera R, t."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    M = np.eye(4)
    M[:3, :3] = R.T @ CV_TO_BLENDER
    M[:3, 3] = -R.T @ t
    return M


def opencv_from_world_matrix(matrix_world):
    """OpenCV world->camera (R, t) from a Blender camera's world matrix (scale removed)."""
    M = np.array(Matrix(matrix_world).normalized(), dtype=np.float64)
    cam_to_world = M[:3, :3] @ CV_TO_BLENDER      # OpenCV camera axes in world
    R = cam_to_world.T
    t = -R @ M[:3, 3]
    return R, t


def pixel_aspect_from_K(K):
    """(pixel_aspect_x, pixel_aspect_y) reproducing fy / fx (Blender wants both >= 1)."""
    fx, fy = float(K[0, 0]), float(K[1, 1])
    return (fy / fx, 1.0) if fy >= fx else (1.0, fx / fy)


def sensor_fit_for(size, pixel_aspect=(1.0, 1.0)):
    """'HORIZONTAL' when the (aspect-corrected) image is at least as wide as high, else 'VERTICAL'."""
    w, h = size
    return 'HORIZONTAL' if w * pixel_aspect[0] >= h * pixel_aspect[1] else 'VERTICAL'


def set_intrinsics(cam_data, K, size, sensor_size=36.0):
    """Set lens, sensor, fit and shift of camera data `cam_data` from OpenCV `K` for `size`.

    Returns the pixel aspect (x, y) the scene must use for fx != fy to hold.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    w, h = size
    aspect = pixel_aspect_from_K(K)
    fit = sensor_fit_for(size, aspect)
    # Blender's view plane (BKE_camera_params_compute_viewplane) is measured in x pixels
    # horizontally and ycor * y pixels vertically, ycor = aspect_y / aspect_x; the shift is
    # in units of viewfac, the fitted side: w (HORIZONTAL) or ycor * h (VERTICAL).
    ycor = aspect[1] / aspect[0]
    if fit == 'HORIZONTAL':
        lens = K[0, 0] * sensor_size / w
        viewfac = w
    else:
        lens = K[1, 1] * sensor_size / h
        viewfac = ycor * h
    cam_data.type = 'PERSP'
    cam_data.lens_unit = 'MILLIMETERS'
    cam_data.sensor_fit = fit
    cam_data.sensor_width = sensor_size
    cam_data.sensor_height = sensor_size
    cam_data.lens = lens
    cam_data.shift_x = (0.5 * w - K[0, 2]) / viewfac
    cam_data.shift_y = (K[1, 2] - 0.5 * h) * ycor / viewfac
    return aspect


def set_render_size(scene, size, pixel_aspect=(1.0, 1.0)):
    """Set `scene`'s render resolution (100 %) and pixel aspect."""
    scene.render.resolution_x, scene.render.resolution_y = int(size[0]), int(size[1])
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = float(pixel_aspect[0]), float(pixel_aspect[1])


def use_camera_resolution(cam_obj, scene=None):
    """Set the scene's resolution/pixel aspect to those stored on `cam_obj` (and make it the
    scene camera), so that looking through it matches its calibration."""
    scene = scene if scene is not None else bpy.context.scene
    data = cam_obj.data
    if "mocap_size" not in data:
        raise InputError(f"camera {cam_obj.name!r} was not made by Metaball Mocap (no mocap_size)")
    set_render_size(scene, tuple(data["mocap_size"]), tuple(data.get("mocap_pixel_aspect", (1.0, 1.0))))
    scene.camera = cam_obj


def camera_from_opencv(cam, *, scene=None, name=None, sensor_size=36.0, set_render=True,
                       background=None, clip_start=0.01, clip_end=1000.0, replace=True):
    """A Blender camera object for the calibrated OpenCV camera `cam`; returns the object.

    `cam` has ``name``, ``size`` (w, h) pixels, ``K`` 3x3, ``dist`` (k1, k2, p1, p2[, k3]),
    ``R`` 3x3 and ``t`` (3,) metres, world->camera.  The object goes to the add-on's
    "cameras" collection (replacing a previous one of the same name when `replace`).
    `set_render`: set the scene's resolution and pixel aspect to this camera's (see the
    module docstring).  `background`: an image file / folder of frames / movie file shown
    behind the camera's view (see `set_background`).
    """
    scene = scene if scene is not None else bpy.context.scene
    cam_name, size, K, R, t = _as_camera_arrays(cam)
    name = name or cam_name
    data = bpy.data.cameras.new(name)
    aspect = set_intrinsics(data, K, size, sensor_size)
    data.clip_start, data.clip_end = clip_start, clip_end
    data["mocap_size"] = list(size)
    data["mocap_pixel_aspect"] = list(aspect)
    dist = getattr(cam, "dist", None)
    if dist is not None:
        data["mocap_dist"] = [float(v) for v in np.asarray(dist, dtype=np.float64).ravel()]
    if replace:
        obj = collection.replace_object(name, data, "cameras", scene)
    else:
        obj = collection.new_object(name, data, "cameras", scene)
    obj.matrix_world = Matrix(world_matrix_from_opencv(R, t).tolist())
    if set_render:
        set_render_size(scene, size, aspect)
        if scene.camera is None:
            scene.camera = obj
    if background is not None:
        set_background(obj, background, scene=scene)
    return obj


def cameras_from_rig(cameras, *, scene=None, backgrounds=None, **kwargs):
    """Blender cameras for every OpenCV camera of `cameras` (an iterable, e.g. a ``Rig``).

    The scene's resolution is set to the first camera's size and it becomes the scene camera.
    `backgrounds`: optional {camera name: image/folder/movie path}.  Returns the objects.
    """
    scene = scene if scene is not None else bpy.context.scene
    objs = []
    for i, cam in enumerate(cameras):
        bg = (backgrounds or {}).get(str(cam.name))
        objs.append(camera_from_opencv(cam, scene=scene, set_render=(i == 0), background=bg, **kwargs))
    if objs:
        scene.camera = objs[0]
    return objs


def opencv_from_camera(cam_obj, scene=None, size=None):
    """OpenCV ``(K, R, t, size)`` of a Blender camera object.

    `size` (w, h) defaults to the size stored by `camera_from_opencv`, else the scene's
    render resolution.  K is read from Blender's own view frame (``Camera.view_frame``), so
    it is what ``bpy_extras.object_utils.world_to_camera_view`` projects with, for the
    scene's current resolution and pixel aspect.
    """
    scene = scene if scene is not None else bpy.context.scene
    data = cam_obj.data
    if data.type != 'PERSP':
        raise InputError(f"camera {cam_obj.name!r} is not a perspective camera")
    if size is None:
        size = tuple(data["mocap_size"]) if "mocap_size" in data else (
            scene.render.resolution_x, scene.render.resolution_y)
    w, h = (float(v) for v in size)
    frame = data.view_frame(scene=scene)          # top-right, bottom-right, bottom-left, top-left
    d = -frame[0].z
    min_x, max_x = frame[2].x, frame[1].x
    min_y, max_y = frame[1].y, frame[0].y
    K = np.array([
        [w * d / (max_x - min_x), 0.0, -w * min_x / (max_x - min_x)],
        [0.0, h * d / (max_y - min_y), h * max_y / (max_y - min_y)],
        [0.0, 0.0, 1.0],
    ])
    R, t = opencv_from_world_matrix(cam_obj.matrix_world)
    return K, R, t, (int(round(w)), int(round(h)))


def project_pixels(cam_obj, points, scene=None, size=None):
    """(N, 2) OpenCV pixel coordinates of world `points` seen by Blender camera `cam_obj`,
    through ``world_to_camera_view`` (for checks; u right, v down from the top-left)."""
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    scene = scene if scene is not None else bpy.context.scene
    if size is None:
        size = (scene.render.resolution_x, scene.render.resolution_y)
    w, h = size
    out = []
    for p in np.asarray(points, dtype=np.float64).reshape(-1, 3):
        ndc = world_to_camera_view(scene, cam_obj, Vector(p))
        out.append((ndc.x * w, (1.0 - ndc.y) * h))
    return np.array(out)


# --------------------------------------------------------------------------- backgrounds


def _frames_in(folder):
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    if not files:
        raise InputError(f"no image files in {folder}", path=str(folder))
    return files


def set_background(cam_obj, path, *, scene=None, frame_start=None, alpha=1.0, depth='BACK'):
    """Show `path` behind the view through `cam_obj` (the viewport's camera background).

    `path`: a movie file (loaded as a movie clip), a folder of frames or the first frame of
    a numbered image sequence (loaded as an image sequence; Blender maps frame numbers
    from the file names: the first file is shown at `frame_start`, default the scene's
    start frame), or a single still image.  Replaces earlier backgrounds of the camera.
    Returns the image or movie clip.
    """
    scene = scene if scene is not None else bpy.context.scene
    path = Path(path)
    if not path.exists():
        raise InputError(f"background {path} does not exist", path=str(path))
    frame_start = scene.frame_start if frame_start is None else int(frame_start)
    data = cam_obj.data
    for bg in list(data.background_images):
        data.background_images.remove(bg)
    bg = data.background_images.new()
    bg.alpha = alpha
    bg.display_depth = depth
    bg.frame_method = 'FIT'
    data.show_background_images = True
    if path.is_file() and path.suffix.lower() in MOVIE_EXTENSIONS:
        clip = bpy.data.movieclips.load(str(path), check_existing=True)
        clip.frame_start = frame_start
        bg.source = 'MOVIE_CLIP'
        bg.use_camera_clip = False
        bg.clip = clip
        return clip
    files = _frames_in(path) if path.is_dir() else [path]
    image = bpy.data.images.load(str(files[0]), check_existing=True)
    bg.source = 'IMAGE'
    bg.image = image
    if path.is_dir() or len(files) > 1 or _is_numbered(files[0]):
        count = len(files) if path.is_dir() else _sequence_length(files[0])
        if count > 1:
            image.source = 'SEQUENCE'
            user = bg.image_user
            user.frame_start = frame_start
            user.frame_duration = count
            user.frame_offset = _number(files[0]) - 1
            user.use_auto_refresh = True
    return image


def _number(path):
    """The trailing frame number of a file name (0 when it has none)."""
    stem = Path(path).stem
    digits = ""
    for ch in reversed(stem):
        if not ch.isdigit():
            break
        digits = ch + digits
    return int(digits) if digits else 0


def _is_numbered(path):
    return Path(path).stem[-1:].isdigit()


def _sequence_length(first):
    """How many files of `first`'s folder share its extension (a numbered sequence)."""
    first = Path(first)
    return sum(1 for p in os.scandir(first.parent) if p.name.lower().endswith(first.suffix.lower()))
