"""solver/vmath.py: the vectorisable exp and log the grouped pass uses, against math's."""

import math

import numpy as np

from metaball_mocap.solver.residuals import D_CUTOFF
from metaball_mocap.solver.vmath import exp_neg2, log_array


def _ulps(a, b):
    return np.abs(a - b) / np.spacing(np.maximum(np.abs(a), np.abs(b)))


def test_exp_neg2_is_within_an_ulp_of_math_exp_and_zero_beyond_the_cutoff():
    rng = np.random.default_rng(0)
    D = np.concatenate([rng.uniform(0.0, D_CUTOFF, 20000), rng.uniform(0.0, 1e-6, 1000), [0.0, 1e-300],
                        rng.uniform(D_CUTOFF, 1e3, 100), [D_CUTOFF]])
    E, T = np.empty_like(D), np.empty_like(D)
    exp_neg2(D, E, T, D.size)
    ref = np.array([math.exp(-2.0 * d) if d < D_CUTOFF else 0.0 for d in D])
    inside = D < D_CUTOFF
    assert _ulps(E[inside], ref[inside]).max() <= 1.0
    assert np.all(E[~inside] == 0.0)
    assert E[D == 0.0][0] == 1.0


def test_log_array_is_within_an_ulp_of_math_log_over_the_normal_range():
    rng = np.random.default_rng(1)
    x = np.concatenate([np.exp(rng.uniform(math.log(1e-300), math.log(1e300), 20000)),
                        rng.uniform(0.5, 2.0, 20000), 1.0 + rng.uniform(-1e-6, 1e-6, 2000),
                        [1.0, 2.0, 0.5, math.sqrt(2.0), math.nextafter(math.sqrt(2.0), 2.0), 1e-300]])
    out, E = np.empty_like(x), np.empty(x.size, np.int64)
    log_array(x, out, E, x.size)
    # math's log (glibc's, within an ulp): numpy's own SIMD log differs from it by 2 ulp on
    # an AVX-512 machine (AMD EPYC, session 37)
    ref = np.array([math.log(v) for v in x])
    assert _ulps(out, ref).max() <= 1.0
    assert out[x == 1.0][0] == 0.0
    y = x.copy()  # in place, and only the first n entries
    log_array(y, y, E, 100)
    np.testing.assert_array_equal(y[:100], out[:100])
    np.testing.assert_array_equal(y[100:], x[100:])
