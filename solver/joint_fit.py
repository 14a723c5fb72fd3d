"""Fit the body model's pose (and optionally its skeleton scale) to 3-D named-joint positions.

Used to retarget motion-capture skeletons (synth/motions.py) and to initialise tracking from
clicked or triangulated 3-D joints (§3.1: "the user supplies the approximate 2-D/3-D
locations of a few key joints ... used to compute a rough skeleton scale and pose").

`fit_pose_to_joints(model, state, targets, free="pose")` minimises

    sum_j w_j |X_j(x) - T_j|^2  +  prior^2 |x_free - x0_free|^2       (x0 = the start state)

over the free entries of the state vector, within the model's joint limits, with
scipy.optimize.least_squares (trust-region reflective) and the exact Jacobian of the
model's own forward kinematics (solver.kinematics): a revolute DoF k moves a named joint X
below it by w_k x (X - p_k), a translation DoF by w_k, a skeleton parameter by the world
direction of its translation.  The weak prior keeps the DoFs the targets do not determine
(wrist twist, head turn, ... or a whole limb when its joints are missing) at their start
values.

`targets` is either a dict {named joint: xyz} (any subset of `model.named_joint_names`;
None or NaN values are ignored), or an array [n_named, 3] in `model.named_joint_names`
order (NaN rows ignored), or a pair (array, mask).

`free`: "pose" (root + joints), "root", "pose+scale" (pose and one global scale factor of
all skeleton parameters: the rough skeleton scale of §3.1), "pose+skeleton" (pose and every
skeleton parameter), or anything `StateLayout.select` accepts.
"""

import contextlib
import ctypes

import numpy as np
from scipy.optimize import least_squares

from ..errors import SolverError
from .kinematics import frames, named_joint_positions
from .problem import _layout, _per_model
from .state import StateLayout

ROTATION = 0

# named joints whose positions depend on the root (and nearby torso DoFs) only: used for
# the closed-form initial alignment (Kabsch) of the root
_TORSO = ("pelvis", "l_hip", "r_hip", "spine", "neck", "l_shoulder", "r_shoulder")


_BLAS = None


def _blas_thread_controls():
    """(get, set) pairs of the OpenBLAS libraries loaded in this process (Linux; else none)."""
    global _BLAS
    if _BLAS is None:
        _BLAS = []
        try:
            with open("/proc/self/maps") as f:
                paths = {line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line}
        except OSError:
            paths = set()
        for path in sorted(paths):
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            for get, set_ in (("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
                              ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
                              ("openblas_get_num_threads", "openblas_set_num_threads")):
                if hasattr(lib, get) and hasattr(lib, set_):
                    g, s = getattr(lib, get), getattr(lib, set_)
                    g.restype, s.argtypes = ctypes.c_int, [ctypes.c_int]
                    _BLAS.append((g, s))
                    break
    return _BLAS


@contextlib.contextmanager
def single_blas_thread():
    """Run small dense linear algebra on one BLAS thread: scipy's SVD of a 100 x 50 matrix
    is ~50x slower with OpenBLAS threads spinning on a busy machine."""
    controls = _blas_thread_controls()
    saved = [g() for g, _s in controls]
    for _g, s in controls:
        s(1)
    try:
        yield
    finally:
        for (_g, s), n in zip(controls, saved, strict=True):
            s(n)


def targets_array(model, targets):
    """(T [n_named, 3], mask [n_named]) from a dict, an array or an (array, mask) pair."""
    names = list(model.named_joint_names)
    n = len(names)
    if isinstance(targets, dict):
        T = np.full((n, 3), np.nan)
        for name, value in targets.items():
            if name not in names:
                raise SolverError(f"unknown named joint {name!r}; known: {', '.join(names)}")
            if value is not None:
                T[names.index(name)] = np.asarray(value, float).reshape(3)
        mask = np.all(np.isfinite(T), axis=1)
    else:
        if isinstance(targets, tuple) and len(targets) == 2:
            T, mask = np.asarray(targets[0], float), np.asarray(targets[1], bool)
        else:
            T = np.asarray(targets, float)
            mask = np.ones(len(T), bool)
        if T.shape != (n, 3) or mask.shape != (n,):
            raise SolverError(f"targets must be [{n}, 3] (+ mask [{n}]) in model.named_joint_names order")
        mask = mask & np.all(np.isfinite(T), axis=1)
    return T, mask


def _ancestors(model):
    """anc[k, m] = DoF m is DoF k or one of its ancestors."""
    parent = model.arrays.dof_parent
    n = len(parent)
    anc = np.zeros((n, n), bool)
    for k in range(n):
        if parent[k] >= 0:
            anc[k] = anc[parent[k]]
        anc[k, k] = True
    return anc


def named_joint_jacobian(model, x, layout=None, fr=None, anc=None):
    """Positions X [n_named, 3] and d X / d x [n_named, 3, state size] (exact)."""
    layout = layout or StateLayout(model)
    fr = fr or frames(model, x, layout)
    anc = _ancestors(model) if anc is None else anc
    a = model.arrays
    X = named_joint_positions(model, x, layout, fr)
    n_named, n_dof = len(X), model.n_dof
    J = np.zeros((n_named, 3, layout.size))
    bones = a.named_bone
    A = anc[bones]                                   # [n_named, n_dof]
    rot = a.dof_kind == ROTATION
    # revolute: w_k x (X - p_k); translation: w_k
    lever = X[:, None, :] - fr.p[None, :, :]         # [n_named, n_dof, 3]
    dX = np.where(rot[None, :, None], np.cross(fr.w[None, :, :], lever), fr.w[None, :, :])
    J[:, :, :n_dof] = np.transpose(dX * A[:, :, None], (0, 2, 1))
    # skeleton parameters: DoF translations below them, and the named joints' own offsets
    sk0 = layout.slices["skeleton"].start
    for k in np.flatnonzero(a.dof_skel >= 0):
        J[:, :, sk0 + a.dof_skel[k]] += A[:, k, None] * fr.tdir[k][None, :]
    for i in np.flatnonzero(a.named_skel >= 0):
        J[i, :, sk0 + a.named_skel[i]] += fr.R[bones[i]] @ a.named_c1[i]
    return X, J


def root_angles(R):
    """Root rotation angles (rz, rx, ry) with R = Rz(rz) Rx(rx) Ry(ry) (the root's DoF order)."""
    rx = np.arcsin(np.clip(R[2, 1], -1.0, 1.0))
    rz = np.arctan2(-R[0, 1], R[1, 1])
    ry = np.arctan2(-R[2, 0], R[2, 2])
    return np.array([rz, rx, ry])


def _root_rotation(angles):
    rz, rx, ry = angles
    cz, sz, cx, sx, cy, sy = np.cos(rz), np.sin(rz), np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry)
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return Rz @ Rx @ Ry


def align_root(model, state, T, mask, layout=None):
    """Closed-form root pose: rotate/translate the model (its current joint angles) so its
    torso joints match the targets best (Kabsch); needs >= 3 non-collinear torso targets.
    Returns the new state (unchanged if the alignment is not determined)."""
    layout = layout or StateLayout(model)
    names = list(model.named_joint_names)
    idx = [names.index(n) for n in _TORSO if n in names and mask[names.index(n)]]
    if len(idx) < 3:
        return state
    x = state.copy()
    X = named_joint_positions(model, x, layout)[idx]
    Y = T[idx]
    cx, cy = X.mean(0), Y.mean(0)
    H = (X - cx).T @ (Y - cy)
    s = np.linalg.svd(H, compute_uv=False)
    if s[1] < 1e-6 * max(s[0], 1e-12):
        return state
    U, _s, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    Q = Vt.T @ D @ U.T                              # Y ~ Q (X - cx) + cy
    R0 = _root_rotation(x[3:6])
    p0 = x[0:3]
    x[3:6] = root_angles(Q @ R0)
    x[0:3] = Q @ (p0 - cx) + cy
    lo, hi = layout.lower[:6], layout.upper[:6]
    if np.any(x[:6] < lo) or np.any(x[:6] > hi):
        return state
    return x


# Between adults of one stature, segment lengths and widths differ by about 5 % (one SD;
# the coefficients of variation of segment-to-stature ratios in anthropometric surveys are
# 3-6 %): the spread of a body's proportions around the model's, at one global scale.
PROPORTION_SD = 0.05
# the least target noise (m per axis) `fit_pose_and_proportions` assumes
NOISE_FLOOR = 0.002


def rigid_pairs(model, poses=8):
    """[(i, j, k, c)]: named joints i < j whose distance is c * (skeleton parameter k) in
    every pose (the two ends of a limb segment, the hips; not the shoulders, whose distance
    the clavicles change), found on `poses` random poses within the joint limits; kept per
    model."""
    return _per_model(model, "_rigid_pairs_cache", poses, lambda: _rigid_pairs(model, poses))


def _rigid_pairs(model, poses):
    layout = _layout(model)
    sk = layout.slices["skeleton"]
    x0 = layout.default_state()
    rng = np.random.default_rng(0)
    j = np.arange(6, layout.n_pose)
    X = []
    for _ in range(poses):
        x = x0.copy()
        x[j] = rng.uniform(np.maximum(layout.lower[j], -np.pi), np.minimum(layout.upper[j], np.pi))
        X.append(named_joint_positions(model, x, layout))
    X = np.array(X)
    D = np.linalg.norm(X[:, :, None] - X[:, None, :], axis=3)
    d0 = D[0]
    rigid = D.std(axis=0) <= 1e-9 * np.maximum(d0, 1e-3)
    moved = []
    for k in range(sk.stop - sk.start):
        x = x0.copy()
        x[sk.start + k] *= 1.01
        J = named_joint_positions(model, x, layout)
        moved.append(np.linalg.norm(J[:, None] - J[None], axis=2))
    pairs = []
    n = d0.shape[0]
    for a in range(n):
        for b in range(a + 1, n):
            if not rigid[a, b] or d0[a, b] < 1e-6:
                continue
            ks = [k for k in range(len(moved)) if abs(moved[k][a, b] - d0[a, b]) > 1e-9]
            # one parameter, in proportion: a closed-form measurement of it
            if len(ks) == 1 and abs(moved[ks[0]][a, b] - 1.01 * d0[a, b]) <= 1e-9:
                k = ks[0]
                pairs.append((a, b, k, d0[a, b] / x0[sk.start + k]))
    return pairs


def fit_pose_and_proportions(model, state, targets):
    """§3.1's rough skeleton from 3-D joints: pose and one global scale ("pose+scale"), then
    each skeleton parameter that the distance between two given joints measures (a limb
    segment, the hip width: rigid_pairs) as a MAP estimate -- its measured distances, each
    with the noise sqrt(2) sigma (sigma per axis: the scale fit's residual, at least
    NOISE_FLOOR), against the scaled value with the proportions' spread PROPORTION_SD -- and
    the pose again at that skeleton.  Parameters no pair measures (the spine's split, the
    shoulder width) keep the global scale.  Returns (state, residual rms in metres)."""
    x, rms = fit_pose_to_joints(model, state, targets, free="pose+scale", init_root=True)
    T, mask = targets_array(model, targets)
    sigma_d2 = 2.0 * max(rms / np.sqrt(3.0), NOISE_FLOOR) ** 2
    layout = _layout(model)
    sk = layout.slices["skeleton"]
    info = {}  # skeleton parameter -> (sum c m / var, sum c^2 / var)
    for a, b, k, c in rigid_pairs(model):
        if mask[a] and mask[b]:
            m = float(np.linalg.norm(T[a] - T[b]))
            num, den = info.get(k, (0.0, 0.0))
            info[k] = (num + c * m / sigma_d2, den + c * c / sigma_d2)
    if not info:
        return x, rms
    x = x.copy()
    for k, (num, den) in info.items():
        scaled = x[sk.start + k]
        w = 1.0 / (PROPORTION_SD * scaled) ** 2
        x[sk.start + k] = (num + w * scaled) / (den + w)
    x = np.clip(x, layout.lower, layout.upper)
    return fit_pose_to_joints(model, x, targets, free="pose", init_root=False)


def fit_pose_to_joints(model, state, targets, free="pose", weights=None, prior=1e-3, loss="linear",
                       f_scale=0.05, init_root="auto", max_nfev=200, tol=1e-10, return_info=False):
    """Fit the state's free entries so the model's named joints reach `targets`.

    `state`: the start (full state vector; e.g. the previous frame's result).  `weights`:
    per named joint (dict or array in `model.named_joint_names` order, default 1).  `prior`:
    weight of |x - x0| per free entry (metres per radian / per metre).  `loss`, `f_scale`:
    scipy's robust losses ("soft_l1", "huber", ...) for outlying targets (f_scale in metres).
    `init_root`: align the root in closed form first (True; "auto" = when the start is more
    than 0.1 m rms off).  Returns (state, residual_rms in metres over the used targets); with
    `return_info`, also scipy's result.
    """
    layout = StateLayout(model)
    x0 = layout.check(np.array(state, float, copy=True))
    T, mask = targets_array(model, targets)
    if not mask.any():
        raise SolverError("fit_pose_to_joints: no target joint given")
    names = list(model.named_joint_names)
    w = np.ones(len(names))
    if weights is not None:
        if isinstance(weights, dict):
            for k, v in weights.items():
                w[names.index(k)] = float(v)
        else:
            w = np.asarray(weights, float).reshape(len(names))
    used = np.flatnonzero(mask & (w > 0))
    sw = np.sqrt(w[used])[:, None]

    scale_mode = False
    if isinstance(free, str) and free in ("pose+scale", "pose+skeleton"):
        idx = layout.select("pose")
        if free == "pose+skeleton":
            idx = np.concatenate([idx, layout.select("skeleton")])
        else:
            scale_mode = True
    else:
        idx = layout.select(free)
    sk = layout.slices["skeleton"]
    skel0 = x0[sk].copy()

    def rms_of(x):
        X = named_joint_positions(model, x, layout)
        return float(np.sqrt(np.mean(np.sum((X[used] - T[used]) ** 2, axis=1))))

    pose_only = np.all(idx < layout.n_pose)
    if init_root is True or (init_root == "auto" and pose_only | scale_mode and rms_of(x0) > 0.1
                             and np.isin(np.arange(6), idx).all()):
        x0 = align_root(model, x0, T, mask, layout)

    lo, hi = layout.lower[idx].copy(), layout.upper[idx].copy()
    if scale_mode:
        # one factor c on all skeleton parameters: s = c * s0
        s_lo = np.max(layout.lower[sk] / skel0)
        s_hi = np.min(layout.upper[sk] / skel0)
        lo, hi = np.append(lo, s_lo), np.append(hi, s_hi)
    p0 = x0[idx]
    if scale_mode:
        p0 = np.append(p0, 1.0)
    margin = 1e-9 * np.maximum(1.0, np.abs(hi - lo))
    finite = np.isfinite(lo) & np.isfinite(hi)
    lo_in = np.where(finite, lo + margin, lo)
    hi_in = np.where(finite, hi - margin, hi)
    p_start = np.clip(p0, lo_in, hi_in)
    anc = _ancestors(model)

    def expand(p):
        x = x0.copy()
        x[idx] = p[:len(idx)]
        if scale_mode:
            x[sk] = skel0 * p[-1]
        return x

    def fun(p):
        x = expand(p)
        X = named_joint_positions(model, x, layout)
        r = ((X[used] - T[used]) * sw).ravel()
        return np.concatenate([r, prior * (p - p0)])

    def jac(p):
        x = expand(p)
        _X, J = named_joint_jacobian(model, x, layout, anc=anc)
        Ju = (J[used] * sw[:, :, None]).reshape(-1, layout.size)
        Jp = Ju[:, idx]
        if scale_mode:
            Jp = np.column_stack([Jp, Ju[:, sk] @ skel0])
        return np.vstack([Jp, prior * np.eye(len(p))])

    with single_blas_thread():
        res = least_squares(fun, p_start, jac=jac, bounds=(lo, hi), method="trf", loss=loss, f_scale=f_scale,
                            x_scale="jac", max_nfev=max_nfev, ftol=tol, xtol=tol, gtol=tol)
    x = np.clip(expand(res.x), layout.lower, layout.upper)
    out = (x, rms_of(x))
    return out + (res,) if return_info else out
