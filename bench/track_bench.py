"""`./mocap bench track`: sequence tracking and the global fit on model-made sequences.

- tracking frames/s, solver only: the simple (54-primitive) model, ~4,000 stereo points per
  frame from the model's own skin (5 mm noise, 10 % outliers), a walk at 25 frames/s,
  prediction on (both starts solved, on two threads: solver/parallel.py), and the same on
  one thread (target >= 100 frames/s), with the tracked named joints' error against the
  walk's (mpjpe_mm);
- fitting 100 frames with the detailed model (target <= 30 s; the pipeline's iteration
  count), timed without tracemalloc
  (which traces every numpy allocation and slowed this fit ~2.5x), with its CPU time
  (time.process_time) and the load average next to the wall time: the machine is shared;
- fitting 1,000 frames, with the peak memory of 100 and 1,000 frames (tracemalloc) to show
  that the block-arrow Schur elimination grows linearly.
"""

import os
import time
import tracemalloc

import numpy as np

from ..solver import body, fit, parallel, synthetic, track
from ..solver.problem import make_observations
from ..solver.state import StateLayout

FPS = 25.0


def walk(model, n):
    layout = StateLayout(model)
    x0 = layout.default_state()
    states = []
    for f in range(n):
        t, w = f / FPS, 2 * np.pi
        x = x0.copy()
        x[layout.index("pelvis.ty")] -= 1.0 * t
        for side, phase, sign in (("l", 0.0, -1), ("r", np.pi, 1)):
            x[layout.index(f"{side}_hip.rx")] = 0.45 * np.sin(w * t + phase)
            x[layout.index(f"{side}_knee.rx")] = 0.35 * (1 - np.cos(w * t + phase))
            x[layout.index(f"{side}_shoulder.rx")] = -0.4 * np.sin(w * t + phase)
            x[layout.index(f"{side}_elbow.rz")] = sign * 0.3 * (1 + np.sin(w * t))
        states.append(np.clip(x, layout.lower, layout.upper))
    return states


def observations(model, states, rng, n_points):
    out = []
    for x in states:
        cams = [x[:3] + np.array([dx, -3.5, 0.2]) for dx in (-0.4, 0.4)]
        P = [
            synthetic.surface_points(model, x, int(0.45 * n_points), rng, noise=0.005, camera=c) for c in cams
        ]
        P.append(synthetic.outliers(n_points // 10, rng, x[:3]))
        out.append(make_observations(points=np.concatenate(P)))
    return out


def tracking(n_frames, n_points, threads=None):
    """threads: parallel.set_threads for the run (None: the default, every core)."""
    model = body.default_body("tracking")
    rng = np.random.default_rng(0)
    truth = walk(model, n_frames)
    obs = observations(model, truth, rng, n_points)
    parallel.set_threads(threads)
    try:
        track.track(model, list(enumerate(obs[:2])), truth[0])  # JIT and caches warm
        t = time.perf_counter()
        results = track.track(model, list(enumerate(obs)), truth[0])
        seconds = time.perf_counter() - t
    finally:
        parallel.set_threads(None)
    return {
        "frames": n_frames,
        "points_per_frame": n_points,
        "threads": parallel.threads() if threads is None else threads,
        "frames_per_s": n_frames / seconds,
        "ms_per_frame_median": 1000 * float(np.median([r.seconds for r in results])),
        "lost": sum(r.status == track.LOST for r in results),
        # what the speed buys: the tracked named joints against the walk's own (a faster
        # schedule must not trade this away; 1.6 mm with session 23's code)
        "mpjpe_mm": 1000 * _mpjpe(model, [r.state for r in results], truth),
    }


def fitting(n_frames, n_points, iterations, trace=True):
    model = body.default_body("shape")
    layout = StateLayout(model)
    rng = np.random.default_rng(1)
    truth = walk(model, n_frames)
    obs = observations(model, truth, rng, n_points)
    start = [
        np.clip(
            x + np.concatenate([rng.normal(0, 0.01, layout.n_pose), np.zeros(layout.size - layout.n_pose)]),
            layout.lower,
            layout.upper,
        )
        for x in truth
    ]
    if trace:
        tracemalloc.start()
    t, cpu = time.perf_counter(), time.process_time()
    result = fit.fit_sequence(
        model, obs, start, fit.FitOptions(max_iterations=iterations, velocity=0.5, acceleration=0.5)
    )
    seconds, cpu = time.perf_counter() - t, time.process_time() - cpu
    out = {
        "frames": n_frames,
        "points_per_frame": n_points,
        "iterations": result.iterations,
        "seconds": seconds,
        "cpu_seconds": cpu,
        "load_average": os.getloadavg()[0],
        "seconds_per_iteration": seconds / max(result.iterations, 1),
        "cost_reduction": 1 - result.cost / result.initial_cost,
        "mpjpe_start_mm": 1000 * _mpjpe(model, start, truth),
        "mpjpe_fitted_mm": 1000 * _mpjpe(model, result.states, truth),
    }
    if trace:
        out["peak_memory_mb"] = tracemalloc.get_traced_memory()[1] / 1e6
        tracemalloc.stop()
    return out


def _mpjpe(model, states, truth):
    from ..solver.kinematics import named_joint_positions

    errors = [np.linalg.norm(named_joint_positions(model, s) - named_joint_positions(model, x), axis=1).mean()
              for s, x in zip(states, truth, strict=True)]
    return float(np.mean(errors))


def run(quick=False):
    out = {"tracking": tracking(20 if quick else 100, 4000)}
    out["tracking_frames_per_s"] = out["tracking"]["frames_per_s"]
    out["tracking_one_thread"] = tracking(20 if quick else 100, 4000, threads=1)
    fitting(3, 300, 1, trace=False)  # JIT and caches warm
    from ..pipeline import Options

    # the fit's own iteration count (./mocap track's, pipeline.Options.fit_iterations)
    iterations = 3 if quick else Options().fit_iterations
    out["fit_100"] = fitting(10 if quick else 100, 1500, iterations, trace=False)
    out["fit_100_frames_s"] = out["fit_100"]["seconds"]
    big = fitting(40 if quick else 1000, 500, 2)
    small = fitting(4 if quick else 100, 500, 2)
    out["fit_memory"] = {
        "small": small,
        "large": big,
        "memory_per_frame_mb": [
            small["peak_memory_mb"] / small["frames"],
            big["peak_memory_mb"] / big["frames"],
        ],
    }
    return out
