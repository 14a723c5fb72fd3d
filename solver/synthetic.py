"""Synthetic observations from the body model itself (tests, benchmarks, demos).

- `surface_points`: points on the model's skin (each body part's level set f_bp = 1/2,
  Eq. 15, keeping only points outside every other part), optionally only the side facing a
  camera, with Gaussian noise.
- `blended_surface_points`: points on the skin of Eq. 7's blended field (every primitive's
  sum = 1/2), as a renderer of the model shows it.
- `outliers`: uniform points in a working volume (background, stereo blunders).
- `silhouette_rays`: camera rays tangent to a body part's skin (Eq. 16 residual zero).
"""

import math

import numpy as np
from numba import njit

from .field import THRESHOLD, ray_closest_part, ray_field_maximum
from .kinematics import frames
from .skin import field_and_gradient, project
from .state import StateLayout


@njit(cache=True, nogil=True)
def _part_field(Rw, cw, lw, prim_part, X0, X1, X2, out):
    for k in range(out.shape[0]):
        out[k] = 0.0
    for i in range(cw.shape[0]):
        dx, dy, dz = X0 - cw[i, 0], X1 - cw[i, 1], X2 - cw[i, 2]
        d = 0.0
        for k in range(3):
            v = (Rw[i, 0, k] * dx + Rw[i, 1, k] * dy + Rw[i, 2, k] * dz) / lw[i, k]
            d += v * v
        out[prim_part[i]] += math.exp(-2.0 * d)


@njit(cache=True, nogil=True)
def _surface_kernel(Rw, cw, lw, prim_part, n_parts, prim, dirs, X, normal, ok):
    F = np.empty(n_parts)
    for s in range(prim.shape[0]):
        i = prim[s]
        bp = prim_part[i]
        c0, c1, c2 = cw[i, 0], cw[i, 1], cw[i, 2]
        u0, u1, u2 = dirs[s, 0], dirs[s, 1], dirs[s, 2]
        lo = 0.0
        hi = 4.0 * max(lw[i, 0], max(lw[i, 1], lw[i, 2]))
        for _ in range(60):  # bisection for f_bp = T along the ray from the primitive's centre
            t = 0.5 * (lo + hi)
            _part_field(Rw, cw, lw, prim_part, c0 + t * u0, c1 + t * u1, c2 + t * u2, F)
            if F[bp] > 0.5:
                lo = t
            else:
                hi = t
        t = 0.5 * (lo + hi)
        x0, x1, x2 = c0 + t * u0, c1 + t * u1, c2 + t * u2
        _part_field(Rw, cw, lw, prim_part, x0, x1, x2, F)
        good = True
        for k in range(n_parts):
            if k != bp and F[k] >= 0.5:
                good = False
        ok[s] = good
        X[s, 0], X[s, 1], X[s, 2] = x0, x1, x2
        # outward normal = -grad f_bp
        n0 = n1 = n2 = 0.0
        for j in range(cw.shape[0]):
            if prim_part[j] != bp:
                continue
            dx, dy, dz = x0 - cw[j, 0], x1 - cw[j, 1], x2 - cw[j, 2]
            d = 0.0
            g = np.zeros(3)
            for k in range(3):
                v = (Rw[j, 0, k] * dx + Rw[j, 1, k] * dy + Rw[j, 2, k] * dz) / lw[j, k]
                d += v * v
                for r in range(3):
                    g[r] += Rw[j, r, k] * 2.0 * v / lw[j, k]
            e = math.exp(-2.0 * d)
            n0 += e * g[0]
            n1 += e * g[1]
            n2 += e * g[2]
        nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2) + 1e-300
        normal[s, 0], normal[s, 1], normal[s, 2] = n0 / nn, n1 / nn, n2 / nn


def surface_points(model, x, n, rng, noise=0.0, parts=None, camera=None, return_parts=False):
    """`n` points on the skin at state x (area-weighted over primitives, outside other parts),
    from body `parts` (names; default all), facing `camera` (a 3-D centre) if given, plus
    isotropic Gaussian `noise` (m)."""
    layout = StateLayout(model)
    fr = frames(model, layout.check(x), layout)
    a = model.arrays
    sel = np.arange(model.n_primitives)
    if parts is not None:
        ids = [model.part_names.index(p) for p in parts]
        sel = sel[np.isin(a.prim_part, ids)]
    l = fr.prim_l[sel]
    area = l[:, 0] * l[:, 1] + l[:, 1] * l[:, 2] + l[:, 0] * l[:, 2]
    out, out_parts, have = [], [], 0
    for _ in range(50):
        m = max(2 * (n - have), 256)
        prim = sel[rng.choice(sel.size, m, p=area / area.sum())]
        dirs = rng.normal(size=(m, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        X, N, ok = np.empty((m, 3)), np.empty((m, 3)), np.zeros(m, np.bool_)
        _surface_kernel(fr.prim_R, fr.prim_c, fr.prim_l, a.prim_part, model.n_parts, prim.astype(np.int64),
                        dirs, X, N, ok)
        if camera is not None:
            ok &= np.einsum("ij,ij->i", N, X - np.asarray(camera, float)) < 0.0
        out.append(X[ok])
        out_parts.append(a.prim_part[prim[ok]])
        have += int(ok.sum())
        if have >= n:
            break
    X = np.concatenate(out)[:n]
    P = np.concatenate(out_parts)[:n]
    if noise > 0:
        X = X + rng.normal(0.0, noise, X.shape)
    return (X, P) if return_parts else X


def blended_surface_points(model, x, n, rng, noise=0.0, camera=None):
    """`n` points on the skin f = 1/2 of the whole field (Eq. 7: every primitive's sum), the
    surface a renderer of the model shows (synth/isosurface.py): surface_points projected
    onto it (Newton steps, skin.project); only those facing `camera` (a 3-D centre) if
    given; plus isotropic Gaussian `noise` (m).  Where parts meet this skin lies outside
    each part's own (surface_points'), by a centimetre or more at the hips."""
    layout = StateLayout(model)
    x = layout.check(x)
    fr = frames(model, x, layout)
    out, have = [], 0
    for _ in range(20):
        X = project(fr, surface_points(model, x, max(2 * (n - have), 256), rng, noise=0.01), iterations=30)
        f, grad = field_and_gradient(fr, X)
        on = np.abs(f - THRESHOLD) < 1e-6
        if camera is not None:  # -grad f points out of the skin
            on &= np.einsum("ij,ij->i", -grad, np.asarray(camera, float) - X) > 0.0
        X = X[on]
        out.append(X)
        have += X.shape[0]
        if have >= n:
            break
    X = np.concatenate(out)[:n]
    if noise > 0:
        X = X + rng.normal(0.0, noise, X.shape)
    return X


def outliers(n, rng, center, size=(2.0, 2.0, 2.2)):
    """`n` uniform points in a box of `size` (m) around `center`."""
    return np.asarray(center, float) + (rng.random((n, 3)) - 0.5) * np.asarray(size, float)


def _max_field(fr, model, O, U, part):
    a = model.arrays
    reach = fr.prim_l.max(axis=1) * math.sqrt(math.log(2.0) / 2.0)
    sel = np.flatnonzero(a.prim_part == part)
    ptr = np.array([0, sel.size], np.int64)
    only = np.where(a.prim_part == part, 0, -1).astype(np.int64)
    # closest primitive of that part for the start
    _bp, _dd, t0 = ray_closest_part(fr.prim_R[sel], fr.prim_c[sel], fr.prim_l[sel], only[sel], reach[sel],
                                    O, U)
    t = ray_field_maximum(fr.prim_R, fr.prim_c, fr.prim_l, sel.astype(np.int64), ptr[0], ptr[1], O, U, t0,
                          np.empty((sel.size, 3)))
    X = O + t * U
    d = np.einsum("nji,nj->ni", fr.prim_R[sel], X - fr.prim_c[sel]) / fr.prim_l[sel]
    return float(np.exp(-2.0 * (d * d).sum(axis=1)).sum())


def silhouette_rays(model, x, part, camera, n, rng=None, spread=0.9):
    """`n` rays from `camera` tangent to body part `part`'s skin (max field along the ray = T):
    aimed at points along the part's primitives, then turned sideways (perpendicular to the
    part's main axis in the image) until they graze the skin.  Returns (origins, directions)."""
    layout = StateLayout(model)
    fr = frames(model, layout.check(x), layout)
    bp = model.part_names.index(part)
    sel = np.flatnonzero(model.arrays.prim_part == bp)
    C = np.asarray(camera, float)
    centers = fr.prim_c[sel]
    axis = np.linalg.svd(centers - centers.mean(0))[2][0] if sel.size > 1 else fr.prim_R[sel[0]][:, 0]
    lo_t, hi_t = (centers - centers.mean(0)) @ axis, None
    lo_t, hi_t = lo_t.min() * spread, lo_t.max() * spread
    O, U = [], []
    for k in range(n):
        s = lo_t + (hi_t - lo_t) * (k // 2) / max(1, (n - 1) // 2)
        target = centers.mean(0) + s * axis
        a = target - C
        a /= np.linalg.norm(a)
        side = np.cross(a, axis)
        side /= np.linalg.norm(side)
        if k % 2:
            side = -side
        lo, hi = 0.0, 1.0  # bisection on the sideways tilt (radians-ish)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            u = a + mid * side
            u /= np.linalg.norm(u)
            if _max_field(fr, model, C, u, bp) > THRESHOLD:
                lo = mid
            else:
                hi = mid
        u = a + 0.5 * (lo + hi) * side
        O.append(C.copy())
        U.append(u / np.linalg.norm(u))
    return np.array(O), np.array(U)
