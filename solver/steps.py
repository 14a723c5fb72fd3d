"""The Levenberg-Marquardt loop's small numba helpers (lm.py, scipy `_lsq/common.py` style):
Moré scaling, the damped projected step, Nielsen's damping update, the gain ratio, the
scaled gradient, clipping.  Kept apart from the loops that use them: lm.levenberg_marquardt
and its compiled form for a tracking step (fused.py)."""

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def update_scaling(D, H, floor_fraction):
    """Moré's scaling: D_j = max(D_j, sqrt(H_jj)) (never shrinks), floored at floor_fraction *
    max D so that parameters the data barely see (a limb far from its points) stay damped."""
    for j in range(D.shape[0]):
        D[j] = max(D[j], np.sqrt(max(H[j, j], 0.0)))
    floor = floor_fraction * max(1e-300, D.max())
    for j in range(D.shape[0]):
        if D[j] < floor:
            D[j] = floor


@njit(cache=True, nogil=True)
def damped_step(H, g, D, mu, x, lo, hi, limit):
    """(H + mu D^2) dx = -g, a projected Newton step for the bounds: parameters at a bound
    that the gradient pushes outwards are held, parameters whose step would cross a bound are
    put on it and the rest re-solved (at most 6 rounds); finally shortened so that no |dx_j|
    exceeds limit_j (as a whole, keeping its direction; a box of step limits was tried and
    measured worse, solver/README.md).  Returns (step, predicted cost reduction of the local
    model)."""
    n = g.shape[0]
    held = np.zeros(n, np.bool_)
    dx = np.zeros(n)
    for j in range(n):
        if (x[j] <= lo[j] and g[j] > 0.0) or (x[j] >= hi[j] and g[j] < 0.0):
            held[j] = True
    free = np.empty(n, np.int64)
    A = np.empty((n, n))
    b = np.empty(n)
    for _round in range(6):
        m = 0
        for j in range(n):
            if not held[j]:
                free[m] = j
                m += 1
        if m == 0:
            break
        for a in range(m):
            ia = free[a]
            s = -g[ia]
            for j in range(n):
                s -= H[ia, j] * dx[j] if held[j] else 0.0
            b[a] = s
            for c in range(m):
                A[a, c] = H[ia, free[c]]
            A[a, a] += mu * D[ia] * D[ia]
        sol = _spd_solve(A, b, m)
        crossed = False
        for a in range(m):
            j = free[a]
            dx[j] = sol[a]
            if x[j] + dx[j] < lo[j]:
                dx[j] = lo[j] - x[j]
                held[j] = True
                crossed = True
            elif x[j] + dx[j] > hi[j]:
                dx[j] = hi[j] - x[j]
                held[j] = True
                crossed = True
        if not crossed:
            break
    shrink = 1.0
    for j in range(n):
        if abs(dx[j]) * shrink > limit[j]:
            shrink = limit[j] / abs(dx[j])
    for a in range(n):
        dx[a] *= shrink
    pred = 0.0
    for a in range(n):
        s = g[a] * dx[a]
        for c in range(n):
            s += 0.5 * dx[a] * H[a, c] * dx[c]
        pred -= s
    return dx, pred


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})  # the dot products vectorise
def _spd_solve(A, b, m):
    """The solution of A[:m, :m] y = b[:m] for a symmetric positive definite A (H + mu D^2 with
    D > 0), by Cholesky (A = L L^T, L into A's lower triangle and diagonal; ~8 us against
    np.linalg.solve's ~13 at the tracking model's 44 unknowns); np.linalg.solve where a pivot
    is not positive (A not positive definite to rounding), on A rebuilt from its strict upper
    triangle, which the factorisation leaves as it was, and its diagonal."""
    diag = np.empty(m)
    for j in range(m):
        diag[j] = A[j, j]
    for j in range(m):
        s = 0.0
        for k in range(j):
            s += A[j, k] * A[j, k]
        s = A[j, j] - s
        if not s > 0.0:
            S = np.empty((m, m))
            for i in range(m):
                S[i, i] = diag[i]
                for k in range(i + 1, m):
                    S[i, k] = S[k, i] = A[i, k]
            return np.linalg.solve(S, b[:m].copy())
        d = np.sqrt(s)
        A[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, m):
            t = 0.0
            for k in range(j):
                t += A[i, k] * A[j, k]
            A[i, j] = (A[i, j] - t) * inv
    y = np.empty(m)
    for i in range(m):  # L y' = b
        t = 0.0
        for k in range(i):
            t += A[i, k] * y[k]
        y[i] = (b[i] - t) / A[i, i]
    for i in range(m - 1, -1, -1):  # L^T y = y'
        t = y[i]
        for k in range(i + 1, m):
            t -= A[k, i] * y[k]
        y[i] = t / A[i, i]
    return y


@njit(cache=True, nogil=True)
def largest_move(before, after):
    """The largest distance between corresponding rows of two [n, 3] arrays of points (how
    far a step moved the primitives' centres, Options.step_tolerance); 0 if n = 0."""
    top = 0.0
    for i in range(before.shape[0]):
        d = 0.0
        for k in range(3):
            d += (after[i, k] - before[i, k]) ** 2
        if d > top:
            top = d
    return math.sqrt(top)


@njit(cache=True, nogil=True)
def gain_ratio(actual, predicted):
    if predicted <= 0.0:
        return -1.0 if actual <= 0.0 else 1.0
    return actual / predicted


@njit(cache=True, nogil=True)
def update_damping(mu, nu, rho):
    """Nielsen (1999): shrink mu smoothly after a good step, grow geometrically after a bad one."""
    if rho > 0.0:
        return mu * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 2.0
    return mu * nu, 2.0 * nu


@njit(cache=True, nogil=True)
def clip(x, lo, hi):
    """np.clip(x, lo, hi) of 1-D float arrays, a new array (np.clip's dispatch costs 40 us):
    its own rule, min(max(x, lo), hi) with NaN kept and the bound taken on ties (signed
    zeros: tests/solver/test_speed_paths.py)."""
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        v = x[i]
        if v == v:
            v = v if v > lo[i] else lo[i]
        if v == v:
            v = v if v < hi[i] else hi[i]
        out[i] = v
    return out


@njit(cache=True, nogil=True)
def _rejected(part):
    """Number of observations assigned to no part (-1)."""
    n = 0
    for p in part:
        if p < 0:
            n += 1
    return n


@njit(cache=True, nogil=True)
def _scaled_gradient(g, D, cost):
    """scaled_gradient of a non-empty g, as np.max (NaN wins) and Python's max would."""
    m = _ratio(abs(g[0]), D[0])
    for j in range(1, g.shape[0]):
        v = _ratio(abs(g[j]), D[j])
        if v > m or v != v:
            m = v
        if m != m:
            break
    c = 2.0 * cost
    if 1e-300 > c:
        c = 1e-300
    return m / np.sqrt(c)


@njit(cache=True, nogil=True)
def _ratio(a, b):
    """a / b with numpy's IEEE result for b == 0 (numba's raises; Options.damping_floor = 0)."""
    if b == 0.0:
        return np.nan if a == 0.0 or a != a else np.inf * a
    return a / b
