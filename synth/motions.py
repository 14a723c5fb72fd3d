"""Per-frame states of the body model for named motions (issue 8).

Every motion is first a trajectory of the 16 named joints, built bone by bone from unit
directions and the *model's own* bone lengths (so a perfect fit exists), then retargeted to
the model by `solver.joint_fit.fit_pose_to_joints` frame by frame (pose only, warm-started
from the previous frame, within the joint limits).  The ground truth is the fitted state:
its joints come from the same forward kinematics the solver uses.

Motions (`MOTIONS`):

* ``walk``: a procedural walk along a line across the cameras' view (mostly in profile,
  so the legs pass each other and one occludes the other), arm swing, pelvis and thorax
  counter-rotation, vertical bob with the lower foot on the floor.
* ``arms``: standing, upper-body arm motion in the spirit of the paper's Fig. 10: both
  shoulders sweeping through elevation and azimuth, elbows bending, torso bending forward
  and sideways.
* ``cmu``: the CMU motion 01_01 (BVH, 120 fps, "playground: forward jumps, turn around";
  mocap.cs.cmu.edu, free for research and commercial use), or ``cmu:PATH.bvh`` for
  another CMU-skeleton BVH; resampled to the sequence frame rate.
* ``fast``: the same CMU motion played 3x faster (large inter-frame motion).
"""

import os
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..progress import call
from ..solver.joint_fit import fit_pose_to_joints
from ..solver.kinematics import named_joint_positions
from ..solver.state import StateLayout
from . import bvh as bvh_io

MOTIONS = ("walk", "arms", "fast", "cmu")
# The real CMU motion 01_01 (B. Hahne's BVH conversion; CMU: free for research and commercial
# use, see data/cmu_01_01.SOURCE.txt), bundled with the generator.
CMU_BVH = os.environ.get("METABALL_MOCAP_CMU_BVH",
                         os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "cmu_01_01.bvh"))
FAST_SPEED = 3.0

# bones of the named-joint tree used to build targets: (parent, child), parents first
EDGES = (("pelvis", "l_hip"), ("pelvis", "r_hip"), ("pelvis", "spine"), ("spine", "neck"),
         ("neck", "head"), ("spine", "l_shoulder"), ("spine", "r_shoulder"),
         ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"), ("r_shoulder", "r_elbow"),
         ("r_elbow", "r_wrist"), ("l_hip", "l_knee"), ("l_knee", "l_ankle"),
         ("r_hip", "r_knee"), ("r_knee", "r_ankle"))

# CMU (Hahne BVH) joints for each named joint; a tuple = the midpoint of those points
# ("Head_end" = the End Site of Head).  The model's "spine" is the thoraco-lumbar joint
# half-way between the hip centre and the neck: CMU's "Spine" sits there (CMU "Spine1" is
# at the shoulders' level and "Neck" coincides with it; "Neck1" is the base of the neck).
CMU_MAP = {
    "pelvis": ("LeftUpLeg", "RightUpLeg"), "spine": "Spine", "neck": "Neck1", "head": ("Head", "Head_end"),
    "l_shoulder": "LeftArm", "l_elbow": "LeftForeArm", "l_wrist": "LeftHand",
    "r_shoulder": "RightArm", "r_elbow": "RightForeArm", "r_wrist": "RightHand",
    "l_hip": "LeftUpLeg", "l_knee": "LeftLeg", "l_ankle": "LeftFoot",
    "r_hip": "RightUpLeg", "r_knee": "RightLeg", "r_ankle": "RightFoot",
}


@dataclass
class Motion:
    """A motion of one body: `states` [F, state size], true named joints `joints` [F, n, 3]."""

    name: str
    fps: float
    frames: list                  # motion frame numbers (the A:B range)
    states: np.ndarray
    joints: np.ndarray
    joint_names: list
    fit_rms: np.ndarray           # retargeting residual per frame (m)
    info: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- helpers


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


_SOLE_CACHE = {}


def sole_height(model, x, step=0.01):
    """Lowest z of the skin at state x (the soles, for standing poses)."""
    from .isosurface import skin_mesh

    key = (id(model), np.asarray(x, float).tobytes(), step)
    if key not in _SOLE_CACHE:
        if len(_SOLE_CACHE) > 16:
            _SOLE_CACHE.clear()
        _SOLE_CACHE[key] = float(skin_mesh(model, x, step)[0][:, 2].min())
    return _SOLE_CACHE[key]


def rest_geometry(model, state):
    """Rest-pose named joints {name: xyz} and bone lengths {(parent, child): m} of a body."""
    layout = StateLayout(model)
    x = state.copy()
    x[:layout.n_pose] = 0.0
    x[:6] = model.default_root
    P = named_joint_positions(model, x, layout)
    P[:, 2] -= sole_height(model, x)            # the floor (z = 0) under the rest-pose soles
    rest = dict(zip(model.named_joint_names, P, strict=True))
    lengths = {e: float(np.linalg.norm(rest[e[1]] - rest[e[0]])) for e in EDGES}
    return rest, lengths


def chain_targets(pelvis, directions, lengths):
    """Named-joint targets from the pelvis position and unit bone directions {edge: [3]}."""
    T = {"pelvis": np.asarray(pelvis, float)}
    for e in EDGES:
        T[e[1]] = T[e[0]] + lengths[e] * _unit(directions[e])
    return T


def retarget(model, state0, targets_per_frame, progress=None, label="retarget"):
    """Fit the pose to each frame's targets (dicts), warm-started; returns (states, joints, rms)."""
    layout = StateLayout(model)
    x = state0.copy()
    states, joints, rms = [], [], []
    n = len(targets_per_frame)
    for i, T in enumerate(targets_per_frame):
        x, r = fit_pose_to_joints(model, x, T, free="pose", prior=1e-3, init_root=(i == 0) or "auto")
        states.append(x.copy())
        joints.append(named_joint_positions(model, x, layout))
        rms.append(r)
        call(progress, (i + 1) / n, f"{label} {i + 1}/{n}")
    return np.array(states), np.array(joints), np.array(rms)


# ----------------------------------------------------------------------------- procedural


def _leg_directions(alpha, kappa, yaw_rot, abduct=0.0):
    """Thigh and shin directions in the body frame from hip flexion alpha (forward +) and
    knee flexion kappa (rad), rotated by `yaw_rot` (body -> world)."""
    thigh = np.array([np.sin(abduct), -np.sin(alpha), -np.cos(alpha)])
    shin = np.array([np.sin(abduct) * 0.5, -np.sin(alpha - kappa), -np.cos(alpha - kappa)])
    return yaw_rot @ thigh, yaw_rot @ shin


def walk_targets(rest, lengths, times, yaw_deg=75.0, speed=None, period=1.2, amplitude_deg=19.0, start=None):
    """Named-joint targets of a procedural walk at `times` (s), facing `yaw_deg` from -Y.

    `speed` (m/s) defaults to the stride the legs make (two steps of 2 L sin(amplitude) per
    `period`), so the stance foot hardly slides."""
    ankle_h = rest["l_ankle"][2]
    leg = lengths[("l_hip", "l_knee")] + lengths[("l_knee", "l_ankle")]
    amp = np.radians(amplitude_deg)
    if speed is None:
        speed = 2 * 2 * leg * np.sin(amp) * 0.95 / period
    out = []
    heading = _rot_z(np.radians(yaw_deg))
    forward = heading @ np.array([0.0, -1.0, 0.0])
    total = speed * (times[-1] - times[0]) if len(times) > 1 else 0.0
    origin = -0.5 * total * forward if start is None else np.asarray(start, float)
    for t in times:
        ph = 2 * np.pi * t / period
        d = {}
        pelvis_yaw = np.radians(6) * np.sin(ph)
        thorax_yaw = -np.radians(5) * np.sin(ph)
        Qp = heading @ _rot_z(pelvis_yaw)
        Qt = heading @ _rot_z(thorax_yaw) @ _rot_x(-np.radians(4))       # slight forward lean
        legs = {}
        for side, phase, sgn in (("l", ph, 1.0), ("r", ph + np.pi, -1.0)):
            alpha = amp * np.sin(phase)
            kappa = np.radians(6) + np.radians(55) * max(0.0, np.cos(phase)) ** 2 * (np.sin(phase) < 0.6)
            kappa = np.radians(6) + np.radians(55) * max(0.0, np.cos(phase + 0.35)) ** 2
            thigh, shin = _leg_directions(alpha, kappa, Qp, abduct=-sgn * np.radians(2))
            d[("pelvis", f"{side}_hip")] = Qp @ _unit(rest[f"{side}_hip"] - rest["pelvis"])
            d[(f"{side}_hip", f"{side}_knee")] = thigh
            d[(f"{side}_knee", f"{side}_ankle")] = shin
            legs[side] = (thigh, shin)
            beta = -np.radians(22) * np.sin(phase)          # arm opposite to the leg
            elbow = np.radians(18) + np.radians(14) * max(0.0, np.sin(-phase))
            lat = sgn * (0.18 + max(0.0, -np.sin(beta)) * 0.5)
            upper = _unit([lat, -np.sin(beta), -np.cos(beta)])
            fore = _unit([lat * 0.6, -np.sin(beta + elbow), -np.cos(beta + elbow)])
            d[(f"{side}_shoulder", f"{side}_elbow")] = Qt @ upper
            d[(f"{side}_elbow", f"{side}_wrist")] = Qt @ fore
            d[("spine", f"{side}_shoulder")] = Qt @ _unit(rest[f"{side}_shoulder"] - rest["spine"])
        d[("pelvis", "spine")] = Qp @ _rot_x(-np.radians(2)) @ np.array([0, 0, 1.0])
        d[("spine", "neck")] = Qt @ np.array([0, 0, 1.0])
        d[("neck", "head")] = heading @ np.array([0, -0.05, 1.0])
        # lowest ankle on the floor
        drop = max(-(lengths[(f"{s}_hip", f"{s}_knee")] * legs[s][0][2]
                     + lengths[(f"{s}_knee", f"{s}_ankle")] * legs[s][1][2]) for s in "lr")
        pelvis = origin + forward * speed * (t - times[0])
        pelvis = np.array([pelvis[0], pelvis[1], ankle_h + drop])
        out.append(chain_targets(pelvis, d, lengths))
    return out


def arms_targets(rest, lengths, times, yaw_deg=-15.0):
    """Standing, both arms sweeping, elbows bending, torso bending (cf. Fig. 10)."""
    heading = _rot_z(np.radians(yaw_deg))
    out = []
    pelvis = np.array([0.0, 0.0, rest["pelvis"][2] - 0.01])
    for t in times:
        d = {}
        bend = np.radians(14) * (1 - np.cos(2 * np.pi * t / 3.2)) / 2
        side = np.radians(10) * np.sin(2 * np.pi * t / 4.1)
        twist = np.radians(12) * np.sin(2 * np.pi * t / 2.9)
        Ql = heading @ _rot_x(-0.5 * bend) @ _rot_y(0.5 * side)
        Qt = Ql @ _rot_z(twist) @ _rot_x(-0.5 * bend) @ _rot_y(0.5 * side)
        for s, sgn, ph in (("l", 1.0, 0.0), ("r", -1.0, 1.9)):
            theta = np.radians(65) + np.radians(55) * np.sin(2 * np.pi * t / 2.3 + ph)   # elevation
            psi = np.radians(35) + np.radians(40) * np.sin(2 * np.pi * t / 3.1 + 0.7 * ph)  # forward
            upper = np.array([sgn * np.sin(theta) * np.cos(psi), -np.sin(theta) * np.sin(psi),
                              -np.cos(theta)])
            kappa = np.radians(20) + np.radians(45) * (1 + np.sin(2 * np.pi * t / 1.7 + ph)) / 2
            g = _unit([0.0, -1.0, 0.6])
            perp = g - (g @ upper) * upper
            if np.linalg.norm(perp) < 1e-6:
                perp = np.array([0.0, -1.0, 0.0])
            perp = _unit(perp)
            fore = np.cos(kappa) * upper + np.sin(kappa) * perp
            d[(f"{s}_shoulder", f"{s}_elbow")] = Qt @ upper
            d[(f"{s}_elbow", f"{s}_wrist")] = Qt @ fore
            d[("spine", f"{s}_shoulder")] = Qt @ _unit(rest[f"{s}_shoulder"] - rest["spine"])
            d[("pelvis", f"{s}_hip")] = heading @ _unit(rest[f"{s}_hip"] - rest["pelvis"])
            d[(f"{s}_hip", f"{s}_knee")] = heading @ _unit([sgn * 0.06, -0.02, -1.0])
            d[(f"{s}_knee", f"{s}_ankle")] = heading @ _unit([sgn * 0.02, 0.04, -1.0])
        d[("pelvis", "spine")] = Ql @ np.array([0, 0, 1.0])
        d[("spine", "neck")] = Qt @ np.array([0, 0, 1.0])
        d[("neck", "head")] = Qt @ _unit([0, -0.1, 1.0])
        out.append(chain_targets(pelvis, d, lengths))
    return out


# ----------------------------------------------------------------------------- CMU


def reference_frames(bvh, check=8):
    """How many leading BVH frames are a reference pose rather than the recording: 1 when
    the first frame's joints are far from the second's (by more than 5 % of the body's size
    and 20 times the median frame-to-frame motion of the next `check` frames), else 0.  The
    cgspeed.com conversion of the CMU database adds a T-pose as every file's first frame."""
    n = min(bvh.n_frames, check + 2)
    if n < 3:
        return 0
    P, _ends = bvh.world_positions(np.arange(n), end_sites=True)
    step = np.linalg.norm(np.diff(P, axis=0), axis=2).max(axis=1)  # largest joint move per frame
    size = np.ptp(P[1], axis=0).max()
    return int(step[0] > 0.05 * size and step[0] > 20.0 * max(np.median(step[1:]), 1e-12))


def cmu_joint_positions(bvh, times):
    """CMU named-joint positions [len(times), 16, 3] (file units, converted to Z up,
    facing -Y) at `times` (s, from the first frame of the recording: a leading reference
    pose is skipped, see reference_frames), linearly interpolated between BVH frames, and
    the names."""
    names = list(CMU_MAP)
    first = reference_frames(bvh)
    f = np.clip(first + np.asarray(times, float) * bvh.fps, first, bvh.n_frames - 1)
    i0 = np.floor(f).astype(int)
    i1 = np.minimum(i0 + 1, bvh.n_frames - 1)
    need = np.unique(np.concatenate([i0, i1]))
    P, ends = bvh.world_positions(need, end_sites=True)
    pos = {}
    for j, n in enumerate(bvh.names):
        pos[n] = P[:, j]
    for n, v in ends.items():
        pos[n + "_end"] = v
    out = np.empty((len(need), len(names), 3))
    for k, name in enumerate(names):
        src = CMU_MAP[name]
        src = (src,) if isinstance(src, str) else src
        for s in src:
            if s not in pos:
                raise InputError(f"BVH has no joint {s!r} (a CMU skeleton is expected)")
        out[:, k] = np.mean([pos[s] for s in src], axis=0)
    # Y up, facing +Z  ->  Z up, facing -Y:  (x, y, z) -> (x, -z, y)
    out = np.stack([out[..., 0], -out[..., 2], out[..., 1]], axis=-1)
    lut = {v: k for k, v in enumerate(need)}
    a = np.array([lut[i] for i in i0])
    b = np.array([lut[i] for i in i1])
    w = (f - i0)[:, None, None]
    return (1 - w) * out[a] + w * out[b], names


_BVH_CACHE = {}


def load_bvh(path):
    """`bvh.load` with a small cache keyed by path and modification time."""
    key = (os.path.abspath(path), os.path.getmtime(path))
    if key not in _BVH_CACHE:
        _BVH_CACHE.clear()
        _BVH_CACHE[key] = bvh_io.load(path)
    return _BVH_CACHE[key]


def cmu_targets(rest, lengths, times, path=CMU_BVH, yaw_deg=60.0):
    """Named-joint targets from a CMU BVH: bone directions of the recording with the model's
    bone lengths; the root trajectory scaled by the leg-length ratio, centred over `times`
    horizontally and put on the floor (lowest ankle at the model's ankle height)."""
    b = load_bvh(path)
    P, names = cmu_joint_positions(b, times)
    idx = {n: i for i, n in enumerate(names)}
    rest_cmu = cmu_joint_positions_rest(b)
    leg_cmu = np.mean([np.linalg.norm(rest_cmu[f"{s}_ankle"] - rest_cmu[f"{s}_knee"])
                       + np.linalg.norm(rest_cmu[f"{s}_knee"] - rest_cmu[f"{s}_hip"]) for s in "lr"])
    leg_model = np.mean([lengths[(f"{s}_hip", f"{s}_knee")] + lengths[(f"{s}_knee", f"{s}_ankle")]
                         for s in "lr"])
    scale = leg_model / leg_cmu
    Q = _rot_z(np.radians(yaw_deg))
    P = P @ Q.T
    pelvis = P[:, idx["pelvis"]] * scale
    centre = pelvis[:, :2].mean(axis=0)
    out = []
    for k in range(len(times)):
        d = {e: P[k, idx[e[1]]] - P[k, idx[e[0]]] for e in EDGES}
        out.append(chain_targets(pelvis[k] - [centre[0], centre[1], 0.0], d, lengths))
    low = min(min(T["l_ankle"][2], T["r_ankle"][2]) for T in out)
    dz = rest["l_ankle"][2] - low
    for T in out:
        for n in T:
            T[n] = T[n] + [0.0, 0.0, dz]
    info = {"bvh": os.path.abspath(path), "bvh_fps": b.fps, "bvh_frames": b.n_frames, "root_scale": scale,
            "yaw_deg": float(yaw_deg)}
    return out, info


def cmu_joint_positions_rest(b):
    """Rest-pose CMU named joints {name: xyz} (file units, Z up)."""
    P = b.rest_positions()
    pos = {n: P[j] for j, n in enumerate(b.names)}
    for n, o in b.end_sites.items():
        pos[n + "_end"] = P[b.index(n)] + o
    out = {}
    for name, src in CMU_MAP.items():
        src = (src,) if isinstance(src, str) else src
        v = np.mean([pos[s] for s in src], axis=0)
        out[name] = np.array([v[0], -v[2], v[1]])
    return out


def walk_behind(model, state0, frames, fps=25.0, through=(0.0, 0.95), yaw_deg=255.0, period=1.0,
                phase_s=0.3, progress=None):
    """A second person (body `state0`) walking the other way along a line behind the subject's
    walk: heading `yaw_deg` from -Y (255 = opposite to `walk`'s 75), a quicker gait (`period`
    s per stride pair, phase shifted by `phase_s`), at the middle frame's time passing the
    point `through` (x, y) on the floor.  Returns a `Motion`."""
    frames = list(frames)
    if not frames:
        raise InputError("no frames to generate")
    times = np.array(frames, float) / fps + phase_s
    rest, lengths = rest_geometry(model, state0)
    heading = _rot_z(np.radians(yaw_deg))
    forward = heading @ np.array([0.0, -1.0, 0.0])
    ankle_leg = lengths[("l_hip", "l_knee")] + lengths[("l_knee", "l_ankle")]
    speed = 2 * 2 * ankle_leg * np.sin(np.radians(19.0)) * 0.95 / period
    t_mid = 0.5 * (times[0] + times[-1])
    start = np.array([through[0], through[1], 0.0]) - forward * speed * (t_mid - times[0])
    targets = walk_targets(rest, lengths, times, yaw_deg=yaw_deg, speed=speed, period=period, start=start)
    states, joints, rms = retarget(model, state0, targets, progress=progress, label="second person")
    info = {"motion": "walk_behind", "yaw_deg": float(yaw_deg), "speed": float(speed),
            "through": list(through), "period": float(period), "max_fit_rms_m": float(rms.max())}
    return Motion(name="walk_behind", fps=float(fps), frames=frames, states=states, joints=joints,
                  joint_names=list(model.named_joint_names), fit_rms=rms, info=info)


# ----------------------------------------------------------------------------- entry point


def parse_motion(spec):
    """'walk' | 'arms' | 'fast' | 'cmu' | 'cmu:PATH.bvh' | 'fast:PATH.bvh' -> (name, bvh path or None)."""
    name, _, path = str(spec).partition(":")
    if name not in MOTIONS:
        raise InputError(f"unknown motion {spec!r}; known: {', '.join(MOTIONS)} "
                         "(cmu:PATH.bvh for a BVH file)")
    if name in ("cmu", "fast"):
        path = path or CMU_BVH
        if not os.path.exists(path):
            raise InputError(f"motion {name}: BVH file not found: {path} (use cmu:PATH.bvh)", path=path)
        return name, path
    if path:
        raise InputError(f"motion {name} takes no file")
    return name, None


def make_motion(spec, model, state0, frames, fps=25.0, progress=None):
    """States of `model` (body parameters of `state0`) for motion `spec` at frame numbers
    `frames` (of the motion at `fps`)."""
    name, path = parse_motion(spec)
    frames = list(frames)
    if not frames:
        raise InputError("no frames to generate")
    if fps <= 0:
        raise InputError("fps must be positive")
    times = np.array(frames, float) / fps
    rest, lengths = rest_geometry(model, state0)
    info = {"motion": name}
    if name == "walk":
        targets = walk_targets(rest, lengths, times)
    elif name == "arms":
        targets = arms_targets(rest, lengths, times)
    else:
        speed = FAST_SPEED if name == "fast" else 1.0
        targets, cinfo = cmu_targets(rest, lengths, times * speed, path=path)
        info.update(cinfo, speed=speed)
    states, joints, rms = retarget(model, state0, targets, progress=progress)
    info["max_fit_rms_m"] = float(rms.max())
    return Motion(name=name, fps=float(fps), frames=frames, states=states, joints=joints,
                  joint_names=list(model.named_joint_names), fit_rms=rms, info=info)
