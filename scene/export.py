"""Export the add-on's armature (and optional meshes) through Blender's own exporters, and
read joint positions back.

* glTF (.glb/.gltf): ``bpy.ops.export_scene.gltf``, Y-up through the exporter
  (``export_yup``), every frame sampled (``export_force_sampling``, no animation
  optimisation), the action's frame range, rest position = the armature's rest pose.
* FBX: ``bpy.ops.export_scene.fbx`` with ``axis_forward='-Z', axis_up='Y'``,
  ``apply_scale_options='FBX_SCALE_ALL'``, no leaf bones, bones along +Y, every frame baked
  (``bake_anim_step=1``) and never simplified (``bake_anim_simplify_factor=0``).
* BVH: ``bpy.ops.export_anim.bvh`` writes armature-space data only and has no axis option,
  so it runs on a temporary copy of the armature whose rest pose is transformed by the
  object's world matrix and by the Z-up -> Y-up conversion, animated by the original's
  visual pose baked into plain keys (`bake_pose`; bone-local values survive a rigid change
  of the rest pose, locations are scaled by a uniform object scale).  The file is thus
  Y-up, in world coordinates, with one ROOT (the root bone).

Selection and the active object are set to the exported objects and restored afterwards;
the scene's frame range is set to the export range for the FBX exporter and restored.
"""

from contextlib import contextmanager
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.io_utils import axis_conversion
from mathutils import Matrix

from ..errors import InputError
from . import animation

FORMATS = {".glb": "GLTF", ".gltf": "GLTF", ".fbx": "FBX", ".bvh": "BVH"}

#: Blender (Z up) -> Y up, -Z forward: the inverse of what Blender's BVH importer applies
#: by default (axis_forward='-Z', axis_up='Y'), i.e. the usual BVH convention.
Z_UP_TO_Y_UP = axis_conversion(from_forward='-Z', from_up='Y').to_4x4().inverted()

GLTF_OPTIONS = dict(
    export_yup=True, export_apply=False, export_animations=True, export_animation_mode='ACTIVE_ACTIONS',
    export_frame_range=True, export_force_sampling=True, export_frame_step=1,
    export_optimize_animation_size=False, export_anim_slide_to_zero=False, export_def_bones=False,
    export_rest_position_armature=True, export_reset_pose_bones=True, export_anim_single_armature=True,
    export_leaf_bone=False, export_skins=True, export_morph=False, export_materials='NONE',
    export_cameras=False, export_lights=False, export_extras=False,
    # only the active scene: else every scene's selected objects are written, each scene a
    # glTF scene (a user's selection in another scene ended up in the results)
    use_active_scene=True,
)
FBX_OPTIONS = dict(
    object_types={'ARMATURE', 'MESH'}, global_scale=1.0, apply_unit_scale=True,
    apply_scale_options='FBX_SCALE_ALL', axis_forward='-Z', axis_up='Y', bake_space_transform=False,
    use_mesh_modifiers=True, add_leaf_bones=False, primary_bone_axis='Y', secondary_bone_axis='X',
    use_armature_deform_only=False, armature_nodetype='NULL', bake_anim=True, bake_anim_use_all_bones=True,
    bake_anim_use_nla_strips=False, bake_anim_use_all_actions=False, bake_anim_force_startend_keying=True,
    bake_anim_step=1.0, bake_anim_simplify_factor=0.0, use_custom_props=False, path_mode='AUTO',
)
BVH_OPTIONS = dict(global_scale=1.0, rotate_mode='NATIVE', root_transform_only=False)


# --------------------------------------------------------------------------- joint positions


def joint_positions(armature_obj, frames, bones=None, which="head", scene=None):
    """(F, B, 3) world positions of bone heads (or tails, `which='tail'`) at each frame.

    Read by ``scene.frame_set(f)`` then ``matrix_world @ pose.bones[b].head``.  `bones`
    defaults to every bone in armature order.  The current frame is restored.
    Returns ``(positions, bone_names)``.
    """
    scene = scene if scene is not None else bpy.context.scene
    names = list(bones) if bones is not None else [b.name for b in armature_obj.data.bones]
    missing = [n for n in names if n not in armature_obj.pose.bones]
    if missing:
        raise InputError(f"armature {armature_obj.name!r} has no bones {missing}")
    frames = [int(f) for f in frames]
    out = np.empty((len(frames), len(names), 3))
    current = scene.frame_current
    try:
        for i, frame in enumerate(frames):
            scene.frame_set(frame)
            M = np.array(armature_obj.matrix_world)
            local = np.array([tuple(getattr(armature_obj.pose.bones[n], which)) for n in names])
            out[i] = local @ M[:3, :3].T + M[:3, 3]
    finally:
        scene.frame_set(current)
    return out, names


def bake_pose(armature_obj, frames, action_name=None, scene=None, target=None):
    """Bake `armature_obj`'s *visual* pose (constraints, drivers, NLA included) at `frames`
    into a plain keyframed action: quaternion rotation, location and scale per bone, written
    in bulk.  The action is assigned to `target` (default: the armature itself; a copy of
    the armature with the same bone names works too).  Returns the action.
    """
    scene = scene if scene is not None else bpy.context.scene
    frames = [int(f) for f in frames]
    bones = list(armature_obj.pose.bones)
    loc = np.empty((len(frames), len(bones), 3))
    rot = np.empty((len(frames), len(bones), 4))
    size = np.empty((len(frames), len(bones), 3))
    current = scene.frame_current
    try:
        for i, frame in enumerate(frames):
            scene.frame_set(frame)
            for j, pb in enumerate(bones):
                basis = armature_obj.convert_space(pose_bone=pb, matrix=pb.matrix, from_space='POSE',
                                                   to_space='LOCAL')
                t, q, sc = basis.decompose()
                loc[i, j], rot[i, j], size[i, j] = t, q, sc
    finally:
        scene.frame_set(current)
    target = target if target is not None else armature_obj
    channels = {}
    for j, pb in enumerate(bones):
        path = pb.path_from_id()
        q = animation.continuous_quaternions(rot[:, j])
        for k in range(4):
            channels[(f"{path}.rotation_quaternion", k, pb.name)] = q[:, k]
        for k in range(3):
            channels[(f"{path}.location", k, pb.name)] = loc[:, j, k]
            channels[(f"{path}.scale", k, pb.name)] = size[:, j, k]
        target.pose.bones[pb.name].rotation_mode = 'QUATERNION'
    action = animation.new_action(action_name or f"{armature_obj.name} Baked", owner=target)
    animation.write_channels(target, action, channels, frames)
    return action


# --------------------------------------------------------------------------- helpers


@contextmanager
def _selected(objects, active, view_layer=None):
    """Select exactly `objects` (with `active` active) for the duration; restore after."""
    view_layer = view_layer if view_layer is not None else bpy.context.view_layer
    before = [o for o in view_layer.objects if o.select_get(view_layer=view_layer)]
    before_active = view_layer.objects.active
    hidden = []
    try:
        for obj in before:
            obj.select_set(False, view_layer=view_layer)
        for obj in objects:
            if obj.hide_get(view_layer=view_layer):
                hidden.append(obj)
                obj.hide_set(False, view_layer=view_layer)
            obj.select_set(True, view_layer=view_layer)
        view_layer.objects.active = active
        yield
    finally:
        for obj in list(view_layer.objects):
            if obj.select_get(view_layer=view_layer) and obj not in before:
                obj.select_set(False, view_layer=view_layer)
        for obj in before:
            if obj.name in view_layer.objects:
                obj.select_set(True, view_layer=view_layer)
        for obj in hidden:
            obj.hide_set(True, view_layer=view_layer)
        view_layer.objects.active = before_active


@contextmanager
def _scene_range(scene, start, end):
    """Temporarily set the scene's frame range (exporters read it)."""
    old = scene.frame_start, scene.frame_end, scene.frame_current
    try:
        scene.frame_start, scene.frame_end = start, end
        yield
    finally:
        scene.frame_start, scene.frame_end = old[0], old[1]
        scene.frame_set(old[2])


def _check_armature(armature_obj):
    if armature_obj is None or armature_obj.type != 'ARMATURE':
        raise InputError(f"export: {getattr(armature_obj, 'name', None)!r} is not an armature object")
    if not len(armature_obj.data.bones):
        raise InputError(f"export: armature {armature_obj.name!r} has no bones")


def _export_range(armature_obj, frame_range):
    if frame_range is not None:
        return int(frame_range[0]), int(frame_range[1])
    anim = armature_obj.animation_data
    if anim is None or anim.action is None:
        raise InputError(f"export: armature {armature_obj.name!r} has no action; give frame_range")
    return animation.frame_range(anim.action, armature_obj)


def supported_options(op, options):
    """`options` restricted to the properties operator `op` has in this Blender version
    (exporter options come and go between 4.2 and 5.0; our defaults must not break)."""
    known = set(op.get_rna_type().properties.keys())
    return {k: v for k, v in options.items() if k in known}


def _run(op, filepath, **options):
    """Run an exporter operator; a failure becomes an InputError naming the file."""
    Path(filepath).parent.mkdir(parents=True, exist_ok=True)
    try:
        result = op(filepath=str(filepath), **options)
    except RuntimeError as err:
        raise InputError(f"export to {filepath} failed: {err}", path=str(filepath)) from err
    if 'FINISHED' not in result:
        raise InputError(f"export to {filepath} failed ({result})", path=str(filepath))
    return Path(filepath)


@contextmanager
def _posed(armature_obj):
    """Make sure the armature shows its pose (not its rest position) while exporting."""
    data = armature_obj.data
    old = data.pose_position
    data.pose_position = 'POSE'
    try:
        yield
    finally:
        data.pose_position = old


def _object_mode():
    """Leave edit/pose/... mode: exporters and the BVH copy need object mode."""
    if bpy.context.mode != 'OBJECT' and bpy.context.view_layer.objects.active is not None:
        bpy.ops.object.mode_set(mode='OBJECT')


@contextmanager
def _exporting(armature_obj, meshes, scene, start, end):
    """Object mode, posed armature, scene range start..end, exactly armature + meshes selected."""
    _object_mode()
    with _posed(armature_obj), _scene_range(scene, start, end):
        with _selected([armature_obj, *meshes], armature_obj):
            yield


# --------------------------------------------------------------------------- exporters


def export_gltf(filepath, armature_obj, meshes=(), frame_range=None, scene=None, **options):
    """Write `armature_obj` (+ `meshes` skinned to it) and its action to glTF (.glb binary,
    .gltf JSON + .bin); `options` override `GLTF_OPTIONS`.  Returns the path."""
    _check_armature(armature_obj)
    scene = scene if scene is not None else bpy.context.scene
    start, end = _export_range(armature_obj, frame_range)
    fmt = 'GLTF_SEPARATE' if str(filepath).lower().endswith(".gltf") else 'GLB'
    opts = dict(supported_options(bpy.ops.export_scene.gltf, GLTF_OPTIONS), export_format=fmt,
                use_selection=True, **options)
    with _exporting(armature_obj, meshes, scene, start, end):
        return _run(bpy.ops.export_scene.gltf, filepath, **opts)


def export_fbx(filepath, armature_obj, meshes=(), frame_range=None, scene=None, **options):
    """Write `armature_obj` (+ `meshes`) and its baked action to FBX; `options` override
    `FBX_OPTIONS`.  Returns the path."""
    _check_armature(armature_obj)
    scene = scene if scene is not None else bpy.context.scene
    start, end = _export_range(armature_obj, frame_range)
    opts = dict(supported_options(bpy.ops.export_scene.fbx, FBX_OPTIONS), use_selection=True, **options)
    with _exporting(armature_obj, meshes, scene, start, end):
        return _run(bpy.ops.export_scene.fbx, filepath, **opts)


def _world_copy(armature_obj, scene, start, end):
    """A temporary copy of `armature_obj` whose rest pose is in Y-up world coordinates
    (the object's world matrix and Z_UP_TO_Y_UP applied to its bones), animated by the
    original's visual pose baked at start..end (`bake_pose`; constraints and drivers of the
    copy are removed, so world-space constraint targets cannot disturb it).
    Returns (copy, baked action)."""
    _object_mode()
    W = Z_UP_TO_Y_UP @ armature_obj.matrix_world
    scale = W.to_scale()
    if max(scale) - min(scale) > 1e-6 * max(scale):
        raise InputError(f"BVH export: armature {armature_obj.name!r} has a non-uniform scale {tuple(scale)}")
    data = armature_obj.data.copy()
    copy = armature_obj.copy()
    copy.data = data
    copy.animation_data_clear()
    data.animation_data_clear()
    for owner in (copy, *copy.pose.bones):
        for con in list(owner.constraints):
            owner.constraints.remove(con)
    copy.matrix_world = Matrix.Identity(4)
    scene.collection.objects.link(copy)
    view_layer = bpy.context.view_layer
    with _selected([copy], copy, view_layer):
        bpy.ops.object.mode_set(mode='EDIT')
        try:
            # Disconnect first: moving a connected parent's tail would move the child's
            # head again.  Heads/tails still coincide afterwards, so reconnecting is exact.
            connected = [b.name for b in data.edit_bones if b.use_connect]
            for bone in data.edit_bones:
                bone.use_connect = False
            # EditBone.transform(roll=True) only approximates the roll; set full matrices.
            rot = W.to_3x3().normalized().to_4x4()
            for bone in data.edit_bones:
                length = bone.length * scale[0]
                matrix = rot @ bone.matrix
                matrix.translation = W @ bone.head
                bone.matrix = matrix
                bone.length = length
            for name in connected:
                data.edit_bones[name].use_connect = True
        finally:
            bpy.ops.object.mode_set(mode='OBJECT')
    # The pose relative to the rest pose is unchanged by a rigid change of the rest pose;
    # bone-local translations scale with it.
    action = bake_pose(armature_obj, range(start, end + 1), f"{armature_obj.name} BVH", scene, target=copy)
    if abs(scale[0] - 1.0) > 1e-9:
        for fc in animation.fcurves_of(action, copy):
            if fc.data_path.endswith(".location"):
                frames, values = animation.read_fcurve(fc)
                animation.write_fcurve(fc, frames, values * scale[0])
    return copy, action


def export_bvh(filepath, armature_obj, frame_range=None, scene=None, **options):
    """Write `armature_obj`'s animation to BVH, Y-up, in world coordinates (see the module
    docstring); `options` override `BVH_OPTIONS`.  Returns the path."""
    _check_armature(armature_obj)
    scene = scene if scene is not None else bpy.context.scene
    start, end = _export_range(armature_obj, frame_range)
    roots = [b for b in armature_obj.data.bones if b.parent is None]
    if len(roots) != 1:
        raise InputError(f"BVH export: armature {armature_obj.name!r} needs exactly one root bone, "
                         f"has {[b.name for b in roots]}")
    copy, baked = _world_copy(armature_obj, scene, start, end)
    try:
        opts = dict(supported_options(bpy.ops.export_anim.bvh, BVH_OPTIONS), frame_start=start, frame_end=end,
                    **options)
        with _exporting(copy, (), scene, start, end):
            return _run(bpy.ops.export_anim.bvh, filepath, **opts)
    finally:
        data = copy.data
        bpy.data.objects.remove(copy, do_unlink=True)
        bpy.data.armatures.remove(data)
        bpy.data.actions.remove(baked)


def export_animation(filepath, armature_obj, meshes=(), frame_range=None, scene=None, **options):
    """Export by file extension: .glb/.gltf (glTF), .fbx, .bvh (armature only)."""
    fmt = FORMATS.get(Path(filepath).suffix.lower())
    if fmt is None:
        raise InputError(f"export: unknown format {Path(filepath).suffix!r} (use .glb, .gltf, .fbx or .bvh)",
                         path=str(filepath))
    if fmt == "GLTF":
        return export_gltf(filepath, armature_obj, meshes, frame_range, scene, **options)
    if fmt == "FBX":
        return export_fbx(filepath, armature_obj, meshes, frame_range, scene, **options)
    return export_bvh(filepath, armature_obj, frame_range, scene, **options)


# --------------------------------------------------------------------------- re-import

#: Importer options that invert the export options above (used by `import_armature`).
GLTF_IMPORT_OPTIONS = dict(bone_heuristic='BLENDER', disable_bone_shape=True, guess_original_bind_pose=True)
#: FBX: keys at the exported frames (``anim_offset=0``), bone axes as exported; keep childless
#: bones (the importer's leaf heuristic would drop a real end bone such as a forearm; leaf
#: bones are not exported by default, see FBX_OPTIONS).
FBX_IMPORT_OPTIONS = dict(use_anim=True, anim_offset=0.0, ignore_leaf_bones=False,
                          automatic_bone_orientation=False, primary_bone_axis='Y', secondary_bone_axis='X',
                          global_scale=1.0,
                          use_manual_orientation=False, use_custom_props=False)
#: BVH: Y-up file, frame i of the file at frame_start + i, no fps scaling.
BVH_IMPORT_OPTIONS = dict(target='ARMATURE', global_scale=1.0, use_fps_scale=False, rotate_mode='NATIVE',
                          axis_forward='-Z', axis_up='Y', update_scene_fps=False, update_scene_duration=False)


def import_armature(filepath, frame_start=1, **options):
    """Import `filepath` (.glb/.gltf/.fbx/.bvh) with Blender's importer into the current
    scene, with options inverting this module's export options; returns the new armature
    objects.  BVH files carry no frame numbers: their first frame goes to `frame_start`."""
    fmt = FORMATS.get(Path(filepath).suffix.lower())
    if fmt is None:
        raise InputError(f"import: unknown format {Path(filepath).suffix!r}", path=str(filepath))
    before = set(bpy.data.objects)
    if fmt == "GLTF":
        op, opts = bpy.ops.import_scene.gltf, dict(GLTF_IMPORT_OPTIONS)
    elif fmt == "FBX":
        op, opts = bpy.ops.import_scene.fbx, dict(FBX_IMPORT_OPTIONS)
    else:
        op, opts = bpy.ops.import_anim.bvh, dict(BVH_IMPORT_OPTIONS, frame_start=int(frame_start))
    opts = supported_options(op, opts)
    opts.update(options)
    try:
        result = op(filepath=str(filepath), **opts)
    except RuntimeError as err:
        raise InputError(f"import of {filepath} failed: {err}", path=str(filepath)) from err
    if 'FINISHED' not in result:
        raise InputError(f"import of {filepath} failed ({result})", path=str(filepath))
    return [o for o in bpy.data.objects if o not in before and o.type == 'ARMATURE']


def match_bones(names, armature_obj, leaf_suffixes=("_end", "_leaf")):
    """{original name: bone name in `armature_obj`} for the bones of `names` found there.

    Exact names first; exporters that rename (FBX/glTF may replace characters such as ``.``
    or spaces) are matched by a normalised name.  Bones the exporters add at chain ends
    (``<name>_end`` FBX leaf bones) are never matched to an original bone."""
    def norm(name):
        return "".join(ch for ch in name.lower() if ch.isalnum())

    bones = [b.name for b in armature_obj.data.bones if not b.name.endswith(leaf_suffixes)]
    by_norm = {norm(b): b for b in bones}
    out = {}
    for name in names:
        if name in armature_obj.data.bones:
            out[name] = name
        elif norm(name) in by_norm:
            out[name] = by_norm[norm(name)]
    return out
