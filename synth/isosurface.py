"""The body's exact skin f = 0.5 (Eq. 7) as a triangle mesh: the field evaluated on a
regular grid over the body (numba, each primitive only where exp(-2 d) > 1e-6), then
marching cubes (PyMCubes).  Per vertex: the body part and bone of the dominant primitive,
and the vertex's rest-pose position in that bone (texture coordinates that follow the body).
"""


import numpy as np

from ..solver import skin
from ..solver.field import THRESHOLD, field
from ..solver.kinematics import frames
from ..solver.state import StateLayout


def field_grid(model, x, step=0.01, layout=None):
    """(volume [nx, ny, nz], origin (3,), frames) of f over the body's box (solver/skin.py)."""
    layout = layout or StateLayout(model)
    fr = frames(model, layout.check(x), layout)
    vol, lo = skin.field_grid(fr, step)
    return vol, lo, fr


def dominant_primitive(fr, V, chunk=20000):
    """Index of the primitive with the largest exp(-2 d_i) at each point V [n, 3]."""
    out = np.empty(len(V), np.int64)
    for s in range(0, len(V), chunk):
        d = V[s:s + chunk, None, :] - fr.prim_c[None]                  # [n, P, 3]
        y = np.einsum("npk,pkj->npj", d, fr.prim_R) / fr.prim_l[None]
        out[s:s + chunk] = np.argmin(np.sum(y * y, axis=2), axis=1)
    return out


def refine(model, x, V, iterations=2, h=1e-4):
    """Newton steps moving points V onto the exact level f = 0.5 along the field gradient."""
    for _ in range(iterations):
        P = np.concatenate([V, V + [h, 0, 0], V + [0, h, 0], V + [0, 0, h]])
        f = field(model, x, P).reshape(4, -1)
        g = (f[1:] - f[0]).T / h
        g2 = np.maximum(np.sum(g * g, axis=1), 1e-12)
        step = ((f[0] - THRESHOLD) / g2)[:, None] * g
        n = np.linalg.norm(step, axis=1, keepdims=True)
        V = V - step * np.minimum(1.0, 0.005 / np.maximum(n, 1e-12))   # at most 5 mm per step
    return V


def skin_mesh(model, x, step=0.01, layout=None, rest_state=None):
    """The skin f = 0.5 at state `x` as (vertices [V, 3] world m, faces [F, 3] int, part [V] int,
    rest [V, 3]): rest = the vertex carried rigidly by its dominant primitive's bone back to
    `rest_state` (default: the rest pose of the same body), for textures that follow the body."""
    import mcubes

    layout = layout or StateLayout(model)
    vol, origin, fr = field_grid(model, x, step, layout)
    V, F = mcubes.marching_cubes(vol, THRESHOLD)
    V = origin + V * step
    V = refine(model, x, V)
    F = np.asarray(F, np.int64)
    # marching cubes winds faces for increasing values outward; our field decreases outward
    F = F[:, ::-1].copy()
    prim = dominant_primitive(fr, V)
    part = model.arrays.prim_part[prim]
    if rest_state is None:
        rest_state = np.array(x, float)
        rest_state[:layout.n_pose] = 0.0
    fr0 = frames(model, rest_state, layout)
    bone = model.arrays.prim_bone[prim]
    local = np.einsum("nji,nj->ni", fr.R[bone], V - fr.p[bone])
    rest = fr0.p[bone] + np.einsum("nij,nj->ni", fr0.R[bone], local)
    return V, F, part, rest
