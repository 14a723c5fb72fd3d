"""scene.animation: bulk pose keyframes on layered (5.0) actions, and the legacy (4.2)
code path exercised with stand-ins for the 4.2 ``Action.fcurves`` API."""

import math

import numpy as np
import pytest

pytestmark = pytest.mark.blender


def make_armature(bpy, name="Rig"):
    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode='EDIT')
    root = arm.edit_bones.new("root")
    root.head, root.tail, root.roll = (0.1, 0.2, 1.0), (0.1, 0.3, 1.4), 0.8
    child = arm.edit_bones.new("child")
    child.head, child.tail, child.roll = (0.1, 0.3, 1.4), (0.5, 0.3, 1.5), -0.4
    child.parent, child.use_connect = root, True
    bpy.ops.object.mode_set(mode='OBJECT')
    return obj


def quats(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_pose_keyframes_bulk(blender):
    bpy = blender
    from metaball_mocap.scene import animation

    obj = make_armature(bpy)
    frames = np.arange(5, 25)
    q = quats(len(frames))
    euler = np.column_stack([np.linspace(0, 1, 20), np.zeros(20), np.linspace(0, -0.5, 20)])
    heads = np.column_stack([np.linspace(0, 1, 20), np.full(20, 0.5), np.full(20, 1.2)])
    action = animation.write_pose_keyframes(obj, frames, {"root": q, "child": euler}, heads,
                                            action_name="Take", euler_order="ZXY")
    assert action.name == "Take" and obj.animation_data.action == action
    assert animation.is_layered(action) == (bpy.app.version >= (4, 4, 0))
    if animation.is_layered(action):
        assert obj.animation_data.action_slot is not None
    counts = animation.keyframe_counts(action, obj)
    assert len(counts) == 4 + 3 + 3 and set(counts.values()) == {20}
    assert obj.pose.bones["root"].rotation_mode == 'QUATERNION'
    assert obj.pose.bones["child"].rotation_mode == 'ZXY'
    assert animation.frame_range(action, obj) == (5, 24)
    curves = {(fc.data_path, fc.array_index): fc for fc in animation.fcurves_of(action, obj)}
    fc = curves[('pose.bones["root"].rotation_quaternion', 0)]
    assert fc.group is not None and fc.group.name == "root"
    assert all(k.interpolation == 'LINEAR' for k in fc.keyframe_points)
    # Quaternion signs are continuous, and each key is +-the input.
    stored = np.column_stack([animation.read_fcurve(curves[('pose.bones["root"].rotation_quaternion', i)])[1]
                              for i in range(4)])
    assert np.all(np.sum(stored[1:] * stored[:-1], axis=1) >= 0)
    np.testing.assert_allclose(np.abs(np.sum(stored * q, axis=1)), 1.0, atol=1e-6)
    # The evaluated pose: the root head at the given armature-space positions.
    scene = bpy.context.scene
    for i in (0, 7, 19):
        scene.frame_set(int(frames[i]))
        np.testing.assert_allclose(obj.pose.bones["root"].head, heads[i], atol=1e-5)
        np.testing.assert_allclose(obj.pose.bones["child"].rotation_euler, euler[i], atol=1e-6)


def test_rewriting_replaces_the_action(blender):
    bpy = blender
    from metaball_mocap.scene import animation

    obj = make_armature(bpy)
    animation.write_pose_keyframes(obj, range(1, 11), {"root": quats(10)}, action_name="Take")
    action = animation.write_pose_keyframes(obj, range(1, 4), {"child": quats(3)}, action_name="Take")
    assert [a.name for a in bpy.data.actions] == ["Take"]
    assert set(animation.keyframe_counts(action, obj)) == {('pose.bones["child"].rotation_quaternion', i)
                                                           for i in range(4)}
    assert set(animation.keyframe_counts(action, obj).values()) == {3}
    assert action.get(animation.TAG)


def test_a_users_action_of_the_same_name_is_kept(blender):
    bpy = blender
    from metaball_mocap.scene import animation

    obj = make_armature(bpy)
    user = bpy.data.actions.new("Take")                      # not made by the add-on
    user.use_fake_user = True
    action = animation.write_pose_keyframes(obj, range(1, 4), {"root": quats(3)}, action_name="Take")
    assert action != user and user.name == "Take" and action.name == "Take.001"
    # Our own action in use by another object is kept as well.
    other = make_armature(bpy, "Other")
    mine = animation.write_pose_keyframes(other, range(1, 4), {"root": quats(3)}, action_name="Mine")
    again = animation.write_pose_keyframes(obj, range(1, 4), {"root": quats(3)}, action_name="Mine")
    assert other.animation_data.action == mine and again != mine


def test_bad_input_is_reported(blender):
    bpy = blender
    from metaball_mocap.errors import InputError
    from metaball_mocap.scene import animation

    obj = make_armature(bpy)
    with pytest.raises(InputError, match="no bone"):
        animation.write_pose_keyframes(obj, [1, 2], {"tail": quats(2)})
    with pytest.raises(InputError, match="shape"):
        animation.write_pose_keyframes(obj, [1, 2], {"root": quats(3)})
    with pytest.raises(InputError, match="root_locations"):
        animation.write_pose_keyframes(obj, [1, 2], {}, np.zeros((2, 2)))


def test_object_channels_and_reuse_of_curves(blender):
    bpy = blender
    from metaball_mocap.scene import animation

    obj = bpy.data.objects.new("Empty", None)
    bpy.context.scene.collection.objects.link(obj)
    action = animation.new_action("Move")
    animation.write_channels(obj, action, {("location", 2, "Object"): [0.0, 1.0, 4.0]}, [1, 2, 3])
    animation.write_channels(obj, action, {("location", 2, "Object"): [2.0, 3.0]}, [1, 5])
    assert animation.keyframe_counts(action, obj) == {("location", 2): 2}
    bpy.context.scene.frame_set(3)
    assert math.isclose(obj.location.z, 2.5, abs_tol=1e-6)


# --------------------------------------------------------------------------- legacy (4.2) path


class FakeKeyframes:
    def __init__(self):
        self.data = {}
        self.count = 0

    def __len__(self):
        return self.count

    def add(self, n):
        self.count += n

    def clear(self):
        self.count, self.data = 0, {}

    def foreach_set(self, name, values):
        self.data[name] = np.asarray(values).copy()


class FakeFCurve:
    def __init__(self, data_path, index, group):
        self.data_path, self.array_index, self.group_name = data_path, index, group
        self.keyframe_points = FakeKeyframes()
        self.updated = 0

    def update(self):
        self.updated += 1


class FakeActionFCurves(list):
    """Blender 4.2's ActionFCurves: new(data_path, index=0, action_group=''), find(...)."""

    def new(self, data_path, index=0, action_group=""):
        curve = FakeFCurve(data_path, index, action_group)
        self.append(curve)
        return curve

    def find(self, data_path, index=0):
        return next((c for c in self if c.data_path == data_path and c.array_index == index), None)


class FakeLegacyAction:
    """A 4.2 action: ``fcurves`` and ``id_root``, no layers or slots."""

    def __init__(self, name):
        self.name = name
        self.fcurves = FakeActionFCurves()
        self.id_root = None


class FakeAnimData:
    action = None


class LegacyOwner:
    """The real armature object, but with a stand-in AnimData that accepts a fake action."""

    def __init__(self, obj):
        self._obj = obj
        self.animation_data = None
        self.id_type = 'OBJECT'

    def animation_data_create(self):
        self.animation_data = FakeAnimData()
        return self.animation_data

    def __getattr__(self, name):
        return getattr(self._obj, name)


def test_legacy_path_uses_action_fcurves(blender, monkeypatch):
    bpy = blender
    from metaball_mocap.scene import animation

    obj = make_armature(bpy)
    owner = LegacyOwner(obj)
    made = []

    def new_action(name, replace=True, owner=None):
        made.append(FakeLegacyAction(name))
        return made[-1]

    monkeypatch.setattr(animation, "new_action", new_action)
    frames = [1, 2, 3]
    q = quats(3)
    action = animation.write_pose_keyframes(owner, frames, {"root": q}, np.zeros((3, 3)), action_name="Old")
    assert action is made[0] and not animation.is_layered(action)
    assert action.id_root == 'OBJECT' and owner.animation_data.action is action
    assert len(action.fcurves) == 7
    curve = action.fcurves.find('pose.bones["root"].rotation_quaternion', index=0)
    assert curve.group_name == "root" and curve.updated == 1 and len(curve.keyframe_points) == 3
    co = curve.keyframe_points.data["co"].reshape(-1, 2)
    np.testing.assert_allclose(co[:, 0], frames)
    np.testing.assert_allclose(np.abs(co[:, 1]), np.abs(q[:, 0]), atol=1e-6)
    linear = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value
    assert set(curve.keyframe_points.data["interpolation"]) == {linear}
    assert animation.fcurves_of(action) == list(action.fcurves)
