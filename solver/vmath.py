"""exp and log over arrays in loops the compiler vectorises (the grouped pass's, grouped.py).

math.exp and math.log are a library call per element, which keeps a loop scalar (numba's
SVML path needs Intel's library, which Blender does not ship): ~9 ns an element here against
~3 for these.  Both are within 1 ulp of math's (tests/solver/test_vmath.py), work on the bits
of the floats through int64 views of the arrays, and take scratch arrays, so that the loops
stay free of calls and branches.  They compile with fused multiply-adds (fastmath
"contract"), which only shortens their roundings.
"""

import math

import numpy as np
from numba import njit

from .residuals import D_CUTOFF

LOG2E = 1.0 / math.log(2.0)
LN2_HI = 6.93147180369123816490e-01  # ln 2 in two parts (fdlibm's): LN2_HI * k is exact
LN2_LO = 1.90821492927058770002e-10
LN2 = math.log(2.0)
ROUND = 6755399441055744.0  # 1.5 * 2^52: t + ROUND rounds t to an integer, held in the low bits
ROUND_BITS = int(np.array([ROUND]).view(np.int64)[0])
EXP_TAYLOR = tuple(1.0 / math.factorial(c) for c in range(14))  # exp's, to r^13


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def exp_neg2(D, E, T, n):
    """E[:n] = exp(-2 D[:n]) for D >= 0, 0 where D >= D_CUTOFF (Eq. 7): exp(x) = 2^k exp(r), k
    the integer nearest x / ln 2, |r| <= ln 2 / 2, exp(r) by its Taylor polynomial to r^13
    (truncation 2e-17), 2^k added to the exponent bits; within 1 ulp of math.exp.  T:
    scratch of n entries."""
    for j in range(n):
        x = -2.0 * min(D[j], D_CUTOFF)
        t = x * LOG2E + ROUND
        k = t - ROUND
        r = (x - k * LN2_HI) - k * LN2_LO
        p = EXP_TAYLOR[13]
        for c in range(12, -1, -1):  # Horner
            p = p * r + EXP_TAYLOR[c]
        E[j] = p
        T[j] = t
    Eb, Tb = E[:n].view(np.int64), T[:n].view(np.int64)
    for j in range(n):
        Eb[j] += (Tb[j] - ROUND_BITS) << 52
    for j in range(n):
        E[j] = E[j] if D[j] < D_CUTOFF else 0.0


MANTISSA = (1 << 52) - 1
ONE_BITS = 0x3FF0000000000000  # 1.0's bits
HALF_BITS = ONE_BITS - (1 << 52)  # 0.5's
SQRT2_MANTISSA = int(np.array([math.sqrt(2.0)]).view(np.int64)[0]) & MANTISSA
LOG_POLY = (6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01,
            2.222219843214978396e-01, 1.818357216161805012e-01, 1.531383769920937332e-01,
            1.479819860511658591e-01)  # fdlibm's e_log.c Lg1..Lg7


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def log_array(x, out, E, n):
    """out[:n] = log(x[:n]) for finite normal x > 0 (out may be x), fdlibm's e_log.c without
    its branches: x = 2^k m, m in [sqrt(2)/2, sqrt(2)), log m from s = (m - 1) / (m + 1) by its
    minimax polynomial.  E: int64 scratch of n entries."""
    xb = x[:n].view(np.int64)
    ob = out[:n].view(np.int64)
    for j in range(n):
        b = xb[j]
        mant = b & MANTISSA
        big = mant > SQRT2_MANTISSA  # m in [sqrt 2, 2): take m / 2
        E[j] = (b >> 52) - 1023 + (1 if big else 0)
        ob[j] = mant | (HALF_BITS if big else ONE_BITS)
    Lg1, Lg2, Lg3, Lg4, Lg5, Lg6, Lg7 = LOG_POLY
    for j in range(n):
        k = float(E[j])
        f = out[j] - 1.0
        s = f / (2.0 + f)
        z = s * s
        w = z * z
        R = z * (Lg1 + w * (Lg3 + w * (Lg5 + w * Lg7))) + w * (Lg2 + w * (Lg4 + w * Lg6))
        hfsq = 0.5 * f * f
        out[j] = k * LN2_HI - ((hfsq - (s * (hfsq + R) + k * LN2_LO)) - f)
