"""The state vector S^body = [S^motion, S^skel] of Eq. 1 and its named slices.

Layout of a full state `x` (float64, see solver/README.md):

    root      x[0:6]                    pelvis tx, ty, tz (m), rz, rx, ry (rad)
    joints    x[6:n_dof]                every other single-DoF joint angle (rad), file order
    skeleton  next n_skeleton           skeleton parameters s of Eq. 3 (m)
    radii     next 3 * n_primitives     base radii L_i = (lx, ly, lz) of Eq. 6 (m), per primitive
    shape     next n_shape              high-level shape parameters (scale factors, 1 = as built)

The effective radii of primitive i are L_i * shape[k] per axis (k the axis's shape
parameter, if any).  Tracking frees "pose" (= root + joints), fitting frees "fit"
(= pose + skeleton + shape); any list of slice names, DoF names or indices works too.
"""

import numpy as np

from ..errors import SolverError
from .body import MIN_RADIUS

SLICE_NAMES = ("root", "joints", "skeleton", "radii", "shape")
GROUPS = {
    "pose": ("root", "joints"),
    "fit": ("root", "joints", "skeleton", "shape"),
    "all": SLICE_NAMES,
    "shared": ("skeleton", "radii", "shape"),
}


class StateLayout:
    """Named slices, names, bounds and the default state of a body model's state vector."""

    def __init__(self, model):
        self.model = model
        n_dof, n_skel, n_prim, n_shape = model.n_dof, len(model.skeleton_names), model.n_primitives, \
            len(model.shape_names)
        o = [0, 6, n_dof, n_dof + n_skel, n_dof + n_skel + 3 * n_prim, n_dof + n_skel + 3 * n_prim + n_shape]
        self.slices = {name: slice(o[i], o[i + 1]) for i, name in enumerate(SLICE_NAMES)}
        self.size = o[-1]
        self.names = (list(model.dof_names) + [f"skeleton.{n}" for n in model.skeleton_names]
                      + [f"radius.{p}.{a}" for p in model.primitive_names for a in "xyz"]
                      + [f"shape.{n}" for n in model.shape_names])
        self.lower = np.concatenate([model.dof_lower, model.skeleton_lower,
                                     np.full(3 * n_prim, MIN_RADIUS), model.shape_lower])
        self.upper = np.concatenate([model.dof_upper, model.skeleton_upper,
                                     np.full(3 * n_prim, np.inf), model.shape_upper])

    @property
    def n_pose(self):
        return self.slices["joints"].stop

    def default_state(self):
        """Rest pose (T-pose) standing at the model's default root, the model's own parameters."""
        m = self.model
        x = np.concatenate([np.zeros(m.n_dof), m.skeleton, m.radii.ravel(), m.shape])
        x[0:6] = m.default_root
        return np.clip(x, self.lower, self.upper)

    def index(self, name):
        """Index of one state entry by name ("l_elbow.rz", "skeleton.thigh_length", ...)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise SolverError(f"state has no entry {name!r}") from None

    def joint_indices(self, articulations):
        """State indices of all DoFs of the named articulations ("l_shoulder", ...)."""
        out = []
        for art in articulations:
            _name, first, last = next((a for a in self.model.articulations if a[0] == art), (None, -1, -1))
            if first < 0:
                raise SolverError(f"body model has no joint {art!r}")
            out += list(range(first, last + 1))
        return np.array(out, np.int64)

    def select(self, free):
        """Sorted state indices of a free-parameter selection.

        `free`: a group ("pose", "fit", "all", "shared"), a slice name, or a list mixing slice
        names, entry names and integer indices; or a boolean mask of length `size`.
        """
        if isinstance(free, str):
            free = list(GROUPS.get(free, (free,)))
        arr = np.asarray(free)
        if arr.ndim == 1 and arr.dtype.kind in "iu" and arr.size and 0 <= arr.min() and arr.max() < self.size:
            return np.unique(arr).astype(np.int64)  # indices (lm._solve_once's stages): sorted, unique
        if arr.dtype == bool:
            if arr.shape != (self.size,):
                raise SolverError(f"free mask must have length {self.size}")
            return np.flatnonzero(arr).astype(np.int64)
        idx = set()
        for item in free:
            if isinstance(item, (int, np.integer)):
                if not 0 <= int(item) < self.size:
                    raise SolverError(f"state index {item} out of range 0..{self.size - 1}")
                idx.add(int(item))
            elif item in self.slices:
                s = self.slices[item]
                idx.update(range(s.start, s.stop))
            elif item in GROUPS:
                for g in GROUPS[item]:
                    s = self.slices[g]
                    idx.update(range(s.start, s.stop))
            else:
                idx.add(self.index(item))
        return np.array(sorted(idx), np.int64)

    def split(self, x):
        """Views of `x` by slice name."""
        return {name: x[s] for name, s in self.slices.items()}

    def check(self, x):
        x = np.asarray(x, float)
        if x.shape != (self.size,):
            raise SolverError(f"state has length {x.shape}, the model's is {self.size}")
        if not np.all(np.isfinite(x)):
            raise SolverError("state contains NaN or inf")
        return x
