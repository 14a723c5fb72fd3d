"""Bad input never produces NaN or an exception from the solver: a status instead."""

import json

import numpy as np
import pytest

from metaball_mocap.errors import InputError, SolverError
from metaball_mocap.solver import body, synthetic
from metaball_mocap.solver.lm import Options, Status, solve
from metaball_mocap.solver.problem import make_observations
from metaball_mocap.solver.state import StateLayout


def test_nan_and_inf_observations_are_dropped_and_counted(tracking_model, known):
    rng = np.random.default_rng(5)
    P = synthetic.surface_points(tracking_model, known, 500, rng, noise=0.003)
    bad = P.copy()
    bad[::10, 1] = np.nan
    bad[5::50, 2] = np.inf
    O = np.tile([0.0, -3.0, 1.0], (4, 1))
    U = np.array([[0, 1, 0], [np.nan, 1, 0], [0, 0, 0], [0, 1, 0.1]], float)
    obs = make_observations(bad, O, U)
    assert obs.dropped_points == 60 and obs.points.shape[0] == 440
    assert obs.dropped_rays == 2 and obs.ray_origins.shape[0] == 2
    res = solve(tracking_model, obs, known)
    assert res.dropped_points == 60 and res.dropped_rays == 2
    assert np.all(np.isfinite(res.x)) and np.isfinite(res.cost)
    assert res.converged


@pytest.mark.parametrize("points", [None, np.zeros((0, 3)), np.full((20, 3), np.nan)])
def test_empty_observations_return_the_start_state(tracking_model, known, points):
    res = solve(tracking_model, make_observations(points), known)
    assert res.status == Status.NO_OBSERVATIONS and not res.converged
    np.testing.assert_array_equal(res.x, known)


def test_all_observations_rejected_returns_the_start_state(tracking_model, known):
    far = np.random.default_rng(0).normal(0, 0.1, (50, 3)) + [30.0, 0.0, 0.0]
    res = solve(tracking_model, far, known)
    assert res.status == Status.NO_OBSERVATIONS
    np.testing.assert_array_equal(res.x, known)


def test_non_convergence_is_a_status(tracking_model, known):
    rng = np.random.default_rng(6)
    P = synthetic.surface_points(tracking_model, known, 400, rng, noise=0.005)
    x0 = known.copy()
    x0[StateLayout(tracking_model).index("l_elbow.rz")] += 0.3
    res = solve(tracking_model, P, x0, options=Options(max_iterations=1, coarse_schedule=()))
    assert res.status == Status.MAX_ITERATIONS and np.all(np.isfinite(res.x))


def test_bad_shapes_and_states_raise_our_errors(tracking_model, known):
    with pytest.raises(InputError):
        make_observations(np.zeros((5, 2)))
    with pytest.raises(SolverError):
        solve(tracking_model, np.zeros((5, 3)), known[:-1])
    x = known.copy()
    x[4] = np.nan
    with pytest.raises(SolverError):
        solve(tracking_model, np.zeros((5, 3)), x)


def test_body_file_round_trip_and_errors(tmp_path, tracking_model, known):
    layout = StateLayout(tracking_model)
    x = known.copy()
    x[layout.index("skeleton.thigh_length")] = 0.47
    x[layout.index("shape.upper_arm_width")] = 1.2
    path = body.save_body(tracking_model, tmp_path / "fitted.json", state=x)
    fitted = body.load_body(path)
    assert fitted.skeleton[fitted.skeleton_names.index("thigh_length")] == pytest.approx(0.47)
    assert fitted.shape[fitted.shape_names.index("upper_arm_width")] == pytest.approx(1.2)
    assert fitted.n_primitives == 54 and fitted.n_dof == tracking_model.n_dof
    data = json.loads(path.read_text())
    data["version"] = 99
    (tmp_path / "v99.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="version"):
        body.load_body(tmp_path / "v99.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(InputError, match="JSON"):
        body.load_body(tmp_path / "broken.json")
    with pytest.raises(InputError):
        body.load_body(tmp_path / "missing.json")
