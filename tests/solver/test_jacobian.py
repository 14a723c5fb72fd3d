"""Analytic Jacobians (residuals.py) against central finite differences, per parameter class."""

import numpy as np
import pytest

from metaball_mocap.solver import kinematics
from metaball_mocap.solver.problem import Options, Problem, make_observations
from metaball_mocap.solver.state import StateLayout


def _problem(model, seed, mode=0, rays=True):
    rng = np.random.default_rng(seed)
    layout = StateLayout(model)
    x = layout.default_state()
    x[3:model.n_dof] += rng.uniform(-0.3, 0.3, model.n_dof - 3)
    x[layout.slices["skeleton"]] *= rng.uniform(0.9, 1.1, len(model.skeleton_names))
    x[layout.slices["shape"]] *= rng.uniform(0.8, 1.2, len(model.shape_names))
    x = np.clip(x, layout.lower, layout.upper)
    fr = kinematics.frames(model, x, layout)
    idx = rng.integers(0, model.n_primitives, 400)
    X = fr.prim_c[idx] + rng.normal(0, 0.04, (400, 3))
    k = rng.integers(0, model.n_primitives, 60)
    O = fr.prim_c[k] + np.array([0.0, -2.5, 0.3]) + rng.normal(0, 0.03, (60, 3))
    U = fr.prim_c[k] + rng.normal(0, 0.03, (60, 3)) - O
    obs = make_observations(X, O, U) if rays else make_observations(X)
    problem = Problem(model, obs, free="all", options=Options(reject_distance=1.0))
    problem.mode = mode
    return problem, x


def max_relative_errors(problem, x, h=1e-6):
    """Per parameter class: max over columns of max|J - J_fd| / max|J_fd| (central differences,
    segmentation held fixed; silhouette points X* re-maximised at every perturbed state)."""
    r, J, parts = problem.rows(x)
    Jfd = np.zeros_like(J)
    for c, i in enumerate(problem.free):
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        Jfd[:, c] = (problem.rows(xp, segment=False)[0] - problem.rows(xm, segment=False)[0]) / (2 * h)
    scale = np.abs(Jfd).max(axis=0)
    err = np.abs(J - Jfd).max(axis=0) / np.maximum(scale, 1e-300)
    out = {}
    for name, sl in problem.layout.slices.items():
        cols = np.isin(problem.free, np.arange(sl.start, sl.stop)) & (scale > 1e-6)
        out[name] = (float(err[cols].max()), int(cols.sum()))
    return out, int((parts >= 0).sum())


@pytest.mark.parametrize("level", ["tracking", "shape"])
@pytest.mark.parametrize("mode", [0, 2], ids=["field", "distance"])
def test_jacobian_matches_central_differences(level, mode, tracking_model, shape_model):
    """Eq. 15/16 as f - 1/2 (mode 0) and in their distance form (mode 2, the tracker's)."""
    model = tracking_model if level == "tracking" else shape_model
    problem, x = _problem(model, seed=3, mode=mode)
    errors, used = max_relative_errors(problem, x)
    assert used > 300
    for name, (err, n_cols) in errors.items():
        assert n_cols > 0, f"no column of class {name} is observed"
        assert err <= 1e-5, f"{level}: {name} Jacobian max relative error {err:.2e}"


def test_coarse_stage_pose_jacobian(tracking_model):
    """The coarse metric residual of points (lm.solve's first stages) has exact rows too (its
    ray rows hold X* fixed, an approximation the coarse stages tolerate)."""
    problem, x = _problem(tracking_model, seed=4, mode=1, rays=False)
    errors, _ = max_relative_errors(problem, x)
    for name in problem.layout.slices:
        assert errors[name][0] <= 1e-5, (name, errors[name])


def test_normal_equations_match_the_rows(tracking_model):
    """The per-part accumulation + scatter equals J^T P J / J^T P r built from the dense rows
    (plain least squares; with §3.7 weights P = P_bp per row), split into pose/shared blocks."""
    problem, x = _problem(tracking_model, seed=5)
    for part_weighting in (False, True):
        problem.options = Options(reject_distance=1.0, robust_sigma=0.0, type_normalisation=False,
                                  part_weighting=part_weighting)
        problem.start(x)
        ne = problem.normal_equations(x)
        r, J, parts = problem.rows(x)
        n_pts = problem.obs.points.shape[0]
        w = np.ones(len(r))
        if part_weighting:
            for sl in (slice(0, n_pts), slice(n_pts, len(r))):
                p = parts[sl]
                counts = np.bincount(p[p >= 0], minlength=tracking_model.n_parts)
                used = counts > 0
                P = np.zeros(tracking_model.n_parts)
                P[used] = counts.sum() / (used.sum() * counts[used])
                w[sl] = np.where(p >= 0, P[np.maximum(p, 0)], 0.0)
        H = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        ip = np.flatnonzero(np.isin(problem.free, ne["pose_cols"]))
        is_ = np.flatnonzero(np.isin(problem.free, ne["shared_cols"]))
        np.testing.assert_allclose(ne["H_pp"], H[np.ix_(ip, ip)], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(ne["H_ps"], H[np.ix_(ip, is_)], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(ne["H_ss"], H[np.ix_(is_, is_)], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.concatenate([ne["g_p"], ne["g_s"]]), np.concatenate([g[ip], g[is_]]),
                                   rtol=1e-10, atol=1e-10)
        assert ne["cost"] == pytest.approx(0.5 * float(w @ (r * r)), rel=1e-10)


def test_field_distance_is_the_field_residual_at_the_skin_and_a_distance_outside():
    """residuals.field_distance: zero on the skin with Eq. 15's slope; for a lone primitive,
    outside the skin, the radial distance in units of the radius times the skin gradient."""
    from metaball_mocap.solver.residuals import SQRT_D_T, field_distance

    r, slope = field_distance(0.5)
    assert abs(r) < 1e-15 and slope == pytest.approx(1.0)
    for f in (0.45, 0.55):  # first order: f - 1/2
        assert field_distance(f)[0] == pytest.approx(f - 0.5, abs=3e-3)  # second order: (f - 1/2)^2
    for y in (0.7, 1.0, 2.0, 4.0):  # |y| of a point outside a lone primitive's skin (|y| = s_T)
        f = np.exp(-2.0 * y * y)
        assert field_distance(f)[0] == pytest.approx(-2.0 * SQRT_D_T * (y - SQRT_D_T), rel=1e-12)
    h = 1e-7
    for f in (0.01, 0.3, 0.7, 1.5):  # the slope it returns
        fd = (field_distance(f + h)[0] - field_distance(f - h)[0]) / (2 * h)
        assert field_distance(f)[1] == pytest.approx(fd, rel=1e-6)
    assert field_distance(0.0) == (field_distance(1e-300)[0], 0.0)  # beyond the cutoff: finite, flat
