"""The points pass of a tracking step, part by part (residuals.points_pass's common case).

A tracking solve spends most of its time in points passes over every stereo point (README,
session 23), and nearly every point keeps its body part from one pass to the next.  So the
points are grouped by the part they had and evaluated part by part: for each primitive of
the part, loops over the part's points (Eq. 6 and the gradients, the exponentials of Eq. 7,
the sums), which the compiler vectorises, instead of one short loop over a point's
primitives per point.  The segmentation (§3.6) visits the parts as closest_part_grouped
does, for all points at once; the points that change part (or had none: every point in a
problem's first pass) are grouped by their new part and evaluated alike.  Residuals (Eq. 15,
or the coarse distance), robust weights, stats and each part's normal equations are summed
over these groups in loops that vectorise too (session 26): J^T W J and J^T W r part by
part over the points (twist form or the compact rows of _dof_sums), the exponentials and
logarithms by vmath.

The numbers are points_pass's to rounding (~1e-15 relative): the loops multiply by inverse
radii and take one division where points_pass divides (divisions and square roots bound
them), fuse multiplies and adds (fastmath "contract", session 29: a 4,000-point pass 453 ->
418 us), sum in another order, and vmath's exp and log are within an ulp of math's; the
segmentation is the same but where two parts' distances tie to rounding.
tests/solver/test_speed_paths.py compares them.

It applies when the pass segments and wants the normal equations in twist form (no stored
rows), without the blended field or fractional visibility weights (weights of 0 or 1, the
parts a point's colour allows, appearance.py, it honours as points_pass does: a point whose
closest part it may not belong to goes to the closest it may, within the rejection
distance), and every column is a DoF or a skeleton parameter of D_ini (pose or skeleton, no
primitive terms): `applies`.
"""

import math

import numpy as np
from numba import njit

from .field import SQRT_D_SKIN, closest_part
from .residuals import (
    FAR_DISTANCE,
    MAX_SLOTS,
    PRISMATIC,
    REVOLUTE,
    SKEL_DOF,
    SQRT_D_COARSE,
    SQRT_D_T,
    _no_part,
    _twist_finish,
)
from .vmath import LN2, exp_neg2, log_array


def applies_to_terms(terms):
    """Whether every column of a terms table is one grouped_points_pass computes (see the
    module doc): a DoF or a skeleton parameter of D_ini."""
    return bool(np.all(terms[:, 0] <= SKEL_DOF))


def applies(terms_apply, segment, want, rows_stored, mode, weighted, blend):
    """Whether grouped_points_pass computes this pass (see the module doc); terms_apply:
    applies_to_terms of the pass's terms; weighted: the points have visibility weights other
    than 0 and 1."""
    return terms_apply and segment and want and not rows_stored and not weighted and not blend


@njit(cache=True, nogil=True)
def grouped_points_pass(X, geo, dofg, terms, idx, n_parts, Rw, cw, lw, prim_part, prim_reach, sphere, reject,
                        search, part_scale, mode, assign, resid, weight, dist, geo_dist, H, g, stats,
                        visible, trial_stats):
    """residuals.points_pass(X, geo, dofg, terms, idx, n_parts, radii, shape, Rw, ..., segment=True,
    reject, search, part_scale, want=True, mode, assign, resid, weight, dist, geo_dist, H, g,
    stats, rows=none, visible, trial_stats) where `applies` (its columns read neither radii
    nor shape; visible: [n, n_parts] of 0 and 1, or no rows); trial_stats with n_parts rows
    makes it a speculative trial's pass."""
    n = X.shape[0]
    n_prims = geo.shape[0]
    o_prims = 2 * (n_parts + 1)
    o_nact = o_prims + 2 * n_prims
    part_prims = idx[o_prims:o_prims + n_prims]
    speculative = trial_stats.shape[0] == n_parts
    # 1. the points grouped by their previous part: fields, segmentation (§3.6) at this state
    start, order = _group_by_part(assign, n_parts)
    m = start[n_parts]
    P = _gather(X, order)
    own = np.full(n, search)  # radial distance to the part's skin (closest_part_grouped's)
    f, Wslot = _fields(P, start, geo, idx, n_parts, mode, own)
    first = np.full(n, -1, np.int64)
    for bp in range(n_parts):
        first[start[bp]:start[bp + 1]] = bp
    part = _segment(P, first, own, search, sphere, Rw, cw, lw, prim_reach, idx, part_prims)
    use_visible = visible.shape[0] == n
    if use_visible:
        _visible_parts(P, order, part, own, visible, reject, Rw, cw, lw, prim_part, prim_reach)
    new_part = np.empty(n, np.int64)
    keep = np.zeros(m, np.bool_)  # grouped point j keeps its part
    for j in range(n):
        o = order[j]
        dd = own[j] if part[j] >= 0 else np.inf
        dist[o] = dd
        new_part[o] = -1 if dd > reject else part[j]
        if j < m:
            keep[j] = new_part[o] == first[j]
    # 2. the points that changed part (or had none) grouped by their new part, evaluated alike
    n_moved = 0
    for o in range(n):
        if new_part[o] >= 0 and new_part[o] != assign[o]:
            n_moved += 1
    moved_o = np.empty(n_moved, np.int64)
    k = 0
    for o in range(n):
        if new_part[o] >= 0 and new_part[o] != assign[o]:
            moved_o[k] = o
            k += 1
    start2, order2 = _group_by_part(new_part[moved_o], n_parts)
    order2 = moved_o[order2]  # the point of each grouped moved point
    P2 = _gather(X, order2)
    f2, Wslot2 = _fields(P2, start2, geo, idx, n_parts, mode, np.full(n_moved, search))
    # residuals and robust weights (a kept point's under its part, which a speculative trial's
    # cost takes for every point that had a part), stats, and the outputs
    K = np.empty((6, m))  # r, gradient weight, curvature weight, dr/df, rho, |grad_X r|
    K2 = np.empty((6, n_moved))
    L, U, Ei = np.empty(max(m, n_moved)), np.empty(max(m, n_moved)), np.empty(max(m, n_moved), np.int64)
    all_kept = np.ones(n_moved, np.bool_)
    no_trial = np.zeros((0, 2))
    for bp in range(n_parts):
        n_slots = idx[o_nact + n_parts + bp]
        j0, j1 = start[bp], start[bp + 1]
        _part_residuals(j0, j1, f, Wslot, n_slots, mode, part_scale[bp], K, L, U, Ei)
        if use_visible:
            _visible_rows(bp, j0, j1, order, visible, K)
        _part_stats(bp, j0, j1, keep, K, stats, trial_stats if speculative else no_trial)
        j0, j1 = start2[bp], start2[bp + 1]
        _part_residuals(j0, j1, f2, Wslot2, n_slots, mode, part_scale[bp], K2, L, U, Ei)
        if use_visible:
            _visible_rows(bp, j0, j1, order2, visible, K2)
        _part_stats(bp, j0, j1, all_kept, K2, stats, no_trial)
    for o in range(n):
        if new_part[o] < 0:
            _no_part(o, assign, resid, weight, geo_dist)
        else:
            assign[o] = new_part[o]
    _outputs(K, order, keep, resid, weight, geo_dist)
    _outputs(K2, order2, all_kept, resid, weight, geo_dist)
    # 3. the normal equations, part by part over both groups' columns
    M = np.zeros((n_parts, 2, 6, 6))  # the twist-form sums (residuals._twist_add's)
    g6 = np.zeros((n_parts, 6))
    most = 1
    for bp in range(n_parts):
        most = max(most, start[bp + 1] - start[bp], start2[bp + 1] - start2[bp])
    Jc = np.empty((max(6, H.shape[1]), most))
    Wsum = np.empty((6, most))
    for bp in range(n_parts):
        for Pk, Wk, Kk, j0, j1 in ((P, Wslot, K, start[bp], start[bp + 1]),
                                   (P2, Wslot2, K2, start2[bp], start2[bp + 1])):
            _part_rows(bp, j0, j1, Pk, Wk, Kk, terms, dofg, geo, idx, n_parts, H, g, stats, M, g6, Jc, Wsum)
    _twist_finish(H, g, stats, M, g6, terms, idx, geo, dofg, n_parts, n_prims)


@njit(cache=True, nogil=True)
def _visible_parts(P, order, part, best, visible, reject, Rw, cw, lw, prim_part, prim_reach):
    """points_pass's "prefer a part visible there": a grouped point j whose closest part
    part[j] it may not belong to (visible[its point, part] < 1) goes to the closest part it
    may belong to, if that is within `reject` (best[j] becomes its distance)."""
    y = np.empty(3)
    for j in range(P.shape[1]):
        bp = part[j]
        if bp >= 0 and visible[order[j], bp] < 1.0:
            b2, d2 = closest_part(Rw, cw, lw, prim_part, prim_reach, P[0, j], P[1, j], P[2, j], y,
                                  visible[order[j]])
            if b2 >= 0 and d2 <= reject:
                part[j], best[j] = b2, d2


@njit(cache=True, nogil=True)
def _visible_rows(bp, j0, j1, order, visible, K):
    """The visibility weights of the grouped points j0..j1 on part bp (points_pass's _finish):
    their gradient and curvature weights and rho times visible[point, bp]."""
    for j in range(j0, j1):
        v = visible[order[j], bp]
        K[1, j] *= v
        K[2, j] *= v
        K[4, j] *= v


@njit(cache=True, nogil=True)
def _gather(X, order):
    """X[order].T: the grouped points, one coordinate per row."""
    P = np.empty((3, order.shape[0]))
    for j in range(order.shape[0]):
        o = order[j]
        P[0, j], P[1, j], P[2, j] = X[o, 0], X[o, 1], X[o, 2]
    return P


@njit(cache=True, nogil=True)
def _outputs(K, order, keep, resid, weight, geo_dist):
    """resid, weight and geo_dist (|r| / |grad_X r|) of the grouped points that keep their part."""
    for j in range(K.shape[1]):
        if keep[j]:
            o = order[j]
            r, gn = K[0, j], K[5, j]
            resid[o] = r
            weight[o] = K[1, j]
            geo_dist[o] = abs(r) / gn if gn > 0.0 else np.inf


@njit(cache=True, nogil=True)
def _part_rows(bp, j0, j1, P, Wslot, K, terms, dofg, geo, idx, n_parts, H, g, stats, M, g6, Jc, Wsum):
    """Part bp's rows of the grouped points j0..j1 (those with zero weights in K add nothing):
    in twist form into M and g6 (_twist_sums), else into H, g and stats (_dof_sums)."""
    if j1 == j0:
        return
    o_prims = 2 * (n_parts + 1)
    o_nact = o_prims + 2 * geo.shape[0]
    if idx[o_nact + 2 * n_parts + bp] == 1:
        i0 = idx[o_prims + idx[bp]]  # twist form's origin c_0 (observation_row)
        _twist_sums(bp, j0, j1, P, Wslot, K, geo[i0, 9], geo[i0, 10], geo[i0, 11], M, g6, Jc)
    else:
        _dof_sums(bp, j0, j1, P, Wslot, K, terms, dofg, idx, n_parts, idx[o_nact + bp],
                  idx[o_nact + n_parts + bp], H, g, stats, Jc, Wsum)


@njit(cache=True, nogil=True)
def _group_by_part(assign, n_parts):
    """(start, order): the points that have a part grouped by it, in point order within a
    part (part bp's are order[start[bp]:start[bp + 1]]), then those without one."""
    n = assign.shape[0]
    start = np.zeros(n_parts + 1, np.int64)
    for o in range(n):
        if assign[o] >= 0:
            start[assign[o] + 1] += 1
    for bp in range(n_parts):
        start[bp + 1] += start[bp]
    order = np.empty(n, np.int64)
    fill = start[:n_parts].copy()
    rest = start[n_parts]
    for o in range(n):
        bp = assign[o]
        if bp >= 0:
            order[fill[bp]] = o
            fill[bp] += 1
        else:
            order[rest] = o
            rest += 1
    return start, order


@njit(cache=True, nogil=True)
def _fields(P, start, geo, idx, n_parts, mode, own):
    """(f, W per bone slot) of every grouped point that has a part, and `own` (see
    _part_field): Eq. 7's field of the point's part and sum e_i G_i (mode 1: the coarse
    radial distance and grad r / -2, _part_coarse).  A part's columns of W have its own
    bones' rows only."""
    n_prims = geo.shape[0]
    o_prims = 2 * (n_parts + 1)
    o_slot = o_prims + n_prims
    o_nact = o_slot + n_prims
    m = start[n_parts]
    max_slots = 1
    most = 0
    for bp in range(n_parts):
        max_slots = max(max_slots, idx[o_nact + n_parts + bp])
        most = max(most, start[bp + 1] - start[bp])
    f = np.full(m, np.inf) if mode == 1 else np.zeros(m)
    Wslot = np.empty((3 * max_slots, m))
    D, E, G, T = np.empty(most), np.empty(most), np.empty((3, most)), np.empty(most)
    B = np.zeros((9, most) if mode == 1 else (9, 0))
    for bp in range(n_parts):
        j0, j1, n_slots = start[bp], start[bp + 1], idx[o_nact + n_parts + bp]
        Wslot[:3 * n_slots, j0:j1] = 0.0
        if mode == 1:
            _part_coarse(bp, j0, j1, P, geo, idx, o_prims, o_slot, n_slots, f, Wslot, own, B)
        else:
            _part_field(bp, j0, j1, P, geo, idx, o_prims, o_slot, n_slots, f, Wslot, own, D, E, G, T)
    return f, Wslot


@njit(cache=True, nogil=True, inline="always")
def _primitive(geo, i):
    """Primitive i's packed rotation (row-major), centre and radii (residuals._pack)."""
    return (geo[i, 0], geo[i, 1], geo[i, 2], geo[i, 3], geo[i, 4], geo[i, 5], geo[i, 6], geo[i, 7], geo[i, 8],
            geo[i, 9], geo[i, 10], geo[i, 11], geo[i, 12], geo[i, 13], geo[i, 14])


# error_model "numpy": no zero-division branches, so the loops vectorise; "contract": fused multiply-adds
@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def _part_field(bp, j0, j1, P, geo, idx, o_prims, o_slot, n_slots, f, Wslot, own, D, E, G, T):
    """Eq. 6-7 of part bp's primitives at the grouped points j0..j1: f, W per bone slot (as
    observation_row sums them: primitive by primitive, from 0) and the radial distance to the
    part's closest lone skin (closest_part_grouped's, min over the primitives).  D, E, G:
    scratch of j1 - j0 entries (3 rows for G).  Per primitive, three loops: Eq. 6 and the
    gradients (vectorised), the exponentials, the sums (vectorised)."""
    nj = j1 - j0
    for q in range(idx[bp], idx[bp + 1]):
        i = idx[o_prims + q]
        s = 3 * idx[o_slot + i] if n_slots > 1 else 0
        R0, R1, R2, R3, R4, R5, R6, R7, R8, c0, c1, c2, l0, l1, l2 = _primitive(geo, i)
        i0, i1, i2 = 1.0 / l0, 1.0 / l1, 1.0 / l2  # (divisions and square roots bound these loops)
        h0, h1, h2 = 2.0 * i0, 2.0 * i1, 2.0 * i2
        Px, Py, Pz = P[0, j0:j1], P[1, j0:j1], P[2, j0:j1]
        ownj = own[j0:j1]
        G0, G1, G2 = G[0], G[1], G[2]
        for j in range(nj):
            dx, dy, dz = Px[j] - c0, Py[j] - c1, Pz[j] - c2
            y0 = (R0 * dx + R3 * dy + R6 * dz) * i0  # R^T (X - c) / L   (Eq. 6)
            y1 = (R1 * dx + R4 * dy + R7 * dz) * i1
            y2 = (R2 * dx + R5 * dy + R8 * dz) * i2
            g0, g1, g2 = y0 * h0, y1 * h1, y2 * h2
            d = y0 * y0 + y1 * y1 + y2 * y2
            D[j] = d
            G0[j] = R0 * g0 + R1 * g1 + R2 * g2  # G_i = grad_X d_i
            G1[j] = R3 * g0 + R4 * g1 + R5 * g2
            G2[j] = R6 * g0 + R7 * g1 + R8 * g2
            n = math.sqrt(dx * dx + dy * dy + dz * dz)
            rd = n - SQRT_D_SKIN * (n / math.sqrt(max(d, 1e-300)))  # segmentation's radial distance
            ownj[j] = rd if rd < ownj[j] else ownj[j]
        exp_neg2(D, E, T, nj)  # Eq. 7
        fj = f[j0:j1]
        w0, w1, w2 = Wslot[s, j0:j1], Wslot[s + 1, j0:j1], Wslot[s + 2, j0:j1]
        for j in range(nj):
            ei = E[j]
            fj[j] += ei
            w0[j] += ei * G0[j]
            w1[j] += ei * G1[j]
            w2[j] += ei * G2[j]


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def _part_coarse(bp, j0, j1, P, geo, idx, o_prims, o_slot, n_slots, r, Wslot, own, B):
    """The coarse residual (mode 1, residuals._coarse_distance) of part bp at the grouped
    points j0..j1: r = the radial distance to the closest primitive's lone skin (the first
    closest, primitive by primitive), W from that primitive (grad_X r = -2 W), and `own` as
    _part_field.  B: scratch [9, j1 - j0] (the closest primitive's d, |X - c|, X - c, G, slot)."""
    nj = j1 - j0
    B0, B1, B2, B3, B4, B5, B6, B7, B8 = B[0], B[1], B[2], B[3], B[4], B[5], B[6], B[7], B[8]
    for q in range(idx[bp], idx[bp + 1]):
        i = idx[o_prims + q]
        slot = float(idx[o_slot + i]) if n_slots > 1 else 0.0
        R0, R1, R2, R3, R4, R5, R6, R7, R8, c0, c1, c2, l0, l1, l2 = _primitive(geo, i)
        i0, i1, i2 = 1.0 / l0, 1.0 / l1, 1.0 / l2
        h0, h1, h2 = 2.0 * i0, 2.0 * i1, 2.0 * i2
        Px, Py, Pz = P[0, j0:j1], P[1, j0:j1], P[2, j0:j1]
        ownj, rj = own[j0:j1], r[j0:j1]
        for j in range(nj):
            dx, dy, dz = Px[j] - c0, Py[j] - c1, Pz[j] - c2
            y0 = (R0 * dx + R3 * dy + R6 * dz) * i0  # R^T (X - c) / L   (Eq. 6)
            y1 = (R1 * dx + R4 * dy + R7 * dz) * i1
            y2 = (R2 * dx + R5 * dy + R8 * dz) * i2
            d = y0 * y0 + y1 * y1 + y2 * y2
            n = math.sqrt(dx * dx + dy * dy + dz * dz)
            u = n / math.sqrt(max(d, 1e-300))
            rd = n - SQRT_D_SKIN * u  # segmentation's (field.py)
            ownj[j] = rd if rd < ownj[j] else ownj[j]
            rd = n - SQRT_D_COARSE * u  # the residual's (the same level)
            g0, g1, g2 = y0 * h0, y1 * h1, y2 * h2
            closer = rd < rj[j]  # the first closest primitive's, without branches (vectorised)
            rj[j] = rd if closer else rj[j]
            B0[j] = d if closer else B0[j]
            B1[j] = n if closer else B1[j]
            B2[j] = dx if closer else B2[j]
            B3[j] = dy if closer else B3[j]
            B4[j] = dz if closer else B4[j]
            B5[j] = R0 * g0 + R1 * g1 + R2 * g2 if closer else B5[j]  # G_i = grad_X d_i
            B6[j] = R3 * g0 + R4 * g1 + R5 * g2 if closer else B6[j]
            B7[j] = R6 * g0 + R7 * g1 + R8 * g2 if closer else B7[j]
            B8[j] = slot if closer else B8[j]
    for j in range(nj):  # W = -grad_X r / 2 into the closest primitive's slot (row 0 with one slot)
        d = max(B0[j], 1e-300)
        n = max(B1[j], 1e-300)
        sd = math.sqrt(d)
        a = (1.0 - SQRT_D_COARSE / sd) / n
        b = 0.5 * n * SQRT_D_COARSE / (d * sd)
        B0[j] = -0.5 * (a * B2[j] + b * B5[j])
        B1[j] = -0.5 * (a * B3[j] + b * B6[j])
        B2[j] = -0.5 * (a * B4[j] + b * B7[j])
    if n_slots == 1:
        Wslot[0, j0:j1] = B0[:nj]
        Wslot[1, j0:j1] = B1[:nj]
        Wslot[2, j0:j1] = B2[:nj]
    else:
        for j in range(nj):
            s = 3 * int(B8[j])
            Wslot[s, j0 + j], Wslot[s + 1, j0 + j], Wslot[s + 2, j0 + j] = B0[j], B1[j], B2[j]


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def _segment(P, first, best, bound, sphere, Rw, cw, lw, prim_reach, part_ptr, part_prims):
    """§3.6 for the grouped points P: closest_part_grouped(..., first[j], P[:, j], bound) of
    each, given best[j] = min(bound, the radial distance to part first[j]'s closest primitive)
    -- the other parts visited in the same order with the same tests and arithmetic, part by
    part for all points at once: the bounding-sphere test, then each primitive's over the
    points near the part (vectorised loops over those points).  Returns the parts (-1: none
    within the bound); best[j] becomes the distance to it."""
    n = P.shape[1]
    part = np.empty(n, np.int64)
    for j in range(n):
        part[j] = first[j] if first[j] >= 0 and best[j] < bound else -1
    near = np.empty(n, np.int64)
    sel = np.empty(n + 1, np.int64)
    Q = np.empty((4, n))  # the near points and their best distance so far
    hit = np.empty(n)  # 1: a primitive of this part is the closest so far
    Px, Py, Pz = P[0], P[1], P[2]
    for bp in range(sphere.shape[0]):
        s0, s1, s2, sr = sphere[bp, 0], sphere[bp, 1], sphere[bp, 2], sphere[bp, 3]
        for j in range(n):
            dx, dy, dz = Px[j] - s0, Py[j] - s1, Pz[j] - s2
            t = best[j] + sr
            near[j] = (t > 0.0) & (dx * dx + dy * dy + dz * dz < t * t) & (first[j] != bp)  # no branches
        nn = 0
        for b0 in range(0, n, 64):  # the near points' indices; most blocks of 64 have none
            b1 = min(b0 + 64, n)
            any_near = 0
            for j in range(b0, b1):
                any_near |= near[j]
            if any_near:
                for j in range(b0, b1):
                    sel[nn] = j
                    nn += near[j]
        if nn == 0:
            continue
        for q in range(nn):
            j = sel[q]
            Q[0, q], Q[1, q], Q[2, q], Q[3, q] = Px[j], Py[j], Pz[j], best[j]
            hit[q] = 0.0
        Q0, Q1, Q2, Qb = Q[0, :nn], Q[1, :nn], Q[2, :nn], Q[3, :nn]
        for k in range(part_ptr[bp], part_ptr[bp + 1]):
            i = part_prims[k]
            c0, c1, c2, reach = cw[i, 0], cw[i, 1], cw[i, 2], prim_reach[i]
            R00, R01, R02 = Rw[i, 0, 0], Rw[i, 0, 1], Rw[i, 0, 2]
            R10, R11, R12 = Rw[i, 1, 0], Rw[i, 1, 1], Rw[i, 1, 2]
            R20, R21, R22 = Rw[i, 2, 0], Rw[i, 2, 1], Rw[i, 2, 2]
            i0, i1, i2 = 1.0 / lw[i, 0], 1.0 / lw[i, 1], 1.0 / lw[i, 2]
            for q in range(nn):  # closest_part_grouped's test and radial distance
                dx, dy, dz = Q0[q] - c0, Q1[q] - c1, Q2[q] - c2
                n2 = dx * dx + dy * dy + dz * dz
                t = Qb[q] + reach
                y0 = (R00 * dx + R10 * dy + R20 * dz) * i0
                y1 = (R01 * dx + R11 * dy + R21 * dz) * i1
                y2 = (R02 * dx + R12 * dy + R22 * dz) * i2
                d = y0 * y0 + y1 * y1 + y2 * y2
                nq = math.sqrt(n2)
                rd = nq - SQRT_D_SKIN * (nq / math.sqrt(max(d, 1e-300)))
                closer = t > 0.0 and n2 < t * t and rd < Qb[q]
                Qb[q] = rd if closer else Qb[q]
                hit[q] = 1.0 if closer else hit[q]
        for q in range(nn):
            if hit[q] != 0.0:
                j = sel[q]
                best[j] = Qb[q]
                part[j] = bp
    return part


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def _part_residuals(j0, j1, f, Wslot, n_slots, mode, scale, K, L, U, E):
    """K[:, j] = (r, gradient weight, curvature weight, dr/df, rho, |grad_X r|) of the grouped
    points j0..j1 of one part: _residual's and robust's (with the part's scale), in loops that
    vectorise (their logs by vmath.log_array, so within an ulp of theirs).  L, U, E: scratch
    of j1 - j0 entries (E int64)."""
    n = j1 - j0
    fj = f[j0:j1]
    if mode == 2:  # residuals.field_distance
        for j in range(n):
            L[j] = max(fj[j], 1e-300)
        log_array(L, L, E, n)
    for j in range(n):
        fv = fj[j]
        if mode == 2:
            s = math.sqrt(max(-0.5 * L[j], 0.0))
            r_in, k_in = 0.5 * (L[j] + LN2), 0.5 / fv
            r_out, k_out = -2.0 * SQRT_D_T * (s - SQRT_D_T), SQRT_D_T / (2.0 * fv * s)
            r = r_in if fv >= 0.5 else (r_out if fv >= 1e-290 else FAR_DISTANCE)
            kf = k_in if fv >= 0.5 else (k_out if fv >= 1e-290 else 0.0)
        elif mode == 1:
            r, kf = fv, 1.0
        else:
            r, kf = fv - 0.5, 1.0
        W0 = W1 = W2 = 0.0
        for sl in range(n_slots):
            W0 += Wslot[3 * sl, j0 + j]
            W1 += Wslot[3 * sl + 1, j0 + j]
            W2 += Wslot[3 * sl + 2, j0 + j]
        K[0, j0 + j] = r
        K[3, j0 + j] = kf
        K[5, j0 + j] = 2.0 * kf * math.sqrt(W0 * W0 + W1 * W1 + W2 * W2)
        U[j] = 1.0 + r * r / scale ** 2 if scale > 0.0 else 1.0
    log_array(U, L, E, n)
    for j in range(n):  # residuals.robust (its log1p as residuals.log1p)
        r = K[0, j0 + j]
        if scale > 0.0:
            s2 = scale * scale
            z = r * r / s2
            u = U[j]
            wg = 1.0 / (1.0 + z)
            K[4, j0 + j] = s2 * (z if u == 1.0 else L[j] * (z / (u - 1.0)))
            K[1, j0 + j] = wg
            K[2, j0 + j] = max((1.0 - z) * wg * wg, 0.1 * wg)
        else:
            K[4, j0 + j] = r * r
            K[1, j0 + j] = 1.0
            K[2, j0 + j] = 1.0


@njit(cache=True, nogil=True)
def _part_stats(bp, j0, j1, keep, K, stats, trial_stats):
    """Part bp's grouped points j0..j1: stats' (count, sum rho) of those it keeps (the others'
    weights in K are zeroed: no row), and a speculative trial's of them all (trial_stats with
    no rows: none)."""
    n_kept = 0
    s = 0.0
    t = 0.0
    for j in range(j0, j1):
        t += K[4, j]
        if keep[j]:
            n_kept += 1
            s += K[4, j]
        else:
            K[0, j] = K[1, j] = K[2, j] = K[3, j] = 0.0
    stats[bp, 0] += n_kept
    stats[bp, 1] += s
    if trial_stats.shape[0] > 0:
        trial_stats[bp, 0] += j1 - j0
        trial_stats[bp, 1] += t


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _twist_sums(bp, j0, j1, P, Wslot, K, c0, c1, c2, M, g6, Phi):
    """Part bp's kept rows in twist form summed into M[bp] and g6[bp] (_twist_add's sums over
    the grouped points j0..j1; a point that left the part has zero weights in K)."""
    nj = j1 - j0
    for j in range(nj):
        jj = j0 + j
        R0, R1, R2 = P[0, jj] - c0, P[1, jj] - c1, P[2, jj] - c2
        W0, W1, W2 = Wslot[0, jj], Wslot[1, jj], Wslot[2, jj]
        k2 = 2.0 * K[3, jj]
        Phi[0, j] = k2 * (R1 * W2 - R2 * W1)
        Phi[1, j] = k2 * (R2 * W0 - R0 * W2)
        Phi[2, j] = k2 * (R0 * W1 - R1 * W0)
        Phi[3, j] = k2 * W0
        Phi[4, j] = k2 * W1
        Phi[5, j] = k2 * W2
    wt, wh, r = K[1, j0:j1], K[2, j0:j1], K[0, j0:j1]
    for a in range(6):
        pa = Phi[a, :nj]
        s = 0.0
        for j in range(nj):
            s += wt[j] * r[j] * pa[j]
        g6[bp, a] += s
        for b in range(a, 6):
            pb = Phi[b, :nj]
            s0 = 0.0
            s1 = 0.0
            for j in range(nj):
                q = pa[j] * pb[j]
                s0 += wh[j] * q
                s1 += wt[j] * q
            M[bp, 0, a, b] += s0
            M[bp, 1, a, b] += s1


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _dof_sums(bp, j0, j1, P, Wslot, K, terms, dofg, idx, n_parts, nact, n_slots, H, g, stats, Jc, Wm):
    """Part bp's kept rows (_dof_row's, columns of Jc) summed into H[bp], g[bp] and
    stats[bp, 2] (_add_row's sums over the grouped points j0..j1)."""
    nj = j1 - j0
    X0, X1, X2 = P[0, j0:j1], P[1, j0:j1], P[2, j0:j1]
    Jc[:nact, :nj] = 0.0
    last_mask = -1
    for t in range(idx[n_parts + 1 + bp], idx[n_parts + 2 + bp]):
        kind = terms[t, 0]
        k = terms[t, 2]
        mask = terms[t, 3]
        if mask != last_mask:  # W summed over the bones this parameter moves, and X x W
            Wm[:3, :nj] = 0.0
            for s in range(n_slots):
                if (mask >> s) & 1:
                    for j in range(nj):
                        Wm[0, j] += Wslot[3 * s, j0 + j]
                        Wm[1, j] += Wslot[3 * s + 1, j0 + j]
                        Wm[2, j] += Wslot[3 * s + 2, j0 + j]
            for j in range(nj):
                Wm[3, j] = X1[j] * Wm[2, j] - X2[j] * Wm[1, j]
                Wm[4, j] = X2[j] * Wm[0, j] - X0[j] * Wm[2, j]
                Wm[5, j] = X0[j] * Wm[1, j] - X1[j] * Wm[0, j]
            last_mask = mask
        col = Jc[terms[t, 1], :nj]
        if kind == REVOLUTE:
            w0, w1, w2, p0, p1, p2 = dofg[k, 0], dofg[k, 1], dofg[k, 2], dofg[k, 9], dofg[k, 10], dofg[k, 11]
            for j in range(nj):
                col[j] += 2.0 * (w0 * Wm[3, j] + w1 * Wm[4, j] + w2 * Wm[5, j]
                                 - p0 * Wm[0, j] - p1 * Wm[1, j] - p2 * Wm[2, j])
        else:
            e = 0 if kind == PRISMATIC else 6
            w0, w1, w2 = dofg[k, e], dofg[k, e + 1], dofg[k, e + 2]
            for j in range(nj):
                col[j] += 2.0 * (w0 * Wm[0, j] + w1 * Wm[1, j] + w2 * Wm[2, j])
    kf = K[3, j0:j1]
    wt, wh, r = K[1, j0:j1], K[2, j0:j1], K[0, j0:j1]
    tot = 0.0
    for a in range(nact):
        ca = Jc[a, :nj]
        for j in range(nj):
            ca[j] *= kf[j]
        s = 0.0
        s2 = 0.0
        for j in range(nj):
            s += wt[j] * r[j] * ca[j]
            s2 += wt[j] * ca[j] * ca[j]
        g[bp, a] += s
        tot += s2
    wa = Wm[0, :nj]
    for a in range(nact):
        ca = Jc[a, :nj]
        for j in range(nj):
            wa[j] = wh[j] * ca[j]
        b = a
        while b + 4 <= nact:  # four columns at a time: a load of wa serves four sums
            c0, c1, c2, c3 = Jc[b, :nj], Jc[b + 1, :nj], Jc[b + 2, :nj], Jc[b + 3, :nj]
            s0 = s1 = s2 = s3 = 0.0
            for j in range(nj):
                w = wa[j]
                s0 += w * c0[j]
                s1 += w * c1[j]
                s2 += w * c2[j]
                s3 += w * c3[j]
            H[bp, a, b] += s0
            H[bp, a, b + 1] += s1
            H[bp, a, b + 2] += s2
            H[bp, a, b + 3] += s3
            b += 4
        for c in range(b, nact):
            cb = Jc[c, :nj]
            s0 = 0.0
            for j in range(nj):
                s0 += wa[j] * cb[j]
            H[bp, a, c] += s0
    stats[bp, 2] += tot


assert MAX_SLOTS <= 63  # the terms' slot masks are int64 bit sets
