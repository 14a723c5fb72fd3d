"""Shortcuts taken for speed give exactly what the full computation gives."""

import numpy as np
import pytest

from metaball_mocap.solver import synthetic
from metaball_mocap.solver.problem import Options, Problem, make_observations
from metaball_mocap.solver.state import StateLayout


@pytest.mark.parametrize("mode", [0, 1])
def test_trial_cost_equals_full_cost(tracking_model, known, recovery_data, perturbed, mode):
    """A trial evaluation (no segmentation, no normal equations) takes the cost-only path of
    points_pass; its cost, residuals and weights are bit for bit those of the full path."""
    model = tracking_model
    O, U = synthetic.silhouette_rays(model, known, "l_thigh", [0.5, -3.0, 0.5], 10, spread=0.6)
    obs = make_observations(recovery_data, O, U)
    problem = Problem(model, obs, "pose", Options())
    problem.mode = mode
    problem.start(known)
    x = perturbed(model, known, np.random.default_rng(5), 3.0, 0.01)
    ev_seg = problem.evaluate(x)  # segmentation at x, kept by the next two evaluations
    full = problem.evaluate(x, want=True, segment=False)
    trial = problem.evaluate(x, want=False, segment=False)
    assert trial.cost == full.cost == ev_seg.cost
    np.testing.assert_array_equal(trial.point_residual, full.point_residual)
    np.testing.assert_array_equal(trial.stats["point_weight"], full.stats["point_weight"])
    np.testing.assert_array_equal(trial.point_part, full.point_part)
    y = x.copy()
    y[StateLayout(model).index("l_elbow.rz")] += 0.05  # a trial step away from the segmentation
    assert problem.evaluate(y, want=False, segment=False).cost == problem.evaluate(y, segment=False).cost
