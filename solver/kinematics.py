"""Forward kinematics of the skeleton (§2.2, Eq. 1-3) and world frames of primitives.

Each single DoF k has the local-to-parent transform  D_k = D_ini_k(s) * D_rot_k(theta_k)
(the paper's D = D_rotz * D_ini read as a change of frame):  D_ini = [R_ini | offset + s*dir]
(Eq. 3, s a skeleton parameter) and D_rot a rotation about (root: a translation along) one
local axis.  The world frame of a DoF is the product of its ancestors' D (Eq. 2).

Derivatives (used by residuals.py): a revolute DoF k moves everything below it with angular
velocity w_k (its world axis) about its origin p_k, so a world point X carried by the body
moves by w_k x (X - p_k); a translation DoF moves it by w_k; a skeleton parameter moves
everything below DoF k by R_parent(k) dir_k.
"""

import numpy as np
from numba import njit

from .state import StateLayout


@njit(cache=True, nogil=True)
def _axis_rotation(axis, angle, out):
    c, s = np.cos(angle), np.sin(angle)
    for i in range(3):
        for j in range(3):
            out[i, j] = 0.0
    out[axis, axis] = 1.0
    i, j = (axis + 1) % 3, (axis + 2) % 3
    out[i, i] = c
    out[i, j] = -s
    out[j, i] = s
    out[j, j] = c


@njit(cache=True, nogil=True)
def forward_kinematics(dof_parent, dof_kind, dof_axis, dof_rot_ini, dof_offset, dof_dir, dof_skel,
                       theta, skel, R, p, w, tdir):
    """Eq. 2: world rotation R[k], origin p[k], world DoF axis w[k] and world direction
    tdir[k] of the skeleton-parameter translation of every DoF k (parents first)."""
    n = dof_parent.shape[0]
    Rb = np.empty((3, 3))
    Rz = np.empty((3, 3))
    eye, zero = np.eye(3), np.zeros(3)
    t = np.empty(3)  # the offset (plus the skeleton parameter's translation), no allocation per DoF
    for k in range(n):
        par = dof_parent[k]
        # parent frame
        if par < 0:
            Rp = eye
            pp = zero
        else:
            Rp = R[par]
            pp = p[par]
        for i in range(3):
            t[i] = dof_offset[k, i]
        if dof_skel[k] >= 0:
            sk = skel[dof_skel[k]]
            for i in range(3):
                t[i] += sk * dof_dir[k, i]
        for i in range(3):
            tdir[k, i] = Rp[i, 0] * dof_dir[k, 0] + Rp[i, 1] * dof_dir[k, 1] + Rp[i, 2] * dof_dir[k, 2]
            p[k, i] = pp[i] + Rp[i, 0] * t[0] + Rp[i, 1] * t[1] + Rp[i, 2] * t[2]
            for j in range(3):
                Rb[i, j] = Rp[i, 0] * dof_rot_ini[k, 0, j] + Rp[i, 1] * dof_rot_ini[k, 1, j] \
                    + Rp[i, 2] * dof_rot_ini[k, 2, j]
        a = dof_axis[k]
        for i in range(3):
            w[k, i] = Rb[i, a]
        if dof_kind[k] == 0:  # rotation about the local axis
            _axis_rotation(a, theta[k], Rz)
            for i in range(3):
                for j in range(3):
                    R[k, i, j] = Rb[i, 0] * Rz[0, j] + Rb[i, 1] * Rz[1, j] + Rb[i, 2] * Rz[2, j]
        else:  # translation along the local axis (root)
            for i in range(3):
                p[k, i] += w[k, i] * theta[k]
                for j in range(3):
                    R[k, i, j] = Rb[i, j]


@njit(cache=True, nogil=True)
def primitive_frames(prim_bone, prim_rot, prim_c0, prim_c1, prim_skel, prim_shape, radii, shape, skel,
                     R, p, Rw, cw, lw, c1w):
    """World rotation Rw, centre cw, effective radii lw (= L * shape, Eq. 6) of every
    primitive, and the world direction c1w its centre moves per unit of its skeleton parameter."""
    n = prim_bone.shape[0]
    c = np.empty(3)  # the local centre, no allocation per primitive
    for i in range(n):
        b = prim_bone[i]
        for r in range(3):
            c[r] = prim_c0[i, r]
        if prim_skel[i] >= 0:
            sk = skel[prim_skel[i]]
            for r in range(3):
                c[r] += sk * prim_c1[i, r]
        for r in range(3):
            cw[i, r] = p[b, r] + R[b, r, 0] * c[0] + R[b, r, 1] * c[1] + R[b, r, 2] * c[2]
            c1w[i, r] = R[b, r, 0] * prim_c1[i, 0] + R[b, r, 1] * prim_c1[i, 1] + R[b, r, 2] * prim_c1[i, 2]
            for j in range(3):
                Rw[i, r, j] = R[b, r, 0] * prim_rot[i, 0, j] + R[b, r, 1] * prim_rot[i, 1, j] \
                    + R[b, r, 2] * prim_rot[i, 2, j]
            s = 1.0
            if prim_shape[i, r] >= 0:
                s = shape[prim_shape[i, r]]
            lw[i, r] = radii[i, r] * s


class Frames:
    """World frames at one state: DoF frames (R, p, w, tdir) and primitive frames
    (prim_R, prim_c, prim_l, prim_c1)."""

    __slots__ = ("R", "p", "w", "tdir", "prim_R", "prim_c", "prim_l", "prim_c1")


def empty_frames(model):
    """Frames of `model` with every array allocated (uninitialised), for the kernels to fill."""
    n, n_prim = model.n_dof, model.n_primitives
    f = Frames()
    f.R, f.p, f.w, f.tdir = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    f.prim_R, f.prim_c = np.empty((n_prim, 3, 3)), np.empty((n_prim, 3))
    f.prim_l, f.prim_c1 = np.empty((n_prim, 3)), np.empty((n_prim, 3))
    return f


def frames(model, x, layout=None):
    """Forward kinematics of the full state `x` (numba kernels, Eq. 2)."""
    a = model.arrays
    layout = layout or StateLayout(model)
    s = layout.slices
    n = model.n_dof
    f = empty_frames(model)
    skel = np.ascontiguousarray(x[s["skeleton"]])
    forward_kinematics(a.dof_parent, a.dof_kind, a.dof_axis, a.dof_rot_ini, a.dof_offset, a.dof_dir,
                       a.dof_skel,
                       np.ascontiguousarray(x[:n]), skel, f.R, f.p, f.w, f.tdir)
    primitive_frames(a.prim_bone, a.prim_rot, a.prim_c0, a.prim_c1, a.prim_skel, a.prim_shape,
                     np.ascontiguousarray(x[s["radii"]]).reshape(-1, 3), np.ascontiguousarray(x[s["shape"]]),
                     skel, f.R, f.p, f.prim_R, f.prim_c, f.prim_l, f.prim_c1)
    return f


def dof_ancestors(model):
    """below[b, k]: DoF k is b or one of its ancestors, i.e. DoF k moves the frame of DoF b
    (the chain of Eq. 2)."""
    a = model.arrays
    n = model.n_dof
    below = np.zeros((n, n), bool)
    for b in range(n):  # parents precede children
        if a.dof_parent[b] >= 0:
            below[b] = below[a.dof_parent[b]]
        below[b, b] = True
    return below


def dof_support(model):
    """support[k, p]: pose DoF k moves body part p (a primitive of p hangs below DoF k)."""
    a = model.arrays
    below = dof_ancestors(model)
    support = np.zeros((model.n_dof, model.n_parts))
    for i in range(model.n_primitives):
        support[below[a.prim_bone[i]], a.prim_part[i]] = 1.0
    return support


def named_joint_positions(model, x, layout=None, fr=None):
    """World positions [n_named, 3] of the named joints (order `model.named_joint_names`)."""
    layout = layout or StateLayout(model)
    fr = fr or frames(model, x, layout)
    a = model.arrays
    skel = x[layout.slices["skeleton"]]
    s = np.where(a.named_skel[:, None] >= 0, skel[np.maximum(a.named_skel, 0)][:, None], 0.0)
    local = a.named_c0 + s * a.named_c1
    return fr.p[a.named_bone] + np.einsum("nij,nj->ni", fr.R[a.named_bone], local)


def _matrix(R, p):
    m = np.eye(4)
    m[:3, :3] = R
    m[:3, 3] = p
    return m


def pose_transforms(model, x):
    """Everything a renderer needs at state `x` (e.g. Blender armature + ELLIPSOID metaballs).

    Returns a dict:
      "joints":     {articulation: 4x4 world matrix of its bone (frame after its last DoF)}
      "parents":    {articulation: parent articulation or None}
      "primitives": list of {"name", "joint", "part", "matrix" (4x4 world, columns = the
                    ellipsoid's axes), "radii" (effective L of Eq. 6, m),
                    "surface_radii" (half-sizes of the lone primitive's skin f = 0.5)}
      "named_joints": {name: world position (3,)}
    The skin is the level set sum_i exp(-2 d_i) = 0.5 (Eq. 7); a Blender metaball element
    with radius r and threshold t is a different falloff, so match sizes via "surface_radii".
    """
    layout = StateLayout(model)
    x = layout.check(x)
    fr = frames(model, x, layout)
    joints, parents = {}, {}
    bone_to_art = {last: name for name, _first, last in model.articulations}
    a = model.arrays
    for name, first, last in model.articulations:
        joints[name] = _matrix(fr.R[last], fr.p[last])
        par = a.dof_parent[first]
        parents[name] = bone_to_art.get(int(par)) if par >= 0 else None
    surface = np.sqrt(np.log(2.0) / 2.0)
    prims = []
    for i, pname in enumerate(model.primitive_names):
        prims.append({"name": pname, "joint": bone_to_art[int(a.prim_bone[i])],
                      "part": model.part_names[a.prim_part[i]], "matrix": _matrix(fr.prim_R[i], fr.prim_c[i]),
                      "radii": fr.prim_l[i].copy(), "surface_radii": fr.prim_l[i] * surface})
    named = dict(zip(model.named_joint_names, named_joint_positions(model, x, layout, fr), strict=True))
    return {"joints": joints, "parents": parents, "primitives": prims, "named_joints": named}
