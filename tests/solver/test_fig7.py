"""The paper's Fig. 7 effect (§3.4): fitting arm shape to stereo points alone, from a start
offset from the cloud, moves the arm away and inflates it; silhouette rays fix it.

Set-up (per capture sample): the left arm in a slightly bent T-pose seen by one camera in
front; 600 points on the arm's visible side with 1 cm stereo noise; 20 tangent rays per arm
segment.  Free: shoulder + elbow angles and the "upper_arm_width" / "lower_arm_width" shape
parameters (truth 1).  Start: arm swung 0.1 rad back, away from the camera.  The points get
lambda = 0.003 against the rays' 1 (Eq. 11/13: the rays are exact here, the points carry
1 cm noise, and Eq. 13 gives each type a total weight proportional to its count).
"""

import numpy as np
import pytest

from metaball_mocap.solver import synthetic
from metaball_mocap.solver.lm import Options, solve
from metaball_mocap.solver.problem import make_observations
from metaball_mocap.solver.state import StateLayout


def _fit_arm(model, seed, form):
    """(true state, points-only result, points + rays result) on capture sample `seed`."""
    layout = StateLayout(model)
    x = layout.default_state()
    x[layout.index("l_elbow.rz")] = -0.3
    camera = np.array([0.6, -2.5, 1.45])
    rng = np.random.default_rng(seed)
    P = synthetic.surface_points(model, x, 600, rng, noise=0.01, parts=["l_upper_arm", "l_lower_arm"],
                                 camera=camera)
    O1, U1 = synthetic.silhouette_rays(model, x, "l_upper_arm", camera, 20)
    O2, U2 = synthetic.silhouette_rays(model, x, "l_lower_arm", camera, 20)
    free = list(layout.joint_indices(["l_shoulder", "l_elbow"])) + ["shape.upper_arm_width",
                                                                    "shape.lower_arm_width"]
    start = x.copy()
    start[layout.index("l_shoulder.rz")] += 0.1
    opts = Options(coarse_schedule=(), max_iterations=200, ftol=1e-10, xtol=1e-10, lambda_points=0.003,
                   field_residual=form)
    points_only = solve(model, make_observations(P), start, free=free, options=opts)
    both = solve(model, make_observations(P, np.vstack([O1, O2]), np.vstack([U1, U2])), start, free=free,
                 options=opts)
    return x, points_only, both


@pytest.mark.parametrize("form", ["field", "distance"])
def test_silhouettes_stop_the_arms_inflating(tracking_model, form):
    """Over 8 capture samples, with Eq. 15 as f - 1/2 (the paper's, Options' default) and in
    its distance form (the tracker's, residuals.field_distance).  Measured width errors with the rays: field
    <= 1.6 % on 7 samples, 6.3 % on one; distance <= 0.7 % on 6, 5.0 and 7.0 % on two."""
    layout = StateLayout(tracking_model)
    widths = [layout.index("shape.upper_arm_width"), layout.index("shape.lower_arm_width")]
    errors, away = [], []
    for seed in range(3, 11):
        x, points_only, both = _fit_arm(tracking_model, seed, form)
        assert points_only.converged
        # (with the rays the LM may stop at its iteration limit: on one sample the cost after
        # its accepted steps alternates, as the re-segmentation alternates)
        assert both.converged or both.iterations == 200
        assert np.all(points_only.x[widths] > 1.1)  # inflated (measured 15-128 %)
        # ... and kept away from the cloud, or pushed further (the camera looks along +Y)
        away.append(points_only.x[layout.index("l_shoulder.rz")] - x[layout.index("l_shoulder.rz")])
        errors.append(np.abs(both.x[widths] - 1.0).max())
    assert min(away) > 0.05 and np.median(away) > 0.1  # the start is 0.1 rad away
    errors = np.array(errors)
    assert np.median(errors) <= 0.01
    assert (errors <= 0.05).sum() >= 6 and errors.max() <= 0.08
