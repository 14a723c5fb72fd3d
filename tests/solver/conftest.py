"""Shared fixtures of the solver tests: the default models, a known pose and synthetic data."""

import numpy as np
import pytest

from metaball_mocap.solver import body, synthetic
from metaball_mocap.solver.state import StateLayout

# A known, non-trivial pose (radians): arms lowered and bent, legs flexed, trunk turned.
KNOWN_POSE = {
    "pelvis.rz": 0.3, "spine1.rx": 0.1, "head.rz": 0.3,
    "l_shoulder.ry": 1.0, "l_shoulder.rz": -0.4, "l_shoulder.rx": 0.3, "l_elbow.rz": -0.9, "l_wrist.rz": -0.3,
    "r_shoulder.ry": -0.9, "r_shoulder.rz": 0.3, "r_shoulder.rx": -0.2, "r_elbow.rz": 0.7, "r_wrist.ry": 0.2,
    "l_hip.rx": -0.4, "l_knee.rx": 0.6, "l_ankle.rx": 0.2, "r_hip.rx": 0.15, "r_knee.rx": 0.3,
}


@pytest.fixture(scope="session")
def tracking_model():
    return body.default_body("tracking")


@pytest.fixture(scope="session")
def shape_model():
    return body.default_body("shape")


def known_state(model):
    layout = StateLayout(model)
    x = layout.default_state()
    for name, value in KNOWN_POSE.items():
        x[layout.index(name)] = value
    return x


@pytest.fixture(scope="session")
def known(tracking_model):
    return known_state(tracking_model)


@pytest.fixture(scope="session")
def recovery_data(tracking_model, known):
    """4,000 observations: 3,200 skin points with 5 mm noise + 800 outliers (20 %)."""
    rng = np.random.default_rng(1)
    skin = synthetic.surface_points(tracking_model, known, 3200, rng, noise=0.005)
    junk = synthetic.outliers(800, rng, known[:3])
    return np.vstack([skin, junk])


def perturb(model, x, rng, degrees, metres):
    """Every joint angle by up to +-degrees, the root position by up to +-metres, within limits."""
    layout = StateLayout(model)
    y = x.copy()
    y[3:model.n_dof] += np.deg2rad(rng.uniform(-degrees, degrees, model.n_dof - 3))
    y[:3] += rng.uniform(-metres, metres, 3)
    return np.clip(y, layout.lower, layout.upper)


@pytest.fixture(scope="session")
def perturbed():
    """The `perturb` helper, as a fixture (tests cannot import conftest)."""
    return perturb


def cost_gradient_error(problem, x, g, h=1e-6):
    """Largest |central difference of problem's cost - g| over its free parameters, relative
    to max |g|, with the segmentation (and violating parts) of x held."""
    worst = 0.0
    for c, i in enumerate(problem.free):
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        problem.evaluate(x)
        fd = (problem.evaluate(xp, want=False, segment=False).cost
              - problem.evaluate(xm, want=False, segment=False).cost) / (2 * h)
        worst = max(worst, abs(fd - g[c]) / max(np.abs(g).max(), 1e-12))
    return worst


@pytest.fixture(scope="session")
def gradient_error():
    """The `cost_gradient_error` helper, as a fixture."""
    return cost_gradient_error


def limb_motion_sequence(n_frames, seed=0):
    """A person with skeleton lengths 4-6 % off the default detailed body and n_frames of arm
    and leg motion: (model, layout, person state, true states, the rng that drew them, to
    draw the observations on)."""
    model = body.default_body("shape")
    layout = StateLayout(model)
    rng = np.random.default_rng(seed)
    sk = layout.slices["skeleton"]
    person = layout.default_state()
    person[sk] *= 1 + rng.choice([-1, 1], sk.stop - sk.start) * rng.uniform(0.04, 0.06, sk.stop - sk.start)
    truth = []
    for f in range(n_frames):
        x, t = person.copy(), 0.9 * f
        for side, phase, sign in (("l", 0.0, -1), ("r", np.pi, 1)):
            x[layout.index(f"{side}_hip.rx")] = 0.5 * np.sin(t + phase)
            x[layout.index(f"{side}_knee.rx")] = 0.6 * (1 - np.cos(t + phase))
            x[layout.index(f"{side}_shoulder.rx")] = 0.6 * np.sin(1.3 * t + phase)
            x[layout.index(f"{side}_elbow.rz")] = sign * 0.8 * (1 + np.sin(1.1 * t))
        truth.append(np.clip(x, layout.lower, layout.upper))
    return model, layout, person, truth, rng


@pytest.fixture(scope="session")
def limb_sequence():
    """The `limb_motion_sequence` helper, as a fixture."""
    return limb_motion_sequence
