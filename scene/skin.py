"""The skin mesh of the add-on's armature (bpy): solver.skin's polygonised isosurface at the
armature's rest pose as a mesh object with UVs, one vertex group per bone and an Armature
modifier, so it follows the tracked animation.

* The mesh's vertices are in armature space; the object is parented to the armature with
  identity offsets (so it sits on the armature wherever the user moved it), in the add-on's
  "skin" collection (``Mocap Skin``); re-building replaces it.
* ``resolution`` (m) is the marching-cubes grid step (default 1 cm).  A mesh with more than
  ``max_faces`` triangles is reduced with Blender's Decimate (collapse) modifier, applied,
  and the result re-projected onto the skin and relaxed before weights and UVs.  0 = no
  decimation: the grid step is chosen so marching cubes alone gives <= ``max_faces``.
  Measured surface (chord) error at the rest pose, SIMPLE model: 20000 faces, 1 cm grid
  decimated RMS 0.25 mm / max 2.1 mm vs marching cubes at 17.8 mm RMS 0.40 / max 4.1 mm;
  5000 faces: 0.81 / 3.8 mm vs 1.63 / 23.5 mm — so decimation is the default.
* Bind pose (``bind="MOTION"``): the skin is modelled at the per-DoF median pose of the
  armature's stored tracked states (scene.build.store_states) — pulled towards the rest
  while limbs that are not skeleton neighbours touch in it (solver.skin.new_contacts, e.g.
  the ankles of a median walk) — with weights from the field there, and carried back to
  the rest pose by inverse linear blend skinning; skinning is then exact at that pose and
  the error over the motion smaller than when modelled in the T-pose (whose skin is then
  ~1 cm RMS off the T-pose isosurface).  ``bind="REST"`` (or no stored states): the rest pose.
* Fit to the motion (``fit=True``, with ``bind="MOTION"``): solver.skin.fit_to_poses refines
  the weights (same <= 4 bones per vertex) and rest positions so that skinning to
  ``FIT_FRAMES`` evenly spread tracked states (+ the bind pose) lands on each state's
  isosurface (8 robust iterations, rest positions moved <= 5 cm).  Held-out frames, SIMPLE
  model, RMS skin-to-isosurface: walk 8.2-9.7 mm bound only -> 2.4-4.2 mm fitted; CMU motion
  7.1-12.5 -> 2.2-8.8 mm (mesh roughness +12 %).  A really tracked tiny sequence with
  extreme poses (tests/blender/test_skin_workflow.py): 4.9-11.1 mm.
* Vertex groups: the bones' names (articulations), at most 4 influences per vertex,
  normalised; UV map "UVMap" (per-part cylindrical atlas); smooth shading.
"""

import bpy
import numpy as np
from mathutils import Matrix

from ..errors import InputError
from . import collection

SKIN_NAME = "Mocap Skin"
KIND = "skin"
RESOLUTION = 0.01           # m, marching-cubes grid step before decimation
#: The skin is modelled at this fraction of the tracked motion's median pose (see README).
BIND_FRACTION = 1.0
#: Tracked frames (evenly spread) the weights and rest positions are fitted to.
FIT_FRAMES = 16


def _rest(arm):
    from . import build

    model, body_state = build.armature_model(arm)
    return model, build.rest_state(model, body_state)


def _decimate(V, F, max_faces, scene):
    """(V, F) reduced to <= max_faces triangles by Blender's Decimate modifier (collapse)."""
    mesh = bpy.data.meshes.new("MocapSkinDecimate")
    mesh.from_pydata(V.tolist(), [], F.tolist())
    obj = bpy.data.objects.new("MocapSkinDecimate", mesh)
    scene.collection.objects.link(obj)
    try:
        mod = obj.modifiers.new("Decimate", 'DECIMATE')
        mod.decimate_type = 'COLLAPSE'
        mod.use_collapse_triangulate = True
        mod.ratio = max(1e-3, 0.995 * max_faces / len(F))
        dg = bpy.context.evaluated_depsgraph_get()
        ev = obj.evaluated_get(dg)
        out = bpy.data.meshes.new_from_object(ev)
        try:
            out.calc_loop_triangles()
            co = np.empty(3 * len(out.vertices))
            out.vertices.foreach_get("co", co)
            tri = np.empty(3 * len(out.loop_triangles), np.int64)
            out.loop_triangles.foreach_get("vertices", tri)
        finally:
            bpy.data.meshes.remove(out)
    finally:
        bpy.data.objects.remove(obj, do_unlink=True)
        bpy.data.meshes.remove(mesh)
    return co.reshape(-1, 3), tri.reshape(-1, 3)


def tracked_states(arm, model):
    """The armature's stored tracked states (scene.build.store_states) of `model`, or None."""
    from . import build

    stored = build.stored_states(arm)
    if stored is None:
        return None
    level, _frames, S, _status = stored
    if level != arm.get("mocap_level") or S.shape[1] != len(arm["mocap_body_state"]) or not len(S):
        return None
    return S


def compute_skin(arm, resolution=RESOLUTION, max_faces=20000, smooth_iterations=6, scene=None, bind="MOTION",
                 bind_fraction=BIND_FRACTION, fit=True, fit_frames=FIT_FRAMES):
    """solver.skin.Skin of the armature's body at its rest pose (see the module docstring)."""
    out, model, rest, x_bind, states = _bound(arm, resolution, max_faces, smooth_iterations, scene, bind,
                                              bind_fraction)
    if fit and states is not None and bind == "MOTION":
        from ..solver import skin as sk

        poses = [x_bind] + [states[i] for i in sk.fit_frames(len(states), fit_frames)]
        out, _info = sk.fit_to_poses(model, rest, out, poses)
    return out


def _bound(arm, resolution, max_faces, smooth_iterations, scene, bind, bind_fraction):
    from ..solver import skin as sk
    from ..solver.state import StateLayout

    if max_faces < 100:
        raise InputError(f"max_faces must be at least 100 (got {max_faces})")
    if resolution < 0:
        raise InputError(f"resolution must be >= 0 m (got {resolution})")
    scene = scene if scene is not None else bpy.context.scene
    model, rest = _rest(arm)
    states = tracked_states(arm, model) if bind == "MOTION" else None
    x_bind = sk.bind_pose(model, rest, states, bind_fraction)
    if not resolution:
        out = sk.bound_skin(model, rest, x_bind, None, max_faces, smooth_iterations)
        out.info["decimated"] = False
        return out, model, rest, x_bind, states
    if resolution < 0.002:
        raise InputError(f"resolution {resolution} m is too fine (>= 0.002 m)")
    layout = StateLayout(model)
    V, F = sk.polygonise(model, x_bind, float(resolution), layout)
    decimated = len(F) > max_faces
    if decimated:
        V, F = _decimate(V, F, max_faces, scene)
    out = sk.finish(model, x_bind, V, F, float(resolution), smooth_iterations=smooth_iterations,
                    layout=layout)
    out = sk.to_rest(model, rest, x_bind, out)
    out.info["decimated"] = decimated
    return out, model, rest, x_bind, states


def skin_to_mesh(skin, name=SKIN_NAME):
    """A mesh data-block from a solver.skin.Skin (geometry, UVs, smooth shading)."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(skin.vertices.tolist(), [], skin.faces.tolist())
    uv = mesh.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", np.ascontiguousarray(skin.uv, np.float32).ravel())
    mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), bool))
    mesh.update()
    return mesh


def add_vertex_groups(obj, skin):
    """One vertex group per bone (all bones, so empty groups exist for bones without skin)."""
    groups = [obj.vertex_groups.new(name=n) for n in skin.bone_names]
    idx, w = skin.weight_index, skin.weight_value
    for k in range(idx.shape[1]):
        for j, group in enumerate(groups):
            rows = np.flatnonzero(idx[:, k] == j)
            if not rows.size:
                continue
            # vertex_groups.add takes one weight per call: group equal (rounded) weights
            vals = np.round(w[rows, k], 6)
            order = np.argsort(vals, kind="stable")
            rows, vals = rows[order], vals[order]
            cuts = np.flatnonzero(np.diff(vals)) + 1
            for part_rows, part_vals in zip(np.split(rows, cuts), np.split(vals, cuts), strict=True):
                group.add(part_rows.tolist(), float(part_vals[0]), 'REPLACE')


def build_skin(arm, *, resolution=RESOLUTION, max_faces=20000, smooth_iterations=6, scene=None,
               name=SKIN_NAME, bind="MOTION", bind_fraction=BIND_FRACTION, fit=True, fit_frames=FIT_FRAMES):
    """The skinned mesh object of the add-on's armature `arm` (replaces the previous one).
    Returns the object; ``obj["mocap_skin_info"]`` has faces, vertices, step and rest RMS."""
    if arm is None or arm.type != 'ARMATURE':
        raise InputError("no armature: create the body (mocap.create_body) first")
    scene = scene if scene is not None else bpy.context.scene
    skin = compute_skin(arm, resolution, max_faces, smooth_iterations, scene, bind, bind_fraction, fit,
                        fit_frames)
    missing = [n for n in skin.bone_names if n not in arm.data.bones]
    if missing:
        raise InputError(f"armature {arm.name!r} lacks bones {missing}: create the body again")
    mesh = skin_to_mesh(skin, name)
    obj = collection.replace_object(name, mesh, KIND, scene)
    add_vertex_groups(obj, skin)
    # vertices are in armature space: the object sits on the armature (identity offsets)
    obj.parent = arm
    obj.matrix_parent_inverse = Matrix.Identity(4)
    obj.matrix_basis = Matrix.Identity(4)
    mod = obj.modifiers.new("Armature", 'ARMATURE')
    mod.object = arm
    mod.use_vertex_groups = True
    mod.use_bone_envelopes = False
    obj["metaball_mocap_skin"] = True
    obj["mocap_skin_info"] = {k: (float(v) if not isinstance(v, bool) else int(v)) for k, v in
                              dict(skin.info, step=skin.step).items() if np.isscalar(v)}
    return obj


def skin_of(scene=None):
    """The add-on's skin object in `scene`, or None."""
    for obj in collection.objects_of(KIND, scene):
        if obj.type == 'MESH' and obj.get("metaball_mocap_skin"):
            return obj
    return None


def evaluated_vertices(obj, depsgraph=None):
    """World coordinates [V, 3] of `obj`'s evaluated (deformed) mesh."""
    dg = depsgraph if depsgraph is not None else bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    mesh = ev.to_mesh()
    try:
        co = np.empty(3 * len(mesh.vertices))
        mesh.vertices.foreach_get("co", co)
    finally:
        ev.to_mesh_clear()
    M = np.array(ev.matrix_world)
    return co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
