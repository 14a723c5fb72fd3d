"""Basin of convergence from perturbed starts (noise-free skin points, 2,000 of them).

Issue target: >= 95 % of 100 starts perturbed by up to +-20 degrees on every joint and
+-10 cm on the root converge to a named-joint error < 1 cm.

- one solve (Options(restarts=0): 3 coarse stages, then Eq. 15): measured 91 % at +-20
  degrees (the failures are limb-level local minima: a humeral or hip twist that swings the
  forearm / shin onto another limb's points) and 100 % at +-10 degrees;
- default options (restarts=5, only while a solution leaves clustered points near the body
  unexplained, lm.needs_restart: converged solves <= 1.1 % of the points, local minima
  >= 2.8 %, threshold 2 %): measured 100 % at +-20 degrees, and converged solves cost the
  same as without restarts;
- with the fit-score criterion (restart_tolerance=9 mm; noise-free successes score ~7.7 mm,
  failures 11-18 mm): measured 100 % (97 % with 3 restarts).
"""

import numpy as np
import pytest

from metaball_mocap.solver import synthetic
from metaball_mocap.solver.kinematics import named_joint_positions
from metaball_mocap.solver.lm import solve
from metaball_mocap.solver.problem import Options, make_observations


@pytest.fixture(scope="module")
def basin_points(tracking_model, known):
    return make_observations(synthetic.surface_points(tracking_model, known, 2000, np.random.default_rng(1)))


def _rate(model, known, obs, perturb, degrees, metres, n, options=None):
    truth = named_joint_positions(model, known)
    ok = 0
    for seed in range(n):
        start = perturb(model, known, np.random.default_rng(100 + seed), degrees, metres)
        res = solve(model, obs, start, options=options)
        ok += np.linalg.norm(named_joint_positions(model, res.x) - truth, axis=1).max() < 0.01
    return ok / n


@pytest.mark.slow
def test_basin_10_degrees(tracking_model, known, basin_points, perturbed):
    rate = _rate(tracking_model, known, basin_points, perturbed, 10.0, 0.05, 50)
    print(f"basin +-10 deg: {rate:.0%}")
    assert rate >= 0.95  # measured 100 %


@pytest.mark.slow
def test_basin_20_degrees_one_solve(tracking_model, known, basin_points, perturbed):
    rate = _rate(tracking_model, known, basin_points, perturbed, 20.0, 0.10, 100, Options(restarts=0))
    print(f"basin +-20 deg, one solve: {rate:.0%}")
    assert rate >= 0.88  # measured 91 %


@pytest.mark.slow
def test_basin_20_degrees(tracking_model, known, basin_points, perturbed):
    rate = _rate(tracking_model, known, basin_points, perturbed, 20.0, 0.10, 100)
    print(f"basin +-20 deg, default options: {rate:.0%}")
    assert rate >= 0.95  # measured 100 %


def test_no_restart_when_converged(tracking_model, known, recovery_data, perturbed):
    """With noise and 20 % scattered outliers, a converged solve does not restart."""
    start = perturbed(tracking_model, known, np.random.default_rng(3), 5.0, 0.03)
    once = solve(tracking_model, make_observations(recovery_data), start, options=Options(restarts=0))
    default = solve(tracking_model, make_observations(recovery_data), start)
    assert default.iterations == once.iterations
    np.testing.assert_array_equal(default.x, once.x)


@pytest.mark.slow
def test_basin_20_degrees_with_restarts(tracking_model, known, basin_points, perturbed):
    options = Options(restarts=5, restart_tolerance=0.009)
    rate = _rate(tracking_model, known, basin_points, perturbed, 20.0, 0.10, 100, options)
    print(f"basin +-20 deg with restarts: {rate:.0%}")
    assert rate >= 0.95
