"""Bulk keyframes on Blender 4.2 (legacy actions) and 4.4+ / 5.0 (layered actions).

Two code paths, chosen by feature detection (`is_layered`):

* **legacy** (4.2 LTS, and anything without ``Action.layers``): F-curves live directly in
  ``Action.fcurves``; ``fcurves.new(data_path, index=, action_group=)``; the action is
  bound to an object by ``AnimData.action`` alone (``Action.id_root`` says which ID type).
* **layered** (4.4+; the only one in 5.0, where ``Action.fcurves`` is gone): an action has
  slots (one per animated ID), layers, keyframe strips, and per-slot channelbags that own
  the F-curves; ``channelbag.fcurves.new(data_path, index=, group_name=)``; an object
  needs both ``AnimData.action`` and ``AnimData.action_slot``.

Keys are written in bulk: ``keyframe_points.add(n)`` + ``foreach_set("co")`` +
``foreach_set("interpolation")`` + ``fcurve.update()``; never one ``keyframe_insert`` per key.
"""

import bpy
import numpy as np

from ..errors import InputError

#: Rotation modes a (F, 3) Euler array may use.
EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def is_layered(action=None):
    """True when actions are layered (slots + channelbags): Blender 4.4 and later.

    4.2/4.3 expose experimental, differently shaped layer APIs (``channels(handle)``, no
    ``channelbag(slot)``), so the version is checked as well as the attributes.
    """
    if bpy.app.version < (4, 4, 0):
        return False
    if action is not None:
        return hasattr(action, "layers") and hasattr(action, "slots")
    return "layers" in bpy.types.Action.bl_rna.properties


def _interpolation_value(name):
    """The integer RNA value of a keyframe interpolation enum ('LINEAR', 'BEZIER', ...)."""
    return bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items[name].value


# --------------------------------------------------------------------------- actions / slots


#: Custom property marking actions this module created (only those are ever replaced).
TAG = "metaball_mocap"


def new_action(name, replace=True, owner=None):
    """A new, empty action called `name`, tagged as the add-on's.

    With `replace`, an existing action of that name is removed first (so re-running keeps
    the name, no ``.001``) — but only if the add-on made it and nothing except `owner`
    uses it; a user's action of the same name is left alone (the new one gets a suffix).
    """
    old = bpy.data.actions.get(name)
    if old is not None and replace and old.get(TAG):
        anim = getattr(owner, "animation_data", None)
        own_use = 1 if anim is not None and anim.action == old else 0
        if old.users - (1 if old.use_fake_user else 0) <= own_use:
            bpy.data.actions.remove(old)
    action = bpy.data.actions.new(name)
    action[TAG] = True
    return action


def _slot_name(slot):
    """A slot's name without its ID-type prefix (``name_display``, 4.4+)."""
    return getattr(slot, "name_display", None) or getattr(slot, "name", "")


def _slot_for(action, id_owner):
    """The slot of `action` that `id_owner` (an ID such as an Object) should use: the one it
    already uses, else one with the identifier it used last (what Blender itself picks, e.g.
    for a copied action), else the one named after it, else the only suitable one, else a
    new one."""
    anim = id_owner.animation_data
    if anim is not None and anim.action == action and anim.action_slot is not None:
        return anim.action_slot
    suitable = [s for s in action.slots if s.target_id_type in ("UNSPECIFIED", id_owner.id_type)]
    wanted = []
    if anim is not None:
        if anim.action_slot is not None:
            wanted.append(anim.action_slot.identifier)
        wanted.append(getattr(anim, "last_slot_identifier", ""))
    for identifier in wanted:
        for slot in suitable:
            if identifier and slot.identifier == identifier:
                return slot
    for slot in suitable:
        if _slot_name(slot) == id_owner.name:
            return slot
    if len(suitable) == 1:
        return suitable[0]
    return action.slots.new(id_owner.id_type, id_owner.name)


def assign_action(id_owner, action):
    """Make `action` the active action of `id_owner` (an Object, ...); on 4.4+ also its slot.

    Returns the slot on 4.4+, None on 4.2.
    """
    anim = id_owner.animation_data or id_owner.animation_data_create()
    if not is_layered(action):
        action.id_root = id_owner.id_type
        anim.action = action
        return None
    slot = _slot_for(action, id_owner)
    anim.action = action
    if anim.action_slot != slot:
        anim.action_slot = slot
    return slot


def channelbag(action, slot, ensure=False):
    """The channelbag of `slot` in `action` (layered actions only); created when `ensure`.

    Same logic as ``bpy_extras.anim_utils.action_get_channelbag_for_slot`` /
    ``action_ensure_channelbag_for_slot`` (5.0), written out so it also runs on 4.4.
    """
    for layer in action.layers:
        for strip in layer.strips:
            bag = strip.channelbag(slot)
            if bag is not None:
                return bag
    if not ensure:
        return None
    layer = action.layers[0] if len(action.layers) else action.layers.new("Layer")
    strip = layer.strips[0] if len(layer.strips) else layer.strips.new(type='KEYFRAME')
    return strip.channelbag(slot, ensure=True)


def fcurves_of(action, obj=None):
    """All F-curves of `action` as a list, whichever the API version.

    Layered actions: the F-curves of `obj`'s slot when `obj` is given and uses the action,
    else of the slot named after `obj`, else of every slot.
    """
    if action is None:
        return []
    if not is_layered(action):
        return list(action.fcurves)
    slots = list(action.slots)
    if obj is not None:
        anim = obj.animation_data
        if anim is not None and anim.action == action and anim.action_slot is not None:
            slots = [anim.action_slot]
        else:
            named = [s for s in slots if _slot_name(s) == obj.name]
            slots = named or slots
    curves = []
    for slot in slots:
        bag = channelbag(action, slot)
        if bag is not None:
            curves.extend(bag.fcurves)
    return curves


class _CurveWriter:
    """Creates (or reuses) F-curves in `action` for `id_owner` on either API.

    An existing curve of the same path/index is reused with its keys cleared (4.4's
    channelbag collections have no ``remove``); groups are passed to ``fcurves.new`` where
    it accepts them (legacy ``action_group``, 5.0 ``group_name``), else set afterwards
    (4.4/4.5: ``channelbag.groups`` + ``fcurve.group``).
    """

    def __init__(self, action, id_owner):
        self.action = action
        if is_layered(action):
            slot = assign_action(id_owner, action)
            self.bag = channelbag(action, slot, ensure=True)
            params = self.bag.fcurves.bl_rna.functions["new"].parameters
            self.group_kw = "group_name" if "group_name" in params else None
        else:
            assign_action(id_owner, action)
            self.bag = None
            self.group_kw = "action_group"

    def _group(self, name):
        groups = self.bag.groups
        return groups.get(name) or groups.new(name)

    def new(self, data_path, index, group):
        curves = self.bag.fcurves if self.bag is not None else self.action.fcurves
        curve = curves.find(data_path, index=index)
        if curve is not None:
            curve.keyframe_points.clear()
            return curve
        if self.group_kw is not None:
            return curves.new(data_path, index=index, **{self.group_kw: group})
        curve = curves.new(data_path, index=index)
        if group:
            try:
                curve.group = self._group(group)
            except (AttributeError, TypeError, RuntimeError):
                pass            # ungrouped: cosmetic only
        return curve


def write_fcurve(fcurve, frames, values, interpolation="LINEAR"):
    """Replace `fcurve`'s keys by (frames[i], values[i]) in one bulk write."""
    frames = np.asarray(frames, dtype=np.float32).ravel()
    values = np.asarray(values, dtype=np.float32).ravel()
    points = fcurve.keyframe_points
    if len(points):
        points.clear()
    points.add(len(frames))
    points.foreach_set("co", np.column_stack([frames, values]).ravel())
    points.foreach_set("interpolation", np.full(len(frames), _interpolation_value(interpolation), np.int32))
    fcurve.update()


def write_channels(id_owner, action, channels, frames, interpolation="LINEAR"):
    """Write ``{(data_path, index): values}`` (each F values) as F-curves of `id_owner`.

    `channels` may also map ``(data_path, index, group)``.  Existing curves of the same
    path/index in the action are replaced.  Returns the list of F-curves written.
    """
    writer = _CurveWriter(action, id_owner)
    written = []
    for key, values in channels.items():
        data_path, index = key[0], key[1]
        group = key[2] if len(key) > 2 else ""
        curve = writer.new(data_path, index, group)
        write_fcurve(curve, frames, values, interpolation)
        written.append(curve)
    return written


# --------------------------------------------------------------------------- pose keyframes


def continuous_quaternions(quats):
    """(F, 4) wxyz quaternions with signs flipped so consecutive ones are in the same
    hemisphere (q and -q are the same rotation, but interpolate the long way round)."""
    q = np.array(quats, dtype=np.float64).reshape(-1, 4)
    norms = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norms < 1e-12):
        raise InputError("zero-length quaternion in bone rotations")
    q /= norms
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0.0:
            q[i] = -q[i]
    return q


def root_bone_name(armature_obj):
    """Name of the armature's first parentless bone."""
    for bone in armature_obj.data.bones:
        if bone.parent is None:
            return bone.name
    raise InputError(f"armature {armature_obj.name!r} has no bones")


def armature_to_root_location(armature_obj, root_bone, positions):
    """Convert (F, 3) armature-space positions of `root_bone`'s head to the values of its
    ``pose.bones[root].location`` channel (which is in the bone's rest frame).

    Valid for a parentless bone: its head sits at ``head_local + R_rest @ location``.
    """
    bone = armature_obj.data.bones[root_bone]
    if bone.parent is not None:
        raise InputError(f"root bone {root_bone!r} has a parent ({bone.parent.name!r})")
    rest = np.array(bone.matrix_local, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    return (positions - rest[:3, 3]) @ rest[:3, :3]          # R^T (p - head), row by row


def write_pose_keyframes(armature_obj, frames, bone_rotations, root_locations=None, *,
                         action_name=None, root_bone=None, root_space="ARMATURE",
                         euler_order="XYZ", interpolation="LINEAR", replace=True):
    """Key a whole pose animation on `armature_obj` in bulk; returns the action.

    frames:          F frame numbers (ints or floats, increasing).
    bone_rotations:  {bone name: (F, 4) quaternions w, x, y, z, or (F, 3) Euler angles in
                     radians, order `euler_order`}, each the pose bone's local rotation
                     (``rotation_quaternion`` / ``rotation_euler``, relative to its rest).
                     The bone's ``rotation_mode`` is set to match.
    root_locations:  optional (F, 3) root motion of `root_bone` (default: the first
                     parentless bone).  `root_space` 'ARMATURE': positions of the root
                     bone's head in armature space (converted); 'LOCAL': raw values of
                     ``pose.bones[root].location``.
    action_name:     default ``"<object> Action"``; with `replace` a previous action of that
                     name is removed, so re-running replaces the old result.
    Quaternion signs are made continuous.  One F-curve per channel, grouped by bone.
    """
    frames = np.asarray(frames, dtype=np.float64).ravel()
    n = len(frames)
    if n == 0:
        raise InputError("write_pose_keyframes: no frames")
    if armature_obj is None or armature_obj.type != 'ARMATURE':
        raise InputError(f"write_pose_keyframes: {getattr(armature_obj, 'name', None)!r} is not an armature")
    if euler_order not in EULER_ORDERS:
        raise InputError(f"write_pose_keyframes: unknown Euler order {euler_order!r}")
    pose_bones = armature_obj.pose.bones
    channels = {}
    for name, rot in bone_rotations.items():
        if name not in pose_bones:
            raise InputError(f"write_pose_keyframes: armature {armature_obj.name!r} has no bone {name!r}")
        rot = np.asarray(rot, dtype=np.float64)
        if rot.ndim != 2 or rot.shape[0] != n or rot.shape[1] not in (3, 4):
            raise InputError(f"write_pose_keyframes: rotations of {name!r} have shape {rot.shape}, "
                             f"expected ({n}, 4) quaternions or ({n}, 3) Euler angles")
        pb = pose_bones[name]
        path = pb.path_from_id()
        if rot.shape[1] == 4:
            pb.rotation_mode = 'QUATERNION'
            rot = continuous_quaternions(rot)
            prop = "rotation_quaternion"
        else:
            pb.rotation_mode = euler_order
            rot = np.unwrap(rot, axis=0)
            prop = "rotation_euler"
        for i in range(rot.shape[1]):
            channels[(f"{path}.{prop}", i, name)] = rot[:, i]
    if root_locations is not None:
        root = root_bone or root_bone_name(armature_obj)
        locs = np.asarray(root_locations, dtype=np.float64)
        if locs.shape != (n, 3):
            raise InputError(f"write_pose_keyframes: root_locations have shape {locs.shape}, "
                             f"expected ({n}, 3)")
        if root_space == "ARMATURE":
            locs = armature_to_root_location(armature_obj, root, locs)
        elif root_space != "LOCAL":
            raise InputError("write_pose_keyframes: root_space must be 'ARMATURE' or 'LOCAL', "
                             f"not {root_space!r}")
        path = pose_bones[root].path_from_id()
        for i in range(3):
            channels[(f"{path}.location", i, root)] = locs[:, i]
    action = new_action(action_name or f"{armature_obj.name} Action", replace=replace, owner=armature_obj)
    write_channels(armature_obj, action, channels, frames, interpolation)
    return action


# --------------------------------------------------------------------------- readers


def keyframe_counts(action, obj=None):
    """{(data_path, array_index): number of keys} of `action` (for `obj`'s slot)."""
    return {(fc.data_path, fc.array_index): len(fc.keyframe_points) for fc in fcurves_of(action, obj)}


def read_fcurve(fcurve):
    """(frames, values) float arrays of `fcurve`'s keys, read in bulk."""
    n = len(fcurve.keyframe_points)
    co = np.empty(2 * n, dtype=np.float32)
    fcurve.keyframe_points.foreach_get("co", co)
    co = co.reshape(n, 2)
    return co[:, 0].astype(np.float64), co[:, 1].astype(np.float64)


def frame_range(action, obj=None):
    """(first, last) keyed frame of `action` as ints (from its F-curves' keys)."""
    lo, hi = np.inf, -np.inf
    for fc in fcurves_of(action, obj):
        frames, _ = read_fcurve(fc)
        if len(frames):
            lo, hi = min(lo, frames.min()), max(hi, frames.max())
    if not np.isfinite(lo):
        raise InputError(f"action {action.name!r} has no keys")
    return int(np.floor(lo + 1e-6)), int(np.ceil(hi - 1e-6))
