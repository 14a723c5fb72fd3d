"""Accuracy against ground truth: MPJPE, PA-MPJPE, worst frame over the 12 limb joints, and
MPJPE over the joints a camera sees and over the hidden ones."""

import json

import numpy as np

from .errors import InputError

LIMB_JOINTS = (
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "r_shoulder",
    "r_elbow",
    "r_wrist",
    "l_hip",
    "l_knee",
    "l_ankle",
    "r_hip",
    "r_knee",
    "r_ankle",
)


def _load(path):
    """({frame index: [n, 3] joints}, joint names, {frame index: [n] visibility} or {})."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        names = data["joint_names"]
        joints = {int(fr["index"]): np.asarray(fr["joints"], float) for fr in data["frames"]}
        visible = {int(fr["index"]): np.asarray(fr["visible"], float)
                   for fr in data["frames"] if "visible" in fr}
        return joints, names, visible
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"{path}: not a joints3d.json file ({err})", path=str(path)) from None


def procrustes_aligned(P, T):
    """P aligned to T by the similarity transform (rotation, translation, scale) that
    minimises the squared distance (Umeyama)."""
    mp, mt = P.mean(0), T.mean(0)
    A, B = P - mp, T - mt
    U, S, Vt = np.linalg.svd(A.T @ B)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    R = U @ D @ Vt
    scale = (S * np.diag(D)).sum() / max((A * A).sum(), 1e-300)
    return scale * A @ R + mt


def _split(errors, flags):
    """MPJPE over the joint-frames flagged seen and over the others, and the seen share
    (per-frame arrays of joint errors and of bool flags)."""
    e, f = np.concatenate(errors), np.concatenate(flags)
    return {"seen_fraction": float(f.mean()),
            "mpjpe_seen": float(e[f].mean()) if f.any() else None,
            "mpjpe_unseen": float(e[~f].mean()) if (~f).any() else None}


def compare_joints(predicted_path, truth_path, joints=LIMB_JOINTS, seen=None):
    """Scores (metres) of a joints3d.json against the ground truth's, on the frames both have.
    With visibility -- `seen` ({frame index: bool per joint of `joints`}, e.g. from the true
    poses) or else the predicted file's own "visible" -- also the error over the joints a
    camera sees (mpjpe_seen) and over the others (mpjpe_unseen), and seen_fraction; the split
    by the file's own flags is always also given as flagged_mpjpe_seen, flagged_mpjpe_unseen
    and flagged_seen_fraction."""
    pred, names_p, visible = _load(predicted_path)
    truth, names_t, _ = _load(truth_path)
    ip = [names_p.index(j) for j in joints]
    it = [names_t.index(j) for j in joints]
    common = sorted(set(pred) & set(truth))
    if not common:
        raise InputError(f"{predicted_path} and {truth_path} share no frame")
    from .solver.visibility import SEEN

    own = {i: v[ip] >= SEEN for i, v in visible.items()}
    splits = {"": own if seen is None else seen, "flagged_": own}
    per_frame, pa = [], []
    errors = {prefix: ([], []) for prefix in splits}
    for i in common:
        P, T = pred[i][ip], truth[i][it]
        e = np.linalg.norm(P - T, axis=1)
        per_frame.append(e.mean())
        pa.append(np.linalg.norm(procrustes_aligned(P, T) - T, axis=1).mean())
        for prefix, flags in splits.items():
            if i in flags:
                errors[prefix][0].append(e)
                errors[prefix][1].append(np.asarray(flags[i], bool))
    scores = {
        "frames": len(common),
        "mpjpe": float(np.mean(per_frame)),
        "pa_mpjpe": float(np.mean(pa)),
        "worst_frame": float(np.max(per_frame)),
        "worst_frame_index": int(common[int(np.argmax(per_frame))]),
    }
    for prefix, (e, f) in errors.items():
        if e:
            scores.update({prefix + k: v for k, v in _split(e, f).items()})
    return scores
