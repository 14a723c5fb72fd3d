"""The points pass of a tracking step, part by part (residuals.points_pass's common case).

A tracking solve spends most of its time in points passes over every stereo point (README,
session 23), and nearly every point keeps its body part from one pass to the next.  So the
points that had a part are evaluated part by part: for each primitive of the part, loops
over the part's points (Eq. 6 and the gradients, the exponentials of Eq. 7, the sums), which
the compiler vectorises, instead of one short loop over a point's primitives per point.

The numbers are points_pass's bit for bit: every point's field, residual (Eq. 15, or the
coarse distance), gradient W and radial distances come from the same arithmetic in the same
order, and each part's rows are summed into H, g and stats in point order, as there; so
residuals, weights, segmentation (§3.6), a speculative trial's judgement and the normal
equations are the same numbers.  Points that change part or had none (every point in a
problem's first pass) are grouped by their new part and evaluated by the same loops; the
segmentation visits the parts as closest_part_grouped does, for all points at once.

It applies when the pass segments and wants the normal equations in twist form (no stored
rows), without visibility weights or the blended field, and every column is a DoF or a
skeleton parameter of D_ini (pose or skeleton, no primitive terms): `applies`.
"""

import math

import numpy as np
from numba import njit

from .field import SQRT_D_SKIN
from .residuals import (
    D_CUTOFF,
    MAX_SLOTS,
    SKEL_DOF,
    SQRT_D_COARSE,
    _add_row,
    _no_part,
    _pass_finish,
    _pass_scratch,
    _trial_add,
    cost_residual,
    dof_column,
    field_distance,
    robust,
    twist_phi,
)


def applies_to_terms(terms):
    """Whether every column of a terms table is one grouped_points_pass computes (see the
    module doc): a DoF or a skeleton parameter of D_ini."""
    return bool(np.all(terms[:, 0] <= SKEL_DOF))


def applies(terms_apply, segment, want, rows_stored, mode, visible, blend):
    """Whether grouped_points_pass computes this pass (see the module doc); terms_apply:
    applies_to_terms of the pass's terms."""
    return terms_apply and segment and want and not rows_stored and visible.shape[0] == 0 and not blend


@njit(cache=True, nogil=True)
def grouped_points_pass(X, geo, dofg, terms, idx, n_parts, Rw, cw, lw, prim_part, prim_reach, sphere, reject,
                        search, part_scale, mode, assign, resid, weight, dist, geo_dist, H, g, stats,
                        trial_stats):
    """residuals.points_pass(X, geo, dofg, terms, idx, n_parts, radii, shape, Rw, ..., segment=True,
    reject, search, part_scale, want=True, mode, assign, resid, weight, dist, geo_dist, H, g,
    stats, rows=none, visible=none, trial_stats) where `applies` (its columns read neither
    radii nor shape); trial_stats with n_parts rows makes it a speculative trial's pass."""
    n = X.shape[0]
    n_prims = geo.shape[0]
    o_prims = 2 * (n_parts + 1)
    o_slot = o_prims + n_prims
    o_nact = o_slot + n_prims
    o_twist = o_nact + 2 * n_parts
    part_prims = idx[o_prims:o_prims + n_prims]
    speculative = trial_stats.shape[0] == n_parts
    _maxp, oJ, work, _y, row_kind, count, M, g6, bufJ, bufWJ = _pass_scratch(idx, n_parts, H, False, True)
    start, order = _group_by_part(assign, n_parts)
    m = start[n_parts]
    P = np.empty((3, n))  # the grouped points
    for j in range(n):
        o = order[j]
        P[0, j], P[1, j], P[2, j] = X[o, 0], X[o, 1], X[o, 2]
    own = np.full(n, search)  # radial distance to the part's skin (closest_part_grouped's)
    f, Wslot = _fields(P, start, geo, idx, n_parts, mode, own)
    # §3.6 at this state: the part is kept unless another is closer (or none is within reject)
    first = np.full(n, -1, np.int64)
    for bp in range(n_parts):
        first[start[bp]:start[bp + 1]] = bp
    part = _segment(P, first, own, search, sphere, Rw, cw, lw, prim_reach, idx, part_prims)
    new_part = np.empty(n, np.int64)
    slot_of = np.full(n, -1, np.int64)  # the point's column in the grouped arrays
    for j in range(n):
        o = order[j]
        slot_of[o] = j if j < m else -1
        dd = own[j] if part[j] >= 0 else np.inf
        dist[o] = dd
        new_part[o] = -1 if dd > reject else part[j]
    # the points that changed part (or had none) are grouped by their new part and evaluated
    # as the kept ones (the same arithmetic as observation_row's, vectorised)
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
    P2 = np.empty((3, n_moved))
    slot2 = np.empty(n_moved, np.int64)  # a moved point's column in P2
    for j in range(n_moved):
        o = moved_o[order2[j]]
        P2[0, j], P2[1, j], P2[2, j] = X[o, 0], X[o, 1], X[o, 2]
        slot2[order2[j]] = j
    f2, Wslot2 = _fields(P2, start2, geo, idx, n_parts, mode, np.full(n_moved, search))
    # residuals, weights and stats in point order (bit for bit points_pass's); the rows of
    # the points that changed part are kept aside, to be added in point order with their new
    # part's (so that H, g and stats are summed in points_pass's order too)
    moved_row = np.empty((n_moved, max(6, H.shape[1])))
    moved_w = np.empty((3, n_moved))  # r, gradient weight, curvature weight
    kept = np.zeros((4, m))  # the kept points' r, gradient weight, curvature weight, dr/df
    Wm = np.empty(3)
    k = 0
    for o in range(n):
        bp_old = assign[o]
        bp = new_part[o]
        j = slot_of[o]
        X0, X1, X2 = X[o, 0], X[o, 1], X[o, 2]
        if bp < 0:
            if speculative and bp_old >= 0:
                r_old = cost_residual(X0, X1, X2, bp_old, geo, idx, n_parts, mode, 0.0)
                _trial_add(trial_stats, bp_old, r_old, part_scale, 1.0)
            _no_part(o, assign, resid, weight, geo_dist)
            continue
        assign[o] = bp
        n_slots = idx[o_nact + n_parts + bp]
        if bp == bp_old:
            r, kf, gn = _residual(f[j], Wslot, j, n_slots, mode)
        else:
            j2 = slot2[k]
            r, kf, gn = _residual(f2[j2], Wslot2, j2, n_slots, mode)
            if speculative and bp_old >= 0:
                r_old = cost_residual(X0, X1, X2, bp_old, geo, idx, n_parts, mode, 0.0)
                _trial_add(trial_stats, bp_old, r_old, part_scale, 1.0)
        rho, wt, wh = robust(r, part_scale[bp])
        resid[o] = r
        weight[o] = wt
        geo_dist[o] = abs(r) / gn if gn > 0.0 else np.inf
        stats[bp, 0] += 1.0
        stats[bp, 1] += rho
        if speculative and bp == bp_old:
            trial_stats[bp, 0] += 1.0
            trial_stats[bp, 1] += rho
        if bp == bp_old:
            kept[0, j], kept[1, j], kept[2, j], kept[3, j] = r, wt, wh, kf
        else:
            _row(bp, j2, P2, Wslot2, kf, terms, geo, dofg, idx, n_parts, n_slots, work, oJ, Wm)
            nact = idx[o_nact + bp]
            for a in range(6 if idx[o_twist + bp] == 1 else nact):
                moved_row[k, a] = work[oJ + a]
            moved_w[0, k], moved_w[1, k], moved_w[2, k] = r, wt, wh
            k += 1
    # the rows, part by part, in point order
    for bp in range(n_parts):
        _part_rows(bp, start[bp], start[bp + 1], P, Wslot, kept, new_part, order, moved_o, moved_row, moved_w,
                   terms, geo, dofg, idx, n_parts, H, g, stats, M, g6, bufJ, bufWJ, count, work, oJ)
    _pass_finish(H, g, stats, M, g6, bufJ, bufWJ, count, terms, idx, geo, dofg, n_parts, True, row_kind)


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
    D, E, G = np.empty(most), np.empty(most), np.empty((3, most))
    B = np.zeros((9, most) if mode == 1 else (9, 0))
    for bp in range(n_parts):
        j0, j1, n_slots = start[bp], start[bp + 1], idx[o_nact + n_parts + bp]
        Wslot[:3 * n_slots, j0:j1] = 0.0
        if mode == 1:
            _part_coarse(bp, j0, j1, P, geo, idx, o_prims, o_slot, n_slots, f, Wslot, own, B)
        else:
            _part_field(bp, j0, j1, P, geo, idx, o_prims, o_slot, n_slots, f, Wslot, own, D, E, G)
    return f, Wslot


@njit(cache=True, nogil=True, inline="always")
def _primitive(geo, i):
    """Primitive i's packed rotation (row-major), centre and radii (residuals._pack)."""
    return (geo[i, 0], geo[i, 1], geo[i, 2], geo[i, 3], geo[i, 4], geo[i, 5], geo[i, 6], geo[i, 7], geo[i, 8],
            geo[i, 9], geo[i, 10], geo[i, 11], geo[i, 12], geo[i, 13], geo[i, 14])


@njit(cache=True, nogil=True, error_model="numpy")  # no zero-division branches: the loops vectorise
def _part_field(bp, j0, j1, P, geo, idx, o_prims, o_slot, n_slots, f, Wslot, own, D, E, G):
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
        Px, Py, Pz = P[0, j0:j1], P[1, j0:j1], P[2, j0:j1]
        ownj = own[j0:j1]
        G0, G1, G2 = G[0], G[1], G[2]
        for j in range(nj):
            dx, dy, dz = Px[j] - c0, Py[j] - c1, Pz[j] - c2
            y0 = (R0 * dx + R3 * dy + R6 * dz) / l0  # R^T (X - c) / L   (Eq. 6)
            y1 = (R1 * dx + R4 * dy + R7 * dz) / l1
            y2 = (R2 * dx + R5 * dy + R8 * dz) / l2
            g0, g1, g2 = 2.0 * y0 / l0, 2.0 * y1 / l1, 2.0 * y2 / l2
            d = y0 * y0 + y1 * y1 + y2 * y2
            D[j] = d
            G0[j] = R0 * g0 + R1 * g1 + R2 * g2  # G_i = grad_X d_i
            G1[j] = R3 * g0 + R4 * g1 + R5 * g2
            G2[j] = R6 * g0 + R7 * g1 + R8 * g2
            rd = math.sqrt(dx * dx + dy * dy + dz * dz) * (1.0 - SQRT_D_SKIN / math.sqrt(max(d, 1e-300)))
            ownj[j] = rd if rd < ownj[j] else ownj[j]
        for j in range(nj):
            E[j] = math.exp(-2.0 * D[j]) if D[j] < D_CUTOFF else 0.0  # Eq. 7
        fj = f[j0:j1]
        w0, w1, w2 = Wslot[s, j0:j1], Wslot[s + 1, j0:j1], Wslot[s + 2, j0:j1]
        for j in range(nj):
            ei = E[j]
            fj[j] += ei
            w0[j] += ei * G0[j]
            w1[j] += ei * G1[j]
            w2[j] += ei * G2[j]


@njit(cache=True, nogil=True, error_model="numpy")
def _part_coarse(bp, j0, j1, P, geo, idx, o_prims, o_slot, n_slots, r, Wslot, own, B):
    """The coarse residual (mode 1, residuals._coarse_distance) of part bp at the grouped
    points j0..j1: r = the radial distance to the closest primitive's lone skin (the first
    closest, primitive by primitive), W from that primitive (grad_X r = -2 W), and `own` as
    _part_field.  B: scratch [9, j1 - j0] (the closest primitive's d, |X - c|, X - c, G, slot)."""
    nj = j1 - j0
    for q in range(idx[bp], idx[bp + 1]):
        i = idx[o_prims + q]
        slot = float(idx[o_slot + i]) if n_slots > 1 else 0.0
        R0, R1, R2, R3, R4, R5, R6, R7, R8, c0, c1, c2, l0, l1, l2 = _primitive(geo, i)
        Px, Py, Pz = P[0, j0:j1], P[1, j0:j1], P[2, j0:j1]
        ownj, rj = own[j0:j1], r[j0:j1]
        for j in range(nj):
            dx, dy, dz = Px[j] - c0, Py[j] - c1, Pz[j] - c2
            y0 = (R0 * dx + R3 * dy + R6 * dz) / l0  # R^T (X - c) / L   (Eq. 6)
            y1 = (R1 * dx + R4 * dy + R7 * dz) / l1
            y2 = (R2 * dx + R5 * dy + R8 * dz) / l2
            d = y0 * y0 + y1 * y1 + y2 * y2
            n = math.sqrt(dx * dx + dy * dy + dz * dz)
            rd = n * (1.0 - SQRT_D_SKIN / math.sqrt(max(d, 1e-300)))  # segmentation's (field.py)
            ownj[j] = rd if rd < ownj[j] else ownj[j]
            rd = n * (1.0 - SQRT_D_COARSE / math.sqrt(max(d, 1e-300)))  # the residual's (the same level)
            if rd < rj[j]:
                g0, g1, g2 = 2.0 * y0 / l0, 2.0 * y1 / l1, 2.0 * y2 / l2
                rj[j] = rd
                B[0, j], B[1, j], B[2, j], B[3, j], B[4, j] = d, n, dx, dy, dz
                B[5, j] = R0 * g0 + R1 * g1 + R2 * g2  # G_i = grad_X d_i
                B[6, j] = R3 * g0 + R4 * g1 + R5 * g2
                B[7, j] = R6 * g0 + R7 * g1 + R8 * g2
                B[8, j] = slot
    for j in range(nj):
        d = max(B[0, j], 1e-300)
        n = max(B[1, j], 1e-300)
        a = (1.0 - SQRT_D_COARSE / math.sqrt(d)) / n
        b = 0.5 * n * SQRT_D_COARSE * d ** -1.5
        s = 3 * int(B[8, j])
        Wslot[s, j0 + j] = -0.5 * (a * B[2, j] + b * B[5, j])
        Wslot[s + 1, j0 + j] = -0.5 * (a * B[3, j] + b * B[6, j])
        Wslot[s + 2, j0 + j] = -0.5 * (a * B[4, j] + b * B[7, j])


@njit(cache=True, nogil=True, error_model="numpy")
def _segment(P, first, best, bound, sphere, Rw, cw, lw, prim_reach, part_ptr, part_prims):
    """§3.6 for the grouped points P: closest_part_grouped(..., first[j], P[:, j], bound) of
    each, given best[j] = min(bound, the radial distance to part first[j]'s closest primitive)
    -- the other parts visited in the same order with the same tests, part by part for all
    points at once (each part's bounding-sphere test is one vectorised loop).  Returns the
    parts (-1: none within the bound); best[j] becomes the distance to it."""
    n = P.shape[1]
    part = np.empty(n, np.int64)
    for j in range(n):
        part[j] = first[j] if first[j] >= 0 and best[j] < bound else -1
    near = np.empty(n, np.bool_)
    Px, Py, Pz = P[0], P[1], P[2]
    for bp in range(sphere.shape[0]):
        s0, s1, s2, sr = sphere[bp, 0], sphere[bp, 1], sphere[bp, 2], sphere[bp, 3]
        for j in range(n):
            dx, dy, dz = Px[j] - s0, Py[j] - s1, Pz[j] - s2
            t = best[j] + sr
            near[j] = t > 0.0 and dx * dx + dy * dy + dz * dz < t * t and first[j] != bp
        for j in range(n):
            if near[j]:
                _visit_part(bp, j, Px[j], Py[j], Pz[j], best, part, Rw, cw, lw, prim_reach, part_ptr,
                            part_prims)
    return part


@njit(cache=True, nogil=True)
def _visit_part(bp, j, X0, X1, X2, best, part, Rw, cw, lw, prim_reach, part_ptr, part_prims):
    """closest_part_grouped's visit of part bp's primitives for grouped point j."""
    for q in range(part_ptr[bp], part_ptr[bp + 1]):
        i = part_prims[q]
        dx, dy, dz = X0 - cw[i, 0], X1 - cw[i, 1], X2 - cw[i, 2]
        n2 = dx * dx + dy * dy + dz * dz
        t = best[j] + prim_reach[i]
        if t <= 0.0 or n2 >= t * t:
            continue
        y0 = (Rw[i, 0, 0] * dx + Rw[i, 1, 0] * dy + Rw[i, 2, 0] * dz) / lw[i, 0]
        y1 = (Rw[i, 0, 1] * dx + Rw[i, 1, 1] * dy + Rw[i, 2, 1] * dz) / lw[i, 1]
        y2 = (Rw[i, 0, 2] * dx + Rw[i, 1, 2] * dy + Rw[i, 2, 2] * dz) / lw[i, 2]
        d = y0 * y0 + y1 * y1 + y2 * y2
        rd = math.sqrt(n2) * (1.0 - SQRT_D_SKIN / math.sqrt(max(d, 1e-300)))
        if rd < best[j]:
            best[j] = rd
            part[j] = bp


@njit(cache=True, nogil=True)
def _residual(f, Wslot, j, n_slots, mode):
    """Eq. 15 (mode 0) or its distance form (mode 2) of field f (mode 1: f is the coarse
    distance), dr/df and |grad_X r|, as observation_row computes them."""
    if mode == 2:
        r, kf = field_distance(f)
    elif mode == 1:
        r, kf = f, 1.0
    else:
        r, kf = f - 0.5, 1.0
    W0 = W1 = W2 = 0.0
    for s in range(n_slots):
        W0 += Wslot[3 * s, j]
        W1 += Wslot[3 * s + 1, j]
        W2 += Wslot[3 * s + 2, j]
    return r, kf, 2.0 * kf * math.sqrt(W0 * W0 + W1 * W1 + W2 * W2)


@njit(cache=True, nogil=True)
def _next_row(bp, jj, j1, kk, new_part, order, moved_o):
    """The next row of part bp in point order: (jj, kk, kept?) -- the kept point at grouped
    index jj or the moved point kk, whichever comes first; (j1, len, False) after the last."""
    while jj < j1 and new_part[order[jj]] != bp:
        jj += 1
    while kk < moved_o.shape[0] and new_part[moved_o[kk]] != bp:
        kk += 1
    take_kept = jj < j1 and (kk >= moved_o.shape[0] or order[jj] < moved_o[kk])
    return jj, kk, take_kept


@njit(cache=True, nogil=True)
def _part_rows(bp, j0, j1, P, Wslot, kept, new_part, order, moved_o, moved_row, moved_w, terms, geo, dofg,
               idx, n_parts, H, g, stats, M, g6, bufJ, bufWJ, count, work, oJ):
    """Part bp's rows added to its normal equations in point order (residuals._add_row, as
    points_pass adds them): a kept point's row from W (twist form Phi, or the compact row of
    _dof_row), or a moved point's row as observation_row gave it."""
    o_prims = 2 * (n_parts + 1)
    o_nact = o_prims + 2 * geo.shape[0]
    nact = idx[o_nact + bp]
    twist = idx[o_nact + 2 * n_parts + bp] == 1
    n_slots = idx[o_nact + n_parts + bp]
    i0 = idx[o_prims + idx[bp]]  # twist form's origin c_0 (observation_row)
    Wm = np.empty(3)
    jj, kk = j0, 0
    while True:
        jj, kk, take_kept = _next_row(bp, jj, j1, kk, new_part, order, moved_o)
        if take_kept:
            if twist:
                twist_phi(work, oJ, P[0, jj] - geo[i0, 9], P[1, jj] - geo[i0, 10], P[2, jj] - geo[i0, 11],
                          Wslot[0, jj], Wslot[1, jj], Wslot[2, jj], 2.0 * kept[3, jj])
            else:
                _dof_row(bp, jj, P, Wslot, kept[3, jj], terms, dofg, idx, n_parts, nact, n_slots, work, oJ,
                         Wm)
            r, wt, wh = kept[0, jj], kept[1, jj], kept[2, jj]
            jj += 1
        elif kk < moved_o.shape[0]:
            for a in range(6 if twist else nact):
                work[oJ + a] = moved_row[kk, a]
            r, wt, wh = moved_w[0, kk], moved_w[1, kk], moved_w[2, kk]
            kk += 1
        else:
            break
        _add_row(H, g, stats, M, g6, bufJ, bufWJ, count, bp, nact, work, oJ, wh, wt, r, twist, True)


@njit(cache=True, nogil=True)
def _row(bp, j, P, Wslot, kf, terms, geo, dofg, idx, n_parts, n_slots, work, oJ, Wm):
    """work[oJ:] = grouped point j's row on part bp from its W (observation_row's): Phi in
    twist form, else the compact row of _dof_row; kf = dr/df."""
    o_nact = 2 * (n_parts + 1) + 2 * geo.shape[0]
    if idx[o_nact + 2 * n_parts + bp] == 1:
        i0 = idx[2 * (n_parts + 1) + idx[bp]]  # twist form's origin c_0 (observation_row)
        twist_phi(work, oJ, P[0, j] - geo[i0, 9], P[1, j] - geo[i0, 10], P[2, j] - geo[i0, 11], Wslot[0, j],
                  Wslot[1, j], Wslot[2, j], 2.0 * kf)
    else:
        _dof_row(bp, j, P, Wslot, kf, terms, dofg, idx, n_parts, idx[o_nact + bp], n_slots, work, oJ, Wm)


@njit(cache=True, nogil=True)
def _dof_row(bp, j, P, Wslot, kf, terms, dofg, idx, n_parts, nact, n_slots, work, oJ, Wm):
    """work[oJ:oJ + nact] = the row of grouped point j on part bp (observation_row's DoF terms,
    in its order, times dr/df kf)."""
    X0, X1, X2 = P[0, j], P[1, j], P[2, j]
    for c in range(nact):
        work[oJ + c] = 0.0
    last_mask = -1
    C0 = C1 = C2 = 0.0
    for t in range(idx[n_parts + 1 + bp], idx[n_parts + 2 + bp]):
        kind = terms[t, 0]
        k = terms[t, 2]
        mask = terms[t, 3]
        if mask != last_mask:  # W summed over the bones this parameter moves
            Wm[0] = Wm[1] = Wm[2] = 0.0
            for s in range(n_slots):
                if (mask >> s) & 1:
                    Wm[0] += Wslot[3 * s, j]
                    Wm[1] += Wslot[3 * s + 1, j]
                    Wm[2] += Wslot[3 * s + 2, j]
            C0 = X1 * Wm[2] - X2 * Wm[1]  # X x W
            C1 = X2 * Wm[0] - X0 * Wm[2]
            C2 = X0 * Wm[1] - X1 * Wm[0]
            last_mask = mask
        work[oJ + terms[t, 1]] += dof_column(kind, k, dofg, C0, C1, C2, Wm[0], Wm[1], Wm[2])
    if kf != 1.0:
        for c in range(nact):
            work[oJ + c] *= kf


assert MAX_SLOTS <= 63  # the terms' slot masks are int64 bit sets
