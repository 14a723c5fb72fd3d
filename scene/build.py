"""Body model <-> Blender: armature, ELLIPSOID metaballs, pose keyframes, saved results (bpy).

Conventions (documented mapping, tested by tests/blender/test_addon_build.py):

* **Frames**: sequence frame index ``i`` (0-based) is shown at scene frame ``i + FRAME_OFFSET``
  (``FRAME_OFFSET = 1``, Blender's default start frame); `scene_frame` / `sequence_index`.
* **Armature**: the object sits at the world origin with identity transform, so armature space
  is the calibration's world frame (metres, +Z up).  One bone per articulation of the model
  (same names, same parents, unconnected).  The rest pose is the model's rest state (all
  joint angles zero, root at the model's ``default_root``) with the skeleton parameters of
  the body state in use.  Bone rest matrix (armature space)::

      bone.matrix_local = J_rest @ C_b,    C_b = shortest-arc rotation taking +Y to the bone's
                                           direction expressed in its joint frame

  where ``J_rest`` is ``pose_transforms(model, rest)["joints"][b]`` (4x4, origin = the bone
  head).  The direction (bone tail) is the first child articulation's origin; for a leaf the
  named joint carried by the bone if it has an offset (the "head" named joint = tail of bone
  "head"), else the centroid of the bone's primitives, else the parent's direction.
* **Pose**: at state ``x`` the posed bone matrix is ``P_b = J_b(x) @ C_b``, so the bone-local
  basis Blender keys is ``basis_b = (B_p^-1 B_b)^-1 (P_p^-1 P_b)`` (B = rest matrices, p the
  parent; root: ``B_b^-1 P_b``).  For a non-root bone its translation is zero (the skeleton is
  the rest's), so only ``rotation_quaternion`` is keyed; the root also keys ``location``.  The
  pose bone heads then sit exactly at the model's articulation origins; named joints are bone
  heads except "head" (the tail of bone "head").
* **Inverse** (`pose_to_state`): a pose bone's basis gives the articulation's relative
  rotation ``R_ini^T Jp^T J`` which is decomposed into the articulation's single-DoF angles by
  a bounded least-squares fit (exact for 1-3 distinct axes; a rotation a joint cannot make is
  projected onto the closest one it can, within its limits); the root's translation is linear.
* **Metaballs**: one metaball object per primitive, all in the family `BODY_FAMILY`
  ("MocapBody", "MocapBody.001", ...), so they blend; each has one ELLIPSOID element at its
  origin and is parented to its bone (``parent_type='BONE'``); the object's transform carries
  the primitive's centre and axes.  Blender's field of an element is
  ``s (1 - q^2/r^2)^3`` with ``q^2 = sum_k (u_k / size_k)^2`` (u in the element's frame,
  s = stiffness, r = radius) and the surface is ``sum = threshold``; the model's is
  ``exp(-2 d)`` with ``d = sum_k (u_k / L_k)^2`` and skin 0.5 at ``d_T = ln(2)/2``.  Writing
  ``q^2 / r^2 = ALPHA d`` and matching the value (threshold) and the logarithmic slope of both
  falloffs at the lone skin gives ``ALPHA = 2 / (3 + 2 d_T)`` and
  ``threshold / stiffness = (1 - ALPHA d_T)^3``; then ``size_k r = L_k / sqrt(ALPHA)`` and a
  lone element's surface half-size is ``size_k r sqrt(ALPHA d_T) = L_k sqrt(d_T)`` =
  ``surface_radii`` exactly (``r = max_k L_k / sqrt(ALPHA)``, ``size_k = L_k / max_k L_k``).
"""

import math

import bpy
import numpy as np
from mathutils import Matrix

from ..errors import InputError
from . import animation, collection

FRAME_OFFSET = 1
ARMATURE_NAME = "Mocap Armature"
BODY_FAMILY = "MocapBody"
D_SKIN = math.log(2.0) / 2.0
ALPHA = 2.0 / (3.0 + 2.0 * D_SKIN)
THRESHOLD = 0.5
STIFFNESS = THRESHOLD / (1.0 - ALPHA * D_SKIN) ** 3
RESOLUTION = 0.02          # m, viewport tessellation of the body
RENDER_RESOLUTION = 0.01   # m
LEVELS = {"SIMPLE": "tracking", "DETAILED": "shape"}
STATUS_CODES = {"tracked": 0, "recovered": 1, "lost": 2}
MIN_BONE_LENGTH = 0.02


def scene_frame(index):
    return int(index) + FRAME_OFFSET


def sequence_index(frame):
    return int(frame) - FRAME_OFFSET


# --------------------------------------------------------------------------- model helpers


def load_model(level):
    from ..solver import body

    return body.default_body(LEVELS.get(level, level))


def rest_state(model, x):
    """`x` with the pose at the model's rest (joint angles 0, root at default_root)."""
    y = np.array(x, float, copy=True)
    y[: model.n_dof] = 0.0
    y[0:6] = model.default_root
    return y


def _bone_directions(model, rest):
    """{articulation: tail position (3,)} at the rest state (see the module docstring)."""
    from ..solver.kinematics import pose_transforms

    pt = pose_transforms(model, rest)
    joints, parents = pt["joints"], pt["parents"]
    children = {}
    for name, par in parents.items():
        if par is not None:
            children.setdefault(par, []).append(name)
    a = model.arrays
    bone_to_art = {last: name for name, _f, last in model.articulations}
    named = {}
    for i, nj in enumerate(model.named_joint_names):
        art = bone_to_art[int(a.named_bone[i])]
        pos = pt["named_joints"][nj]
        if np.linalg.norm(pos - joints[art][:3, 3]) > 1e-6:
            named.setdefault(art, pos)
    prims = {}
    for p in pt["primitives"]:
        prims.setdefault(p["joint"], []).append(p["matrix"][:3, 3])
    tails = {}
    for name, _f, _l in model.articulations:          # parents first
        head = joints[name][:3, 3]
        tail = None
        for child in children.get(name, []):
            c = joints[child][:3, 3]
            if np.linalg.norm(c - head) >= MIN_BONE_LENGTH:
                tail = c
                break
        if tail is None and name in named:
            tail = named[name]
        if tail is None and name in prims:
            c = np.mean(prims[name], axis=0)
            if np.linalg.norm(c - head) > 1e-4:
                tail = head + 2.0 * (c - head)
        if tail is None:
            par = parents[name]
            d = (tails[par] - joints[par][:3, 3]) if par is not None else np.array([0.0, 0.0, 1.0])
            tail = head + d / np.linalg.norm(d) * 0.1
        if np.linalg.norm(tail - head) < MIN_BONE_LENGTH:
            tail = head + (tail - head) / max(np.linalg.norm(tail - head), 1e-9) * MIN_BONE_LENGTH
        tails[name] = tail
    return pt, tails


def _shortest_arc(d):
    """Rotation matrix taking +Y to unit vector d."""
    y = np.array([0.0, 1.0, 0.0])
    d = d / np.linalg.norm(d)
    v = np.cross(y, d)
    c = float(np.dot(y, d))
    if c < -1.0 + 1e-9:
        return np.diag([-1.0, -1.0, 1.0])  # 180 degrees about Z
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _mat(m):
    return Matrix([list(map(float, row)) for row in m])


def _np(m):
    return np.array([list(row) for row in m], float)


# --------------------------------------------------------------------------- armature


def build_armature(model, x, *, scene=None, name=ARMATURE_NAME, level=None):
    """The armature of `model` with the skeleton of state `x` (see the module docstring);
    replaces the add-on's previous armature of that name.  Returns the object."""
    scene = scene if scene is not None else bpy.context.scene
    rest = rest_state(model, x)
    pt, tails = _bone_directions(model, rest)
    data = bpy.data.armatures.new(name)
    data.display_type = 'STICK'
    obj = collection.replace_object(name, data, "armature", scene)
    obj.matrix_world = Matrix.Identity(4)
    obj.show_in_front = True
    ctx_scene = getattr(bpy.context, "scene", None)
    view_layer = bpy.context.view_layer if ctx_scene == scene else scene.view_layers[0]
    active = view_layer.objects.active
    current = getattr(bpy.context, "object", None)
    if current is not None and current.mode != 'OBJECT':
        with bpy.context.temp_override(active_object=current, object=current):
            bpy.ops.object.mode_set(mode='OBJECT')
    hidden = obj.hide_get(view_layer=view_layer)
    obj.hide_set(False, view_layer=view_layer)
    view_layer.objects.active = obj
    override = dict(scene=scene, view_layer=view_layer, active_object=obj, object=obj, selected_objects=[obj],
                    selected_editable_objects=[obj])
    with bpy.context.temp_override(**override):
        bpy.ops.object.mode_set(mode='EDIT')
        try:
            for art, _first, _last in model.articulations:
                J = pt["joints"][art]
                head, tail = J[:3, 3], tails[art]
                eb = data.edit_bones.new(art)
                eb.head, eb.tail = tuple(head), tuple(tail)
                C = _shortest_arc(J[:3, :3].T @ (tail - head))
                M = np.eye(4)
                M[:3, :3] = J[:3, :3] @ C
                M[:3, 3] = head
                eb.matrix = _mat(M)
                par = pt["parents"][art]
                if par is not None:
                    eb.parent = data.edit_bones[par]
                    eb.use_connect = False
        finally:
            bpy.ops.object.mode_set(mode='OBJECT')
    keep = active is not None and active.name in view_layer.objects
    view_layer.objects.active = active if keep else obj
    obj.hide_set(hidden, view_layer=view_layer)
    for pb in obj.pose.bones:
        pb.rotation_mode = 'QUATERNION'
    obj["metaball_mocap_armature"] = True
    obj["mocap_level"] = level or model.level
    obj["mocap_body_state"] = [float(v) for v in x]
    return obj


def armature_model(arm):
    """(model, body state) an armature was built from."""
    if arm is None or arm.type != 'ARMATURE' or "mocap_level" not in arm:
        raise InputError("no Metaball Mocap armature: create the body first")
    model = load_model(arm["mocap_level"])
    x = np.array(arm["mocap_body_state"], float)
    return model, x


class _Mapping:
    """Rest matrices B_b, corrections C_b and parents of an armature built by build_armature."""

    def __init__(self, arm, model, body_state):
        from ..solver.kinematics import pose_transforms

        pt = pose_transforms(model, rest_state(model, body_state))
        self.names = [a for a, _f, _l in model.articulations]
        self.parents = pt["parents"]
        self.B, self.C = {}, {}
        for name in self.names:
            bone = arm.data.bones.get(name)
            if bone is None:
                raise InputError(f"armature {arm.name!r} has no bone {name!r}: create the body again")
            B = _np(bone.matrix_local)
            C = np.eye(4)
            C[:3, :3] = pt["joints"][name][:3, :3].T @ B[:3, :3]
            self.B[name], self.C[name] = B, C
        self.Cinv = {n: np.linalg.inv(c) for n, c in self.C.items()}
        self.rel_rest_inv = {}
        for name in self.names:
            par = self.parents[name]
            rel = self.B[name] if par is None else np.linalg.inv(self.B[par]) @ self.B[name]
            self.rel_rest_inv[name] = np.linalg.inv(rel)


def _quat(R):
    from mathutils import Matrix as M

    q = M([list(map(float, r)) for r in R]).to_quaternion()
    return (q.w, q.x, q.y, q.z)


def states_to_pose(arm, model, states, body_state=None):
    """Per-bone local quaternions {bone: (F, 4) wxyz} and the root's ``location`` channel
    values (F, 3) for full states of `model` (consistent with the armature's rest)."""
    from ..solver.kinematics import pose_transforms

    mp = _Mapping(arm, model, body_state if body_state is not None else np.array(arm["mocap_body_state"]))
    F = len(states)
    rots = {n: np.empty((F, 4)) for n in mp.names}
    root = mp.names[0]
    locs = np.empty((F, 3))
    for f, x in enumerate(states):
        J = pose_transforms(model, np.asarray(x, float))["joints"]
        P = {n: J[n] @ mp.C[n] for n in mp.names}
        for n in mp.names:
            par = mp.parents[n]
            rel = P[n] if par is None else np.linalg.inv(P[par]) @ P[n]
            basis = mp.rel_rest_inv[n] @ rel
            rots[n][f] = _quat(basis[:3, :3])
            if par is None:
                locs[f] = basis[:3, 3]
    return rots, locs, root


def write_states(arm, model, frames, states, *, action_name=None):
    """Key every bone's rotation and the root's location at scene `frames` for `states`."""
    rots, locs, root = states_to_pose(arm, model, states)
    action = animation.write_pose_keyframes(arm, frames, rots, locs, root_bone=root, root_space="LOCAL",
                                            action_name=action_name or f"{arm.name} Action")
    action["metaball_mocap"] = True
    return action


def set_pose(arm, model, x):
    """Set the pose bones (no keys) to state `x`."""
    rots, locs, root = states_to_pose(arm, model, [x])
    for name, q in rots.items():
        pb = arm.pose.bones[name]
        pb.rotation_mode = 'QUATERNION'
        pb.rotation_quaternion = tuple(q[0])
        pb.location = tuple(locs[0]) if name == root else (0.0, 0.0, 0.0)
        pb.scale = (1.0, 1.0, 1.0)


def _local_chain(model, first, last, theta, skel):
    """The articulation's local transform (R, p) from its DoF values (its D_ini included)."""
    from ..solver.kinematics import _axis_rotation

    a = model.arrays
    R = a.dof_rot_ini[first].copy()
    p = a.dof_offset[first].copy()
    if a.dof_skel[first] >= 0:
        p = p + skel[a.dof_skel[first]] * a.dof_dir[first]
    Rz = np.empty((3, 3))
    for k in range(first, last + 1):
        ax = int(a.dof_axis[k])
        if a.dof_kind[k] == 0:
            _axis_rotation(ax, float(theta[k - first]), Rz)
            R = R @ Rz
        else:
            p = p + R[:, ax] * theta[k - first]
    return R, p


def pose_to_state(arm, model, x_previous):
    """The full state of the armature's current pose bones (the inverse of `set_pose`): the
    non-pose entries and the starting angles come from `x_previous`."""
    from scipy.optimize import least_squares

    from ..solver.kinematics import pose_transforms

    x = np.array(x_previous, float, copy=True)
    body_state = np.array(arm["mocap_body_state"], float)
    mp = _Mapping(arm, model, body_state)
    from ..solver.state import StateLayout

    layout = StateLayout(model)
    skel = x[layout.slices["skeleton"]]
    a = model.arrays
    # armature-space bone matrices from the basis values (parents first)
    P = {}
    for name in mp.names:
        pb = arm.pose.bones[name]
        basis = _np(pb.matrix_basis)
        par = mp.parents[name]
        rel = np.linalg.inv(mp.rel_rest_inv[name]) @ basis
        P[name] = rel if par is None else P[par] @ rel
    J = {n: P[n] @ mp.Cinv[n] for n in mp.names}
    for name, first, last in model.articulations:
        par = mp.parents[name]
        rel = J[name] if par is None else np.linalg.inv(J[par]) @ J[name]
        kinds = a.dof_kind[first:last + 1]
        theta = x[first:last + 1].copy()
        trans = np.flatnonzero(kinds == 1)
        if trans.size:  # translations precede the rotations (the root): linear
            R0, p0 = _local_chain(model, first, first + trans[-1], np.zeros(trans.size), skel)
            for k in trans:
                theta[k] = float(R0[:, int(a.dof_axis[first + k])] @ (rel[:3, 3] - p0))
        rot = np.flatnonzero(kinds == 0)
        if rot.size:
            target = rel[:3, :3]
            lo, hi = model.dof_lower[first:last + 1][rot], model.dof_upper[first:last + 1][rot]

            def residual(t, rot=rot, theta=theta, first=first, last=last, target=target):
                th = theta.copy()
                th[rot] = t
                R, _p = _local_chain(model, first, last, th, skel)
                return (R - target).ravel()

            t0 = np.clip(theta[rot], lo + 1e-9, hi - 1e-9)
            sol = least_squares(residual, t0, bounds=(lo, hi), xtol=1e-12, ftol=1e-12, gtol=1e-12)
            theta[rot] = sol.x
        x[first:last + 1] = theta
    # sanity: named joints follow from the fitted state (kept for callers that compare)
    pose_transforms(model, x)
    return x


# --------------------------------------------------------------------------- metaballs


def metaball_sizes(surface_radii):
    """(radius, (size_x, size_y, size_z)) of an ELLIPSOID element whose lone surface has
    half-sizes `surface_radii` (with STIFFNESS and THRESHOLD; see the module docstring)."""
    L = np.asarray(surface_radii, float) / math.sqrt(D_SKIN)
    reach = L / math.sqrt(ALPHA)
    r = float(reach.max())
    return r, tuple(float(v) for v in reach / r)


def lone_surface_radii(radius, sizes, stiffness=STIFFNESS, threshold=THRESHOLD):
    """Half-sizes of a lone Blender ELLIPSOID element's surface (the inverse relation)."""
    q = math.sqrt(max(0.0, 1.0 - (threshold / stiffness) ** (1.0 / 3.0)))
    return tuple(radius * s * q for s in sizes)


def new_metaball_object(name, surface_radii, matrix, *, scene=None, kind="body",
                        resolution=RESOLUTION, render_resolution=RENDER_RESOLUTION):
    """A metaball object with one ELLIPSOID element sized to `surface_radii`, at `matrix`."""
    mb = bpy.data.metaballs.new(name)
    mb.threshold = THRESHOLD
    mb.resolution = resolution
    mb.render_resolution = render_resolution
    mb.update_method = 'FAST'
    el = mb.elements.new(type='ELLIPSOID')
    radius, sizes = metaball_sizes(surface_radii)
    el.co = (0.0, 0.0, 0.0)
    el.radius = radius
    el.size_x, el.size_y, el.size_z = sizes
    el.stiffness = STIFFNESS
    obj = collection.new_object(name, mb, kind, scene)
    obj.matrix_world = _mat(matrix)
    return obj


def build_body(arm, model, x, *, scene=None, family=BODY_FAMILY):
    """One metaball per primitive of `model` at state `x`'s sizes, parented to the bones of
    `arm` (built with the same skeleton); replaces the previous body.  Returns the objects."""
    from ..solver.kinematics import pose_transforms

    scene = scene if scene is not None else bpy.context.scene
    collection.clear_kind("body", scene)
    rest = rest_state(model, x)
    pt = pose_transforms(model, rest)
    objs = []
    for i, prim in enumerate(pt["primitives"]):
        name = family if i == 0 else f"{family}.{i:03d}"
        bone = arm.data.bones[prim["joint"]]
        tail_frame = _np(bone.matrix_local) @ np.array(
            [[1, 0, 0, 0], [0, 1, 0, bone.length], [0, 0, 1, 0], [0, 0, 0, 1]], float)
        obj = new_metaball_object(name, prim["surface_radii"], np.eye(4), scene=scene)
        obj.parent = arm
        obj.parent_type = 'BONE'
        obj.parent_bone = prim["joint"]
        obj.matrix_parent_inverse = Matrix.Identity(4)
        obj.matrix_basis = _mat(np.linalg.inv(tail_frame) @ prim["matrix"])
        obj["mocap_primitive"] = prim["name"]
        obj["mocap_part"] = prim["part"]
        obj.hide_select = False
        objs.append(obj)
    return objs


# --------------------------------------------------------------------------- stored states


def store_states(arm, model, seq_frames, states, tracks=None, level=None, statuses=None,
                 distances=None, ratios=None, held=None):
    """Keep the per-frame full states on the armature (ID properties) for `mocap.fit`:
    ``mocap_frames`` (sequence indices), ``mocap_states`` (flat, ``mocap_state_size`` per
    frame, of the ``mocap_states_level`` model), ``mocap_status`` (STATUS_CODES) and
    ``mocap_distance`` (m, -1 unknown), ``mocap_inlier_ratio`` (-1 unknown), ``mocap_held``
    (the DoFs no observation saw, FrameTrack.held: "," between names, ";" between frames).
    `tracks` (FrameTracks) or `statuses` / `distances` / `ratios` / `held`."""
    S = np.asarray(states, float)
    arm["mocap_states_level"] = level or model.level
    arm["mocap_state_size"] = int(S.shape[1])
    arm["mocap_frames"] = [int(i) for i in seq_frames]
    arm["mocap_states"] = S.ravel().tolist()
    if tracks is not None:
        statuses = [t.status for t in tracks]
        distances = [t.distance for t in tracks]
        ratios = [t.inlier_ratio for t in tracks]
        held = [t.held for t in tracks]
    if statuses is not None:
        arm["mocap_status"] = [STATUS_CODES.get(s, s) if isinstance(s, str) else int(s) for s in statuses]
    if distances is not None:
        arm["mocap_distance"] = [float(d) if np.isfinite(d) else -1.0 for d in distances]
    if ratios is not None:
        arm["mocap_inlier_ratio"] = [float(r) if np.isfinite(r) else -1.0 for r in ratios]
    elif "mocap_inlier_ratio" in arm:
        del arm["mocap_inlier_ratio"]
    if held is not None:
        arm["mocap_held"] = ";".join(",".join(names) for names in held)
    elif "mocap_held" in arm:
        del arm["mocap_held"]


def stored_states(arm):
    """(level, sequence frame indices, states [F, size], status codes) or None."""
    if arm is None or "mocap_states" not in arm:
        return None
    n = int(arm["mocap_state_size"])
    S = np.array(arm["mocap_states"], float).reshape(-1, n)
    status = [int(c) for c in arm["mocap_status"]] if "mocap_status" in arm else [0] * len(S)
    return arm["mocap_states_level"], [int(i) for i in arm["mocap_frames"]], S, status


def _stored_list(arm, key):
    n = len(arm["mocap_frames"]) if arm is not None and "mocap_frames" in arm else 0
    if arm is None or key not in arm or len(arm[key]) != n:
        return [-1.0] * n
    return [float(d) for d in arm[key]]


def stored_distances(arm):
    """Per stored frame: the median inlier distance (m), -1 unknown."""
    return _stored_list(arm, "mocap_distance")


def stored_ratios(arm):
    """Per stored frame: the inlier ratio, -1 unknown."""
    return _stored_list(arm, "mocap_inlier_ratio")


def stored_held(arm):
    """Per stored frame: the names of the DoFs no observation saw ([] unknown)."""
    n = len(arm["mocap_frames"]) if arm is not None and "mocap_frames" in arm else 0
    rows = str(arm["mocap_held"]).split(";") if arm is not None and "mocap_held" in arm else []
    if len(rows) != n:
        return [[] for _ in range(n)]
    return [[name for name in row.split(",") if name] for row in rows]


STATUS_NAMES = {v: k for k, v in STATUS_CODES.items()}


# --------------------------------------------------------------------------- markers


def _is_marker(name):
    word, _sep, num = name.partition(" ")
    return word in ("lost", "recovered") and num.isdigit()


def set_markers(scene, seq_frames, statuses):
    """Timeline markers "lost 12" / "recovered 12" (sequence index) for those frames; the
    add-on's previous markers of that form are removed first."""
    for m in list(scene.timeline_markers):
        if _is_marker(m.name):
            scene.timeline_markers.remove(m)
    for i, s in zip(seq_frames, statuses, strict=True):
        if s in ("lost", "recovered"):
            scene.timeline_markers.new(f"{s} {int(i)}", frame=scene_frame(i))


# --------------------------------------------------------------------------- results


def result_to_scene(result, scene=None, level=None):
    """Armature + metaballs + keyframes (+ markers) for a `pipeline.Result` in `scene`."""
    scene = scene if scene is not None else bpy.context.scene
    model = result.model
    states = [np.asarray(x, float) for x in result.states]
    arm = build_armature(model, states[0], scene=scene, level=level or model.level)
    build_body(arm, model, states[0], scene=scene)
    frames = [scene_frame(i) for i in result.frames]
    write_states(arm, model, frames, states)
    store_states(arm, model, result.frames, states, result.tracks)
    set_markers(scene, result.frames, [t.status for t in result.tracks])
    scene.frame_start, scene.frame_end = frames[0], frames[-1]
    scene.render.fps = max(1, int(round(result.fps)))
    scene.render.fps_base = scene.render.fps / result.fps if result.fps else 1.0
    scene.frame_set(frames[0])
    return arm


def _save_copy(path):
    """Save a copy of the file as `path`, replacing what is there without Blender's
    `.blend1` backup of it (results are written again as a whole, and a stray backup beside
    them is one more file for a pipeline to mistake)."""
    paths = bpy.context.preferences.filepaths
    versions = paths.save_version
    paths.save_version = 0
    try:
        bpy.ops.wm.save_as_mainfile(filepath=path, copy=True, check_existing=False)
    finally:
        paths.save_version = versions


def save_results(result, out_dir, skin=True):
    """Build the result in a fresh scene (armature, metaballs, keyframes and, with `skin`,
    the skinned mesh) and write OUT/result.blend, result.glb, result.fbx.

    Returns {name: path}.  The current file's scenes are left as they were (a new scene is
    made, saved with `bpy.ops.wm.save_as_mainfile(copy=True)`, then removed)."""
    import contextlib
    import os

    from . import export

    os.makedirs(out_dir, exist_ok=True)
    # The exporters (glTF sets `context.window.scene`) and saving read the window's scene: use
    # the context's window, else the window manager's first (blender --background --command
    # has windows in the file but none in the context); only without any window an override.
    window = getattr(bpy.context, "window", None)
    wm = bpy.context.window_manager
    outer = contextlib.nullcontext()
    if window is None and wm is not None and len(wm.windows):
        window = wm.windows[0]
        outer = bpy.context.temp_override(window=window)
    with outer:
        previous = window.scene if window is not None else bpy.context.scene
        scene = bpy.data.scenes.new("Metaball Mocap Result")
        paths = {}
        try:
            if window is not None:
                window.scene = scene
                override = contextlib.nullcontext()
            else:
                override = bpy.context.temp_override(scene=scene, view_layer=scene.view_layers[0])
            with override:
                arm = result_to_scene(result, scene)
                meshes = ()
                if skin:
                    from . import skin as scene_skin

                    # the layered model's third layer: the skin over the metaballs (§2.1)
                    meshes = (scene_skin.build_skin(arm, scene=scene),)
                for name in ("result.glb", "result.fbx"):
                    path = os.path.join(out_dir, name)
                    export.export_animation(path, arm, meshes, scene=scene)
                    paths[name] = path
                blend = os.path.join(out_dir, "result.blend")
                _save_copy(blend)
                paths["result.blend"] = blend
        finally:
            if window is not None and previous is not None:
                window.scene = previous
            collection.clear_all(scene)
            bpy.data.scenes.remove(scene)
    return paths
