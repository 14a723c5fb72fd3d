"""scene.cameras: a Blender camera made from an OpenCV camera projects like it (0.01 px),
and converts back to the same K, R, t."""

from types import SimpleNamespace

import numpy as np
import pytest

pytestmark = pytest.mark.blender

# (w, h, fx, fy, cx, cy): landscape, portrait, square-ish, off-centre, fx != fy both ways.
INTRINSICS = [
    (1920, 1080, 1400.0, 1400.0, 1000.5, 500.25),
    (1080, 1920, 1500.0, 1502.0, 520.0, 1010.0),
    (640, 480, 500.0, 497.0, 330.0, 230.0),
    (480, 640, 620.0, 615.0, 251.0, 333.0),
    (1000, 1000, 900.0, 900.0, 400.0, 620.0),
]


def random_rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def opencv_camera(name, w, h, fx, fy, cx, cy, rng):
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return SimpleNamespace(name=name, size=(w, h), K=K, dist=np.array([0.1, -0.05, 0.001, 0.0, 0.01]),
                           R=random_rotation(rng), t=rng.normal(size=3))


def opencv_project(cam, X):
    x = X @ cam.R.T + cam.t
    uv = x @ cam.K.T
    return uv[:, :2] / uv[:, 2:]


def points_in_view(cam, rng, n=60):
    """World points in front of `cam` spread over (and beyond) its image."""
    w, h = cam.size
    uv = np.column_stack([rng.uniform(-0.2 * w, 1.2 * w, n), rng.uniform(-0.2 * h, 1.2 * h, n)])
    z = rng.uniform(1.0, 8.0, n)
    xc = np.column_stack([(uv - cam.K[:2, 2]) / np.diag(cam.K)[:2] * z[:, None], z])
    return (xc - cam.t) @ cam.R


@pytest.mark.parametrize("intrinsics", INTRINSICS, ids=lambda v: f"{v[0]}x{v[1]}")
def test_blender_projection_matches_opencv(blender, intrinsics):
    bpy = blender
    from metaball_mocap.scene import cameras

    rng = np.random.default_rng(intrinsics[0] + intrinsics[1])
    cam = opencv_camera("cam0", *intrinsics, rng)
    obj = cameras.camera_from_opencv(cam)
    scene = bpy.context.scene
    assert (scene.render.resolution_x, scene.render.resolution_y) == cam.size
    expected_fit = 'HORIZONTAL' if cam.size[0] >= cam.size[1] else 'VERTICAL'
    assert obj.data.sensor_fit == expected_fit
    X = points_in_view(cam, rng)
    got = cameras.project_pixels(obj, X)
    assert np.abs(got - opencv_project(cam, X)).max() < 0.01

    K, R, t, size = cameras.opencv_from_camera(obj)
    assert size == cam.size
    np.testing.assert_allclose(K, cam.K, atol=1e-3)
    np.testing.assert_allclose(R, cam.R, atol=1e-6)
    np.testing.assert_allclose(t, cam.t, atol=1e-5)
    np.testing.assert_allclose(obj.data["mocap_dist"], cam.dist)


def test_several_cameras_share_one_render_resolution(blender):
    bpy = blender
    from metaball_mocap.scene import cameras, collection

    rng = np.random.default_rng(5)
    rig = [opencv_camera("left", *INTRINSICS[0], rng), opencv_camera("right", *INTRINSICS[3], rng)]
    left, right = cameras.cameras_from_rig(rig)
    scene = bpy.context.scene
    assert scene.camera == left and (scene.render.resolution_x, scene.render.resolution_y) == (1920, 1080)
    assert {o.name for o in collection.objects_of("cameras")} == {"left", "right"}
    # The other camera is exact once the scene is switched to it.
    cameras.use_camera_resolution(right)
    assert scene.camera == right and (scene.render.resolution_x, scene.render.resolution_y) == (480, 640)
    X = points_in_view(rig[1], rng)
    assert np.abs(cameras.project_pixels(right, X) - opencv_project(rig[1], X)).max() < 0.01
    # Re-creating replaces (same names, no duplicates).
    cameras.cameras_from_rig(rig)
    assert sorted(o.name for o in bpy.data.objects) == ["left", "right"]
    assert len(bpy.data.cameras) == 2


def test_background_image_sequence(blender, tmp_path):
    bpy = blender
    from metaball_mocap.scene import cameras, collection

    folder = tmp_path / "left"
    folder.mkdir()
    for i in range(3):
        image = bpy.data.images.new(f"f{i}", 8, 6)
        image.filepath_raw = str(folder / f"{i:06d}.png")
        image.file_format = 'PNG'
        image.save()
        bpy.data.images.remove(image)
    cam = opencv_camera("left", 8, 6, 10.0, 10.0, 4.0, 3.0, np.random.default_rng(0))
    obj = cameras.camera_from_opencv(cam, background=folder)
    bg = obj.data.background_images[0]
    assert obj.data.show_background_images and bg.source == 'IMAGE'
    assert bg.image.source == 'SEQUENCE' and bg.image_user.frame_duration == 3
    assert bg.image_user.frame_start == bpy.context.scene.frame_start
    # Removing the cameras removes the image too.
    collection.clear_kind("cameras")
    assert len(bpy.data.images) == 0 and len(bpy.data.cameras) == 0


def test_bad_cameras_are_input_errors(blender):
    from metaball_mocap.errors import InputError
    from metaball_mocap.scene import cameras

    rng = np.random.default_rng(1)
    cam = opencv_camera("bad", *INTRINSICS[0], rng)
    cam.R = cam.R * 2.0
    with pytest.raises(InputError, match="rotation"):
        cameras.camera_from_opencv(cam)
    with pytest.raises(InputError):
        cameras.camera_from_opencv(SimpleNamespace(name="x", size=(10, 10)))


def test_background_movie_clip(blender, tmp_path):
    bpy = blender
    cv2 = pytest.importorskip("cv2")
    from metaball_mocap.scene import cameras, collection

    path = tmp_path / "left.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25, (16, 12))
    for i in range(5):
        writer.write(np.full((12, 16, 3), 40 * i, np.uint8))
    writer.release()
    cam = opencv_camera("left", 16, 12, 20.0, 20.0, 8.0, 6.0, np.random.default_rng(0))
    obj = cameras.camera_from_opencv(cam, background=path)
    bg = obj.data.background_images[0]
    assert bg.source == 'MOVIE_CLIP' and bg.clip.frame_duration == 5 and tuple(bg.clip.size) == (16, 12)
    collection.clear_kind("cameras")
    assert len(bpy.data.movieclips) == 0
