"""The layered model's skin (§2.1) as an artist-friendly, skinned triangle mesh (numpy +
numba + PyMCubes, no bpy).

Pipeline (`rest_skin`):

1. **Polygonise** the exact isosurface f = 0.5 of Eq. 7 at the rest pose: the field sampled
   on a regular grid over the body (each primitive only where exp(-2 d) > 1e-6), marching
   cubes (PyMCubes), duplicate / degenerate triangles removed.  With ``step=None`` the grid
   step is chosen so that the mesh has at most ``max_faces`` triangles (the face count of
   marching cubes scales as area / step^2; two or three passes).
2. **Project** every vertex onto f = 0.5 by Newton steps along the analytic gradient
   (`project`): vertices then lie on the true skin to ~1e-6 m.
3. **Smooth** (`relax`): Taubin lambda/mu passes, each followed by the projection, i.e. a
   tangential relaxation that evens out the marching-cubes slivers while keeping every
   vertex on the surface.
4. **Weights** (`bone_weights`): the layered model's idea, each bone's share of the field at
   the vertex, w_b ∝ sum_{i on bone b} exp(-2 d_i(v)), the largest ``max_influences`` kept and
   normalised to sum 1.
5. **UVs** (`part_uvs`): per body part a cylindrical projection about the part's principal
   axis (rest pose), each part in its own tile of a 4 x 4 atlas; UVs are per face corner, a
   face takes the part of its dominant primitive, faces across the cylinder's seam are
   unwrapped so no face spans the whole tile.

`distance_to_skin(model, x, V)` is the distance of points to the skin at any state (Newton
projection), used to check the deformed mesh against the model's true isosurface.
"""

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .field import THRESHOLD
from .kinematics import frames
from .state import StateLayout

D_CUT = 7.0                          # exp(-2 * 7) < 1e-6: contributions beyond are dropped
D_BOX = math.log(400.0) / 2.0        # f >= 0.5 needs some d_i <= ln(2 n) / 2 (n <= 200 prims)
MAX_INFLUENCES = 4
CONTACT_DISTANCE = 3             # bones this many joints apart must not share skin (bind pose)
ATLAS = 4                            # parts in a 4 x 4 grid of UV tiles
UV_MARGIN = 0.01                     # per tile, in atlas units


@dataclass
class Skin:
    """A skinned skin mesh at the rest pose (world metres, the armature's rest)."""

    vertices: np.ndarray             # [V, 3]
    faces: np.ndarray                # [F, 3] int, counter-clockwise seen from outside
    bone_names: list                 # articulation names (= bone names of scene.build)
    weight_index: np.ndarray         # [V, k] int, index into bone_names (-1 = none)
    weight_value: np.ndarray         # [V, k] float, rows sum to 1
    uv: np.ndarray                   # [F, 3, 2] per face corner
    face_part: np.ndarray            # [F] body part index
    step: float                      # marching-cubes grid step used (m)
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- field


@njit(cache=True, nogil=True)
def _grid_field(Rw, cw, lw, origin, step, shape, d_cut, out):
    for i in range(cw.shape[0]):
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        for k in range(3):
            e = 0.0
            for j in range(3):
                e += (Rw[i, k, j] * lw[i, j]) ** 2
            e = math.sqrt(e * d_cut)
            lo[k] = max(0, int(math.floor((cw[i, k] - e - origin[k]) / step)))
            hi[k] = min(shape[k] - 1, int(math.ceil((cw[i, k] + e - origin[k]) / step)))
        for a in range(lo[0], hi[0] + 1):
            dx = origin[0] + a * step - cw[i, 0]
            for b in range(lo[1], hi[1] + 1):
                dy = origin[1] + b * step - cw[i, 1]
                for c in range(lo[2], hi[2] + 1):
                    dz = origin[2] + c * step - cw[i, 2]
                    y0 = (Rw[i, 0, 0] * dx + Rw[i, 1, 0] * dy + Rw[i, 2, 0] * dz) / lw[i, 0]
                    y1 = (Rw[i, 0, 1] * dx + Rw[i, 1, 1] * dy + Rw[i, 2, 1] * dz) / lw[i, 1]
                    y2 = (Rw[i, 0, 2] * dx + Rw[i, 1, 2] * dy + Rw[i, 2, 2] * dz) / lw[i, 2]
                    d = y0 * y0 + y1 * y1 + y2 * y2
                    if d < d_cut:
                        out[a, b, c] += math.exp(-2.0 * d)


@njit(cache=True, nogil=True)
def _field_gradient(Rw, cw, lw, X, f, g, per_prim, keep):
    """f[n], g[n, 3] = field and gradient at X[n]; per_prim[n, i] = exp(-2 d_i) when `keep`
    (per_prim [n, n_prim], else a [1, 1] dummy)."""
    y = np.empty(3)
    for n in range(X.shape[0]):
        f[n] = 0.0
        g[n, 0] = g[n, 1] = g[n, 2] = 0.0
        for i in range(cw.shape[0]):
            dx, dy, dz = X[n, 0] - cw[i, 0], X[n, 1] - cw[i, 1], X[n, 2] - cw[i, 2]
            d = 0.0
            for k in range(3):
                y[k] = (Rw[i, 0, k] * dx + Rw[i, 1, k] * dy + Rw[i, 2, k] * dz) / lw[i, k]
                d += y[k] * y[k]
            if d >= 2.0 * D_CUT:
                if keep:
                    per_prim[n, i] = 0.0
                continue
            e = math.exp(-2.0 * d)
            f[n] += e
            if keep:
                per_prim[n, i] = e
            # grad d = 2 R (y / l);  grad e = -2 e grad d
            for r in range(3):
                s = 0.0
                for k in range(3):
                    s += Rw[i, r, k] * y[k] / lw[i, k]
                g[n, r] += -4.0 * e * s


def _frames(model, x, layout=None):
    layout = layout or StateLayout(model)
    return frames(model, layout.check(x), layout)


def field_and_gradient(fr, V, per_primitive=False):
    """(f [n], grad f [n, 3]) at points V of the body in frames `fr` (and exp(-2 d_i)
    [n, n_prim] when `per_primitive`)."""
    V = np.ascontiguousarray(np.asarray(V, float).reshape(-1, 3))
    f = np.empty(len(V))
    g = np.empty((len(V), 3))
    pp = np.empty((len(V), fr.prim_c.shape[0])) if per_primitive else np.empty((1, 1))
    _field_gradient(fr.prim_R, fr.prim_c, fr.prim_l, V, f, g, pp, bool(per_primitive))
    return (f, g, pp) if per_primitive else (f, g)


def body_box(fr, margin=0.03):
    """Axis-aligned box (lo, hi) holding the whole skin."""
    e = np.sqrt(np.einsum("nkj,nj->nk", fr.prim_R ** 2, fr.prim_l ** 2) * D_BOX)
    return (fr.prim_c - e).min(axis=0) - margin, (fr.prim_c + e).max(axis=0) + margin


def field_grid(fr, step):
    """(volume [nx, ny, nz], origin (3,)) of f over the body's box, grid spacing `step`."""
    lo, hi = body_box(fr, margin=2.0 * step)
    shape = np.ceil((hi - lo) / step).astype(np.int64) + 1
    vol = np.zeros(tuple(int(s) for s in shape))
    _grid_field(fr.prim_R, fr.prim_c, fr.prim_l, lo, float(step), shape, D_CUT, vol)
    return vol, lo


# --------------------------------------------------------------------------- projection


def project(fr, V, iterations=8, max_step=0.005, tol=1e-7):
    """Newton steps along the field gradient moving points V onto f = 0.5 (each step at
    most `max_step` m).  Returns the projected points."""
    V = np.array(V, float, copy=True)
    active = np.arange(len(V))
    for _ in range(iterations):
        f, g = field_and_gradient(fr, V[active])
        g2 = np.maximum(np.sum(g * g, axis=1), 1e-12)
        step = ((f - THRESHOLD) / g2)[:, None] * g
        n = np.linalg.norm(step, axis=1)
        step *= np.minimum(1.0, max_step / np.maximum(n, 1e-12))[:, None]
        V[active] -= step
        active = active[n > tol]
        if not len(active):
            break
    return V


def distance_to_skin(model, x, V, layout=None):
    """Distance (m) of points V to the skin f = 0.5 of `model` at state `x`: the length of
    the Newton projection onto the level set (first order |f - 0.5| / |grad f| near it)."""
    fr = _frames(model, x, layout)
    P = project(fr, V, iterations=20, max_step=0.01, tol=1e-9)
    return np.linalg.norm(P - np.asarray(V, float), axis=1)


# --------------------------------------------------------------------------- mesh helpers


def clean_mesh(V, F, weld=1e-7):
    """Weld coincident vertices, drop degenerate / duplicate triangles and unused vertices."""
    V = np.asarray(V, float)
    F = np.asarray(F, np.int64)
    key = np.round(V / weld).astype(np.int64)
    _u, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    V = V[first]
    F = inverse[F]
    ok = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    F = F[ok]
    srt = np.sort(F, axis=1)
    _u, keep = np.unique(srt, axis=0, return_index=True)
    F = F[np.sort(keep)]
    used = np.zeros(len(V), bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    return V[used], remap[F]


def face_areas(V, F):
    return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


def _umbrella(V, F):
    """Uniform Laplacian (mean of the neighbours minus the vertex)."""
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    E = np.concatenate([E, E[:, ::-1]])
    E = np.unique(E, axis=0)
    acc = np.zeros_like(V)
    np.add.at(acc, E[:, 0], V[E[:, 1]])
    deg = np.bincount(E[:, 0], minlength=len(V)).astype(float)
    return acc / np.maximum(deg, 1.0)[:, None] - V


def relax(fr, V, F, iterations=6, lam=0.5, mu=-0.53):
    """Taubin lambda/mu smoothing, every pass re-projected onto f = 0.5 (tangential)."""
    V = np.array(V, float, copy=True)
    for _ in range(iterations):
        V = V + lam * _umbrella(V, F)
        V = V + mu * _umbrella(V, F)
        V = project(fr, V, iterations=4)
    return project(fr, V)


def polygonise(model, x, step, layout=None):
    """(V, F) marching-cubes mesh of the skin at state `x` (grid step `step` m), vertices
    projected onto f = 0.5, faces counter-clockwise seen from outside."""
    import mcubes

    fr = _frames(model, x, layout)
    vol, origin = field_grid(fr, step)
    V, F = mcubes.marching_cubes(vol, THRESHOLD)
    V = origin + np.asarray(V, float) * step
    # PyMCubes' triangles face down the field's gradient (toward smaller values), i.e. out of
    # the body here (tested: tests/solver/test_skin.py)
    F = np.asarray(F, np.int64)
    V, F = clean_mesh(V, F, weld=step * 1e-4)
    return project(fr, V), F


# --------------------------------------------------------------------------- weights, UVs


def bone_names(model):
    return [name for name, _f, _l in model.articulations]


def bone_weights(model, fr, V, max_influences=MAX_INFLUENCES, local=True):
    """(index [V, k], weight [V, k]): each bone's share of the field at V (w_b ∝ sum of
    exp(-2 d_i) over the bone's primitives), the k largest, normalised to sum 1; with
    `local`, only bones fewer than CONTACT_DISTANCE joints from the vertex's dominant bone."""
    names = bone_names(model)
    bone_to_art = {last: j for j, (_n, _f, last) in enumerate(model.articulations)}
    prim_art = np.array([bone_to_art[int(b)] for b in model.arrays.prim_bone])
    _f, _g, pp = field_and_gradient(fr, V, per_primitive=True)
    W = np.zeros((len(V), len(names)))
    for j in range(len(names)):
        cols = np.flatnonzero(prim_art == j)
        if cols.size:
            W[:, j] = pp[:, cols].sum(axis=1)
    if local:
        # only bones near the dominant one along the skeleton: skin where two distant limbs
        # touch (fused) must not be stretched between them when they part
        D = bone_distances(model)
        W = np.where(D[np.argmax(W, axis=1)] < CONTACT_DISTANCE, W, 0.0)
    k = min(max_influences, len(names))
    idx = np.argsort(-W, axis=1)[:, :k]
    w = np.take_along_axis(W, idx, axis=1)
    # a vertex far from every primitive (cannot happen on the skin): the dominant bone only
    tiny = w.sum(axis=1) <= 1e-300
    w[tiny] = 0.0
    w[tiny, 0] = 1.0
    w = w / w.sum(axis=1, keepdims=True)
    # drop negligible influences (< 1e-4) and renormalise
    w = np.where(w < 1e-4, 0.0, w)
    w = w / w.sum(axis=1, keepdims=True)
    idx = np.where(w > 0.0, idx, -1)
    return idx, w


def dominant_part(model, fr, P):
    _f, _g, pp = field_and_gradient(fr, P, per_primitive=True)
    return model.arrays.prim_part[np.argmax(pp, axis=1)]


def part_uvs(model, fr, V, F):
    """(uv [F, 3, 2], face part [F]): per-part cylindrical projection (see module doc)."""
    centroid = V[F].mean(axis=1)
    part = dominant_part(model, fr, centroid)
    uv = np.zeros((len(F), 3, 2))
    tile = 1.0 / ATLAS
    inner = tile - 2.0 * UV_MARGIN
    for bp in range(model.n_parts):
        sel = np.flatnonzero(part == bp)
        if not sel.size:
            continue
        P = V[F[sel]]                                   # [n, 3, 3]
        pts = P.reshape(-1, 3)
        c = pts.mean(axis=0)
        _s, _v, Vt = np.linalg.svd(pts - c, full_matrices=False)
        axis, e1 = Vt[0], Vt[1]
        e2 = np.cross(axis, e1)
        local = P - c
        h = local @ axis
        theta = np.arctan2(local @ e2, local @ e1)     # [n, 3]
        u = (theta + np.pi) / (2.0 * np.pi)
        # faces across the seam: unwrap relative to the face's first corner
        du = u - u[:, :1]
        u = np.where(du > 0.5, u - 1.0, np.where(du < -0.5, u + 1.0, u))
        u = (u + 0.5 / 16) / (1.0 + 1.0 / 8)           # room for the unwrapped overhang
        hmin, hmax = h.min(), h.max()
        v = (h - hmin) / max(hmax - hmin, 1e-9)
        col, row = bp % ATLAS, bp // ATLAS
        uv[sel, :, 0] = col * tile + UV_MARGIN + inner * np.clip(u, 0.0, 1.0)
        uv[sel, :, 1] = row * tile + UV_MARGIN + inner * v
    return uv, part


# --------------------------------------------------------------------------- the whole skin


def auto_step(model, x, max_faces, start=0.01, layout=None):
    """(step, V, F): the smallest grid step (within ~3 %) whose mesh has <= max_faces."""
    step = float(start)
    V = F = None
    for _ in range(8):
        V, F = polygonise(model, x, step, layout)
        if len(F) <= max_faces:
            if len(F) > 0.85 * max_faces:
                break
            step *= math.sqrt(len(F) / max_faces) * 1.01
            V2, F2 = polygonise(model, x, step, layout)
            if len(F2) <= max_faces:
                V, F = V2, F2
                break
            step /= math.sqrt(len(F) / max_faces) * 1.01
            V, F = polygonise(model, x, step, layout)
            break
        step *= math.sqrt(len(F) / max_faces) * 1.02
    return step, V, F


def finish(model, x, V, F, step, *, smooth_iterations=6, max_influences=MAX_INFLUENCES, layout=None):
    """`Skin` from a mesh (V, F) of the skin at state `x`: projected, relaxed, weights, UVs."""
    fr = _frames(model, x, layout)
    V, F = clean_mesh(V, F, weld=1e-9)
    V = relax(fr, V, F, smooth_iterations) if smooth_iterations else project(fr, V)
    idx, w = bone_weights(model, fr, V, max_influences)
    uv, part = part_uvs(model, fr, V, F)
    f, g = field_and_gradient(fr, V)
    err = np.abs(f - THRESHOLD) / np.maximum(np.linalg.norm(g, axis=1), 1e-12)
    info = {"faces": int(len(F)), "vertices": int(len(V)), "rest_rms_m": float(np.sqrt(np.mean(err ** 2))),
            "min_face_area_m2": float(face_areas(V, F).min()) if len(F) else 0.0}
    return Skin(vertices=V, faces=F, bone_names=bone_names(model), weight_index=idx, weight_value=w,
                uv=uv, face_part=part, step=float(step), info=info)


def rest_skin(model, x, step=None, max_faces=20000, smooth_iterations=6, max_influences=MAX_INFLUENCES):
    """The skinned skin of `model` at state `x` (pass the rest state: see scene.build):
    grid step `step` (m), or chosen for at most `max_faces` triangles when None / <= 0."""
    layout = StateLayout(model)
    if step is None or step <= 0:
        step, V, F = auto_step(model, x, max_faces, layout=layout)
    else:
        V, F = polygonise(model, x, step, layout)
    return finish(model, x, V, F, step, smooth_iterations=smooth_iterations,
                  max_influences=max_influences, layout=layout)


def skinning_matrices(model, x_rest, x_pose):
    """{bone: 4x4} world transforms taking the rest pose to `x_pose` (J(pose) J(rest)^-1)."""
    from .kinematics import pose_transforms

    J0 = pose_transforms(model, x_rest)["joints"]
    J1 = pose_transforms(model, x_pose)["joints"]
    return {n: J1[n] @ np.linalg.inv(J0[n]) for n in bone_names(model)}


def linear_blend(skin_idx, skin_w, mats, names, V):
    """Linear blend skinning of V [n, 3] with per-vertex (index, weight) and {bone: 4x4}."""
    M = np.stack([mats[n] for n in names])                       # [B, 4, 4]
    idx = np.maximum(skin_idx, 0)
    A = np.einsum("nk,nkij->nij", skin_w, M[idx])                # [n, 4, 4]
    return np.einsum("nij,nj->ni", A[:, :3, :3], V) + A[:, :3, 3], A


def bone_distances(model):
    """[B, B] number of joints between two bones along the skeleton (0 = same bone)."""
    from .kinematics import pose_transforms

    names = bone_names(model)
    parents = pose_transforms(model, np.array(StateLayout(model).default_state()))["parents"]
    index = {n: i for i, n in enumerate(names)}
    B = len(names)
    D = np.full((B, B), B, int)
    adj = [[] for _ in range(B)]
    for n, p in parents.items():
        if p is not None:
            adj[index[n]].append(index[p])
            adj[index[p]].append(index[n])
    for s in range(B):
        D[s, s] = 0
        frontier = [s]
        while frontier:
            nxt = []
            for a in frontier:
                for b in adj[a]:
                    if D[s, b] > D[s, a] + 1:
                        D[s, b] = D[s, a] + 1
                        nxt.append(b)
            frontier = nxt
    return D


def contacts(model, x, step=0.03, share=0.1, min_distance=CONTACT_DISTANCE):
    """{(bone a, bone b): number of skin points} at state `x` (coarse polygonisation) where
    two bones at least `min_distance` joints apart both have >= `share` of the field: limbs
    touching and fused (e.g. the two ankles, a hand on the thigh)."""
    layout = StateLayout(model)
    V, _F = polygonise(model, x, step, layout)
    fr = _frames(model, x, layout)
    idx, w = bone_weights(model, fr, V, local=False)
    D = bone_distances(model)
    out = {}
    k = idx.shape[1]
    for a in range(k):
        for b in range(a + 1, k):
            ia, ib = np.maximum(idx[:, a], 0), np.maximum(idx[:, b], 0)
            ok = (idx[:, a] >= 0) & (idx[:, b] >= 0) & (w[:, a] >= share) & (w[:, b] >= share)
            ok &= D[ia, ib] >= min_distance
            for p, q in zip(ia[ok], ib[ok], strict=True):
                key = (int(min(p, q)), int(max(p, q)))
                out[key] = out.get(key, 0) + 1
    return out


def new_contacts(model, x_rest, x, min_points=3):
    """Contacts of `x` (see `contacts`) that the rest pose does not have: {pair: points}."""
    base = contacts(model, x_rest)
    return {k: n for k, n in contacts(model, x).items() if n >= min_points and k not in base}


def bind_pose(model, x_rest, states=None, fraction=1.0, fractions=(1.0, 0.75, 0.5, 0.25)):
    """A bind pose for the skin: the rest state with the joint angles at `fraction` of the
    per-DoF median of the tracked `states` (the pose the skin is modelled at, so linear blend
    skinning is exact there and smallest on average over the motion), pulled further towards
    the rest (the next of `fractions`) while limbs that are not neighbours touch and fuse in
    it (`contacts`: e.g. the ankles of a median walk); `x_rest` without states or when every
    fraction has contacts."""
    x = np.array(x_rest, float, copy=True)
    if states is None or not len(states):
        return x
    S = np.asarray(states, float)
    median = np.median(S[:, 6:model.n_dof], axis=0)
    for frac in [f for f in fractions if f <= fraction] or [fraction]:
        y = x.copy()
        y[6:model.n_dof] = frac * median
        if not new_contacts(model, x_rest, y):
            return y
    return x


def bound_skin(model, x_rest, x_bind, step=None, max_faces=20000, smooth_iterations=6,
               max_influences=MAX_INFLUENCES):
    """`rest_skin` modelled at the bind pose `x_bind` (weights from the field there) and carried
    back to the rest pose `x_rest` by the inverse of linear blend skinning, so that skinning it
    to `x_bind` reproduces the isosurface at `x_bind` exactly.  Same skeleton in both states."""
    out = rest_skin(model, x_bind, step, max_faces, smooth_iterations, max_influences)
    return to_rest(model, x_rest, x_bind, out)


def to_rest(model, x_rest, x_bind, out):
    """Carry a `Skin` modelled at `x_bind` back to `x_rest` (inverse linear blend skinning)."""
    if np.allclose(x_bind[:model.n_dof], x_rest[:model.n_dof]):
        return out
    mats = skinning_matrices(model, x_rest, x_bind)
    _p, A = linear_blend(out.weight_index, out.weight_value, mats, out.bone_names, out.vertices)
    Ainv = np.linalg.inv(A)
    out.vertices = np.einsum("nij,nj->ni", Ainv[:, :3, :3], out.vertices) + Ainv[:, :3, 3]
    out.info["bind_pose"] = True
    return out


def fit_frames(n, max_frames):
    """Indices of at most `max_frames` of `n` frames, evenly spread (first and last included)."""
    if n <= max_frames:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max_frames)).astype(int))


def fit_to_poses(model, x_rest, out, poses, iterations=8, smooth=0.25, robust=0.05, max_step=0.01,
                 max_move=0.05, layout=None):
    """Refine a bound `Skin` (rest vertices + weights) so that linear blend skinning to each
    state of `poses` lands on that pose's isosurface (example-based skinning):

    alternately, per vertex, with q_f the Newton projection of the skinned vertex onto the
    skin f = 0.5 at pose f:  (1) weights on the vertex's (<= 4) bones minimising
    sum_f |sum_k w_k T_k(f) v - q_f|^2 with sum w = 1 (Lagrange; Tikhonov towards the current
    weights; negatives clipped), smoothed over the mesh neighbours by `smooth`; (2) the rest
    position v minimising the same sum (3 x 3 normal equations), moved at most `max_step` per
    iteration and `max_move` in all.  Both solves weight each (vertex, pose) by Cauchy
    1 / (1 + d^2 / robust^2) of its current distance d, so a pose where the vertex is far
    inside merged skin (e.g. an arm pressed to the torso) does not drag it.  Returns
    (Skin, info) with the RMS skinning error at the poses before and after."""
    layout = layout or StateLayout(model)
    poses = [np.asarray(x, float) for x in poses]
    names = out.bone_names
    idx = out.weight_index.copy()
    w = out.weight_value.copy()
    V = out.vertices.copy()
    valid = idx >= 0
    safe = np.maximum(idx, 0)
    frs = [_frames(model, x, layout) for x in poses]
    Ms = [np.stack([m[n] for n in names]) for m in (skinning_matrices(model, x_rest, x) for x in poses)]
    E = np.concatenate([out.faces[:, [0, 1]], out.faces[:, [1, 2]], out.faces[:, [2, 0]]])
    E = np.unique(np.concatenate([E, E[:, ::-1]]), axis=0)
    deg = np.maximum(np.bincount(E[:, 0], minlength=len(V)), 1).astype(float)

    def bone_points(V):
        # P[f, n, k, 3] = T_{idx[n,k]}(f) v_n
        return np.stack([np.einsum("nkij,nj->nki", M[safe][:, :, :3, :3], V) + M[safe][:, :, :3, 3]
                         for M in Ms])

    def errors(V, w):
        P = bone_points(V)
        X = np.einsum("nk,fnki->fni", w, P)
        Q = np.stack([project(fr, X[f], iterations=12, max_step=0.01) for f, fr in enumerate(frs)])
        d2 = np.sum((X - Q) ** 2, axis=2)
        return P, Q, np.sqrt(np.mean(d2)), 1.0 / (1.0 + d2 / robust ** 2)     # Cauchy weights [F, n]

    V0 = V.copy()
    P, Q, before, rho = errors(V, w)
    history = [float(before)]
    k = idx.shape[1]
    for _ in range(iterations):
        # (1) weights
        Pm = np.where(valid[None, :, :, None], P, 0.0) * np.sqrt(rho)[:, :, None, None]
        Qm = Q * np.sqrt(rho)[:, :, None]
        H = np.einsum("fnki,fnli->nkl", Pm, Pm)
        g = np.einsum("fnki,fni->nk", Pm, Qm)
        alpha = 1e-3 * np.trace(H, axis1=1, axis2=2)[:, None, None] / k + 1e-12
        Hr = H + alpha * np.eye(k)
        gr = g + alpha[:, :, 0] * w
        K = np.zeros((len(V), k + 1, k + 1))
        K[:, :k, :k] = Hr
        K[:, :k, k] = K[:, k, :k] = valid.astype(float)
        K[:, :k, :k] += np.where(valid, 0.0, 1.0)[:, :, None] * np.eye(k)[None]    # pin invalid to 0
        rhs = np.concatenate([np.where(valid, gr, 0.0), np.ones((len(V), 1))], axis=1)
        sol = np.linalg.solve(K, rhs[:, :, None])[:, :k, 0]
        sol = np.where(valid, np.maximum(sol, 0.0), 0.0)
        if smooth:
            # blend with the neighbours' weights for the same bones
            acc = np.zeros_like(sol)
            nb = idx[E[:, 1]]
            for kk in range(k):
                bone = idx[E[:, 0], kk]
                match = (nb == bone[:, None]) & (bone[:, None] >= 0)
                np.add.at(acc[:, kk], E[:, 0], np.sum(np.where(match, sol[E[:, 1]], 0.0), axis=1))
            sol = (1.0 - smooth) * sol + smooth * acc / deg[:, None]
        tot = sol.sum(axis=1, keepdims=True)
        w = np.where(tot > 1e-9, sol / np.maximum(tot, 1e-12), w)
        # (2) rest positions (robust least squares, bounded moves)
        P = bone_points(V)
        A = np.einsum("nk,fnkij->fnij", w, np.stack([M[safe] for M in Ms]))        # [F, n, 4, 4]
        R, t = A[:, :, :3, :3], A[:, :, :3, 3]
        lhs = np.einsum("fn,fnji,fnjk->nik", rho, R, R) + 1e-6 * np.eye(3)
        r = np.einsum("fn,fnji,fnj->ni", rho, R, Q - t) + 1e-6 * V
        Vn = np.linalg.solve(lhs, r[:, :, None])[:, :, 0]
        step = Vn - V
        n = np.linalg.norm(step, axis=1, keepdims=True)
        V = V + step * np.minimum(1.0, max_step / np.maximum(n, 1e-12))
        off = V - V0
        n = np.linalg.norm(off, axis=1, keepdims=True)
        V = V0 + off * np.minimum(1.0, max_move / np.maximum(n, 1e-12))
        P, Q, err, rho = errors(V, w)
        history.append(float(err))
    w = np.where(w < 1e-4, 0.0, w)
    w = w / w.sum(axis=1, keepdims=True)
    idx = np.where(w > 0.0, idx, -1)
    out = Skin(vertices=V, faces=out.faces, bone_names=names, weight_index=idx, weight_value=w, uv=out.uv,
               face_part=out.face_part, step=out.step, info=dict(out.info))
    info = {"fit_rms_before_m": history[0], "fit_rms_after_m": history[-1], "fit_history_m": history,
            "fit_poses": len(poses)}
    out.info.update(info)
    return out, info


def chord_error(model, x, V, F, samples=((1 / 3, 1 / 3), (0.5, 0.5), (0.5, 0.0), (0.0, 0.5)), layout=None):
    """RMS and max distance (m) of points inside the faces (barycentric `samples`) to the
    skin: the mesh's surface error between its vertices."""
    P = []
    for a, b in samples:
        P.append(V[F[:, 0]] * (1 - a - b) + V[F[:, 1]] * a + V[F[:, 2]] * b)
    d = distance_to_skin(model, x, np.concatenate(P), layout)
    return float(np.sqrt(np.mean(d ** 2))), float(d.max())
