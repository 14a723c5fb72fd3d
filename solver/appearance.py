"""The colour of each body part (beyond the paper): which parts a stereo point may belong to.

§3.6 gives a point to the closest body part.  A limb that no camera sees is free to move
onto another part's points and take them: on the fast capture the subject's far hand,
hidden behind the body, sat on the trousers' points of the pelvis and thigh in five
frames and took 40-100 of them a frame (session 36), which also kept the tracker from
holding it (track.TrackOptions.min_support).  The points' colours say they are not the
hand's.

A part's appearance is the chromaticity (r, g) = (R, G) / (R + G + B) of the points it
takes (shading changes the brightness, not the chromaticity), summarised robustly by the
median and the median absolute deviation of a bounded sample.  A point may belong to a part
unless its chromaticity lies more than `threshold` scales from that part's median in
either channel (the scale floored at `floor`); parts with fewer than `min_samples` points
learnt allow every point, and a point that no part allows may belong to any.  The result
is a weight [n, n_parts] of 0 or 1 per point and part (problem.Observations.point_parts),
which the segmentation honours as it honours the visibility weights.

Learnt from the tracker's own segmentation (track.Tracker, online, from the frames it
tracked well) or from tracked states (`learn`: the global fit's).
"""

import dataclasses

import numpy as np

from ..errors import SolverError
from .field import part_distances
from .kinematics import frames
from .problem import _per_model
from .state import StateLayout

# a chromaticity sample's spread is floored at this: the render's parts spread by 0.005-0.03
FLOOR = 0.01


def chromaticity(colours):
    """[n, 2] (r, g) chromaticity of [n, 3] RGB colours (0-255)."""
    c = np.asarray(colours, float).reshape(-1, 3) + 1.0
    s = c.sum(axis=1, keepdims=True)
    return c[:, :2] / s


class Appearance:
    """Per-part chromaticity samples (at most `capacity` each, a uniform reservoir) and the
    point-to-part weights they imply (module docstring)."""

    def __init__(self, n_parts, capacity=1500, min_samples=30, threshold=6.0, floor=FLOOR, seed=0):
        self.n_parts = int(n_parts)
        self.capacity, self.min_samples = int(capacity), int(min_samples)
        self.threshold, self.floor = float(threshold), float(floor)
        self.samples = [np.zeros((0, 2)) for _ in range(self.n_parts)]
        self.seen = np.zeros(self.n_parts, np.int64)  # samples offered per part
        self.rng = np.random.default_rng(seed)
        self._summary = None

    def add(self, colours, parts):
        """Learn from points of colours [n, 3] taken by `parts` [n] (-1: none)."""
        parts = np.asarray(parts, np.int64).reshape(-1)
        rg = chromaticity(colours)
        if rg.shape[0] != parts.shape[0]:
            raise SolverError(f"appearance: {rg.shape[0]} colours for {parts.shape[0]} points")
        for p in np.unique(parts[parts >= 0]):
            new = rg[parts == p]
            kept = self.samples[p]
            room = self.capacity - kept.shape[0]
            if new.shape[0] <= room:
                kept = np.concatenate([kept, new])
            else:
                # reservoir sampling over everything offered so far: each sample stays with
                # probability capacity / offered
                kept = np.concatenate([kept, new[:max(room, 0)]])
                rest = new[max(room, 0):]
                offered = self.seen[p] + max(room, 0) + 1 + np.arange(rest.shape[0])
                slot = (self.rng.random(rest.shape[0]) * offered).astype(np.int64)
                take = slot < self.capacity
                kept[slot[take]] = rest[take]
            self.samples[p] = kept
            self.seen[p] += new.shape[0]
        self._summary = None

    def summary(self):
        """(median [n_parts, 2], scale [n_parts, 2], learnt [n_parts] bool)."""
        if self._summary is None:
            median = np.zeros((self.n_parts, 2))
            scale = np.full((self.n_parts, 2), np.inf)
            learnt = np.zeros(self.n_parts, bool)
            for p, s in enumerate(self.samples):
                if s.shape[0] >= self.min_samples:
                    median[p] = np.median(s, axis=0)
                    scale[p] = np.maximum(1.4826 * np.median(np.abs(s - median[p]), axis=0), self.floor)
                    learnt[p] = True
            self._summary = (median, scale, learnt)
        return self._summary

    @property
    def learnt(self):
        return bool(self.summary()[2].any())

    def point_parts(self, colours):
        """[n, n_parts] weights (1: the point may belong to the part, 0: its colour says not),
        or None while no part is learnt."""
        median, scale, learnt = self.summary()
        if not learnt.any():
            return None
        rg = chromaticity(colours)
        z = np.abs(rg[:, None, :] - median[None]) / scale[None]
        allowed = (z.max(axis=2) <= self.threshold) | ~learnt[None]
        allowed[~allowed.any(axis=1)] = True   # a colour no part has: any part
        return allowed.astype(float)


def adjacent_parts(model):
    """[n_parts, n_parts] bool: parts joined by the skeleton (a part and the first part up its
    bones' chain, both ways), and each part with itself."""
    a = model.arrays
    owners = [set() for _ in range(a.dof_parent.shape[0])]
    for b, p in zip(a.prim_bone, a.prim_part, strict=True):
        owners[b].add(int(p))
    adjacent = np.eye(model.n_parts, dtype=bool)
    for b, p in zip(a.prim_bone, a.prim_part, strict=True):
        k = a.dof_parent[b]
        while k >= 0 and not (owners[k] - {int(p)}):
            k = a.dof_parent[k]
        for q in owners[k] - {int(p)} if k >= 0 else ():
            adjacent[p, q] = adjacent[q, p] = True
    return adjacent


def learn(model, states, observations, near=0.05, margin=0.03, appearance=None):
    """An Appearance learnt from every frame's points that lie on one part at that frame's
    state: the closest part (§3.6's radial distance to a part's own primitives,
    field.part_distances; 2-4 cm on the skin of the torso, pelvis and thighs, whose
    primitives blend) within `near` (m), and every part the skeleton does not join to it at
    least `margin` farther.  A point where a hand rests on a thigh teaches neither; where an upper
    arm meets the forearm the few points of the other's colour leave the median and MAD as
    they are."""
    layout = StateLayout(model)
    appearance = appearance or Appearance(model.n_parts)
    for x, obs in zip(states, observations, strict=True):
        if obs.point_colours is None or obs.points.shape[0] == 0:
            continue
        # once per model (the tracker and pipeline.fit_observations call this every frame)
        unrelated = _per_model(model, "_unrelated_parts_cache", 0, lambda: ~adjacent_parts(model))
        fr = frames(model, layout.check(x), layout)
        D = np.empty((obs.points.shape[0], model.n_parts))
        part_distances(np.ascontiguousarray(obs.points), fr.prim_R, fr.prim_c, fr.prim_l,
                       model.arrays.prim_part, D)
        closest = D.argmin(axis=1)
        others = np.where(unrelated[closest], D, np.inf).min(axis=1)
        own = D[np.arange(D.shape[0]), closest]
        ok = (np.abs(own) <= near) & (others - own >= margin)
        appearance.add(obs.point_colours[ok], closest[ok])
    return appearance


def with_point_parts(observations, appearance):
    """`observations` (a problem.Observations) with point_parts from `appearance` (unchanged
    without colours or while nothing is learnt)."""
    if appearance is None or observations.point_colours is None or observations.points.shape[0] == 0:
        return observations
    parts = appearance.point_parts(observations.point_colours)
    if parts is None:
        return observations
    return dataclasses.replace(observations, point_parts=parts)
