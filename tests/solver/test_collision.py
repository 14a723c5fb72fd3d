"""Self-penetration rows (collision.py) and the neutral-pose prior (Options.neutral_prior)."""

import numpy as np
import pytest

from metaball_mocap.bench.track_bench import walk
from metaball_mocap.solver import lm, synthetic
from metaball_mocap.solver.collision import Collisions
from metaball_mocap.solver.field import SQRT_D_SKIN
from metaball_mocap.solver.kinematics import frames, named_joint_positions
from metaball_mocap.solver.problem import Options, Problem, make_observations, tracking_options
from metaball_mocap.solver.state import StateLayout

ARM_IN_TORSO = {"l_shoulder.ry": 1.5, "l_shoulder.rz": -1.4, "l_elbow.rz": -1.6}  # forearm through the chest
# the arm lowered, the hand 6.6 cm deep in the (raised) left thigh, clear of the trunk
HAND_IN_THIGH = {"l_shoulder.ry": 1.4, "l_shoulder.rz": -0.8, "l_shoulder.rx": 0.3, "l_elbow.rz": -0.4}
LEFT_ARM = ("l_upper_arm", "l_lower_arm", "l_hand")
LEFT_LEG = ("l_thigh", "l_shin", "l_foot")


def _with(model, x, values):
    layout = StateLayout(model)
    y = x.copy()
    for name, v in values.items():
        y[layout.index(name)] = v
    return np.clip(y, layout.lower, layout.upper)


def _collisions(model, margin=Options.collision_margin):
    layout = StateLayout(model)
    return Collisions(model, frames(model, layout.default_state(), layout), margin), layout


def test_collision_jacobian_matches_finite_differences(tracking_model):
    model = tracking_model
    coll, layout = _collisions(model)
    rng = np.random.default_rng(2)
    x = layout.default_state()
    x[3:model.n_dof] += rng.uniform(-0.2, 0.2, model.n_dof - 3)
    x = _with(model, x, ARM_IN_TORSO)
    free = layout.select("pose")
    r, J = coll.rows(frames(model, x, layout), free)
    assert r.size >= 3 and np.all(r > 0)
    h = 1e-6
    for c, k in enumerate(free):
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        rp, _ = coll.rows(frames(model, xp, layout), free)
        rm, _ = coll.rows(frames(model, xm, layout), free)
        assert rp.size == rm.size == r.size
        np.testing.assert_allclose(J[:, c], (rp - rm) / (2 * h), atol=1e-6 * max(1.0, np.abs(J).max()))
    # the root moves limb and trunk alike: no derivative
    assert np.all(J[:, :6] == 0.0)


def _hinges_by_numpy(coll, fr):
    """The module docstring's r_i = m_i - D(c_i) of every limb primitive of every group, in
    plain numpy (no bound, no skipping): (group, primitive) -> r_i for those with r_i > 0."""
    out = {}
    for q, g in enumerate(coll.groups):
        for i in g.limb:
            Y = np.einsum("jkc,jk->jc", fr.prim_R[g.trunk], fr.prim_c[i] - fr.prim_c[g.trunk])
            f = max(np.exp(-2.0 * ((Y / fr.prim_l[g.trunk]) ** 2).sum(axis=1)).sum(), 1e-300)
            dist = (-g.length * np.log(2.0 * f) / (4.0 * SQRT_D_SKIN) if f >= 0.5
                    else g.length * (np.sqrt(-0.5 * np.log(f)) - SQRT_D_SKIN))
            need = coll.margin * g.margin * SQRT_D_SKIN * fr.prim_l[i].min()
            if dist < need:
                out[(q, int(i))] = need - dist
    return out


def test_hinge_rows_are_those_of_every_limb_primitive(tracking_model):
    """The kernel skips primitives whose centre-distance bound puts them far from the obstacle:
    its rows are still every penetrating primitive's, with the docstring's values, on poses
    from free of contact to limbs through the body."""
    model = tracking_model
    coll, layout = _collisions(model)
    free = layout.select("pose")
    rng = np.random.default_rng(5)
    n_rows = []
    for k in range(40):
        x = layout.default_state()
        x[3:model.n_dof] += rng.uniform(-0.6, 0.6, model.n_dof - 3)
        if k % 2:
            x = _with(model, x, ARM_IN_TORSO)
        x = np.clip(x, layout.lower, layout.upper)
        fr = frames(model, x, layout)
        r, _ = coll.rows(fr, free)
        ref = _hinges_by_numpy(coll, fr)
        assert r.size == len(ref)
        np.testing.assert_allclose(r, [ref[key] for key in sorted(ref)], rtol=1e-9, atol=1e-12)
        n_rows.append(r.size)
    assert min(n_rows) == 0 and max(n_rows) >= 3  # both kinds of pose were met


def test_natural_poses_do_not_collide(tracking_model, known):
    """A walk's swinging arms and the solver tests' known pose are free of penetration."""
    model = tracking_model
    coll, layout = _collisions(model)
    free = layout.select("pose")
    for x in walk(model, 25) + [known, layout.default_state()]:
        r, _ = coll.rows(frames(model, x, layout), free)
        assert r.size == 0


def _hidden_limb(model, known, hidden, start_values, weight, seed):
    """Solve from `known` with `start_values` on a limb whose parts `hidden` no observation
    sees: (deepest hinge at the start, at the solution, named-joint errors to `known`)."""
    layout = StateLayout(model)
    coll, _ = _collisions(model)
    rng = np.random.default_rng(seed)
    parts = [p for p in model.part_names if p not in hidden]
    pts = synthetic.surface_points(model, known, 3000, rng, noise=0.003, parts=parts)
    start = _with(model, known, start_values)
    r0, _ = coll.rows(frames(model, start, layout), layout.select("pose"))
    res = lm.solve(model, make_observations(pts), start, options=tracking_options(lambda_collision=weight))
    r, _ = coll.rows(frames(model, res.x, layout), layout.select("pose"))
    err = np.linalg.norm(named_joint_positions(model, res.x) - named_joint_positions(model, known), axis=1)
    return r0.max(initial=0.0), r.max(initial=0.0), dict(zip(model.named_joint_names, err, strict=True))


@pytest.mark.parametrize("weight", [0.0, 1.0])
def test_a_hidden_arm_is_pushed_out_of_the_torso(tracking_model, known, weight):
    """No observation sees the left arm, which starts through the chest: only the collision
    rows move it out (without them it stays where it started)."""
    depth0, depth, err = _hidden_limb(tracking_model, known, LEFT_ARM, ARM_IN_TORSO, weight, 3)
    if weight == 0.0:
        assert depth > 0.5 * depth0
    else:
        assert depth < 0.005  # m: out of the torso
    # the observed body is where it was
    for name in ("head", "r_elbow", "r_wrist", "l_knee", "r_ankle"):
        assert err[name] < 0.015


@pytest.mark.parametrize("weight", [0.0, 1.0])
def test_a_hidden_hand_is_pushed_out_of_the_thigh(tracking_model, known, weight):
    """No observation sees the left arm, whose hand starts 6.6 cm deep in the left thigh: only
    the forearm-and-hand against thigh rows move it out (without them it stays in, claiming
    the thigh's points).  The demo's far arm, hidden behind the torso, otherwise settled on
    the thighs' and pelvis's points, claimed 27-70 of them a frame (enough to count as
    seen: TrackOptions.min_support) and swung towards the cameras, its wrist 37-47 cm off."""
    depth0, depth, err = _hidden_limb(tracking_model, known, LEFT_ARM, HAND_IN_THIGH, weight, 3)
    assert depth0 > 0.05
    if weight == 0.0:
        assert depth > 0.5 * depth0
    else:
        assert depth < 0.005  # m: out of the thigh, and not into the trunk instead
    for name in ("head", "r_elbow", "r_wrist", "r_knee", "r_ankle"):
        assert err[name] < 0.015
    # the thigh yields a little to a hand that deep (measured: the knee 15.5 mm, the hip
    # joint 32 mm through the pelvis's tilt, which the surface barely sees)
    assert err["l_knee"] < (0.005 if weight == 0.0 else 0.02)


@pytest.mark.parametrize("weight", [0.0, 1.0])
def test_a_hidden_leg_is_pushed_out_of_the_other(tracking_model, known, weight):
    """No observation sees the left leg (the far leg, behind the near one), which starts
    crossed into the right one (knees 5 cm apart): only the leg-against-leg rows move it out.
    Those rows are quiet on the walk's natural poses (test_natural_poses_do_not_collide)."""
    layout = StateLayout(tracking_model)
    crossed = {"l_hip.ry": 0.3, "l_hip.rx": known[layout.index("r_hip.rx")]}
    depth0, depth, err = _hidden_limb(tracking_model, known, LEFT_LEG, crossed, weight, 5)
    assert depth0 > 0.03
    if weight == 0.0:
        assert depth > 0.02  # measured: 6.3 cm deep at the start, still 2.6 cm at the end
    else:
        assert depth < 0.005
    for name in ("head", "l_wrist", "r_wrist", "r_knee", "r_ankle"):
        assert err[name] < 0.015


def test_neutral_prior_straightens_an_unobserved_spine(tracking_model, known):
    """Seen only from below the waist, the spine keeps a start twist unless the neutral
    prior pulls it to 0.  Its price: a real twist between pelvis and chest, seen all round,
    is recovered only in part (the pelvis turns instead; the data barely tell them apart:
    that mode's curvature is ~1e-4 of a typical DoF's)."""
    model = tracking_model
    layout = StateLayout(model)
    rng = np.random.default_rng(4)
    legs = ["pelvis", "l_thigh", "l_shin", "l_foot", "r_thigh", "r_shin", "r_foot"]
    start = _with(model, known, {"spine1.rz": 0.3, "spine2.rz": -0.3})
    k = [layout.index("spine1.rz"), layout.index("spine2.rz")]
    low = make_observations(synthetic.surface_points(model, known, 2000, rng, noise=0.003, parts=legs))
    off = lm.solve(model, low, start, options=tracking_options(neutral_prior=0.0))
    on = lm.solve(model, low, start, options=tracking_options(neutral_prior=0.03))
    # it drifts, unseen: where it ends depends on when the solve stops (ftol 1e-4: -0.39 /
    # +0.14 after 55 iterations; 3e-3: +0.50 / +0.03 after 18), never straight
    assert np.abs(off.x[k]).max() > 0.3
    assert np.abs(on.x[k]).max() < 0.1
    truth = _with(model, known, {"spine1.rz": 0.2, "spine2.rz": 0.2})
    full = make_observations(synthetic.surface_points(model, truth, 3000, rng, noise=0.003))
    names = model.named_joint_names
    for weight, twist, mm in ((0.0, (0.39, 0.41), 5.0), (0.03, (0.0, 0.2), 35.0)):
        res = lm.solve(model, full, known, options=tracking_options(neutral_prior=weight))
        assert twist[0] < res.x[k].sum() < twist[1]
        err = np.linalg.norm(named_joint_positions(model, res.x) - named_joint_positions(model, truth),
                             axis=1)
        assert err.max() < mm / 1000, names[err.argmax()]


def test_priors_and_collisions_are_off_by_default(tracking_model, known, recovery_data):
    problem = Problem(tracking_model, make_observations(recovery_data), "pose", Options())
    problem.start(known)
    assert problem._neutral_weight == problem._collision_weight == 0.0
