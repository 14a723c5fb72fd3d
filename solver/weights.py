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
