"""On small problems our LM reaches the minimum scipy.optimize.least_squares finds."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from metaball_mocap.solver import synthetic
from metaball_mocap.solver.lm import Options, Status, solve
from metaball_mocap.solver.problem import Problem, make_observations
from metaball_mocap.solver.state import StateLayout

PLAIN = dict(robust_sigma=0.0, part_weighting=False, type_normalisation=False, coarse_schedule=(),
             ftol=1e-14, xtol=1e-12, gtol=1e-12, max_iterations=200)


@pytest.mark.parametrize("case", ["arm_pose", "arm_pose_and_shape", "leg_with_rays"])
def test_same_minimum_as_scipy(case, tracking_model, known):
    model = tracking_model
    layout = StateLayout(model)
    rng = np.random.default_rng(11)
    if case == "leg_with_rays":
        parts, joints = ["l_thigh", "l_shin"], ["l_hip", "l_knee"]
        extra = ["skeleton.thigh_length", "shape.thigh_width"]
    else:
        parts, joints = ["l_upper_arm", "l_lower_arm"], ["l_shoulder", "l_elbow"]
        extra = ["shape.upper_arm_width", "radius.l_forearm.y"] if case == "arm_pose_and_shape" else []
    free = list(layout.joint_indices(joints)) + extra
    P = synthetic.surface_points(model, known, 300, rng, noise=0.004, parts=parts)
    if case == "leg_with_rays":
        O, U = synthetic.silhouette_rays(model, known, "l_shin", [0.5, -3.0, 0.5], 10, spread=0.6)
        obs = make_observations(P, O, U)
    else:
        obs = make_observations(P)
    x0 = known.copy()
    idx = layout.select(free)
    x0[idx[:len(idx) - len(extra)]] += rng.uniform(-0.08, 0.08, len(idx) - len(extra))
    x0[idx[len(idx) - len(extra):]] *= 1.05
    opts = Options(**PLAIN)
    ours = solve(model, obs, x0, free=free, options=opts)
    assert ours.status in (Status.GRADIENT, Status.COST, Status.STEP)

    problem = Problem(model, obs, free, opts)

    def fun(xf):
        x = x0.copy()
        x[idx] = xf
        return problem.rows(x)[0]

    ref = least_squares(fun, x0[idx], method="trf", bounds=(layout.lower[idx], layout.upper[idx]),
                        ftol=1e-14, xtol=1e-14, gtol=1e-14, x_scale="jac")
    ref_cost = 0.5 * float(ref.fun @ ref.fun)
    assert ours.cost == pytest.approx(ref_cost, rel=1e-6)
    np.testing.assert_allclose(ours.x[idx], ref.x, atol=2e-4)
