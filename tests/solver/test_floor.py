"""The global fit's floor-contact term (solver/fit.py) on a sequence made from the model
itself: the left foot planted on the floor z = 0 while the rest of the body moves, noisy
stereo points, a jittery start (as tracking gives).  With the term the planted ankle's
height error and its sliding (horizontal motion during contact) are smaller by a measured
factor; with no foot near the floor it changes nothing."""

import numpy as np
import pytest

from metaball_mocap.solver import body, fit, synthetic
from metaball_mocap.solver.kinematics import named_joint_positions
from metaball_mocap.solver.problem import make_observations
from metaball_mocap.solver.state import StateLayout

FLOOR = ((0.0, 0.0, 1.0), 0.0)       # the plane z = 0
FRAMES = 10


def _standing(model, layout):
    """Height of the ankle over the soles at the rest pose (the fit's own definition)."""
    reg = fit._Regularisers(model, layout, fit.FitOptions(floor=FLOOR, floor_weight=1.0), 1,
                            np.ones(layout.n_pose))
    return reg.standing


def make_sequence(lift=0.0, seed=0):
    """Truth: the left leg planted (its ankle at standing height over z = 0, plus `lift`),
    the right leg swinging and bending, the arms and the trunk moving.  Observations: 700
    points per frame from two cameras with 1 cm noise.  Start: the truth with 0.04 rad /
    1.5 cm of independent noise per frame."""
    model = body.default_body("tracking")
    layout = StateLayout(model)
    rng = np.random.default_rng(seed)
    rest = layout.default_state()
    ankle = list(model.named_joint_names).index("l_ankle")
    rest[2] += _standing(model, layout) - named_joint_positions(model, rest, layout)[ankle, 2] + lift
    truth = []
    for f in range(FRAMES):
        x, t = rest.copy(), 0.6 * f
        x[layout.index("r_hip.rx")] = 0.5 * np.sin(t)
        x[layout.index("r_knee.rx")] = 0.5 * (1 - np.cos(t))
        x[layout.index("l_shoulder.rx")] = 0.6 * np.sin(1.3 * t)
        x[layout.index("r_shoulder.rx")] = -0.6 * np.sin(1.3 * t)
        x[layout.index("spine1.rz")] = 0.15 * np.sin(0.7 * t)
        truth.append(np.clip(x, layout.lower, layout.upper))
    observations, start = [], []
    legs = np.array([k for k, name in enumerate(model.dof_names)
                     if name.split(".")[0][2:] in ("hip", "knee", "ankle")])
    for x in truth:
        cams = [x[:3] + np.array([dx, -3.5, 0.2]) for dx in (-1.0, 1.0)]
        P = np.concatenate([synthetic.blended_surface_points(model, x, 350, rng, noise=0.01, camera=c)
                            for c in cams])
        observations.append(make_observations(points=P))
        s = x.copy()
        s[:3] += rng.normal(0, 0.015, 3)
        s[legs] += rng.normal(0, 0.04, legs.size)
        start.append(np.clip(s, layout.lower, layout.upper))
    return model, layout, truth, observations, start, ankle


def planted_errors(model, states, truth, ankle):
    """(mean |height error|, mean horizontal sliding per frame) of the ankle, m."""
    P = np.array([named_joint_positions(model, x)[ankle] for x in states])
    T = np.array([named_joint_positions(model, x)[ankle] for x in truth])
    height = np.abs(P[:, 2] - T[:, 2]).mean()
    sliding = np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1).mean()
    return height, sliding


def run(sequence, floor_weight):
    model, _layout, _truth, observations, start, _ankle = sequence
    options = fit.FitOptions(max_iterations=15, shared=(), floor=FLOOR, floor_weight=floor_weight)
    return fit.fit_sequence(model, observations, start, options)


@pytest.fixture(scope="module")
def planted():
    return make_sequence()


def test_floor_contact_keeps_a_planted_foot_on_the_floor_and_still(planted):
    model, _layout, truth, _observations, start, ankle = planted
    free = run(planted, 0.0)
    floor = run(planted, 1.0)
    h0, s0 = planted_errors(model, free.states, truth, ankle)
    h1, s1 = planted_errors(model, floor.states, truth, ankle)
    hs, ss = planted_errors(model, start, truth, ankle)
    print(f"start: height {1000 * hs:.1f} mm, sliding {1000 * ss:.1f} mm/frame; without floor "
          f"{1000 * h0:.1f}, {1000 * s0:.1f}; with floor {1000 * h1:.1f}, {1000 * s1:.1f}")
    # measured (the fit's data terms of problem.fitting_options; points on the blended skin):
    # height 1.2 -> 0.7 mm, sliding 10.7 -> 1.1 mm per frame (start 9.0 mm, 55 mm)
    assert s0 > 0.006                      # without the term the planted foot does slide
    assert s1 < min(s0 / 3, 0.003), (s0, s1)
    assert h1 < 0.8 * h0, (h0, h1)


def test_floor_term_changes_nothing_without_contact():
    airborne = make_sequence(lift=0.2, seed=1)       # every foot 20 cm over the floor: a jump
    free = run(airborne, 0.0)
    floor = run(airborne, 1.0)
    assert free.iterations == floor.iterations
    np.testing.assert_allclose(np.array(floor.states), np.array(free.states), rtol=0, atol=1e-12)
