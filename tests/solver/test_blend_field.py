"""Options.blend_field: Eq. 15/16 residuals of the skin's blended field (Eq. 7), not of the
assigned part's primitives alone, so that points on the true skin have zero residual."""

import numpy as np
import pytest

from metaball_mocap.solver import fit, lm, synthetic
from metaball_mocap.solver.kinematics import named_joint_positions
from metaball_mocap.solver.problem import Options, fitting_options, make_observations
from metaball_mocap.solver.residuals import Terms, pack_terms, part_reaches, rest_field, state_geometry
from metaball_mocap.solver.state import StateLayout

CAMERA = np.array([0.0, -3.5, 1.2])  # in front of the subject (who faces -Y), as the captures' pair


def test_rest_field_is_every_other_part_s_field(tracking_model, known):
    model = tracking_model
    layout = StateLayout(model)
    terms = Terms(model, layout, layout.select("pose"))
    _packed, idx = pack_terms(terms, model.n_parts, model.n_primitives)
    fr, reach, geo, _dofg, sphere = state_geometry(model, known, layout, terms.part_ptr, terms.part_prims)
    part_reach = part_reaches(reach, idx, model.n_parts)
    rng = np.random.default_rng(5)
    X = synthetic.surface_points(model, known, 400, rng, noise=0.05)
    y = np.einsum("pji,npj->npi", fr.prim_R, X[:, None, :] - fr.prim_c[None]) / fr.prim_l[None]
    e = np.exp(-2.0 * np.sum(y * y, axis=2))  # [n, primitives]
    part = model.arrays.prim_part
    for o in range(0, X.shape[0], 7):
        for bp in range(model.n_parts):
            expected = e[o, part != bp].sum()
            got = rest_field(*X[o], bp, geo, idx, model.n_parts, sphere, reach, part_reach)
            assert got == pytest.approx(expected, abs=1e-4)  # skipped primitives: < 6e-6 each


def test_points_on_the_blended_skin_are_fitted_without_bias(tracking_model, known):
    """Seen from one side, the true skin's points pull the paper's per-part residual off the
    true pose by centimetres where parts meet (a part's own skin lies inside the blend);
    with blend_field the true pose is the solution."""
    model = tracking_model
    rng = np.random.default_rng(6)
    X = synthetic.blended_surface_points(model, known, 3000, rng, camera=CAMERA)
    obs = make_observations(points=X)
    truth = named_joint_positions(model, known)
    errors = {}
    for blend in (False, True):
        options = Options(field_residual="distance", blend_field=blend, coarse_iterations=0, restarts=0,
                          max_iterations=60)
        result = lm.solve(model, obs, known, "pose", options)
        assert result.converged
        errors[blend] = 1000 * np.linalg.norm(named_joint_positions(model, result.x) - truth, axis=1)
    assert errors[False].max() > 5.0  # the bias this option removes (mm)
    assert errors[True].max() < 1.0


def test_the_fit_recovers_the_skeleton_from_the_blended_skin(limb_sequence):
    """The global fit (fit.fit_sequence, its default data terms: blend_field) on points of
    the blended skin seen all round, from the true poses with the default skeleton (limbs 4-6 %
    off): every limb within 3 % (the sequences' criterion, README) and the poses within 4 mm;
    the paper's per-part residual leaves the upper arm > 5 % off (each part's own skin lies
    inside the blend where the arm meets the chest)."""
    model, layout, person, truth, rng = limb_sequence(8)
    sk = layout.slices["skeleton"]
    observations, start = [], []
    for x in truth:
        cams = [x[:3] + np.array([dx, dy, 0.2]) for dx in (-1.5, 1.5) for dy in (-3.5, 3.5)]
        P = np.concatenate([synthetic.blended_surface_points(model, x, 900, rng, noise=0.005, camera=c)
                            for c in cams])
        s = x.copy()
        s[sk] = layout.default_state()[sk]
        observations.append(make_observations(points=P))
        start.append(s)

    def limb_errors(state):
        return {n: abs(state[layout.index(f"skeleton.{n}")] / person[layout.index(f"skeleton.{n}")] - 1)
                for n in ("upper_arm_length", "lower_arm_length", "thigh_length", "shin_length")}

    errors = {}
    for blend in (True, False):
        options = fit.FitOptions(max_iterations=40, solver=fitting_options(blend_field=blend))
        result = fit.fit_sequence(model, observations, start, options)
        errors[blend] = limb_errors(result.states[0])
        if blend:
            gaps = [named_joint_positions(model, s) - named_joint_positions(model, x)
                    for s, x in zip(result.states, truth, strict=True)]
            mpjpe = np.mean([np.linalg.norm(g, axis=1).mean() for g in gaps])
            assert mpjpe < 0.004
    assert max(errors[True].values()) < 0.03, errors
    assert errors[False]["upper_arm_length"] > 0.05, errors
