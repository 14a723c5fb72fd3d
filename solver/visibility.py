"""Visibility of body parts along each observation's line of sight (beyond the paper; #9).

A stereo point is seen from a camera (Observations.point_viewpoints) and a silhouette ray
starts at its camera centre, so every observation has a line of sight O + t U.  The model,
at the state a solve starts from (the tracker's prediction), says which body parts could
have produced it there: part bp is *visible* on the line of sight unless another part lies
in front of it (by more than `margin`) and at least as close to the line.  A part's depth
on the line is where the line enters its skin (f = 1/2, Eq. 14), or, if the line only
passes near it, the peak of its field on the line (the silhouette point of §3.4); its
closeness is that peak field capped at 1/2.  So a stereo point on bp's skin is hidden when
another part's skin crosses its line of sight first (self-occlusion by the torso, a crossing
arm), and a silhouette ray grazing bp is hidden when a part in front grazes the ray as
closely or covers it (bp's outline is then not on the silhouette in that camera).

visibility(...) returns a weight per (observation, part): 1 where the part is visible,
`floor` where the model predicts it hidden.  The kernels multiply each row by the weight of
the part segmentation (§3.6) gives it, so points and rays that the closest-part rule hands
to a part hidden behind the torso or behind the other arm in that camera stop dragging it;
they count fully again as soon as the predicted state shows the part there.  Parts whose
bounding sphere the line misses have weight 1 (they are not near the observation).
"""

import math

import numpy as np
from numba import njit

from .field import SQRT_D_SKIN, THRESHOLD, line_field, newton_step, part_spheres, ray_quadratics
from .kinematics import frames
from .residuals import _segment_hits_sphere

BEHIND_POINT = 0.5  # m: a point's line of sight extends this far behind it (parts just behind it)


@njit(cache=True, nogil=True)
def _part_depth(Rw, cw, lw, part_prims, lo, hi, O, U, t_end, coef):
    """(depth, closeness) of one part on O + t U, t in [0, t_end]: depth is where the line
    enters its skin, or else the peak of its field on the line; closeness is that peak
    field, capped at the skin value 1/2 (1/2: the line goes through the part).  To ~1 mm:
    a few guarded Newton steps from the primitive the line passes deepest through, then
    bisection for the entry."""
    m = hi - lo
    ray_quadratics(Rw, cw, lw, part_prims, lo, hi, O, U, coef)
    best = np.inf
    t = 0.0
    amax = 0.0
    for q in range(m):  # d_i(t) = a t^2 + 2 b t + c is smallest at t = -b / a
        a, b, c = coef[q, 0], coef[q, 1], coef[q, 2]
        amax = max(amax, a)
        tq = min(max(-b / a, 0.0), t_end)
        dq = (a * tq + 2.0 * b) * tq + c
        if dq < best:
            best, t = dq, tq
    limit = 0.5 / math.sqrt(amax)
    f, g, h = line_field(coef, m, t)
    for _it in range(12):
        if f >= THRESHOLD:
            break
        step = newton_step(g, h, limit)
        t = min(max(t + step, 0.0), t_end)
        f, g, h = line_field(coef, m, t)
        if abs(step) < 1e-4:
            break
    if f < THRESHOLD:
        return t, f
    if line_field(coef, m, 0.0)[0] >= THRESHOLD:
        return 0.0, THRESHOLD  # the line starts inside the part
    lo_t, hi_t = 0.0, t
    while hi_t - lo_t > 1e-3:
        mid = 0.5 * (lo_t + hi_t)
        if line_field(coef, m, mid)[0] >= THRESHOLD:
            hi_t = mid
        else:
            lo_t = mid
    return hi_t, THRESHOLD


@njit(cache=True, nogil=True)
def visibility_kernel(O, U, t_end, Rw, cw, lw, part_ptr, part_prims, sphere, margin, floor, out):
    """out[o, bp] (see module doc) for lines of sight O[o] + t U[o], t in [0, t_end[o]]:
    part A hides part bp if A is in front (depth_A < depth_bp - margin) and at least as
    close to the line (closeness_A >= closeness_bp): for a line through bp's skin (a stereo
    point on it), A's skin must cross the line in front; for a line grazing bp (a silhouette
    ray on its outline), A in front grazes it as closely or covers it."""
    n_parts = sphere.shape[0]
    maxp = 1
    for bp in range(n_parts):
        maxp = max(maxp, part_ptr[bp + 1] - part_ptr[bp])
    coef = np.empty((maxp, 3))
    depth = np.empty(n_parts)
    close = np.empty(n_parts)
    for o in range(O.shape[0]):
        for bp in range(n_parts):
            out[o, bp] = 1.0
            depth[bp] = np.inf
            close[bp] = 0.0
        if not t_end[o] > 0.0:
            continue
        for bp in range(n_parts):
            hit, _ = _segment_hits_sphere(O[o], U[o], t_end[o], sphere, bp)
            if hit:
                depth[bp], close[bp] = _part_depth(Rw, cw, lw, part_prims, part_ptr[bp], part_ptr[bp + 1],
                                                   O[o], U[o], t_end[o], coef)
        for bp in range(n_parts):
            if depth[bp] == np.inf:
                continue
            for other in range(n_parts):
                if other != bp and depth[other] < depth[bp] - margin and close[other] >= close[bp]:
                    out[o, bp] = floor
                    break


def visibility(model, x, origins, directions, lengths, margin, floor, layout=None):
    """[n, n_parts] visibility weights of lines of sight origins + t directions, t in
    [0, lengths], for `model` at full state `x` (see module doc)."""
    n = origins.shape[0]
    out = np.ones((n, model.n_parts))
    if n == 0:
        return out
    fr = frames(model, x, layout)
    reach = fr.prim_l.max(axis=1) * SQRT_D_SKIN
    a = model.arrays
    part_prims = np.argsort(a.prim_part, kind="stable").astype(np.int64)
    part_ptr = np.concatenate([[0], np.cumsum(np.bincount(a.prim_part, minlength=model.n_parts))]).astype(
        np.int64)
    sphere = part_spheres(fr.prim_c, reach, part_ptr, part_prims)
    visibility_kernel(np.ascontiguousarray(origins, float), np.ascontiguousarray(directions, float),
                      np.ascontiguousarray(lengths, float), fr.prim_R, fr.prim_c, fr.prim_l, part_ptr,
                      part_prims, sphere, float(margin), float(floor), out)
    return out


def point_lines(points, viewpoints):
    """Lines of sight of stereo points seen from `viewpoints`: (origins, unit directions,
    lengths reaching BEHIND_POINT past each point); rows without a finite viewpoint get
    length 0 (weight 1 everywhere)."""
    D = points - viewpoints
    L = np.linalg.norm(D, axis=1)
    ok = np.isfinite(L) & (L > 1e-9)
    U = np.zeros_like(D)
    U[ok] = D[ok] / L[ok, None]
    O = np.where(ok[:, None], viewpoints, 0.0)
    return O, U, np.where(ok, L + BEHIND_POINT, 0.0)


def ray_lines(origins, directions, length):
    """Lines of sight of silhouette rays: the rays themselves, `length` long."""
    return origins, directions, np.full(origins.shape[0], float(length))


# ------------------------------------------------------------- what the cameras see of a pose

SEEN = 0.1  # a joint counts as seen where at least this fraction of a part meeting at it is visible


def joint_parts(model, level=0.3):
    """[n_named, n_parts] bool: the body parts that meet at each named joint, i.e. whose field
    (Eq. 5, the part's primitives alone) reaches `level` at the joint in the model's default
    pose (elbow: upper and lower arm; shoulder: torso and upper arm)."""
    from .field import part_fields
    from .kinematics import named_joint_positions
    from .problem import _per_model
    from .state import StateLayout

    def build():
        x = StateLayout(model).default_state()
        F = part_fields(model, x, named_joint_positions(model, x))
        near = F >= level
        near[np.arange(F.shape[0]), np.argmax(F, axis=1)] = True  # at least the part it lies in
        return near

    return _per_model(model, "_joint_parts_cache", level, build)


def _skin_samples(fr, prim_part, n_parts, centre, samples, rng):
    """Up to `samples` points per body part on its primitives' own skins (a lone primitive's
    f = 1/2 ellipsoid, Eq. 6, area-weighted), facing the camera at `centre`: (X, part)."""
    l = fr.prim_l
    area = l[:, 0] * l[:, 1] + l[:, 1] * l[:, 2] + l[:, 0] * l[:, 2]
    X, part = [], []
    for bp in range(n_parts):
        prims = np.flatnonzero(prim_part == bp)
        if prims.size == 0:
            continue
        i = prims[rng.choice(prims.size, 2 * samples, p=area[prims] / area[prims].sum())]
        y = rng.normal(size=(i.size, 3))
        y *= SQRT_D_SKIN / np.linalg.norm(y, axis=1, keepdims=True)
        P = fr.prim_c[i] + np.einsum("nij,nj->ni", fr.prim_R[i], l[i] * y)
        normal = np.einsum("nij,nj->ni", fr.prim_R[i], y / l[i])
        facing = np.flatnonzero(np.einsum("ni,ni->n", normal, P - centre) < 0.0)[:samples]
        X.append(P[facing])
        part.append(np.full(facing.size, bp, np.int64))
    return np.concatenate(X), np.concatenate(part)


def part_visible_fractions(model, x, centres, in_view=None, samples=48, margin=0.03, seed=0):
    """[n_cameras, n_parts]: the fraction of each body part's skin facing each camera (centre
    `centres[c]`) that the camera sees at full state `x`: up to `samples` points per part on
    its primitives' skins, facing the camera (_skin_samples), whose line of sight no other
    part crosses first (visibility_kernel, floor 0) and, with `in_view(c, X) -> bool[n]`,
    that fall inside camera c's image."""
    centres = np.asarray(centres, float).reshape(-1, 3)
    n_cams, n_parts = centres.shape[0], model.n_parts
    fr = frames(model, x)
    rng = np.random.default_rng(seed)
    drawn = [_skin_samples(fr, model.arrays.prim_part, n_parts, C, samples, rng) for C in centres]
    if not drawn or not sum(d[0].shape[0] for d in drawn):
        return np.zeros((n_cams, n_parts))
    X = np.concatenate([d[0] for d in drawn])
    part = np.concatenate([d[1] for d in drawn])
    cam = np.repeat(np.arange(n_cams), [d[0].shape[0] for d in drawn])
    D = X - centres[cam]
    L = np.linalg.norm(D, axis=1)
    weight = visibility(model, x, centres[cam], D / L[:, None], L + margin, margin, 0.0)  # one pass
    seen = weight[np.arange(X.shape[0]), part] > 0.0
    if in_view is not None:
        for c in range(n_cams):
            at = cam == c
            seen[at] &= np.asarray(in_view(c, X[at]), bool)
    slot = cam * n_parts + part
    counts = np.bincount(slot, minlength=n_cams * n_parts)
    return (np.bincount(slot, weights=seen, minlength=n_cams * n_parts) / np.maximum(counts, 1)).reshape(
        n_cams, n_parts)


def joint_visibility(model, x, centres, in_view=None, samples=48):
    """[n_named] in [0, 1]: for each named joint, the largest fraction of a part meeting at it
    (joint_parts) that one camera sees at state `x` (part_visible_fractions).  Below SEEN the
    joint is where the model put it, not where a camera saw it (a limb hidden behind the body,
    or out of view)."""
    seen = part_visible_fractions(model, x, centres, in_view, samples).max(axis=0, initial=0.0)
    return np.where(joint_parts(model), seen[None, :], 0.0).max(axis=1)
