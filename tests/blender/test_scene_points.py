"""scene.points: a preview mesh that shows frame i's points after scene.frame_set(i)."""

import numpy as np
import pytest

pytestmark = pytest.mark.blender


@pytest.fixture(autouse=True)
def no_handler_left():
    """Each test starts and ends without the preview's handlers."""
    from metaball_mocap.scene import points

    points.unregister()
    yield
    points.unregister()


def positions(obj):
    co = np.empty(3 * len(obj.data.vertices), np.float32)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def colours(obj):
    attr = obj.data.color_attributes["Col"]
    out = np.empty(4 * len(attr.data), np.float32)
    attr.data.foreach_get("color", out)
    return out.reshape(-1, 4)


def test_preview_follows_the_current_frame(blender):
    bpy = blender
    from metaball_mocap.scene import collection, points

    rng = np.random.default_rng(3)
    data = {f: (rng.normal(size=(10 + f, 3)), rng.uniform(size=(10 + f, 3))) for f in range(1, 6)}
    scene = bpy.context.scene
    scene.frame_set(2)
    obj = points.show_points("Cloud", data)
    assert obj.users_collection[0] == collection.kind_collection("points")
    np.testing.assert_allclose(positions(obj), data[2][0], atol=1e-6)
    for f in (4, 1, 5, 3):
        scene.frame_set(f)
        np.testing.assert_allclose(positions(obj), data[f][0], atol=1e-6)
        np.testing.assert_allclose(colours(obj)[:, :3], data[f][1], atol=1e-6)
        np.testing.assert_allclose(colours(obj)[:, 3], 1.0)
    scene.frame_set(9)                     # a frame the source does not have: no points
    assert len(obj.data.vertices) == 0
    # The display modifier turns the vertices into a point cloud when evaluated.
    scene.frame_set(3)
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    if hasattr(evaluated, "evaluated_geometry"):          # Blender 4.4+
        geometry = evaluated.evaluated_geometry()          # keep it alive while reading
        cloud = geometry.pointcloud
        assert len(cloud.points) == len(data[3][0])
        assert "Col" in cloud.attributes
        co = np.empty(3 * len(cloud.points), np.float32)
        cloud.attributes["position"].data.foreach_get("vector", co)
        np.testing.assert_allclose(co.reshape(-1, 3), data[3][0], atol=1e-6)


def test_callable_source_and_replacement(blender):
    bpy = blender
    from metaball_mocap.scene import points

    scene = bpy.context.scene
    calls = []

    def source(frame):
        calls.append(frame)
        return np.full((3, 3), float(frame))

    obj = points.show_points("Cloud", source, display=False)
    scene.frame_set(7)
    np.testing.assert_allclose(positions(obj), 7.0)
    assert 7 in calls
    # Showing again under the same name replaces the object and its source.
    new = points.show_points("Cloud", {7: np.zeros((2, 3))})
    assert new.name == "Cloud" and len(bpy.data.objects) == 1 and len(bpy.data.meshes) == 1
    calls.clear()
    scene.frame_set(7)
    assert calls == [] and len(new.data.vertices) == 2


def test_handlers_register_once_and_unregister_cleanly(blender):
    bpy = blender
    from metaball_mocap.scene import points

    handlers = bpy.app.handlers.frame_change_pre
    points.unregister()  # the add-on's register() installed it already
    before = len(handlers)
    points.show_points("A", {1: np.zeros((1, 3))})
    points.show_points("B", {1: np.zeros((1, 3))})
    points.register()
    ours = [h for h in handlers if h.__name__ == points._metaball_mocap_points_frame_change.__name__]
    assert len(ours) == 1
    assert len(handlers) == before + 1
    points.unregister()
    points.unregister()
    assert len(handlers) == before
    assert all(h.__name__ != ours[0].__name__ for h in handlers)
    load_name = points._metaball_mocap_points_load_pre.__name__
    assert all(h.__name__ != load_name for h in bpy.app.handlers.load_pre)
    # Without the handler the mesh simply keeps its last points.
    bpy.context.scene.frame_set(5)
    assert len(bpy.data.objects["A"].data.vertices) == 1
    points.register()  # as the add-on left it


def test_removing_previews_leaves_no_data(blender):
    bpy = blender
    from metaball_mocap.scene import collection, points

    user = bpy.data.objects.new("UserMesh", bpy.data.meshes.new("UserMesh"))
    bpy.context.scene.collection.objects.link(user)
    a = points.show_points("A", {1: np.zeros((4, 3))})
    points.show_points("B", {1: np.zeros((4, 3))})
    points.remove_points(a)
    assert points.NODE_GROUP_NAME in bpy.data.node_groups        # still used by B
    collection.clear_kind("points")
    assert [o.name for o in bpy.data.objects] == ["UserMesh"]
    assert [m.name for m in bpy.data.meshes] == ["UserMesh"]
    assert points.NODE_GROUP_NAME not in bpy.data.node_groups
    assert points.MATERIAL_NAME not in bpy.data.materials


def test_bad_points_are_input_errors(blender):
    from metaball_mocap.errors import InputError
    from metaball_mocap.scene import points

    with pytest.raises(InputError):
        points.show_points("Bad", {1: np.zeros((4, 2))})


def test_a_failing_source_stops_following(blender, capsys):
    bpy = blender
    from metaball_mocap.scene import points

    def source(frame):
        if frame > 2:
            raise ValueError("no such frame on disk")
        return np.zeros((frame, 3))

    bpy.context.scene.frame_set(1)
    obj = points.show_points("Cloud", source)
    bpy.context.scene.frame_set(2)
    assert len(obj.data.vertices) == 2
    bpy.context.scene.frame_set(3)
    assert not points.is_following(obj) and len(obj.data.vertices) == 2
    assert "stopped at frame 3" in capsys.readouterr().out
