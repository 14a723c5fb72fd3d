"""`./mocap bench solver`: speed and accuracy of the body-model LM solver (solver/).

Reports (see solver/README.md, "Benchmark"):
  track_ms_per_frame    median over frames of one tracking step of the 54-primitive model
                        against 4,000 points (3,200 skin + 800 outliers) from a 5-degree /
                        3 cm perturbed start: segmentation + weights + LM to convergence
                        (problem.tracking_options: one coarse stage + Eq. 15), JIT excluded,
                        one core
  scipy_ms_per_frame    the same frames with the Eq. 15 residuals written in numpy, solved by
                        scipy.optimize.least_squares(method="trf") with its own 2-point
                        Jacobian (segmentation and §3.7 weights fixed at the start, Cauchy loss),
                        same start and tolerances
  speedup_vs_scipy      scipy_ms_per_frame / track_ms_per_frame
  jacobian_max_rel_err  analytic vs central finite differences, every parameter class
  jit_compile_s         first solve in a fresh process with an empty numba cache
  iteration_ms          one LM iteration (segmentation + residuals + J^T P J + step) for
                        1k..64k points, 54 and ~230 primitives
quick=True: 3 frames of 1,000 points, 1 scipy frame stopped after 8 evaluations (so its
time and the speedup are lower bounds), iterations for 1k and 4k points only.
"""

import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from ..solver import body, lm, synthetic
from ..solver.kinematics import frames, named_joint_positions
from ..solver.problem import Options, Problem, make_observations, tracking_options
from ..solver.residuals import SQRT_D_T
from ..solver.state import StateLayout

POSE = {"pelvis.rz": 0.3, "spine1.rx": 0.1, "head.rz": 0.3, "l_shoulder.ry": 1.0, "l_shoulder.rz": -0.4,
        "l_elbow.rz": -0.9, "r_shoulder.ry": -0.9, "r_elbow.rz": 0.7, "l_hip.rx": -0.4, "l_knee.rx": 0.6,
        "r_hip.rx": 0.15, "r_knee.rx": 0.3}


def _frame(model, layout, rng, n_points=4000):
    """A random pose near POSE, its observations (80 % skin with 5 mm noise, 20 % outliers)
    and a 5-degree / 3 cm perturbed start."""
    x = layout.default_state()
    for k, v in POSE.items():
        x[layout.index(k)] = v
    x[3:model.n_dof] += np.deg2rad(rng.uniform(-10, 10, model.n_dof - 3))
    x = np.clip(x, layout.lower, layout.upper)
    n_skin = int(0.8 * n_points)
    pts = np.vstack([synthetic.surface_points(model, x, n_skin, rng, noise=0.005),
                     synthetic.outliers(n_points - n_skin, rng, x[:3])])
    x0 = x.copy()
    x0[3:model.n_dof] += np.deg2rad(rng.uniform(-5, 5, model.n_dof - 3))
    x0[:3] += rng.uniform(-0.03, 0.03, 3)
    return x, make_observations(pts), np.clip(x0, layout.lower, layout.upper)


def _scipy_track(model, layout, obs, x0, options, max_nfev=None):
    """The same tracking problem in numpy + scipy least_squares (trf, 2-point Jacobian)."""
    from scipy.optimize import least_squares

    problem = Problem(model, obs, "pose", options)
    problem.start(x0)
    ev = problem.evaluate(x0)
    keep = ev.point_part >= 0
    X, part = obs.points[keep], ev.point_part[keep]
    a = model.arrays
    prims = [np.flatnonzero(a.prim_part == bp) for bp in range(model.n_parts)]
    width = max(len(p) for p in prims)
    table = np.array([np.pad(p, (0, width - len(p)), constant_values=-1) for p in prims])
    idx = table[part]  # [n, width]
    mask = idx >= 0
    idx = np.where(mask, idx, 0)
    counts = np.bincount(part, minlength=model.n_parts).astype(float)
    P = np.where(counts > 0, counts.sum() / (max(1, (counts > 0).sum()) * np.maximum(counts, 1)), 0.0)
    sw = np.sqrt(P[part])
    c = float(np.median(problem.part_scale[part]))
    free = layout.select("pose")

    def residuals(xf):
        x = x0.copy()
        x[free] = xf
        fr = frames(model, x, layout)
        d = X[:, None, :] - fr.prim_c[idx]  # Eq. 6 in numpy
        y = np.einsum("npji,npj->npi", fr.prim_R[idx], d) / fr.prim_l[idx]
        f = (np.exp(-2.0 * (y * y).sum(axis=2)) * mask).sum(axis=1)  # Eq. 15
        if options.field_residual == "distance":  # residuals.field_distance
            f_out = np.clip(f, 1e-290, 0.5)  # the branch np.where takes below the skin (no NaN above)
            outside = -2.0 * SQRT_D_T * (np.sqrt(-0.5 * np.log(f_out)) - SQRT_D_T)
            return sw * np.where(f >= 0.5, 0.5 * np.log(2.0 * np.maximum(f, 0.5)), outside)
        return sw * (f - 0.5)

    t = time.perf_counter()
    res = least_squares(residuals, x0[free], method="trf", loss="cauchy", f_scale=c,
                        bounds=(layout.lower[free], layout.upper[free]), ftol=options.ftol, xtol=options.xtol,
                        x_scale="jac", max_nfev=max_nfev)
    ms = 1e3 * (time.perf_counter() - t)
    x = x0.copy()
    x[free] = res.x
    return ms, x


def _jit_compile_seconds():
    code = ("import time, numpy as np; t=time.perf_counter();"
            "from metaball_mocap.solver import body, lm, synthetic;"
            "from metaball_mocap.solver.state import StateLayout;"
            "m=body.default_body('tracking'); L=StateLayout(m); x=L.default_state();"
            "P=synthetic.surface_points(m,x,300,np.random.default_rng(0));"
            "from metaball_mocap.solver.problem import make_observations;"
            "O,U=synthetic.silhouette_rays(m,x,'l_thigh',[0,-3,1],4);"
            "lm.solve(m, make_observations(P,O,U), x);"
            "print(time.perf_counter()-t)")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                             check=False)
    try:
        return round(float(out.stdout.strip().splitlines()[-1]), 2)
    except (ValueError, IndexError):
        return None


def _jacobian_error(model):
    layout = StateLayout(model)
    rng = np.random.default_rng(3)
    x = layout.default_state()
    x[3:model.n_dof] += rng.uniform(-0.3, 0.3, model.n_dof - 3)
    x = np.clip(x, layout.lower, layout.upper)
    fr = frames(model, x, layout)
    k = rng.integers(0, model.n_primitives, 150)
    X = fr.prim_c[k] + rng.normal(0, 0.04, (150, 3))
    O = fr.prim_c[k[:20]] + np.array([0.0, -2.5, 0.3])
    U = fr.prim_c[k[:20]] + rng.normal(0, 0.03, (20, 3)) - O
    problem = Problem(model, make_observations(X, O, U), "all", Options(reject_distance=1.0))
    _r, J, _p = problem.rows(x)
    h, worst = 1e-6, 0.0
    for c, i in enumerate(problem.free):
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        fd = (problem.rows(xp, segment=False)[0] - problem.rows(xm, segment=False)[0]) / (2 * h)
        scale = np.abs(fd).max()
        if scale > 1e-6:
            worst = max(worst, float(np.abs(J[:, c] - fd).max() / scale))
    return worst


def _iteration_ms(model, n_points, reps):
    layout = StateLayout(model)
    rng = np.random.default_rng(5)
    x = layout.default_state()
    for k, v in POSE.items():
        x[layout.index(k)] = v
    pts = synthetic.surface_points(model, x, n_points, rng, noise=0.005)
    problem = Problem(model, make_observations(pts), "pose", Options())
    problem.start(x)
    problem.evaluate(x)  # the first evaluation after start reuses start's pass: not timed
    free = problem.free
    lo, hi = layout.lower[free], layout.upper[free]
    limit = lm.step_limits(layout, problem.options)[free]
    D = np.ones(free.size)
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        ev = problem.evaluate(x)
        lm.update_scaling(D, ev.H, 1e-3)
        lm.damped_step(ev.H, ev.g, D, 1e-3, x[free], lo, hi, limit)
        best = min(best, time.perf_counter() - t)
    return round(1e3 * best, 3)


def run(quick=False):
    tracking = body.default_body("tracking")
    shape = body.default_body("shape")
    layout = StateLayout(tracking)
    options = tracking_options()
    rng = np.random.default_rng(42)
    n_frames = 3 if quick else 30
    n_points = 1000 if quick else 4000
    frames_data = [_frame(tracking, layout, rng, n_points) for _ in range(n_frames)]
    lm.solve(tracking, frames_data[0][1], frames_data[0][2], options=options)  # JIT / cache load
    ours, theirs, ours_err, theirs_err, iters, converged = [], [], [], [], [], 0
    for x, obs, x0 in frames_data:
        t = time.perf_counter()
        res = lm.solve(tracking, obs, x0, options=options)
        ours.append(1e3 * (time.perf_counter() - t))
        iters.append(res.iterations)
        converged += res.converged
        J0 = named_joint_positions(tracking, x)
        ours_err.append(float(np.linalg.norm(named_joint_positions(tracking, res.x) - J0, axis=1).max()))
    for x, obs, x0 in frames_data[:1 if quick else 3]:
        ms, xs = _scipy_track(tracking, layout, obs, x0, options, max_nfev=8 if quick else None)
        theirs.append(ms)
        J0 = named_joint_positions(tracking, x)
        theirs_err.append(float(np.linalg.norm(named_joint_positions(tracking, xs) - J0, axis=1).max()))
    track_ms = float(np.median(ours))
    scipy_ms = float(np.median(theirs))
    sizes = (1000, 4000) if quick else (1000, 4000, 16000, 64000)
    iteration = {f"{name}_{n // 1000}k": _iteration_ms(model, n, 2 if n > 16000 else 4)
                 for name, model in (("prims54", tracking), (f"prims{shape.n_primitives}", shape))
                 for n in sizes}
    return {
        "track_ms_per_frame": round(track_ms, 3),
        "track_frames": n_frames,
        "track_points": n_points,
        "track_iterations_median": float(np.median(iters)),
        "track_converged": converged,
        "track_named_joint_err_mm_median": round(1e3 * float(np.median(ours_err)), 2),
        "scipy_ms_per_frame": round(scipy_ms, 3),
        "scipy_frames": len(theirs),
        "scipy_max_nfev": 8 if quick else None,
        "scipy_named_joint_err_mm_median": round(1e3 * float(np.median(theirs_err)), 2),
        "speedup_vs_scipy": round(scipy_ms / track_ms, 2),
        "jacobian_max_rel_err": _jacobian_error(tracking),
        "jit_compile_s": _jit_compile_seconds(),
        "iteration_ms": iteration,
        "targets": {"track_ms_per_frame": 5.0, "speedup_vs_scipy": 30.0},
    }
