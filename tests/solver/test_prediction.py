"""§3.5 smoothed constant-velocity prediction."""

import numpy as np

from metaball_mocap.solver.prediction import constant_velocity


def test_exact_on_constant_velocity_motion():
    history = [np.array([0.1 * k, 2.0 - 0.05 * k, 1.0]) for k in range(8)]
    np.testing.assert_allclose(constant_velocity(history), [0.8, 1.6, 1.0], atol=1e-12)


def test_smooths_noise_better_than_two_frame_extrapolation():
    rng = np.random.default_rng(0)
    errors_smooth, errors_linear = [], []
    for _ in range(500):
        truth = 0.3 + 0.02 * np.arange(7)
        noisy = truth[:6] + rng.normal(0, 0.01, 6)
        errors_smooth.append(constant_velocity([[v] for v in noisy])[0] - truth[6])
        errors_linear.append(2 * noisy[-1] - noisy[-2] - truth[6])
    assert np.std(errors_smooth) < 0.5 * np.std(errors_linear)


def test_short_history_and_bounds():
    np.testing.assert_allclose(constant_velocity([np.array([1.0, 2.0])]), [1.0, 2.0])
    np.testing.assert_allclose(constant_velocity([[0.0], [1.0]], upper=[1.5]), [1.5])
