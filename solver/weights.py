"""Observation weights of §3.2 and §3.7 and the assembly of the weighted normal equations.

- Eq. 13 (per-type normalisation): c_type = lambda_type / G_type,
  G_type = sqrt(sum_i p_i |grad f_i(S)|^2) / n_type, computed at the start state of a solve
  ("initially at least") with lambda_type in [0, 1] the user's relative importance.
- §3.7 (dynamic body-part weights): P_bp = nobs / (rho * omega_bp), omega_bp the number of
  observations of the type assigned to part bp, rho the number of parts that have any,
  recomputed at every evaluation (so sum_bp P_bp omega_bp = nobs).
- Robust down-weighting (§3.6 "the model eliminates erroneous data"): residuals.robust.
"""

import numpy as np
from numba import njit


def part_weights(counts):
    """§3.7: P_bp = nobs / (rho * omega_bp) for parts with omega_bp > 0, else 0."""
    return _part_weights(np.ascontiguousarray(counts, dtype=np.float64))


@njit(cache=True, nogil=True)
def _part_weights(counts):
    rho = 0
    nobs = 0.0
    for c in counts:
        if c > 0:
            rho += 1
            nobs += c
    P = np.zeros_like(counts)
    for bp in range(counts.shape[0]):
        if counts[bp] > 0:
            P[bp] = nobs / (rho * counts[bp])
    return P


def type_coefficient(lam, weighted_grad2, n):
    """Eq. 13: c = lambda / G with G = sqrt(sum_i p_i |grad f_i|^2) / n; 0 without data."""
    if n <= 0 or lam <= 0.0:
        return 0.0
    G = np.sqrt(max(float(weighted_grad2), 0.0)) / n
    return float(lam) / G if G > 0.0 else float(lam)


@njit(cache=True, nogil=True)
def assemble(Hp, gp, part_cols, part_nact, scale, H, g):
    """H += sum_bp scale[bp] Hp[bp] and g += ... scattered to the free columns (Hp upper triangle)."""
    for bp in range(part_nact.shape[0]):
        sc = scale[bp]
        if sc == 0.0:
            continue
        n = part_nact[bp]
        for a in range(n):
            ca = part_cols[bp, a]
            g[ca] += sc * gp[bp, a]
            for b in range(a, n):
                v = sc * Hp[bp, a, b]
                cb = part_cols[bp, b]
                H[ca, cb] += v
                if cb != ca:
                    H[cb, ca] += v


@njit(cache=True, nogil=True)
def scales(sp, sr, part_weighting, coef_points, coef_rays):
    """Problem._scales: per part, the points' and rays' §3.7 weights (part_weights of the
    counts sp[:, 0], sr[:, 0], or 1 per part with any observation) times the Eq. 13
    coefficients; returns (scaled points, scaled rays, points, rays)."""
    if part_weighting:
        Pp = _part_weights(np.ascontiguousarray(sp[:, 0]))
        Pr = _part_weights(np.ascontiguousarray(sr[:, 0]))
    else:
        Pp = np.zeros(sp.shape[0])
        Pr = np.zeros(sr.shape[0])
        for bp in range(sp.shape[0]):
            Pp[bp] = 1.0 if sp[bp, 0] > 0 else 0.0
        for bp in range(sr.shape[0]):
            Pr[bp] = 1.0 if sr[bp, 0] > 0 else 0.0
    return Pp * coef_points, Pr * coef_rays, Pp, Pr


@njit(cache=True, nogil=True)
def normal_equations(sp, sr, sf, Hp, gp, Hr, gr, Hf, gf, part_cols, part_nact, part_weighting, coef_points,
                     coef_rays, coef_free, want, H, g, sc):
    """Problem._normal_equations' weights and assembly in one call: sc [3, n_parts] the
    points', rays' and free space's per-part scales, and H, g (zeros) assembled (want) from
    the points' blocks, then the rays', then the free space's if it has rows (that order:
    the same sums).  Outputs, not returned arrays: returning one costs its boxing (~3 us).
    Returns the weighted cost 1/2 sum_type sum_bp sc[type, bp] rho-sum[bp]."""
    scp, scr, _, _ = scales(sp, sr, part_weighting, coef_points, coef_rays)
    sc[0] = scp
    sc[1] = scr
    sc[2] = coef_free
    scf = sc[2]
    if want:
        assemble(Hp, gp, part_cols, part_nact, scp, H, g)
        assemble(Hr, gr, part_cols, part_nact, scr, H, g)
        any_free = False
        for bp in range(sf.shape[0]):
            any_free |= sf[bp, 0] != 0.0
        if any_free:
            assemble(Hf, gf, part_cols, part_nact, scf, H, g)
    return 0.5 * (_weighted_sum(scp, sp) + _weighted_sum(scr, sr) + _weighted_sum(scf, sf))


@njit(cache=True, nogil=True)
def _weighted_sum(scale, stats):
    """sum_bp scale[bp] stats[bp, 1], in part order."""
    s = 0.0
    for bp in range(stats.shape[0]):
        s += scale[bp] * stats[bp, 1]
    return s
