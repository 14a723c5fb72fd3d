"""pipeline.Options.observations and .capture: restricting the observation types (what the
accuracy benchmark compares) and overriding capture parameters, with clear errors."""

import numpy as np
import pytest

from metaball_mocap import pipeline
from metaball_mocap.errors import InputError
from metaball_mocap.solver.problem import make_observations


def _observations():
    rng = np.random.default_rng(0)
    P, O, U = rng.normal(size=(50, 3)), rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    B = rng.normal(size=(30, 3))
    return make_observations(P, O, U, point_viewpoints=np.zeros((50, 3)), background_origins=B,
                             background_directions=B + 1.0)


def test_only_keeps_the_chosen_observation_types():
    obs = _observations()
    assert pipeline.only(obs, "all") is obs
    points = pipeline.only(obs, "points")
    assert points.points.shape == (50, 3) and points.point_viewpoints.shape == (50, 3)
    assert points.ray_origins.shape == (0, 3) and points.background_origins is None
    rays = pipeline.only(obs, "silhouettes")
    assert rays.points.shape == (0, 3) and rays.ray_origins.shape == (20, 3)
    assert rays.background_directions.shape == (30, 3)


def test_bad_options_are_named():
    with pytest.raises(InputError, match="observations"):
        pipeline.run(pipeline.DEMO_SEQUENCE, pipeline.Options(observations="depth", frames="0:2", fit=False))
    with pytest.raises(InputError, match="unknown capture parameter"):
        options = pipeline.Options(capture={"no_such": 1}, frames="0:2", fit=False)
        pipeline.run(pipeline.DEMO_SEQUENCE, options)
    with pytest.raises(InputError, match="refine_silhouettes"):
        from metaball_mocap.capture import sequence

        pipeline.refined_cameras(sequence.open(pipeline.DEMO_SEQUENCE), "sometimes")


def test_tracking_overrides_reach_the_solver_and_unknown_names_are_errors():
    options = pipeline.track_options({"visibility_floor": 0.1, "max_iterations": 7})
    assert options.solver.visibility_floor == 0.1 and options.solver.max_iterations == 7
    assert options.solver.coarse_iterations == pipeline.track_options(None).solver.coarse_iterations
    with pytest.raises(InputError, match="visibilty_floor"):
        pipeline.track_options({"visibilty_floor": 0.1})
