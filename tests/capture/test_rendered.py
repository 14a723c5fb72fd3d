"""A Cycles render of a figure with known geometry: foreground points and silhouette rays."""

import os
import shutil

import cv2
import numpy as np
import pytest

from metaball_mocap.capture import calibration, observations, sequence

pytestmark = pytest.mark.blender
DISTANCE = 3.0          # metres from the cameras to the subject
BASELINE = 0.5
VOLUME = [[-2.0, -2.0, -0.5], [2.0, 3.5, 2.5]]     # includes part of the floor and the wall


def _scene():
    import importlib.util

    spec = importlib.util.spec_from_file_location("blender_scene", os.path.join(os.path.dirname(__file__),
                                                                                "blender_scene.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


OFFSETS = [(x, 0.0, 0.0) for x in np.linspace(-1.2, 1.25, 8)]    # the figure walks left to right
FRAME = 3                                                          # near the middle


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Two sequences of the same Cycles renders: `plate` (8 frames and a clean plate per camera)
    and `median` (the 8 frames only, so the background model is their median)."""
    bpy = pytest.importorskip("bpy")
    scene_module = _scene()
    root = tmp_path_factory.mktemp("rendered")
    plate, median = root / "plate", root / "median"
    cameras = {}
    for camera in scene_module.build(bpy, baseline=BASELINE, distance=DISTANCE, subject=False):
        scene_module.render(bpy, camera, plate / "background" / f"{camera.name}.png")
    for i, offset in enumerate(OFFSETS):
        if i == 0:
            scene_module.build(bpy, baseline=BASELINE, distance=DISTANCE, subject=True)
        bpy.data.objects["subject"].location = offset
        for name in ("left", "right"):
            camera = bpy.data.objects[name]
            scene_module.render(bpy, camera, plate / "images" / name / f"{i:06d}.png")
            cameras[name] = scene_module.opencv_camera(camera, bpy.context.scene)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    rig = calibration.Rig([calibration.Camera(name, size, K, np.zeros(5), R, t)
                           for name, (K, R, t, size) in cameras.items()])
    calibration.save(rig, plate / "calibration.toml")
    shutil.copytree(plate, median, ignore=shutil.ignore_patterns("background"))
    return {"plate": plate, "median": median}, scene_module


@pytest.mark.parametrize("background", ["plate", "median"])
def test_foreground_points_lie_on_the_subject(rendered, background):
    folders, scene_module = rendered
    seq = sequence.open(folders[background])
    assert (background == "plate") == bool(seq.backgrounds)
    params = observations.Params(volume=VOLUME)
    obs = observations.frame_observations(seq, FRAME, params, cache=False)
    offset = OFFSETS[FRAME]
    distance = scene_module.surface_distance(obs.points, offset=offset)
    median, within = float(np.median(distance)), float(np.mean(distance < 0.03))
    print(f"rendered scene ({background} background): {len(obs.points)} points, "
          f"median distance to the surface {1000 * median:.1f} mm "
          f"({100 * median / DISTANCE:.2f} % of {DISTANCE} m), {100 * within:.1f} % within 3 cm, "
          f"worst {1000 * distance.max():.0f} mm")
    assert len(obs.points) == params.target_points and obs.flags == []
    assert median <= 0.01 * DISTANCE
    assert within >= 0.95
    # the floor was found (z = 0) and removed, the wall (y = 3) dropped by the background model
    floor = observations.extractor(seq, params).floor
    assert floor is not None and floor.normal[2] > 0.999 and abs(floor.offset) < 0.01
    assert obs.points[:, 2].min() > params.floor_margin - 0.005 and obs.points[:, 1].max() < 1.0
    # normals from the disparity image against the true ones
    known = np.all(np.isfinite(obs.normals), axis=1)
    cosine = np.einsum("ij,ij->i", obs.normals[known],
                       scene_module.surface_normal(obs.points[known], offset=offset))
    angle = np.degrees(np.arccos(np.clip(cosine, -1, 1)))
    print(f"normals: {100 * known.mean():.0f} % estimated, median error {np.median(angle):.1f} deg")
    assert known.mean() > 0.8 and np.median(angle) < 25


def test_silhouette_rays_touch_the_subject(rendered):
    folders, scene_module = rendered
    seq = sequence.open(folders["plate"])
    obs = observations.frame_observations(seq, FRAME, observations.Params(volume=VOLUME), cache=False)
    s = np.linspace(DISTANCE - 1.0, DISTANCE + 1.5, 1500)
    for cam, rays in obs.rays.items():
        assert len(rays) >= 150
        camera = seq.rig[cam]
        np.testing.assert_allclose(rays.origins, np.repeat(camera.center[None], len(rays), axis=0))
        samples = rays.origins[:, None] + s[None, :, None] * rays.directions[:, None]
        closest = scene_module.surface_distance(samples.reshape(-1, 3), signed=True, offset=OFFSETS[FRAME])
        closest = closest.reshape(len(rays), -1)
        gap = closest.min(axis=1)            # ~0 for a ray tangent to the body (Eq. 16)
        footprint = DISTANCE / camera.K[0, 0]                      # one pixel at the subject
        print(f"{cam}: {len(rays)} rays, median |gap| {1000 * np.median(np.abs(gap)):.1f} mm "
              f"(pixel {1000 * footprint:.1f} mm)")
        assert np.median(np.abs(gap)) < 1.5 * footprint
        assert np.mean(np.abs(gap) < 3 * footprint) > 0.9


def test_blender_camera_round_trip():
    """calibration.blender_camera builds a Blender camera that converts back to the same K, R, t."""
    bpy = pytest.importorskip("bpy")
    import mathutils

    scene_module = _scene()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    R = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    K = np.array([[700.0, 0, 300.2], [0, 700.0, 250.7], [0, 0, 1]])
    camera = calibration.Camera("cam", (640, 480), K, np.zeros(5), R, np.array([0.2, -0.1, 3.0]))
    values = calibration.blender_camera(camera)
    data = bpy.data.cameras.new("cam")
    for key in ("lens", "sensor_width", "sensor_fit", "shift_x", "shift_y"):
        setattr(data, key, values[key])
    obj = bpy.data.objects.new("cam", data)
    bpy.context.scene.collection.objects.link(obj)
    obj.matrix_world = mathutils.Matrix(values["matrix_world"])
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = values["resolution"]
    scene.render.resolution_percentage = 100
    K2, R2, t2, size = scene_module.opencv_camera(obj, scene)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert size == (640, 480)
    np.testing.assert_allclose(K2, K, atol=1e-4)
    np.testing.assert_allclose(R2, R, atol=1e-6)
    np.testing.assert_allclose(t2, camera.t, atol=1e-6)
