"""Fuzzy segmentation (Options.fuzzy_segmentation, §3.6's "weighted or fuzzy assignment"):
a point shared between its two closest parts."""

import numpy as np
import pytest

from metaball_mocap.errors import InputError
from metaball_mocap.solver import lm, synthetic
from metaball_mocap.solver.field import closest_part_grouped, part_distances, two_closest_parts
from metaball_mocap.solver.kinematics import named_joint_positions
from metaball_mocap.solver.problem import Options, Problem, make_observations
from metaball_mocap.solver.residuals import Terms, fuzzy_share, state_geometry
from metaball_mocap.solver.state import StateLayout


def test_share_is_the_two_part_posterior():
    assert fuzzy_share(0.01, 0.01, 0.01) == 0.5  # equidistant
    assert fuzzy_share(-0.02, -0.005, 0.01) == 0.5  # inside both skins
    # exp(-d1^2/2s^2) / (exp(-d1^2/2s^2) + exp(-d2^2/2s^2)) with d1 = 0, d2 = 2 s
    assert fuzzy_share(0.0, 0.02, 0.01) == pytest.approx(1.0 / (1.0 + np.exp(-2.0)), rel=1e-12)
    assert fuzzy_share(0.0, 0.05, 0.01) > 1.0 - 1e-5


def test_two_closest_parts_against_every_distance(tracking_model, known):
    """The first part is the hard segmentation's, exactly; the second is the next closest part
    whenever it lies within the band."""
    model = tracking_model
    layout = StateLayout(model)
    terms = Terms(model, layout, layout.select("pose"))
    ptr, prims = terms.part_ptr, terms.part_prims
    fr, reach, _geo, _dofg, sphere = state_geometry(model, known, layout, ptr, prims)
    rng = np.random.default_rng(3)
    X = synthetic.surface_points(model, known, 600, rng, noise=0.02)
    D = np.empty((X.shape[0], model.n_parts))
    part_distances(X, fr.prim_R, fr.prim_c, fr.prim_l, model.arrays.prim_part, D)
    y = np.empty(3)
    band, bound = 0.04, 0.3
    seconds = 0
    geometry = (fr.prim_R, fr.prim_c, fr.prim_l, reach, ptr, prims, sphere, -1)
    for o, (X0, X1, X2) in enumerate(X):
        hard = closest_part_grouped(*geometry, X0, X1, X2, y, bound)
        bp, d1, b2, d2 = two_closest_parts(*geometry, X0, X1, X2, y, bound, band)
        assert (bp, d1) == hard
        order = np.argsort(D[o])
        assert bp == order[0] and d1 == pytest.approx(D[o, order[0]], abs=1e-12)
        if D[o, order[1]] - D[o, order[0]] < band:
            assert b2 == order[1] and d2 == pytest.approx(D[o, order[1]], abs=1e-12)
            seconds += 1
        else:
            assert b2 == -1
    assert seconds > 100  # the test sees shared points


@pytest.mark.parametrize("residual", ["field", "distance"])
def test_gradient_and_curvature_with_shared_points(tracking_model, known, perturbed, residual,
                                                   gradient_error):
    """With the assignment and shares held, g is the cost's exact gradient and H its
    Gauss-Newton curvature (points shared between two parts enter both)."""
    model = tracking_model
    rng = np.random.default_rng(4)
    obs = make_observations(np.vstack([synthetic.surface_points(model, known, 1500, rng, noise=0.01),
                                       synthetic.outliers(200, rng, known[:3])]))
    options = Options(fuzzy_segmentation=0.01, field_residual=residual, restarts=0)
    x = perturbed(model, known, np.random.default_rng(7), 3.0, 0.01)
    problem = Problem(model, obs, "pose", options)
    problem.start(x)
    ev = problem.evaluate(x)
    shared = problem._pt["assign2"] >= 0
    assert shared.sum() > 100
    # shares: every kept point counts 1 in all, split between its parts
    assert ev.point_counts.sum() == pytest.approx((ev.point_part >= 0).sum(), rel=1e-12)
    # the cost-only pass gives the full pass's cost bit for bit (what a trial step is judged by)
    assert problem.evaluate(x, want=False, segment=False).cost == ev.cost
    assert problem.trial_cost(x) == ev.cost
    assert gradient_error(problem, x, ev.g) <= 1e-5
    # H: the Gauss-Newton curvature, symmetric positive semi-definite
    assert np.allclose(ev.H, ev.H.T)
    assert np.linalg.eigvalsh(ev.H).min() > -1e-9 * np.abs(ev.H).max()


def test_fuzzy_segmentation_recovers_the_pose(tracking_model, known, recovery_data, perturbed):
    """From a 5-degree start, against 3,200 skin points (5 mm noise) and 800 outliers: the named
    joints within 5 mm, as with the hard assignment (§3.7 weights off, as test_recovery says
    why)."""
    model = tracking_model
    obs = make_observations(recovery_data)
    start = perturbed(model, known, np.random.default_rng(11), 5.0, 0.03)
    truth = named_joint_positions(model, known)
    errors = {}
    for sigma in (0.0, 0.01):
        res = lm.solve(model, obs, start, options=Options(fuzzy_segmentation=sigma, part_weighting=False))
        assert res.converged
        errors[sigma] = np.linalg.norm(named_joint_positions(model, res.x) - truth, axis=1).max()
    assert errors[0.01] < 0.005, errors
    assert errors[0.0] < 0.005, errors


def test_fuzzy_segmentation_refuses_visibility(tracking_model):
    obs = make_observations(np.zeros((3, 3)))
    with pytest.raises(InputError, match="fuzzy_segmentation"):
        Problem(tracking_model, obs, "pose", Options(fuzzy_segmentation=0.01, visibility=True))

