"""The metaball field (§2.3): implicit ellipsoid distance (Eq. 6) and exponential
potential (Eq. 7), f(X) = sum_i exp(-2 d_i(X)), skin f = 0.5 (T of Eq. 4).

Also the two geometric helpers of the observation model: the closest body part of a point
or ray (§3.6 segmentation) and the field maximum along a ray (§3.4).

"Radial distance" of X to primitive i: the signed Euclidean distance from X to the lone
primitive's skin measured along the ray from the primitive's centre through X,
|X - c| (1 - sqrt(d_T / d_i(X))) with d_T = ln(2)/2 (exp(-2 d_T) = T = 0.5).  It is cheap,
exact for spheres, negative inside, and is what segmentation and rejection compare.
"""

import math

import numpy as np
from numba import njit

from .kinematics import frames
from .state import StateLayout

THRESHOLD = 0.5  # T of Eq. 4 / 14
D_SKIN = math.log(2.0) / 2.0  # d at which a lone primitive's field is T
SQRT_D_SKIN = math.sqrt(D_SKIN)


@njit(cache=True, nogil=True, inline="always")
def local_scaled(Rw, cw, lw, i, X0, X1, X2, y):
    """y = R_i^T (X - c_i) / L_i (Eq. 6 coordinates); returns (d_i, |X - c_i|^2)."""
    dx, dy, dz = X0 - cw[i, 0], X1 - cw[i, 1], X2 - cw[i, 2]
    y[0] = (Rw[i, 0, 0] * dx + Rw[i, 1, 0] * dy + Rw[i, 2, 0] * dz) / lw[i, 0]
    y[1] = (Rw[i, 0, 1] * dx + Rw[i, 1, 1] * dy + Rw[i, 2, 1] * dz) / lw[i, 1]
    y[2] = (Rw[i, 0, 2] * dx + Rw[i, 1, 2] * dy + Rw[i, 2, 2] * dz) / lw[i, 2]
    return y[0] * y[0] + y[1] * y[1] + y[2] * y[2], dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True)
def closest_part(Rw, cw, lw, prim_part, prim_reach, X0, X1, X2, y, visible=None):
    """§3.6: (part, radial distance) of the primitive whose skin is closest to X (among the
    parts with visible[part] == 1 if `visible` is given, see visibility.py).

    prim_reach[i] = max radius * sqrt(d_T) bounds the lone skin, which lets far primitives
    be skipped without evaluating Eq. 6."""
    best = np.inf
    part = -1
    for i in range(cw.shape[0]):
        if visible is not None and visible[prim_part[i]] < 1.0:
            continue
        dx, dy, dz = X0 - cw[i, 0], X1 - cw[i, 1], X2 - cw[i, 2]
        n2 = dx * dx + dy * dy + dz * dz
        t = best + prim_reach[i]
        if t <= 0.0 or n2 >= t * t:  # lower bound |X - c| - reach >= best
            continue
        d, _ = local_scaled(Rw, cw, lw, i, X0, X1, X2, y)
        dist = math.sqrt(n2) * (1.0 - SQRT_D_SKIN / math.sqrt(max(d, 1e-300)))
        if dist < best:
            best = dist
            part = prim_part[i]
    return part, best


@njit(cache=True, nogil=True)
def closest_part_grouped(Rw, cw, lw, prim_reach, part_ptr, part_prims, sphere, first, X0, X1, X2, y,
                         bound=np.inf, yfirst=None, oy=0):
    """closest_part visiting parts (first the part `first`, e.g. the previous assignment)
    and skipping a whole part when its bounding sphere (sphere[bp] = centre, radius) is
    farther than the best distance so far.  With a finite `bound`, a point farther than
    `bound` from every part returns (-1, inf) without visiting them all (a distance beyond
    it is not needed: a stereo outlier otherwise costs every primitive's d_i); closer
    points get the same (part, distance) as without.  yfirst[oy + 3 q:oy + 3 q + 3], if given,
    holds y (local_scaled's, computed the same way) of the part `first`'s q-th primitive."""
    best = bound
    part = -1
    n_parts = sphere.shape[0]
    for k in range(-1, n_parts):
        bp = first if k < 0 else k
        if bp < 0 or (k >= 0 and bp == first):
            continue
        dx, dy, dz = X0 - sphere[bp, 0], X1 - sphere[bp, 1], X2 - sphere[bp, 2]
        t = best + sphere[bp, 3]
        if t <= 0.0 or dx * dx + dy * dy + dz * dz >= t * t:
            continue
        for q in range(part_ptr[bp], part_ptr[bp + 1]):
            i = part_prims[q]
            dx, dy, dz = X0 - cw[i, 0], X1 - cw[i, 1], X2 - cw[i, 2]
            n2 = dx * dx + dy * dy + dz * dz
            t = best + prim_reach[i]
            if t <= 0.0 or n2 >= t * t:
                continue
            if yfirst is not None and k < 0:
                j = oy + 3 * (q - part_ptr[bp])
                d = yfirst[j] * yfirst[j] + yfirst[j + 1] * yfirst[j + 1] + yfirst[j + 2] * yfirst[j + 2]
            else:
                d, _ = local_scaled(Rw, cw, lw, i, X0, X1, X2, y)
            dist = math.sqrt(n2) * (1.0 - SQRT_D_SKIN / math.sqrt(max(d, 1e-300)))
            if dist < best:
                best = dist
                part = bp
    if part < 0:
        return -1, np.inf
    return part, best


@njit(cache=True, nogil=True)
def segmentation_guess(X, Y, part_Y, cell, out):
    """out[j] = the part of a point of Y (part_Y, -1: none) in X[j]'s cell of a `cell`-sized
    grid, -1 where none: first guesses of §3.6's closest part for X from a segmentation of
    nearby points Y at the same state (lm.finish: a problem's first pass from its subset's).
    A guess only orders the search (closest_part_grouped's `first`): the parts found are the
    closest ones either way, up to ties in rounding.  An open-addressing table of the
    occupied cells (the first point of Y in a cell names its part)."""
    size = 1
    while size < 2 * Y.shape[0] + 2:
        size *= 2
    keys = np.full(size, -1, np.int64)
    parts = np.empty(size, np.int64)
    inv = 1.0 / cell
    for j in range(Y.shape[0]):
        if part_Y[j] < 0:
            continue
        k = _cell_key(Y[j, 0] * inv, Y[j, 1] * inv, Y[j, 2] * inv)
        if k < 0:
            continue
        h = ((k * _GOLDEN) >> 29) & (size - 1)
        while keys[h] >= 0 and keys[h] != k:
            h = (h + 1) & (size - 1)
        if keys[h] < 0:
            keys[h] = k
            parts[h] = part_Y[j]
    for j in range(X.shape[0]):
        out[j] = -1
        k = _cell_key(X[j, 0] * inv, X[j, 1] * inv, X[j, 2] * inv)
        if k < 0:
            continue
        h = ((k * _GOLDEN) >> 29) & (size - 1)
        while keys[h] >= 0:
            if keys[h] == k:
                out[j] = parts[h]
                break
            h = (h + 1) & (size - 1)


_GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15 as an int64: Fibonacci hashing's multiplier


@njit(cache=True, nogil=True, inline="always")
def _cell_key(u, v, w):
    """One int64 for the grid cell (floor u, floor v, floor w), 21 bits an axis; -1 outside
    +-2^20 cells (or NaN)."""
    if not (abs(u) < 1048576.0 and abs(v) < 1048576.0 and abs(w) < 1048576.0):
        return -1
    return ((int(math.floor(u)) + 1048576) << 42) | ((int(math.floor(v)) + 1048576) << 21) \
        | (int(math.floor(w)) + 1048576)


@njit(cache=True, nogil=True)
def two_closest_parts(Rw, cw, lw, prim_reach, part_ptr, part_prims, sphere, first, X0, X1, X2, y, bound,
                      band):
    """(part, distance, second part, its distance) of the two parts whose skins
    (closest_part's radial distances) are closest to X, the second only if it is within
    `band` of the first (else -1, inf); (-1, inf, -1, inf) if every part is farther than
    `bound`.  The first is closest_part_grouped's (part, distance) exactly; parts whose
    bounding sphere is farther than either could be are skipped."""
    best, second = bound, np.inf
    part, part2 = -1, -1
    n_parts = sphere.shape[0]
    for k in range(-1, n_parts):
        bp = first if k < 0 else k
        if bp < 0 or (k >= 0 and bp == first):
            continue
        need = min(bound, min(second, best + band))  # what a part must beat to count
        dx, dy, dz = X0 - sphere[bp, 0], X1 - sphere[bp, 1], X2 - sphere[bp, 2]
        t = need + sphere[bp, 3]
        if t <= 0.0 or dx * dx + dy * dy + dz * dz >= t * t:
            continue
        dist_bp = need
        for q in range(part_ptr[bp], part_ptr[bp + 1]):
            i = part_prims[q]
            dx, dy, dz = X0 - cw[i, 0], X1 - cw[i, 1], X2 - cw[i, 2]
            n2 = dx * dx + dy * dy + dz * dz
            t = dist_bp + prim_reach[i]
            if t <= 0.0 or n2 >= t * t:
                continue
            d, _ = local_scaled(Rw, cw, lw, i, X0, X1, X2, y)
            dist = math.sqrt(n2) * (1.0 - SQRT_D_SKIN / math.sqrt(max(d, 1e-300)))
            if dist < dist_bp:
                dist_bp = dist
        if dist_bp >= need:
            continue
        if dist_bp < best:
            if part >= 0:
                second, part2 = best, part
            best, part = dist_bp, bp
        else:
            second, part2 = dist_bp, bp
    if part < 0:
        return -1, np.inf, -1, np.inf
    if part2 < 0 or second - best >= band or second > bound:
        return part, best, -1, np.inf
    return part, best, part2, second


@njit(cache=True, nogil=True)
def part_spheres(prim_c, reach, part_ptr, part_prims):
    """[n_parts, 4] bounding spheres (centre, radius) of each part's lone-primitive skins."""
    n_parts = part_ptr.shape[0] - 1
    out = np.zeros((n_parts, 4))
    for bp in range(n_parts):
        lo, hi = part_ptr[bp], part_ptr[bp + 1]
        for q in range(lo, hi):
            for k in range(3):
                out[bp, k] += prim_c[part_prims[q], k] / (hi - lo)
        r = 0.0
        for q in range(lo, hi):
            i = part_prims[q]
            dx, dy, dz = prim_c[i, 0] - out[bp, 0], prim_c[i, 1] - out[bp, 1], prim_c[i, 2] - out[bp, 2]
            r = max(r, math.sqrt(dx * dx + dy * dy + dz * dz) + reach[i])
        out[bp, 3] = r
    return out


@njit(cache=True, nogil=True)
def ray_closest_part(Rw, cw, lw, prim_part, prim_reach, O, U, visible=None):
    """§3.6 for a ray (origin O, unit direction U): (part, radial distance, t) of the
    primitive closest to the ray, t the ray parameter of that primitive's smallest d (among
    the parts with visible[part] == 1 if `visible` is given)."""
    best = np.inf
    part = -1
    tbest = 0.0
    for i in range(cw.shape[0]):
        if visible is not None and visible[prim_part[i]] < 1.0:
            continue
        dist, t = _ray_primitive(Rw, cw, lw, prim_reach, i, O, U, best)
        if dist < best:
            best = dist
            part = prim_part[i]
            tbest = t
    return part, best, tbest


@njit(cache=True, nogil=True, inline="always")
def _ray_quadratic(Rw, cw, lw, i, O, U):
    """(a, b, c) of d_i(O + t U) = a t^2 + 2 b t + c (Eq. 6 along a ray)."""
    ox, oy, oz = O[0] - cw[i, 0], O[1] - cw[i, 1], O[2] - cw[i, 2]
    a = 0.0
    b = 0.0
    c = 0.0
    for k in range(3):
        y0 = (Rw[i, 0, k] * ox + Rw[i, 1, k] * oy + Rw[i, 2, k] * oz) / lw[i, k]
        v = (Rw[i, 0, k] * U[0] + Rw[i, 1, k] * U[1] + Rw[i, 2, k] * U[2]) / lw[i, k]
        a += v * v
        b += y0 * v
        c += y0 * y0
    return a, b, c


@njit(cache=True, nogil=True, inline="always")
def _ray_primitive(Rw, cw, lw, prim_reach, i, O, U, best):
    """(radial distance, t) of primitive i to the ray O + t U at the ray's smallest d_i, or
    (inf, 0) when it cannot beat `best`: the distance is at least the line's distance from
    the centre minus prim_reach[i]."""
    ox, oy, oz = O[0] - cw[i, 0], O[1] - cw[i, 1], O[2] - cw[i, 2]
    along = ox * U[0] + oy * U[1] + oz * U[2]
    line2 = ox * ox + oy * oy + oz * oz - along * along  # squared distance centre-line
    tb = best + prim_reach[i]
    if tb <= 0.0 or line2 >= tb * tb:
        return np.inf, 0.0
    # y(t) = y0 + t v in the primitive's scaled frame; d(t) = |y0 + t v|^2
    a, b, c = _ray_quadratic(Rw, cw, lw, i, O, U)
    t = -b / a
    d = max(c - b * b / a, 1e-300)
    px, py, pz = ox + t * U[0], oy + t * U[1], oz + t * U[2]
    return math.sqrt(px * px + py * py + pz * pz) * (1.0 - SQRT_D_SKIN / math.sqrt(d)), t


@njit(cache=True, nogil=True)
def ray_closest_part_grouped(Rw, cw, lw, prim_reach, part_ptr, part_prims, sphere, first, O, U):
    """ray_closest_part visiting parts (first the part `first`, e.g. the previous
    assignment) and skipping a whole part when the line passes its bounding sphere
    (sphere[bp] = centre, radius) farther out than the best distance so far: the same
    minimum (a primitive's radial distance is at least the line's distance to its centre
    minus its reach, and the sphere holds every centre plus reach)."""
    best = np.inf
    part = -1
    tbest = 0.0
    n_parts = sphere.shape[0]
    for k in range(-1, n_parts):
        bp = first if k < 0 else k
        if bp < 0 or (k >= 0 and bp == first):
            continue
        ox, oy, oz = O[0] - sphere[bp, 0], O[1] - sphere[bp, 1], O[2] - sphere[bp, 2]
        along = ox * U[0] + oy * U[1] + oz * U[2]
        tb = best + sphere[bp, 3]
        if tb <= 0.0 or ox * ox + oy * oy + oz * oz - along * along >= tb * tb:
            continue
        for q in range(part_ptr[bp], part_ptr[bp + 1]):
            i = part_prims[q]
            dist, t = _ray_primitive(Rw, cw, lw, prim_reach, i, O, U, best)
            if dist < best:
                best = dist
                part = bp
                tbest = t
    return part, best, tbest


@njit(cache=True, nogil=True, inline="always")
def ray_quadratics(Rw, cw, lw, part_prims, lo, hi, O, U, coef):
    """coef[q] = (a, b, c) of d_i(O + t U) = a t^2 + 2 b t + c (Eq. 6 along a ray) for the
    primitives i = part_prims[lo + q] of a part."""
    for q in range(hi - lo):
        a, b, c = _ray_quadratic(Rw, cw, lw, part_prims[lo + q], O, U)
        coef[q, 0] = a
        coef[q, 1] = b
        coef[q, 2] = c


@njit(cache=True, nogil=True, inline="always")
def line_field(coef, m, t):
    """(f, df/dt, d2f/dt2) of a part's field sum_i exp(-2 d_i) at O + t U, from the m
    quadratics d_i(t) = a t^2 + 2 b t + c of ray_quadratics."""
    f = 0.0
    g = 0.0
    h = 0.0
    for q in range(m):
        a, b, c = coef[q, 0], coef[q, 1], coef[q, 2]
        d = (a * t + 2.0 * b) * t + c
        e = math.exp(-2.0 * d)
        dd = 2.0 * (a * t + b)
        f += e
        g += -2.0 * e * dd
        h += e * (4.0 * dd * dd - 4.0 * a)
    return f, g, h


@njit(cache=True, nogil=True, inline="always")
def newton_step(g, h, limit):
    """A guarded Newton step towards a maximum of a 1-D function with slope g and curvature
    h: -g / h where h < 0, else uphill by `limit`; never longer than `limit`."""
    step = -g / h if h < 0.0 else (limit if g > 0.0 else -limit)
    return min(max(step, -limit), limit)


@njit(cache=True, nogil=True)
def ray_field_maximum(Rw, cw, lw, part_prims, lo, hi, O, U, t0, coef):
    """§3.4: the ray parameter t maximising the part's field sum_i exp(-2 d_i(O + t U))
    (Newton on the 1-D field with a guarded step); the silhouette point is O + t U.

    coef is scratch [n_prims_in_part, 3] for the quadratics d_i(t) = a t^2 + 2 b t + c."""
    m = hi - lo
    ray_quadratics(Rw, cw, lw, part_prims, lo, hi, O, U, coef)
    amax = 0.0
    for q in range(m):
        amax = max(amax, coef[q, 0])
    limit = 0.5 / math.sqrt(amax)  # at most half the smallest radius along the ray
    t = t0
    for _it in range(60):
        _f, g, h = line_field(coef, m, t)
        step = newton_step(g, h, limit)
        t += step
        if abs(step) <= 1e-13 * (1.0 + abs(t)):
            break
    return t


@njit(cache=True, nogil=True)
def part_distances(X, Rw, cw, lw, prim_part, out):
    """out[n, bp] = radial distance of X[n] to the closest primitive of part bp."""
    y = np.empty(3)
    for n in range(X.shape[0]):
        for bp in range(out.shape[1]):
            out[n, bp] = np.inf
        for i in range(cw.shape[0]):
            d, n2 = local_scaled(Rw, cw, lw, i, X[n, 0], X[n, 1], X[n, 2], y)
            dist = math.sqrt(n2) * (1.0 - SQRT_D_SKIN / math.sqrt(max(d, 1e-300)))
            if dist < out[n, prim_part[i]]:
                out[n, prim_part[i]] = dist


@njit(cache=True, nogil=True)
def _field_kernel(Rw, cw, lw, prim_part, n_parts, X, out):
    y = np.empty(3)
    for n in range(X.shape[0]):
        for i in range(cw.shape[0]):
            d, _ = local_scaled(Rw, cw, lw, i, X[n, 0], X[n, 1], X[n, 2], y)
            out[n, prim_part[i]] += math.exp(-2.0 * d)


def part_fields(model, x, X):
    """Field of every body part at points X: array [n, n_parts] (Eq. 7 summed per part)."""
    fr = frames(model, StateLayout(model).check(x))
    X = np.ascontiguousarray(np.asarray(X, float).reshape(-1, 3))
    out = np.zeros((X.shape[0], model.n_parts))
    _field_kernel(fr.prim_R, fr.prim_c, fr.prim_l, model.arrays.prim_part, model.n_parts, X, out)
    return out


def field(model, x, X):
    """Whole-body field f(X) = sum_i exp(-2 d_i(X)) at points X [n, 3] (Eq. 7)."""
    return part_fields(model, x, X).sum(axis=1)
