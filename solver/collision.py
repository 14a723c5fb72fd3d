"""Self-penetration (beyond the paper): a limb may not sink into the trunk, nor a leg into
the other leg.

A limb that no camera sees -- the walk's far arm, hidden behind the torso from a stereo
pair -- is free, for the data, to settle inside the torso, where it claims the torso's own
points and so stays there (tracked walk: the far elbow and wrist 130-200 mm off, towards
the cameras, i.e. through the body).  Bodies do not interpenetrate: the centre of every
limb primitive (arms and hands) must lie at least its own skin radius outside the trunk
(pelvis, torso, head).  One hinge row per limb primitive i:

    r_i = max(0, m_i - D(c_i)),   m_i = margin * sqrt(d_T) * min(L_i),
    D(X) = length * (sqrt(-ln f_B(X) / 2) - sqrt(d_T)),

f_B = the trunk's own field (Eq. 7 over its primitives): D is the field's distance form
(residuals.field_distance), exactly the radial distance to a lone primitive's skin when
`length` is its radius, and it follows the blended skin where primitives merge (the
nearest lone primitive's skin lies well inside it).  d f_B / d theta_k = sum_j (a_ik - a_jk)
grad_X exp(-2 d_j) . (w_k x (c_i - p_k)) for a rotation (w_k for a translation), a_ik = 1
if DoF k moves primitive i: only DoFs that move one primitive and not the other count; the
root moves both and drops out.  Only pose columns get derivatives (skeleton, radii and shape are
held by the caller: tracking).  Primitives that overlap the trunk where the limb joins it
(the deltoid) are not limb primitives here: those whose centre lies within `root_zone` of
their limb's root joint in the rest pose.

The legs (PAIRS): each leg's primitives against the other leg's field, at half the margin
(LEG_MARGIN: the thighs meet near the crotch, and the tracking body's legs touch at the
walk's true poses with the full margin, by up to 2.2 mm).  The far leg of a person seen
from the side, hidden behind the near one, otherwise settles on the near leg's points: the
fast's left knee was tracked 10-13 cm from the right one in its first 14 frames, 20-25 cm
in truth, 70-150 mm off.  Fitted MPJPE over capture samples with / without the leg rows:
fast 48.7 / 51.4 mm (16; tracking 49.7 / 52.8), walk 18.9 / 19.0 (12), arms 12.1 / 12.1,
the ring 6.8 / 6.8; at the full margin walk 20.3 (6 samples), fast 47.7 (8).

The forearms and hands against the thighs (full margin; session 31): the demo's far arm,
hidden behind the torso, lay on the thighs' and the pelvis's points, claimed 27-70 of them
a frame -- enough to count as seen (track.TrackOptions.min_support), so it was not held --
and swung towards the cameras in its last 5 frames, its wrist 37-47 cm off.  Fitted MPJPE
over capture samples with / without these rows (per-sample difference, standard error): the
demo 22.64 / 24.17 mm (-1.53, 0.82; 7 of 10 better), fast 31.81 / 33.01 (-1.21, 1.19; 10 of
16), walk 14.58 / 14.59 (12), arms 10.70 / 10.70; tracking alone the demo -2.27, fast -2.78.
The true poses of the demo, the walk and the arms never violate them, the fast's by up to
7.5 mm with its true body (0 with the tracking body).  A hand that starts deep in an
observed thigh pushes it a little too (tests/solver/test_collision.py); making the thigh's
DoFs immovable for these rows was measured worse there (the spine and the pelvis's tilt then
yield instead).
"""

import math

import numpy as np
from numba import njit

from .field import SQRT_D_SKIN as SQRT_D_T
from .kinematics import dof_ancestors

MAX_DOF_TABLES = 256  # Collisions.rows' DoF tables kept (one per free set)

LIMB_PARTS = ("l_upper_arm", "l_lower_arm", "l_hand", "r_upper_arm", "r_lower_arm", "r_hand")
TRUNK_PARTS = ("pelvis", "torso", "head")
LEFT_LEG = ("l_thigh", "l_shin", "l_foot")
RIGHT_LEG = ("r_thigh", "r_shin", "r_foot")
LEG_MARGIN = 0.5
FOREARMS = ("l_lower_arm", "l_hand", "r_lower_arm", "r_hand")
THIGHS = ("l_thigh", "r_thigh")
# (limb parts, the parts they may not sink into, factor on the margin): the arms and the
# trunk, each leg and the other, the forearms and hands and the thighs
PAIRS = ((LIMB_PARTS, TRUNK_PARTS, 1.0), (LEFT_LEG, RIGHT_LEG, LEG_MARGIN), (RIGHT_LEG, LEFT_LEG, LEG_MARGIN),
         (FOREARMS, THIGHS, 1.0))


class Collisions:
    """The limb / obstacle primitive pairs of a model (PAIRS) and what their rows need."""

    def __init__(self, model, fr_rest, margin=1.0, root_zone=0.1):
        a = model.arrays
        # anc[k, b]: DoF k moves the frame of DoF b (k is b or one of its ancestors)
        self.ancestors = np.ascontiguousarray(dof_ancestors(model).T)
        self.kind = a.dof_kind.copy()
        self.margin = float(margin)
        self.bone = a.prim_bone
        self.groups = [_Group(model, fr_rest, self.ancestors, limb, obstacle, factor, root_zone)
                       for limb, obstacle, factor in PAIRS]
        self.groups = [g for g in self.groups if g.limb.size and g.trunk.size]
        # the groups packed for group_rows (one kernel call for all of them)
        self.limbs = np.concatenate([g.limb for g in self.groups] + [np.zeros(0, np.int64)])
        self.trunks = np.concatenate([g.trunk for g in self.groups] + [np.zeros(0, np.int64)])
        self.limb_ptr = np.cumsum([0] + [g.limb.size for g in self.groups]).astype(np.int64)
        self.trunk_ptr = np.cumsum([0] + [g.trunk.size for g in self.groups]).astype(np.int64)
        self.lengths = np.array([g.length for g in self.groups], float)
        self.margins = np.array([self.margin * g.margin for g in self.groups], float)
        self._dofs = {}  # free.tobytes() -> each column's DoF or -1

    def rows(self, fr, free):
        """(r [m], J [m, n_free]) of the violated hinges at the state of kinematics.Frames
        `fr`, group after group; free: state indices of the columns (non-pose columns get zero
        derivatives)."""
        key = free.tobytes()
        dofs = self._dofs.get(key)
        if dofs is None:
            if len(self._dofs) >= MAX_DOF_TABLES:  # a tracker's held-joint sets can keep coming
                self._dofs.clear()
            dofs = self._dofs[key] = np.where(free < self.kind.shape[0], free, -1).astype(np.int64)
        r, J = np.empty(self.limbs.size), np.zeros((self.limbs.size, free.size))
        m = group_rows(fr.prim_R, fr.prim_c, fr.prim_l, self.limbs, self.limb_ptr, self.trunks,
                       self.trunk_ptr, self.bone, self.ancestors, self.kind, fr.w, fr.p, self.lengths,
                       self.margins, dofs, r, J)
        return r[:m], J[:m]


class _Group:
    """One (limb parts, obstacle parts) pair of Collisions: the limb primitives (those away
    from the limb's root joint) and the obstacle's primitives and field length."""

    def __init__(self, model, fr_rest, anc, limb_parts, obstacle_parts, margin, root_zone):
        self.margin = float(margin)
        a = model.arrays
        parts = model.part_names
        limb_ids = [parts.index(p) for p in limb_parts if p in parts]
        trunk_ids = [parts.index(p) for p in obstacle_parts if p in parts]
        trunk_bones = np.unique(a.prim_bone[np.isin(a.prim_part, trunk_ids)])
        carries_trunk = anc[:, trunk_bones].any(axis=1)  # DoF k moves some trunk primitive
        limb = []
        for i in np.flatnonzero(np.isin(a.prim_part, limb_ids)):
            # the limb's root joint: the first DoF of its chain that carries no trunk primitive
            b = a.prim_bone[i]
            chain = np.flatnonzero(anc[:, b] & ~carries_trunk)
            root = chain[0] if chain.size else b
            if np.linalg.norm(fr_rest.prim_c[i] - fr_rest.p[root]) >= root_zone:
                limb.append(i)
        self.limb = np.array(limb, np.int64)
        self.trunk = np.flatnonzero(np.isin(a.prim_part, trunk_ids)).astype(np.int64)
        # length of the field's distance (a lone primitive's radial distance when it equals
        # its radius): the obstacle primitives' median mean radius at rest
        self.length = float(np.median(fr_rest.prim_l[self.trunk].mean(axis=1))) if self.trunk.size else 0.0


@njit(cache=True, nogil=True)
def group_rows(Rw, cw, lw, limbs, limb_ptr, trunks, trunk_ptr, bone, anc, kind, w, p, lengths, margins, dofs,
               r, J):
    """hinge_rows of every group (limbs[limb_ptr[q]:limb_ptr[q + 1]] against
    trunks[trunk_ptr[q]:...], lengths[q], margins[q]) one after the other into r, J (J
    zeroed by the caller); returns the number of rows."""
    m = 0
    for q in range(lengths.shape[0]):
        m += hinge_rows(Rw, cw, lw, limbs[limb_ptr[q]:limb_ptr[q + 1]], trunks[trunk_ptr[q]:trunk_ptr[q + 1]],
                        bone, anc, kind, w, p, lengths[q], margins[q], dofs, r[m:], J[m:])
    return m


@njit(cache=True, nogil=True)
def hinge_rows(Rw, cw, lw, limb, trunk, bone, anc, kind, w, p, length, margin, dofs, r, J):
    """The hinge rows (module docstring) into r[:m], J[:m] (J zeroed by the caller); dofs[c]
    is column c's DoF or -1.  Returns m, the number of violated hinges."""
    m = 0
    E = np.empty(trunk.shape[0])
    Y = np.empty((trunk.shape[0], 3))
    G = np.empty((trunk.shape[0], 3))
    # 1 / (largest radius)^2 of each obstacle primitive: d_j >= |c_i - c_j|^2 / max(l_j)^2
    inv_top2 = np.empty(trunk.shape[0])
    for t in range(trunk.shape[0]):
        j = trunk[t]
        top = max(lw[j, 0], max(lw[j, 1], lw[j, 2]))
        inv_top2[t] = 1.0 / (top * top)
    for a in range(limb.shape[0]):
        i = limb[a]
        need = margin * SQRT_D_T * min(lw[i, 0], min(lw[i, 1], lw[i, 2]))
        # a row only where dist < need, i.e. f > exp(-2 (need / length + sqrt(d_T))^2) (f < 1/2
        # there): f <= n exp(-2 min_j |c_i - c_j|^2 / max(l_j)^2), from the centres alone,
        # below half that skips a primitive far from the obstacle without its rotations,
        # divisions and exponentials -- the same rows (it has none; on `bench solver`'s and
        # `bench track`'s states 9.7 -> 5.1 us a call, session 30)
        q = need / length + SQRT_D_T
        nearest = np.inf
        for t in range(trunk.shape[0]):
            j = trunk[t]
            e0, e1, e2 = cw[i, 0] - cw[j, 0], cw[i, 1] - cw[j, 1], cw[i, 2] - cw[j, 2]
            nearest = min(nearest, (e0 * e0 + e1 * e1 + e2 * e2) * inv_top2[t])
        if trunk.shape[0] * math.exp(-2.0 * nearest) <= 0.5 * math.exp(-2.0 * q * q):
            continue
        f = 0.0
        for t in range(trunk.shape[0]):
            j = trunk[t]
            d = 0.0
            for c in range(3):
                y = (Rw[j, 0, c] * (cw[i, 0] - cw[j, 0]) + Rw[j, 1, c] * (cw[i, 1] - cw[j, 1])
                     + Rw[j, 2, c] * (cw[i, 2] - cw[j, 2]))
                Y[t, c] = y
                d += y * y / (lw[j, c] * lw[j, c])
            E[t] = math.exp(-2.0 * d)  # Eq. 7 term
            f += E[t]
        f = max(f, 1e-300)
        # residuals.field_distance times -length / (2 s_T), written out: the tracked fast moves
        # by millimetres with its rounding (README "Results")
        if f >= 0.5:  # inside: -ln(2f), value and slope continuous with the outside form
            dist = -length * math.log(2.0 * f) / (4.0 * SQRT_D_T)
            slope = length / (4.0 * f * SQRT_D_T)
        else:
            depth = math.sqrt(-0.5 * math.log(f))
            dist = length * (depth - SQRT_D_T)
            slope = length / (4.0 * f * depth)
        if dist >= need:
            continue
        r[m] = need - dist
        for t in range(trunk.shape[0]):  # grad_X exp(-2 d_j) = -4 e_j R_j (y / l^2): R_j (y / l^2)
            j = trunk[t]
            G[t, 0] = G[t, 1] = G[t, 2] = 0.0
            for cc in range(3):
                v = Y[t, cc] / (lw[j, cc] * lw[j, cc])
                G[t, 0] += Rw[j, 0, cc] * v
                G[t, 1] += Rw[j, 1, cc] * v
                G[t, 2] += Rw[j, 2, cc] * v
        for c in range(dofs.shape[0]):
            k = dofs[c]
            if k < 0:
                continue
            a_i = 1.0 if anc[k, bone[i]] else 0.0
            # move = w_k x (c_i - p_k) for a rotation, w_k for a translation
            if kind[k] == 0:
                q0, q1, q2 = cw[i, 0] - p[k, 0], cw[i, 1] - p[k, 1], cw[i, 2] - p[k, 2]
                m0 = w[k, 1] * q2 - w[k, 2] * q1
                m1 = w[k, 2] * q0 - w[k, 0] * q2
                m2 = w[k, 0] * q1 - w[k, 1] * q0
            else:
                m0, m1, m2 = w[k, 0], w[k, 1], w[k, 2]
            df = 0.0
            for t in range(trunk.shape[0]):
                j = trunk[t]
                sign = a_i - (1.0 if anc[k, bone[j]] else 0.0)
                if sign == 0.0:
                    continue
                df += sign * -4.0 * E[t] * (G[t, 0] * m0 + G[t, 1] * m1 + G[t, 2] * m2)
            J[m, c] = slope * df  # r = need - dist, d dist / df = -slope
        m += 1
    return m
