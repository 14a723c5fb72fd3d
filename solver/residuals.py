"""Observation residuals and their analytic Jacobians (§3.3 Eq. 15, §3.4 Eq. 16).

Stereo point X assigned to body part bp (Eq. 15):
    r(X) = sum_{i in bp} exp(-2 d_i(x_i)) - 1/2,   x_i = X in primitive i's frame.
Silhouette ray (origin O, unit direction U) assigned to bp (Eq. 16):
    r = sum_{i in bp} exp(-2 d_i(X*)) - 1/2,   X* = O + t* U maximising the part's field.
Because X* maximises the field along the ray, dr/dS = df/dS at fixed X* (envelope theorem),
so Eq. 17 is implied at convergence (the paper's argument) and rays reuse the point row.
Both also come in a distance form (Options.field_residual, `field_distance`): r = g(f)
with g monotone, g(1/2) = 0, g'(1/2) = 1, so X* is the same and the row is Eq. 15's
times g'(f).

Jacobian of one row.  With e_i = exp(-2 d_i), y_i = x_i / L_i, G_i = grad_X d_i =
2 R_i (y_i / L_i) (world) and W = sum_i e_i G_i over the primitives that a parameter moves:
    revolute DoF k (axis w_k, origin p_k):   dr/dtheta_k = 2 (w_k . (X x W) - (w_k x p_k) . W)
    translation DoF k:                        dr/dtheta_k = 2 w_k . W
    skeleton parameter s in D_ini of DoF k:  dr/ds += 2 (R_parent(k) dir_k) . W        (Eq. 3)
    skeleton parameter s in a centre:         dr/ds += 2 e_i G_i . (R_bone c1_i)
    base radius L_ia (effective l = L s_k):   dr/dL_ia = 4 e_i y_ia^2 / L_ia             (Eq. 6)
    shape parameter s_k:                      dr/ds_k += 4 e_i y_ia^2 / s_k
A row only touches the parameters of its part's kinematic chain and primitives, so each
part has a compact list of columns ("terms" below) and rows are never stored in full: the
kernels accumulate per-part normal equations J^T w J and J^T w r (compact, upper triangle).
"""

import math

import numpy as np
from numba import njit

from .field import (
    closest_part,
    closest_part_grouped,
    line_field,
    part_spheres,
    ray_closest_part,
    ray_closest_part_grouped,
    ray_field_maximum,
    ray_quadratics,
    two_closest_parts,
)
from .kinematics import empty_frames, forward_kinematics, primitive_frames

REVOLUTE, PRISMATIC, SKEL_DOF, SKEL_PRIM, RADIUS, SHAPE = range(6)
MAX_SLOTS = 16  # bones per body part
# coarse residual: radial distance to a lone primitive's level set f_i = T_COARSE, larger than
# its skin (f_i = 1/2) because overlapping primitives blend into a skin bigger than each
T_COARSE = 0.5  # = the skin; larger level sets were tried and widen the basin less
SQRT_D_COARSE = math.sqrt(-math.log(T_COARSE) / 2.0)
D_CUTOFF = 40.0  # exp(-2 d) < 2e-35 beyond: taken as 0 (avoids slow denormals, changes nothing)
SQRT_D_T = math.sqrt(math.log(2.0) / 2.0)  # sqrt(d) on a lone primitive's skin (exp(-2 d) = 1/2)
# field_distance at f < 1e-290
FAR_DISTANCE = -2.0 * SQRT_D_T * (math.sqrt(0.5 * 290.0 * math.log(10.0)) - SQRT_D_T)


@njit(cache=True, nogil=True)
def field_distance(f):
    """Eq. 15's residual f - 1/2 in its distance form (mode 2): the same zero set (the skin
    f = 1/2) and the same value and slope there (r ~ f - 1/2 to first order), but outside the
    skin r = -2 s_T (sqrt(-ln(f) / 2) - s_T), which for a lone primitive is the normalised
    radial distance |y| - s_T times the skin gradient, linear in the point's position (the
    field itself saturates at -1/2 and its slope vanishes a few cm out, which makes
    Gauss-Newton steps far too short); inside r = ln(2 f) / 2.  Returns (r, dr/df)."""
    if f >= 0.5:
        return 0.5 * math.log(2.0 * f), 0.5 / f
    if f < 1e-290:
        return FAR_DISTANCE, 0.0
    s = math.sqrt(-0.5 * math.log(f))
    return -2.0 * SQRT_D_T * (s - SQRT_D_T), SQRT_D_T / (2.0 * f * s)


class Terms:
    """Per-part Jacobian term tables for one model and one free-parameter selection.

    part_cols[bp, :part_nact[bp]] are the free-parameter indices (0..n_free-1) of part bp's
    compact columns; term_* (CSR by term_ptr) say how each column is computed (see module doc).
    """

    def __init__(self, model, layout, free_idx):
        a = model.arrays
        n_parts = model.n_parts
        free_idx = np.asarray(free_idx, np.int64)
        self.free_idx = free_idx
        col_of = np.full(layout.size, -1, np.int64)
        col_of[free_idx] = np.arange(free_idx.size)
        skel0, rad0, shape0 = (layout.slices[k].start for k in ("skeleton", "radii", "shape"))
        prim_slot = np.zeros(model.n_primitives, np.int64)
        part_prims, part_ptr = [], [0]
        all_terms, term_ptr, cols_list = [], [0], []
        for bp in range(n_parts):
            prims = [int(i) for i in np.flatnonzero(a.prim_part == bp)]
            bones = sorted({int(a.prim_bone[i]) for i in prims})
            if len(bones) > MAX_SLOTS:
                raise ValueError(f"body part {model.part_names[bp]} has more than {MAX_SLOTS} bones")
            for i in prims:
                prim_slot[i] = bones.index(int(a.prim_bone[i]))
            part_prims += prims
            part_ptr.append(len(part_prims))
            masks = {}
            for s, b in enumerate(bones):
                k = b
                while k >= 0:
                    masks[k] = masks.get(k, 0) | (1 << s)
                    k = int(a.dof_parent[k])
            cols, slot_of = [], {}

            def slot(state_index, cols=cols, slot_of=slot_of):
                c = int(col_of[state_index])
                if c < 0:
                    return -1
                if c not in slot_of:
                    slot_of[c] = len(cols)
                    cols.append(c)
                return slot_of[c]

            terms = []
            for k in sorted(masks):
                s = slot(k)
                if s >= 0:
                    terms.append((REVOLUTE if a.dof_kind[k] == 0 else PRISMATIC, s, k, masks[k], -1))
                if a.dof_skel[k] >= 0:
                    s = slot(skel0 + a.dof_skel[k])
                    if s >= 0:
                        terms.append((SKEL_DOF, s, k, masks[k], -1))
            terms.sort(key=lambda t: t[3])  # kernels cache the per-mask sums
            for q, i in enumerate(prims):  # primitive terms store the index q within the part
                if a.prim_skel[i] >= 0:
                    s = slot(skel0 + a.prim_skel[i])
                    if s >= 0:
                        terms.append((SKEL_PRIM, s, q, -1, -1))
                for ax in range(3):
                    s = slot(rad0 + 3 * i + ax)
                    if s >= 0:
                        terms.append((RADIUS, s, q, ax, -1))
                    k = a.prim_shape[i, ax]
                    if k >= 0:
                        s = slot(shape0 + k)
                        if s >= 0:
                            terms.append((SHAPE, s, q, ax, int(k)))
            all_terms += terms
            term_ptr.append(len(all_terms))
            cols_list.append(cols)
        t = np.array(all_terms, np.int64).reshape(-1, 5)
        self.term_kind, self.term_slot, self.term_a, self.term_b, self.term_c = (
            np.ascontiguousarray(t[:, j]) for j in range(5))
        self.term_ptr = np.array(term_ptr, np.int64)
        self.part_ptr = np.array(part_ptr, np.int64)
        self.part_prims = np.array(part_prims, np.int64)
        self.prim_slot = prim_slot
        self.part_nact = np.array([len(c) for c in cols_list], np.int64)
        self.max_act = max(1, int(self.part_nact.max()))
        self.part_cols = np.full((n_parts, self.max_act), -1, np.int64)
        for bp, c in enumerate(cols_list):
            self.part_cols[bp, :len(c)] = c
        self.max_prims = int(np.diff(self.part_ptr).max())


# Packed arguments (few arrays per call keep the per-observation call cheap):
#   geo[i]  = R_i (9, row-major) | centre c_i (3) | effective radii l_i (3) | c1w_i (3)   (world)
#   dofg[k] = axis w_k (3) | origin p_k (3) | tdir_k (3) | w_k x p_k (3)                  (world)
#   terms[t] = kind, slot, a, b, c  (see Terms)
#   idx = part_ptr (n_parts+1) | term_ptr (n_parts+1) | part_prims | prim_slot | part_nact | part_nslots
#         | part_twist (1: the part's rows are taken in twist form, see twist_parts)
#   work = e (maxp) | G (3 maxp) | Y (3 maxp) | Wslot (3 MAX_SLOTS) | J (max_act) | y (3)


def state_geometry(model, x, layout, part_ptr, part_prims):
    """(kinematics.Frames, reach, geo, dofg, part spheres) at full state `x`: what
    kinematics.frames, the packing of geo and dofg (_pack) and field.part_spheres compute (reach = the largest
    radius times sqrt(d_T)), in one kernel call (geometry_kernel; the same numbers)."""
    a = model.arrays
    s = layout.slices
    n, n_prim = model.n_dof, model.n_primitives
    f = empty_frames(model)
    reach, geo, dofg = np.empty(n_prim), np.empty((n_prim, 18)), np.empty((n, 12))
    sphere = np.empty((part_ptr.shape[0] - 1, 4))
    geometry_kernel(a.dof_parent, a.dof_kind, a.dof_axis, a.dof_rot_ini, a.dof_offset, a.dof_dir,
                             a.dof_skel, a.prim_bone, a.prim_rot, a.prim_c0, a.prim_c1, a.prim_skel,
                             a.prim_shape, np.ascontiguousarray(x[:n]),
                             np.ascontiguousarray(x[s["skeleton"]]),
                             np.ascontiguousarray(x[s["radii"]]).reshape(-1, 3),
                             np.ascontiguousarray(x[s["shape"]]), part_ptr, part_prims, f.R, f.p, f.w, f.tdir,
                             f.prim_R, f.prim_c, f.prim_l, f.prim_c1, reach, geo, dofg, sphere)
    return f, reach, geo, dofg, sphere


@njit(cache=True, nogil=True)
def geometry_kernel(dof_parent, dof_kind, dof_axis, dof_rot_ini, dof_offset, dof_dir, dof_skel, prim_bone,
                    prim_rot, prim_c0, prim_c1, prim_skel, prim_shape, theta, skel, radii, shape, part_ptr,
                    part_prims, R, p, w, tdir, Rw, cw, lw, c1w, reach, geo, dofg, sphere):
    """state_geometry's kernels in one call (a call's overhead is most of a small kernel's
    time), the part spheres into `sphere` (returning an array costs 5 us: its boxing)."""
    forward_kinematics(dof_parent, dof_kind, dof_axis, dof_rot_ini, dof_offset, dof_dir, dof_skel, theta,
                       skel, R, p, w, tdir)
    primitive_frames(prim_bone, prim_rot, prim_c0, prim_c1, prim_skel, prim_shape, radii, shape, skel, R, p,
                     Rw, cw, lw, c1w)
    for i in range(lw.shape[0]):
        reach[i] = max(lw[i, 0], max(lw[i, 1], lw[i, 2])) * SQRT_D_T
    _pack(Rw, cw, lw, c1w, w, p, tdir, geo, dofg)
    sphere[:] = part_spheres(cw, reach, part_ptr, part_prims)


@njit(cache=True, nogil=True)
def _pack(Rw, cw, lw, c1w, w, p, tdir, geo, dofg):
    for i in range(cw.shape[0]):
        for r in range(3):
            for c in range(3):
                geo[i, 3 * r + c] = Rw[i, r, c]
            geo[i, 9 + r] = cw[i, r]
            geo[i, 12 + r] = lw[i, r]
            geo[i, 15 + r] = c1w[i, r]
    for k in range(w.shape[0]):
        for r in range(3):
            dofg[k, r] = w[k, r]
            dofg[k, 3 + r] = p[k, r]
            dofg[k, 6 + r] = tdir[k, r]
        dofg[k, 9] = w[k, 1] * p[k, 2] - w[k, 2] * p[k, 1]
        dofg[k, 10] = w[k, 2] * p[k, 0] - w[k, 0] * p[k, 2]
        dofg[k, 11] = w[k, 0] * p[k, 1] - w[k, 1] * p[k, 0]


def pack_terms(t, n_parts, n_prims):
    """terms and idx arrays (see above) of a Terms table."""
    nslots = np.zeros(n_parts, np.int64)
    for bp in range(n_parts):
        prims = t.part_prims[t.part_ptr[bp]:t.part_ptr[bp + 1]]
        nslots[bp] = t.prim_slot[prims].max() + 1
    terms = np.ascontiguousarray(np.stack([t.term_kind, t.term_slot, t.term_a, t.term_b, t.term_c], axis=1)
                                 .reshape(-1, 5))
    idx = np.concatenate([t.part_ptr, t.term_ptr, t.part_prims, t.prim_slot, t.part_nact, nslots,
                          twist_parts(t, nslots)])
    idx = idx.astype(np.int64)
    return terms, idx


def twist_parts(t, nslots):
    """1 for the parts whose normal equations are accumulated in twist form (observation_row,
    want_row 2): every column a DoF (pose only), all primitives on one bone, and more than 6
    columns.  Then every revolute column is 2 (w . (X x W) - (w x p) . W) = xi_k . Phi with
    xi_k = (w_k, -(w_k x (p_k - c))) (a prismatic one: xi_k = (0, w_k)) and Phi =
    2 ((X - c) x W, W) for any c (c = the part's first primitive centre, so that nothing
    cancels), so
    sum wh J J^T = Xi^T (sum wh Phi Phi^T) Xi: a 6 x 6 sum per observation instead of
    nact x nact (the articulated-ICP form, e.g. Ganapathi et al. 2012)."""
    out = np.zeros(nslots.size, np.int64)
    for bp in range(nslots.size):
        kinds = t.term_kind[t.term_ptr[bp]:t.term_ptr[bp + 1]]
        out[bp] = int(nslots[bp] == 1 and t.part_nact[bp] > 6 and bool(np.all(kinds <= PRISMATIC)))
    return out


@njit(cache=True, nogil=True)
def observation_row(X0, X1, X2, bp, geo, dofg, terms, idx, n_parts, n_prims, radii, shape, work, maxp,
                    want_row, mode, f0=0.0):
    """Residual r (Eq. 15/16) and |grad_X r| at X for part bp; with want_row 1 the compact
    row J (work[J0:J0 + nact]); with want_row 2 the same, except for the parts taken in twist
    form (twist_parts), whose work[J0:J0 + 6] receives Phi (J = Xi^T Phi).

    mode 1 (coarse stage, see lm.solve) replaces Eq. 15 by the radial distance to the part's
    closest primitive, a metric residual with a long reach; mode 2 is Eq. 15 in its distance
    form (field_distance: r and the row scaled by dr/df).

    f0: the field of every other part at X (rest_field; Options.blend_field), added to the
    part's own sum so that r is Eq. 7's blended field's; it is held fixed in the row (the
    row differentiates the part's own primitives only)."""
    lo, hi = idx[bp], idx[bp + 1]
    o_prims = 2 * (n_parts + 1)
    o_slot = o_prims + n_prims
    o_nact = o_slot + n_prims
    nact = idx[o_nact + bp]
    n_slots = idx[o_nact + n_parts + bp]
    oG, oY, oW = maxp, 4 * maxp, 7 * maxp
    oJ = oW + 3 * MAX_SLOTS
    twist = want_row == 2 and idx[o_nact + 2 * n_parts + bp] == 1
    # e_i, G_i kept per primitive only where the row's primitive terms (or the coarse
    # distance) read them; mode 1 reads no e_i (its residual and W are the coarse distance's)
    per_prim = mode == 1 or (want_row != 0 and not twist)
    field = mode != 1
    one = n_slots == 1  # then W is summed in registers (the same sums in the same order)
    for s in range(3 * n_slots):
        work[oW + s] = 0.0
    f = f0
    Ws0 = Ws1 = Ws2 = 0.0
    for q in range(hi - lo):
        i = idx[o_prims + lo + q]
        dx, dy, dz = X0 - geo[i, 9], X1 - geo[i, 10], X2 - geo[i, 11]
        l0, l1, l2 = geo[i, 12], geo[i, 13], geo[i, 14]
        y0 = (geo[i, 0] * dx + geo[i, 3] * dy + geo[i, 6] * dz) / l0  # R^T (X - c) / L   (Eq. 6)
        y1 = (geo[i, 1] * dx + geo[i, 4] * dy + geo[i, 7] * dz) / l1
        y2 = (geo[i, 2] * dx + geo[i, 5] * dy + geo[i, 8] * dz) / l2
        g0, g1, g2 = 2.0 * y0 / l0, 2.0 * y1 / l1, 2.0 * y2 / l2
        G0 = geo[i, 0] * g0 + geo[i, 1] * g1 + geo[i, 2] * g2  # G_i = grad_X d_i
        G1 = geo[i, 3] * g0 + geo[i, 4] * g1 + geo[i, 5] * g2
        G2 = geo[i, 6] * g0 + geo[i, 7] * g1 + geo[i, 8] * g2
        work[oY + 3 * q] = y0  # also read by points_pass's segmentation (closest_part_grouped's yfirst)
        work[oY + 3 * q + 1] = y1
        work[oY + 3 * q + 2] = y2
        if per_prim:
            work[oG + 3 * q] = G0
            work[oG + 3 * q + 1] = G1
            work[oG + 3 * q + 2] = G2
        if not field:
            continue
        d = y0 * y0 + y1 * y1 + y2 * y2
        ei = math.exp(-2.0 * d) if d < D_CUTOFF else 0.0  # Eq. 7 with w_i = 1
        if per_prim:
            work[q] = ei
        if one:
            Ws0 += ei * G0
            Ws1 += ei * G1
            Ws2 += ei * G2
        else:
            s = oW + 3 * idx[o_slot + i]
            work[s] += ei * G0
            work[s + 1] += ei * G1
            work[s + 2] += ei * G2
        f += ei
    if one:
        work[oW], work[oW + 1], work[oW + 2] = Ws0, Ws1, Ws2
    resid = f - 0.5  # Eq. 15: T = 1/2
    kf = 1.0
    if mode == 2:
        resid, kf = field_distance(f)
    qbest = -1
    cn = 0.0
    cd = 1.0
    if mode == 1:
        resid, qbest, cn, cd = _coarse_distance(X0, X1, X2, lo, hi, geo, idx, o_prims, o_slot, work, maxp,
                                                n_slots)
    W0 = 0.0
    W1 = 0.0
    W2 = 0.0
    for s in range(n_slots):
        W0 += work[oW + 3 * s]
        W1 += work[oW + 3 * s + 1]
        W2 += work[oW + 3 * s + 2]
    gradnorm = 2.0 * kf * math.sqrt(W0 * W0 + W1 * W1 + W2 * W2)  # |grad_X r| = 2 |W| (dr/df)
    if want_row == 0:
        return resid, gradnorm
    if twist:  # twist form: Phi = 2 kf (X' x W, W)
        # X' = X - c_0 (the part's first primitive centre; twist_parts): the identity holds
        # for any origin, and one on the part keeps X' x W from cancelling in H = Xi^T M Xi
        i0 = idx[o_prims + lo]
        R0, R1, R2 = X0 - geo[i0, 9], X1 - geo[i0, 10], X2 - geo[i0, 11]
        twist_phi(work, oJ, R0, R1, R2, W0, W1, W2, 2.0 * kf)
        return resid, gradnorm
    for c in range(nact):
        work[oJ + c] = 0.0
    last_mask = -1
    M0 = M1 = M2 = 0.0
    C0 = C1 = C2 = 0.0
    for t in range(idx[n_parts + 1 + bp], idx[n_parts + 2 + bp]):
        kind = terms[t, 0]
        if kind <= SKEL_DOF:
            k = terms[t, 2]
            mask = terms[t, 3]
            if mask != last_mask:  # W summed over the bones this parameter moves
                M0 = M1 = M2 = 0.0
                for s in range(n_slots):
                    if (mask >> s) & 1:
                        M0 += work[oW + 3 * s]
                        M1 += work[oW + 3 * s + 1]
                        M2 += work[oW + 3 * s + 2]
                C0 = X1 * M2 - X2 * M1  # X x W
                C1 = X2 * M0 - X0 * M2
                C2 = X0 * M1 - X1 * M0
                last_mask = mask
            val = dof_column(kind, k, dofg, C0, C1, C2, M0, M1, M2)
        else:
            q = terms[t, 2]
            i = idx[o_prims + lo + q]
            ax = terms[t, 3]
            if mode == 1:  # coarse residual: only the closest primitive qbest matters
                val = 0.0
                if q == qbest:
                    sl = oW + 3 * idx[o_slot + i]
                    if kind == SKEL_PRIM:
                        val = 2.0 * (work[sl] * geo[i, 15] + work[sl + 1] * geo[i, 16]
                                     + work[sl + 2] * geo[i, 17])
                    else:  # dr/dl_a = -n sqrt(d_T) d^-1.5 y_a^2 / l_a, times dl_a/dL_a or dl_a/ds_k
                        ya = work[oY + 3 * q + ax]
                        val = -cn * SQRT_D_COARSE * cd ** -1.5 * ya * ya
                        val /= radii[i, ax] if kind == RADIUS else shape[terms[t, 4]]
            elif kind == SKEL_PRIM:
                eq = work[q]
                val = 2.0 * eq * (work[oG + 3 * q] * geo[i, 15] + work[oG + 3 * q + 1] * geo[i, 16]
                                  + work[oG + 3 * q + 2] * geo[i, 17])
            else:
                ya = work[oY + 3 * q + ax]
                val = 4.0 * work[q] * ya * ya
                val /= radii[i, ax] if kind == RADIUS else shape[terms[t, 4]]
        work[oJ + terms[t, 1]] += val
    if mode == 2:
        for c in range(nact):
            work[oJ + c] *= kf
    return resid, gradnorm


@njit(cache=True, nogil=True, inline="always")
def twist_phi(work, oJ, R0, R1, R2, W0, W1, W2, k2):
    """work[oJ:oJ + 6] = Phi = k2 (R x W, W), a twist-form row (twist_parts; R = X - c_0,
    k2 = 2 dr/df)."""
    work[oJ] = k2 * (R1 * W2 - R2 * W1)
    work[oJ + 1] = k2 * (R2 * W0 - R0 * W2)
    work[oJ + 2] = k2 * (R0 * W1 - R1 * W0)
    work[oJ + 3] = k2 * W0
    work[oJ + 4] = k2 * W1
    work[oJ + 5] = k2 * W2


@njit(cache=True, nogil=True, inline="always")
def dof_column(kind, k, dofg, C0, C1, C2, M0, M1, M2):
    """A DoF's or D_ini skeleton parameter's entry of a row (module doc), from M = W summed
    over the bones it moves and C = X x M."""
    if kind == REVOLUTE:  # 2 (w . (X x W) - (w x p) . W)
        return 2.0 * (dofg[k, 0] * C0 + dofg[k, 1] * C1 + dofg[k, 2] * C2
                      - dofg[k, 9] * M0 - dofg[k, 10] * M1 - dofg[k, 11] * M2)
    if kind == PRISMATIC:
        return 2.0 * (dofg[k, 0] * M0 + dofg[k, 1] * M1 + dofg[k, 2] * M2)
    return 2.0 * (dofg[k, 6] * M0 + dofg[k, 7] * M1 + dofg[k, 8] * M2)  # skeleton in D_ini (Eq. 3)


@njit(cache=True, nogil=True)
def _coarse_distance(X0, X1, X2, lo, hi, geo, idx, o_prims, o_slot, work, maxp, n_slots):
    """Radial distance to the part's closest lone primitive skin (field.py); sets Wslot so
    that grad_X r = -2 W as for Eq. 15 (the DoF terms of observation_row then apply)."""
    oG, oY, oW = maxp, 4 * maxp, 7 * maxp
    best = np.inf
    qb = 0
    for q in range(hi - lo):
        i = idx[o_prims + lo + q]
        d = work[oY + 3 * q] ** 2 + work[oY + 3 * q + 1] ** 2 + work[oY + 3 * q + 2] ** 2
        dx, dy, dz = X0 - geo[i, 9], X1 - geo[i, 10], X2 - geo[i, 11]
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        dist = n * (1.0 - SQRT_D_COARSE / math.sqrt(max(d, 1e-300)))
        if dist < best:
            best = dist
            qb = q
    i = idx[o_prims + lo + qb]
    d = max(work[oY + 3 * qb] ** 2 + work[oY + 3 * qb + 1] ** 2 + work[oY + 3 * qb + 2] ** 2, 1e-300)
    dx, dy, dz = X0 - geo[i, 9], X1 - geo[i, 10], X2 - geo[i, 11]
    n = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-300)
    a = (1.0 - SQRT_D_COARSE / math.sqrt(d)) / n
    b = 0.5 * n * SQRT_D_COARSE * d ** -1.5
    for s in range(3 * n_slots):
        work[oW + s] = 0.0
    s = oW + 3 * idx[o_slot + i]
    work[s] = -0.5 * (a * dx + b * work[oG + 3 * qb])
    work[s + 1] = -0.5 * (a * dy + b * work[oG + 3 * qb + 1])
    work[s + 2] = -0.5 * (a * dz + b * work[oG + 3 * qb + 2])
    return best, qb, n, d


@njit(cache=True, nogil=True)
def cost_residual(X0, X1, X2, bp, geo, idx, n_parts, mode, f0=0.0):
    """The residual of observation_row alone (Eq. 15, or the coarse radial distance in mode
    1), computed in the same order (bit for bit the same r) without gradients or rows: what a
    trial evaluation (cost only) needs."""
    o_prims = 2 * (n_parts + 1)
    f = f0
    best = np.inf
    for q in range(idx[bp], idx[bp + 1]):
        i = idx[o_prims + q]
        dx, dy, dz = X0 - geo[i, 9], X1 - geo[i, 10], X2 - geo[i, 11]
        y0 = (geo[i, 0] * dx + geo[i, 3] * dy + geo[i, 6] * dz) / geo[i, 12]
        y1 = (geo[i, 1] * dx + geo[i, 4] * dy + geo[i, 7] * dz) / geo[i, 13]
        y2 = (geo[i, 2] * dx + geo[i, 5] * dy + geo[i, 8] * dz) / geo[i, 14]
        d = y0 * y0 + y1 * y1 + y2 * y2
        if mode == 1:
            n = math.sqrt(dx * dx + dy * dy + dz * dz)
            dist = n * (1.0 - SQRT_D_COARSE / math.sqrt(max(d, 1e-300)))
            if dist < best:
                best = dist
        else:
            f += math.exp(-2.0 * d) if d < D_CUTOFF else 0.0
    if mode == 1:
        return best
    if mode == 2:
        return field_distance(f)[0]
    return f - 0.5


# rest_field: beyond REST_REACH lone-skin radii (reach_i = the largest radius times sqrt(d_T))
# of its centre a primitive's exp(-2 d) is below 6e-6 (d >= (distance / largest radius)^2)
REST_REACH = 4.16


@njit(cache=True, nogil=True)
def part_reaches(prim_reach, idx, n_parts):
    """Per part, the largest reach of its primitives (rest_field's bound for whole parts)."""
    o_prims = 2 * (n_parts + 1)
    out = np.zeros(n_parts)
    for k in range(n_parts):
        for q in range(idx[k], idx[k + 1]):
            out[k] = max(out[k], prim_reach[idx[o_prims + q]])
    return out


@njit(cache=True, nogil=True)
def rest_field(X0, X1, X2, bp, geo, idx, n_parts, sphere, prim_reach, part_reach):
    """The field of Eq. 7 at X of every part but bp: what Eq. 15's sum over bp's primitives
    leaves out of the skin's blend (Options.blend_field).  Primitives farther than REST_REACH
    reaches (field < 6e-6) are skipped, whole parts too when their sphere is."""
    o_prims = 2 * (n_parts + 1)
    f = 0.0
    for k in range(n_parts):
        if k == bp:
            continue
        dx, dy, dz = X0 - sphere[k, 0], X1 - sphere[k, 1], X2 - sphere[k, 2]
        t = sphere[k, 3] + (REST_REACH - 1.0) * part_reach[k]
        if dx * dx + dy * dy + dz * dz >= t * t:
            continue
        for q in range(idx[k], idx[k + 1]):
            i = idx[o_prims + q]
            dx, dy, dz = X0 - geo[i, 9], X1 - geo[i, 10], X2 - geo[i, 11]
            t = REST_REACH * prim_reach[i]
            if dx * dx + dy * dy + dz * dz >= t * t:
                continue
            y0 = (geo[i, 0] * dx + geo[i, 3] * dy + geo[i, 6] * dz) / geo[i, 12]
            y1 = (geo[i, 1] * dx + geo[i, 4] * dy + geo[i, 7] * dz) / geo[i, 13]
            y2 = (geo[i, 2] * dx + geo[i, 5] * dy + geo[i, 8] * dz) / geo[i, 14]
            f += math.exp(-2.0 * (y0 * y0 + y1 * y1 + y2 * y2))
    return f


@njit(cache=True, nogil=True)
def robust(resid, scale):
    """Cauchy loss rho = c^2 log(1 + z), z = r^2 / c^2: returns (rho, gradient weight rho',
    curvature weight).  The curvature weight is the exact second derivative of rho along r,
    rho' + 2 z rho'' = (1 - z) / (1 + z)^2, floored at rho' / 10 to stay positive (Triggs et
    al. 2000; plain IRLS uses rho' and overestimates the curvature, which halves every step).
    scale c <= 0: plain r^2.

    c = (part's skin gradient) * sigma (Problem.start) turns a geometric scale sigma into
    field units, so a point about sigma off the skin is down-weighted by half."""
    if scale <= 0.0:
        return resid * resid, 1.0, 1.0
    s2 = scale * scale
    z = resid * resid / s2
    wg = 1.0 / (1.0 + z)
    return s2 * log1p(z), wg, max((1.0 - z) * wg * wg, 0.1 * wg)


@njit(cache=True, nogil=True, inline="always")
def log1p(z):
    """math.log1p(z) for z >= 0 within 2 ulp, ~2x faster (a log and a division, Goldberg 1991,
    Theorem 4: u = 1 + z rounded, log(u) z / (u - 1))."""
    u = 1.0 + z
    return z if u == 1.0 else math.log(u) * (z / (u - 1.0))


@njit(cache=True, nogil=True)
def _finish(o, bp, r, gn, part_scale, want, store, work, oJ, nact, resid, weight, geo_dist, H, g, stats,
            rows, visible=1.0, count=1.0):
    """Robust weights, per-part normal equations (upper triangle) and stats of one row;
    weight[o] is the IRLS weight (times `visible`, the observation's visibility weight for
    part bp, see visibility.py), stats[bp, 3] sums the geometric distances |r| / |grad r|;
    the observation counts `count` in stats[bp, 0] (a fuzzy share, fuzzy_points_pass).
    Returns the row's curvature weight and rho (both times `visible`)."""
    rho, wt, wh = robust(r, part_scale[bp])
    rho *= visible
    wt *= visible
    wh *= visible
    resid[o] = r
    weight[o] = wt
    if gn > 0.0:
        geo_dist[o] = abs(r) / gn
    else:
        geo_dist[o] = np.inf
    if store:
        for a in range(nact):
            rows[o, a] = work[oJ + a]
    stats[bp, 0] += count
    stats[bp, 1] += rho
    if want:
        s = 0.0
        for a in range(nact):
            ja = work[oJ + a]
            s += ja * ja
            g[bp, a] += wt * ja * r
            hj = wh * ja
            for b in range(a, nact):
                H[bp, a, b] += hj * work[oJ + b]
        stats[bp, 2] += wt * s
    return wh, rho


@njit(cache=True, nogil=True, inline="always")
def _no_part(o, assign, resid, weight, geo_dist):
    """Point o is taken by no part (rejected, §3.6): no residual, no weight, no row."""
    assign[o] = -1
    resid[o] = 0.0
    weight[o] = 0.0
    geo_dist[o] = np.inf


@njit(cache=True, nogil=True)
def _finish_cost(o, bp, r, part_scale, visible, resid, weight, geo_dist, stats):
    """_finish for a trial evaluation (cost only): robust weight and stats of residual r;
    its distance to the skin is not computed (NaN)."""
    rho, wt, _wh = robust(r, part_scale[bp])
    resid[o] = r
    weight[o] = wt * visible
    geo_dist[o] = np.nan
    stats[bp, 0] += 1.0
    stats[bp, 1] += rho * visible


# fuzzy segmentation: a second part farther than this many sigma beyond the first gets no share
FUZZY_BAND = 4.0


@njit(cache=True, nogil=True)
def fuzzy_share(d1, d2, sigma):
    """The closest part's share of a point at (radial) distances d1 <= d2 from its two closest
    parts' skins, the fuzzy assignment §3.6 proposes: the posterior of a two-part mixture with
    Gaussian distance noise sigma, exp(-d1^2 / 2 sigma^2) / (that + exp(-d2^2 / 2 sigma^2)),
    distances inside a skin taken as 0 (a point inside both is shared equally)."""
    a, b = max(d1, 0.0), max(d2, 0.0)
    return 1.0 / (1.0 + math.exp(-(b * b - a * a) / (2.0 * sigma * sigma)))


@njit(cache=True, nogil=True)
def _shared_cost(stats, bp, r, part_scale, share):
    """A cost-only row of residual r on part bp with its fuzzy share: stats (count, sum rho)
    += share (1, rho); returns the gradient weight times the share."""
    rho, wt, _wh = robust(r, part_scale[bp])
    stats[bp, 0] += share
    stats[bp, 1] += rho * share
    return wt * share


@njit(cache=True, nogil=True)
def _trial_add(trial_stats, bp, r, part_scale, visible):
    """A speculative trial's (count, sum rho) of residual r on part bp, as _finish_cost's."""
    rho, _wt, _wh = robust(r, part_scale[bp])
    trial_stats[bp, 0] += 1.0
    trial_stats[bp, 1] += rho * visible


@njit(cache=True, nogil=True)
def points_pass(X, geo, dofg, terms, idx, n_parts, radii, shape, Rw, cw, lw, prim_part, prim_reach, sphere,
                segment, reject, search, part_scale, want, mode, assign, resid, weight, dist, geo_dist, H, g,
                stats, rows, visible, trial_stats, blend=False):
    """One pass over stereo points: §3.6 segmentation (if `segment`, else use `assign`;
    points farther than reject are rejected, and their distance dist[o] is exact up to
    `search` >= reject, inf beyond),
    Eq. 15 residuals, robust weights and (want) per-part normal equations H, g; stats[bp] =
    (count, sum rho, sum w |J|^2).  rows [n, max_act] receives compact rows if it has n rows.
    visible [n, n_parts] weighs point o's row by visible[o, its part] (visibility.py); with
    0 rows every point has weight 1.

    trial_stats with n_parts rows (a speculative trial, Problem.trial_cost; with `segment`):
    the pass also accumulates there the (count, sum rho) that a cost-only pass with the
    incoming `assign` would (the trial's judgement under the previous segmentation, bit for
    bit), while it segments anew and computes everything else at this state, ready for the
    evaluation that follows if the step is accepted.

    blend (Options.blend_field; not in mode 1): each residual is of the blended field, the
    point's part's own sum plus rest_field (held fixed in its row)."""
    n_prims = geo.shape[0]
    o_prims = 2 * (n_parts + 1)
    o_nact = o_prims + 2 * n_prims
    o_twist = o_nact + 2 * n_parts
    part_prims = idx[o_prims:o_prims + n_prims]
    store = rows.shape[0] == X.shape[0]
    use_visible = visible.shape[0] == X.shape[0]
    maxp, oJ, work, y, row_kind, count, M, g6, bufJ, bufWJ = _pass_scratch(idx, n_parts, H, store, want)
    # a trial evaluation (no segmentation, no normal equations, no rows) needs the cost only:
    # residuals without gradients; its distances to the skin (geo_dist) are not computed (NaN)
    cost_only = not segment and row_kind == 0
    speculative = segment and trial_stats.shape[0] == n_parts
    part_reach = part_reaches(prim_reach, idx, n_parts) if blend else prim_reach[:0]
    f0 = f0_old = 0.0
    for o in range(X.shape[0]):
        X0, X1, X2 = X[o, 0], X[o, 1], X[o, 2]
        if cost_only:
            bp = assign[o]
            if bp < 0:
                resid[o] = 0.0
                weight[o] = 0.0
                geo_dist[o] = np.inf
                continue
            if blend:
                f0 = rest_field(X0, X1, X2, bp, geo, idx, n_parts, sphere, prim_reach, part_reach)
            _finish_cost(o, bp, cost_residual(X0, X1, X2, bp, geo, idx, n_parts, mode, f0), part_scale,
                         visible[o, bp] if use_visible else 1.0, resid, weight, geo_dist, stats)
            continue
        bp_old = assign[o]
        # a point that keeps its part (nearly all with one) has its row computed first, and
        # the segmentation takes that part's d_i from the row's y_i (the same numbers)
        pre = segment and bp_old >= 0
        r, gn = 0.0, 0.0
        if pre:
            if blend:
                f0_old = rest_field(X0, X1, X2, bp_old, geo, idx, n_parts, sphere, prim_reach, part_reach)
            r, gn = observation_row(X0, X1, X2, bp_old, geo, dofg, terms, idx, n_parts, n_prims, radii, shape,
                                    work, maxp, row_kind, mode, f0_old)
            bp, dd = closest_part_grouped(Rw, cw, lw, prim_reach, idx, part_prims, sphere, bp_old,
                                          X0, X1, X2, y, search, work, 4 * maxp)
        elif segment:
            bp, dd = closest_part_grouped(Rw, cw, lw, prim_reach, idx, part_prims, sphere, bp_old,
                                          X0, X1, X2, y, search)
        if segment:
            if use_visible and bp >= 0 and visible[o, bp] < 1.0:  # prefer a part visible there
                b2, d2 = closest_part(Rw, cw, lw, prim_part, prim_reach, X0, X1, X2, y, visible[o])
                if b2 >= 0 and d2 <= reject:
                    bp, dd = b2, d2
            dist[o] = dd
            if dd > reject:
                bp = -1
        else:
            bp = assign[o]
        if bp < 0:
            if speculative and bp_old >= 0:
                r_old = cost_residual(X0, X1, X2, bp_old, geo, idx, n_parts, mode, f0_old)
                _trial_add(trial_stats, bp_old, r_old, part_scale, visible[o, bp_old] if use_visible else 1.0)
            _no_part(o, assign, resid, weight, geo_dist)
            continue
        assign[o] = bp
        if not (pre and bp == bp_old):
            if blend:
                f0 = rest_field(X0, X1, X2, bp, geo, idx, n_parts, sphere, prim_reach, part_reach)
            r, gn = observation_row(X0, X1, X2, bp, geo, dofg, terms, idx, n_parts, n_prims, radii, shape,
                                    work, maxp, row_kind, mode, f0)
        if speculative and bp_old >= 0 and bp_old != bp:
            r_old = cost_residual(X0, X1, X2, bp_old, geo, idx, n_parts, mode, f0_old)
            _trial_add(trial_stats, bp_old, r_old, part_scale, visible[o, bp_old] if use_visible else 1.0)
        nact = idx[o_nact + bp]
        vis = visible[o, bp] if use_visible else 1.0
        # H, g: rows buffered per part and added BLOCK at a time (_flush_rows); _add_row's
        # body written out (called, even inlined, the pass took 4-5 % longer: in-process A/B)
        wh, rho = _finish(o, bp, r, gn, part_scale, False, store, work, oJ, nact, resid, weight, geo_dist, H,
                          g, stats, rows, vis)
        if speculative and bp_old == bp:  # the same part: _trial_add's rho is _finish's (the same r)
            trial_stats[bp, 0] += 1.0
            trial_stats[bp, 1] += rho
        if row_kind == 2 and idx[o_twist + bp] == 1:
            _twist_add(M, g6, bp, work, oJ, wh, weight[o], r)
        elif want:
            wt = weight[o]  # robust gradient weight times vis (_finish)
            k = count[bp]
            s = 0.0
            for a in range(nact):
                ja = work[oJ + a]
                s += ja * ja
                g[bp, a] += wt * ja * r
                bufJ[bp, a, k] = ja
                bufWJ[bp, a, k] = wh * ja
            stats[bp, 2] += wt * s
            count[bp] = k + 1
            if k + 1 == BLOCK:
                _flush_rows(H, bufJ, bufWJ, bp, nact, BLOCK)
                count[bp] = 0
    _pass_finish(H, g, stats, M, g6, bufJ, bufWJ, count, terms, idx, geo, dofg, n_parts, want, row_kind)


@njit(cache=True, nogil=True)
def _pass_scratch(idx, n_parts, H, store, want):
    """The scratch of a points pass: (maxp, oJ, work, y, row_kind, count, M, g6, bufJ, bufWJ);
    row_kind 1 = compact rows stored, 2 = twist form where the part allows (twist_parts) when
    only H and g are wanted, 0 = no rows."""
    maxp = 1
    for bp in range(n_parts):
        maxp = max(maxp, idx[bp + 1] - idx[bp])
    oJ = 7 * maxp + 3 * MAX_SLOTS
    work = np.zeros(oJ + H.shape[1] + 3)
    y = np.empty(3)
    row_kind = 1 if store else (2 if want else 0)
    count = np.zeros(n_parts, np.int64)
    M = np.zeros((n_parts, 2, 6, 6) if row_kind == 2 else (0, 2, 6, 6))
    g6 = np.zeros((n_parts, 6) if row_kind == 2 else (0, 6))
    bufJ = np.empty((n_parts, H.shape[1], BLOCK) if want else (0, 0, 0))
    bufWJ = np.empty((n_parts, H.shape[1], BLOCK) if want else (0, 0, 0))
    return maxp, oJ, work, y, row_kind, count, M, g6, bufJ, bufWJ


@njit(cache=True, nogil=True)
def _pass_finish(H, g, stats, M, g6, bufJ, bufWJ, count, terms, idx, geo, dofg, n_parts, want, row_kind):
    """The end of a points pass: the buffered rows and the twist-form sums into H, g, stats."""
    n_prims = geo.shape[0]
    o_nact = 2 * (n_parts + 1) + 2 * n_prims
    if want:
        for bp in range(n_parts):
            if count[bp] > 0:
                _flush_rows(H, bufJ, bufWJ, bp, idx[o_nact + bp], count[bp])
    if row_kind == 2:
        _twist_finish(H, g, stats, M, g6, terms, idx, geo, dofg, n_parts, n_prims)


@njit(cache=True, nogil=True)
def fuzzy_points_pass(X, geo, dofg, terms, idx, n_parts, radii, shape, Rw, cw, lw, prim_part, prim_reach,
                      sphere, segment, reject, search, part_scale, want, mode, assign, resid, weight, dist,
                      geo_dist, H, g, stats, rows, fuzzy, assign2, share):
    """points_pass with the fuzzy assignment of §3.6 (fuzzy_share; Options.fuzzy_segmentation
    = fuzzy > 0, a length sigma) over each point's two closest parts: its row enters part
    assign[o] with weight share[o] and part assign2[o] (-1: none) with 1 - share[o] (rows
    stores the first only); counts (stats[:, 0]) are the summed shares.  Without segmenting,
    the assignment and shares are the last ones.  No visibility weights, no speculative
    trial.  A kernel of its own, so that points_pass (and its compilation) stays as it is."""
    n_prims = geo.shape[0]
    o_prims = 2 * (n_parts + 1)
    o_nact = o_prims + 2 * n_prims
    o_twist = o_nact + 2 * n_parts
    part_prims = idx[o_prims:o_prims + n_prims]
    store = rows.shape[0] == X.shape[0]
    maxp, oJ, work, y, row_kind, count, M, g6, bufJ, bufWJ = _pass_scratch(idx, n_parts, H, store, want)
    cost_only = not segment and row_kind == 0
    band = FUZZY_BAND * fuzzy
    for o in range(X.shape[0]):
        X0, X1, X2 = X[o, 0], X[o, 1], X[o, 2]
        if cost_only:
            bp = assign[o]
            if bp < 0:
                resid[o] = 0.0
                weight[o] = 0.0
                geo_dist[o] = np.inf
                continue
            gm = share[o]
            r = cost_residual(X0, X1, X2, bp, geo, idx, n_parts, mode)
            resid[o] = r
            weight[o] = _shared_cost(stats, bp, r, part_scale, gm)
            geo_dist[o] = np.nan
            b2 = assign2[o]
            if b2 >= 0:
                r2 = cost_residual(X0, X1, X2, b2, geo, idx, n_parts, mode)
                _shared_cost(stats, b2, r2, part_scale, 1.0 - gm)
            continue
        if segment:
            bp, dd, b2, d2 = two_closest_parts(Rw, cw, lw, prim_reach, idx, part_prims, sphere, assign[o],
                                               X0, X1, X2, y, search, band)
            dist[o] = dd
            if dd > reject:
                bp = -1
            if bp < 0 or d2 > reject:
                b2 = -1
            gm = 1.0 if b2 < 0 else fuzzy_share(dd, d2, fuzzy)
            assign2[o] = b2
            share[o] = gm
        else:
            bp, b2, gm = assign[o], assign2[o], share[o]
        assign[o] = bp
        if bp < 0:
            resid[o] = 0.0
            weight[o] = 0.0
            geo_dist[o] = np.inf
            continue
        r, gn = observation_row(X0, X1, X2, bp, geo, dofg, terms, idx, n_parts, n_prims, radii, shape,
                                work, maxp, row_kind, mode)
        nact = idx[o_nact + bp]
        wh, _rho = _finish(o, bp, r, gn, part_scale, False, store, work, oJ, nact, resid, weight,
                           geo_dist, H, g, stats, rows, gm, gm)
        _add_row(H, g, stats, M, g6, bufJ, bufWJ, count, bp, nact, work, oJ, wh, weight[o], r,
                 row_kind == 2 and idx[o_twist + bp] == 1, want)
        if b2 >= 0:  # the second part's row, weighted by its share (not in `rows`)
            r2, _gn2 = observation_row(X0, X1, X2, b2, geo, dofg, terms, idx, n_parts, n_prims, radii,
                                       shape, work, maxp, row_kind, mode)
            s2 = 1.0 - gm
            rho2, wt2, wh2 = robust(r2, part_scale[b2])
            stats[b2, 0] += s2
            stats[b2, 1] += rho2 * s2
            _add_row(H, g, stats, M, g6, bufJ, bufWJ, count, b2, idx[o_nact + b2], work, oJ, wh2 * s2,
                     wt2 * s2, r2, row_kind == 2 and idx[o_twist + b2] == 1, want)
    _pass_finish(H, g, stats, M, g6, bufJ, bufWJ, count, terms, idx, geo, dofg, n_parts, want, row_kind)


BLOCK = 8  # points_pass: rows per part added to H at a time


@njit(cache=True, nogil=True)
def _add_row(H, g, stats, M, g6, bufJ, bufWJ, count, bp, nact, work, oJ, wh, wt, r, twist, want):
    """Add the row in work[oJ:] (curvature weight wh, gradient weight wt, residual r) to part
    bp's normal equations: in twist form (_twist_add), or buffered and added BLOCK rows at a
    time (_flush_rows)."""
    if twist:
        _twist_add(M, g6, bp, work, oJ, wh, wt, r)
    elif want:
        k = count[bp]
        s = 0.0
        for a in range(nact):
            ja = work[oJ + a]
            s += ja * ja
            g[bp, a] += wt * ja * r
            bufJ[bp, a, k] = ja
            bufWJ[bp, a, k] = wh * ja
        stats[bp, 2] += wt * s
        count[bp] = k + 1
        if k + 1 == BLOCK:
            _flush_rows(H, bufJ, bufWJ, bp, nact, BLOCK)
            count[bp] = 0


@njit(cache=True, nogil=True)
def _twist_add(M, g6, bp, work, oJ, wh, wt, r):
    """Add one twist-form row Phi (work[oJ:oJ + 6], twist_parts) of part bp: M[bp, 0] +=
    wh Phi Phi^T (curvature), M[bp, 1] += wt Phi Phi^T (for stats' sum wt |J|^2), g6 +=
    wt r Phi (upper triangles)."""
    for a in range(6):
        pa = work[oJ + a]
        g6[bp, a] += wt * r * pa
        ha = wh * pa
        ta = wt * pa
        for b in range(a, 6):
            pb = work[oJ + b]
            M[bp, 0, a, b] += ha * pb
            M[bp, 1, a, b] += ta * pb


@njit(cache=True, nogil=True)
def _twist_finish(H, g, stats, M, g6, terms, idx, geo, dofg, n_parts, n_prims):
    """Per-part H, g and stats[bp, 2] of the rows taken in twist form: H = Xi^T M Xi,
    g = Xi^T g6, sum wt |J|^2 = trace(Xi^T M_t Xi); Xi's column for DoF k is (w_k, -(w_k x
    (p_k - c_0))) (revolute; c_0 the origin of Phi, observation_row) or (0, w_k) (prismatic)."""
    xi = np.zeros((H.shape[1], 6))
    Mf = np.empty((2, 6, 6))
    T = np.empty((6, H.shape[1]))
    o_prims = 2 * (n_parts + 1)
    o_nact = o_prims + 2 * n_prims
    for bp in range(n_parts):
        if idx[o_nact + 2 * n_parts + bp] != 1:
            continue
        nact = idx[o_nact + bp]
        i0 = idx[o_prims + idx[bp]]
        for t in range(idx[n_parts + 1 + bp], idx[n_parts + 2 + bp]):
            k = terms[t, 2]
            c = terms[t, 1]
            if terms[t, 0] == REVOLUTE:
                q0, q1, q2 = dofg[k, 3] - geo[i0, 9], dofg[k, 4] - geo[i0, 10], dofg[k, 5] - geo[i0, 11]
                xi[c, 0], xi[c, 1], xi[c, 2] = dofg[k, 0], dofg[k, 1], dofg[k, 2]
                xi[c, 3] = -(dofg[k, 1] * q2 - dofg[k, 2] * q1)
                xi[c, 4] = -(dofg[k, 2] * q0 - dofg[k, 0] * q2)
                xi[c, 5] = -(dofg[k, 0] * q1 - dofg[k, 1] * q0)
            else:
                for j in range(3):
                    xi[c, j] = 0.0
                    xi[c, 3 + j] = dofg[k, j]
        for m in range(2):
            for a in range(6):
                for b in range(a, 6):
                    Mf[m, a, b] = M[bp, m, a, b]
                    Mf[m, b, a] = M[bp, m, a, b]
        for a in range(6):
            for c in range(nact):
                s = 0.0
                for b in range(6):
                    s += Mf[0, a, b] * xi[c, b]
                T[a, c] = s
        trace = 0.0
        for c in range(nact):
            s = 0.0
            for a in range(6):
                s += xi[c, a] * g6[bp, a]
            g[bp, c] += s
            for c2 in range(c, nact):
                s = 0.0
                for a in range(6):
                    s += xi[c, a] * T[a, c2]
                H[bp, c, c2] += s
            for a in range(6):
                s = 0.0
                for b in range(6):
                    s += Mf[1, a, b] * xi[c, b]
                trace += xi[c, a] * s
        stats[bp, 2] += trace


@njit(cache=True, nogil=True)
def _flush_rows(H, bufJ, bufWJ, bp, nact, k):
    """H[bp] += sum over the k buffered rows of wh J J^T (upper triangle)."""
    for a in range(nact):
        for b in range(a, nact):
            s = 0.0
            for q in range(k):
                s += bufWJ[bp, a, q] * bufJ[bp, b, q]
            H[bp, a, b] += s


@njit(cache=True, nogil=True)
def rays_pass(O, U, geo, dofg, terms, idx, n_parts, radii, shape, Rw, cw, lw, prim_part, prim_reach, sphere,
              segment, reject, part_scale, want, mode, assign, tray, resid, weight, dist, geo_dist, H, g,
              stats, rows, visible, blend=False):
    """As points_pass for silhouette rays (Eq. 16): X* = O + t* U is re-estimated at every
    call (the field maximum along the ray, started from tray / the closest primitive); with
    `blend` the residual at X* is of the blended field (points_pass)."""
    n_prims = geo.shape[0]
    maxp = 1
    for bp in range(n_parts):
        maxp = max(maxp, idx[bp + 1] - idx[bp])
    oJ = 7 * maxp + 3 * MAX_SLOTS
    work = np.zeros(oJ + H.shape[1] + 3)
    coef = np.empty((maxp, 3))
    o_prims = 2 * (n_parts + 1)
    o_nact = o_prims + 2 * n_prims
    part_prims = idx[o_prims:o_prims + n_prims]
    o_twist = o_nact + 2 * n_parts
    store = rows.shape[0] == O.shape[0]
    use_visible = visible.shape[0] == O.shape[0]
    row_kind = 1 if store else (2 if want else 0)  # as points_pass
    cost_only = not segment and row_kind == 0
    M = np.zeros((n_parts, 2, 6, 6) if row_kind == 2 else (0, 2, 6, 6))
    g6 = np.zeros((n_parts, 6) if row_kind == 2 else (0, 6))
    part_reach = part_reaches(prim_reach, idx, n_parts) if blend else prim_reach[:0]
    f0 = 0.0
    for o in range(O.shape[0]):
        if segment:
            bp, dd, t0 = ray_closest_part_grouped(Rw, cw, lw, prim_reach, idx, part_prims, sphere, assign[o],
                                                  O[o], U[o])
            if use_visible and bp >= 0 and visible[o, bp] < 1.0:  # prefer a part visible there
                b2, d2, t2 = ray_closest_part(Rw, cw, lw, prim_part, prim_reach, O[o], U[o], visible[o])
                if b2 >= 0 and d2 <= reject:
                    bp, dd, t0 = b2, d2, t2
            dist[o] = dd
            if dd > reject:
                bp = -1
        else:
            bp = assign[o]
            t0 = tray[o]
        if bp < 0:
            _no_part(o, assign, resid, weight, geo_dist)
            continue
        assign[o] = bp
        t = ray_field_maximum(Rw, cw, lw, part_prims, idx[bp], idx[bp + 1], O[o], U[o], t0, coef)
        tray[o] = t
        X0, X1, X2 = O[o, 0] + t * U[o, 0], O[o, 1] + t * U[o, 1], O[o, 2] + t * U[o, 2]
        if blend:
            f0 = rest_field(X0, X1, X2, bp, geo, idx, n_parts, sphere, prim_reach, part_reach)
        if cost_only:  # as points_pass: the residual alone, bit for bit observation_row's
            _finish_cost(o, bp, cost_residual(X0, X1, X2, bp, geo, idx, n_parts, mode, f0), part_scale,
                         visible[o, bp] if use_visible else 1.0, resid, weight, geo_dist, stats)
            continue
        r, gn = observation_row(X0, X1, X2, bp, geo, dofg, terms, idx, n_parts, n_prims, radii, shape, work,
                                maxp, row_kind, mode, f0)
        twist = row_kind == 2 and idx[o_twist + bp] == 1
        wh, _rho = _finish(o, bp, r, gn, part_scale, want and not twist, store, work, oJ, idx[o_nact + bp],
                           resid, weight, geo_dist, H, g, stats, rows, visible[o, bp] if use_visible else 1.0)
        if twist:
            _twist_add(M, g6, bp, work, oJ, wh, weight[o], r)
    if row_kind == 2:
        _twist_finish(H, g, stats, M, g6, terms, idx, geo, dofg, n_parts, n_prims)


@njit(cache=True, nogil=True)
def _segment_hits_sphere(O, U, length, sphere, bp):
    """Does the segment O + t U, t in [0, length], pass within sphere[bp]'s radius of its centre?
    Returns (hit, t of the closest approach clipped to the segment)."""
    ox, oy, oz = sphere[bp, 0] - O[0], sphere[bp, 1] - O[1], sphere[bp, 2] - O[2]
    t = min(max(ox * U[0] + oy * U[1] + oz * U[2], 0.0), length)
    px, py, pz = ox - t * U[0], oy - t * U[1], oz - t * U[2]
    return px * px + py * py + pz * pz < sphere[bp, 3] * sphere[bp, 3], t


@njit(cache=True, nogil=True)
def _segment_field_bound(cw, lw, part_prims, lo, hi, O, U, length):
    """An upper bound of a part's field anywhere on the segment O + t U, t in [0, length]:
    d_i >= (distance of the segment from c_i / largest radius)^2 for every primitive (Eq. 6)."""
    f = 0.0
    for q in range(lo, hi):
        i = part_prims[q]
        cx, cy, cz = cw[i, 0] - O[0], cw[i, 1] - O[1], cw[i, 2] - O[2]
        t = min(max(cx * U[0] + cy * U[1] + cz * U[2], 0.0), length)
        px, py, pz = cx - t * U[0], cy - t * U[1], cz - t * U[2]
        l = max(lw[i, 0], lw[i, 1], lw[i, 2])
        f += math.exp(-2.0 * (px * px + py * py + pz * pz) / (l * l))
    return f


@njit(cache=True, nogil=True)
def _part_field(Rw, cw, lw, part_prims, lo, hi, X0, X1, X2, y):
    f = 0.0
    for q in range(lo, hi):
        i = part_prims[q]
        dx, dy, dz = X0 - cw[i, 0], X1 - cw[i, 1], X2 - cw[i, 2]
        d = 0.0
        for k in range(3):
            v = (Rw[i, 0, k] * dx + Rw[i, 1, k] * dy + Rw[i, 2, k] * dz) / lw[i, k]
            d += v * v
        if d < D_CUTOFF:
            f += math.exp(-2.0 * d)
    return f


@njit(cache=True, nogil=True)
def _segment_entry(Rw, cw, lw, part_prims, lo, hi, O, U, t_max, coef):
    """The first t in [0, t_max] where the part's field reaches the skin (f = 1/2) along
    O + t U, given f(O) < 1/2 <= f(O + t_max U): bisection, then Newton to machine precision
    (the free-space row differentiates through it).  coef: scratch [n_prims_in_part, 3]."""
    m = hi - lo
    ray_quadratics(Rw, cw, lw, part_prims, lo, hi, O, U, coef)
    lo_t = 0.0
    hi_t = t_max
    t = t_max
    for it in range(64):
        if it < 30:
            t = 0.5 * (lo_t + hi_t)
        f, df, _h = line_field(coef, m, t)
        if f >= 0.5:
            hi_t = t
        else:
            lo_t = t
        if it >= 30:  # Newton, kept inside the bracket
            if df <= 0.0:
                break
            step = (f - 0.5) / df
            t_new = min(max(t - step, lo_t), hi_t)
            if abs(t_new - t) <= 1e-15 * (1.0 + abs(t)):
                t = t_new
                break
            t = t_new
    return t


@njit(cache=True, nogil=True)
def free_space_pass(O, U, length, own, kind, geo, dofg, terms, idx, n_parts, radii, shape, Rw, cw, lw,
                    sphere, segment, part_scale, skin_gradient, mode, want, assign, tray, resid, weight,
                    geo_dist, H, g, stats, own_margin):
    """Free space in front of the observed surface (beyond the paper, cf. §4 and the
    free-space terms of depth trackers): a stereo point X seen from camera centre O means the
    segment O -> X (shortened by a margin: `length`) crosses no skin.  For each such segment
    the body part whose field peaks highest on it is found -- `own`, the point's own part,
    on the segment shortened by own_margin more (its skin is at X: a part may not hide its
    own points from their camera; own_margin < 0: the own part is exempt) -- and where the
    peak exceeds the skin (f > 1/2) the part's skin lies in front of the
    observed surface, by d = length - t_e along the ray, t_e where the ray enters that skin
    (f = 1/2): the row is r = d in the metric coarse stages (mode 1) and r = k_bp d in the
    field units of Eq. 15 (mode 0; k_bp = skin_gradient[bp], the part's field gradient at
    its skin), with dt_e/dS = -(df/dS) / (grad f . U) at the entry point (implicit function
    theorem).  It pushes the part back along the ray, behind the observed
    surface, even where a segment passes through a limb's core (where grad f vanishes).
    No violation: r = 0 (a one-sided term).  With segment=False the previous part
    (`assign`) is kept.

    kind 1 segments are rays through background pixels (capture.silhouette.background_rays,
    own = -2: no part excluded): the whole ray is free, so the part is pushed sideways, out
    of the ray, with Eq. 16's row at the field's peak X* on the ray: r = f(X*) - 1/2 (mode 0),
    (f(X*) - 1/2) / k_bp in metres (mode 1)."""
    n_prims = geo.shape[0]
    maxp = 1
    for bp in range(n_parts):
        maxp = max(maxp, idx[bp + 1] - idx[bp])
    oJ = 7 * maxp + 3 * MAX_SLOTS
    work = np.zeros(oJ + H.shape[1] + 3)
    coef = np.empty((maxp, 3))
    y = np.empty(3)
    o_prims = 2 * (n_parts + 1)
    o_nact = o_prims + 2 * n_prims
    part_prims = idx[o_prims:o_prims + n_prims]
    no_rows = np.zeros((0, 1))
    for o in range(O.shape[0]):
        L = length[o]
        if own[o] == -1:  # a rejected point (background, blunder) says nothing about free space
            assign[o] = -1
            resid[o] = 0.0
            weight[o] = 0.0
            geo_dist[o] = 0.0
            continue
        best_bp = -1
        best_f = 0.5
        best_t = 0.0
        if segment:
            candidates = n_parts
        else:
            candidates = 1
        for k in range(candidates):
            bp = k if segment else assign[o]
            Lb = L
            if bp == own[o]:
                Lb = L - own_margin if own_margin >= 0.0 else 0.0
            if bp < 0 or Lb <= 0.0:
                continue
            if segment:
                hit, t0 = _segment_hits_sphere(O[o], U[o], Lb, sphere, bp)
                if not hit or _segment_field_bound(cw, lw, part_prims, idx[bp], idx[bp + 1], O[o], U[o],
                                                   Lb) <= best_f:
                    continue  # its field cannot peak above the skin, nor above the best part's
            else:
                t0 = tray[o]
            t = ray_field_maximum(Rw, cw, lw, part_prims, idx[bp], idx[bp + 1], O[o], U[o], t0, coef)
            t = min(max(t, 0.0), Lb)
            f = _part_field(Rw, cw, lw, part_prims, idx[bp], idx[bp + 1], O[o, 0] + t * U[o, 0],
                            O[o, 1] + t * U[o, 1], O[o, 2] + t * U[o, 2], y)
            if f > best_f or not segment:
                best_f, best_bp, best_t = f, bp, t
        if segment:
            assign[o] = best_bp
        if best_bp < 0 or best_f <= 0.5:
            resid[o] = 0.0
            weight[o] = 0.0
            geo_dist[o] = 0.0
            continue
        tray[o] = best_t
        k_bp = skin_gradient[best_bp]
        if kind[o] == 1:
            X0, X1, X2 = O[o, 0] + best_t * U[o, 0], O[o, 1] + best_t * U[o, 1], O[o, 2] + best_t * U[o, 2]
            r, gn = observation_row(X0, X1, X2, best_bp, geo, dofg, terms, idx, n_parts, n_prims, radii,
                                    shape, work, maxp, 1 if want else 0, 0)
            if mode == 1:
                r /= k_bp
                if want:
                    for c in range(idx[o_nact + best_bp]):
                        work[oJ + c] /= k_bp
            _finish(o, best_bp, r, gn, part_scale, want, False, work, oJ, idx[o_nact + best_bp], resid,
                    weight, geo_dist, H, g, stats, no_rows)
            continue
        if _part_field(Rw, cw, lw, part_prims, idx[best_bp], idx[best_bp + 1], O[o, 0], O[o, 1], O[o, 2],
                       y) >= 0.5:
            te = 0.0  # the camera itself is inside the part: nothing sensible to push along
        else:
            te = _segment_entry(Rw, cw, lw, part_prims, idx[best_bp], idx[best_bp + 1], O[o], U[o], best_t,
                                coef)
        X0, X1, X2 = O[o, 0] + te * U[o, 0], O[o, 1] + te * U[o, 1], O[o, 2] + te * U[o, 2]
        _, gn = observation_row(X0, X1, X2, best_bp, geo, dofg, terms, idx, n_parts, n_prims, radii, shape,
                                work, maxp, 1 if want else 0, 0)
        # grad_X f = -2 W (observation_row); its component along the ray at the entry
        W0 = 0.0
        W1 = 0.0
        W2 = 0.0
        for sl in range(idx[o_nact + n_parts + best_bp]):
            W0 += work[7 * maxp + 3 * sl]
            W1 += work[7 * maxp + 3 * sl + 1]
            W2 += work[7 * maxp + 3 * sl + 2]
        along = -2.0 * (W0 * U[o, 0] + W1 * U[o, 1] + W2 * U[o, 2])
        if along <= 0.05 * gn or te <= 0.0:  # grazing entry: the depth is ill-defined
            resid[o] = 0.0
            weight[o] = 0.0
            geo_dist[o] = 0.0
            continue
        unit = 1.0 if mode == 1 else k_bp
        if best_bp == own[o]:  # the own part's segment (shortened by own_margin more)
            L -= own_margin
        r = unit * (L - te)  # the depth by which the part's skin lies in front of the point
        if want:
            for c in range(idx[o_nact + best_bp]):  # dr/dS = unit * (df/dS) / (grad f . U)
                work[oJ + c] *= unit / along
        _finish(o, best_bp, r, gn, part_scale, want, False, work, oJ, idx[o_nact + best_bp], resid, weight,
                geo_dist, H, g, stats, no_rows)
