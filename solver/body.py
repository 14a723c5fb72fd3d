"""The articulated body model of §2: skeleton of single-DoF joints, metaball primitives,
body parts, named joints and the skeleton / shape parameters.

The model is data (see solver/README.md, "Body model file"): `load_body` reads a versioned
JSON file, `save_body` writes one (optionally baking a fitted state into it), and
`default_body(level)` loads the bundled models in solver/data/.

Conventions: metres, radians in memory (degrees in the file), right-handed world with
+Z up, the subject facing -Y, the subject's left = +X.  At the rest state (all joint angles
zero) every joint frame is parallel to the world frame (a T-pose).

An *articulation* of the file ("l_shoulder", 3 DoF) is expanded into single-DoF joints
sharing one location (§2.2): the first carries the static transform D_ini of Eq. 3, the
others have identity D_ini.  Each single DoF is a rotation about (or, for the root, a
translation along) one axis of its local frame: the paper's D_rotz with the axis choice
folded into D_ini.  The frame after the last DoF of an articulation is its *bone*;
primitives and named joints are fixed in bones.
"""

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, SolverError

FORMAT = "metaball_mocap.body"
VERSION = 1
DATA_DIR = Path(__file__).with_name("data")
LEVELS = {"tracking": "tracking_54.json", "shape": "shape_230.json"}

ROTATION, TRANSLATION = 0, 1
AXES = {"x": 0, "y": 1, "z": 2}
NAMED_JOINTS = ("pelvis", "spine", "neck", "head", "l_shoulder", "l_elbow", "l_wrist", "r_shoulder",
                "r_elbow", "r_wrist", "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle")
MIN_RADIUS = 0.004  # m, lower bound of every radius (positive radii, §3.2 bounds)


def euler_xyz(deg):
    """Rotation matrix R = Rz(c) Ry(b) Rx(a) from [a, b, c] in degrees."""
    a, b, c = (math.radians(v) for v in deg)
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass
class Arrays:
    """Flat arrays of the model, as the numba kernels take them (index order = file order)."""

    dof_parent: np.ndarray  # int64 [n_dof], -1 for the first root DoF; parents precede children
    dof_kind: np.ndarray  # int64 [n_dof], ROTATION or TRANSLATION
    dof_axis: np.ndarray  # int64 [n_dof], 0/1/2 = local x/y/z
    dof_rot_ini: np.ndarray  # float64 [n_dof,3,3], rotation part of D_ini (Eq. 3)
    dof_offset: np.ndarray  # float64 [n_dof,3], constant translation of D_ini
    dof_dir: np.ndarray  # float64 [n_dof,3], translation per unit skeleton parameter (the sT of Eq. 3)
    dof_skel: np.ndarray  # int64 [n_dof], skeleton parameter index or -1
    prim_bone: np.ndarray  # int64 [n_prim], DoF whose frame carries the primitive
    prim_part: np.ndarray  # int64 [n_prim], body part index
    prim_rot: np.ndarray  # float64 [n_prim,3,3], orientation in the bone frame
    prim_c0: np.ndarray  # float64 [n_prim,3], centre in the bone frame (constant part)
    prim_c1: np.ndarray  # float64 [n_prim,3], centre per unit of skeleton parameter prim_skel
    prim_skel: np.ndarray  # int64 [n_prim], skeleton parameter index or -1
    prim_shape: np.ndarray  # int64 [n_prim,3], shape parameter scaling each radius or -1
    named_bone: np.ndarray  # int64 [n_named]
    named_c0: np.ndarray  # float64 [n_named,3]
    named_c1: np.ndarray  # float64 [n_named,3]
    named_skel: np.ndarray  # int64 [n_named]


@dataclass
class BodyModel:
    """A body model: the parsed file (`data`) plus derived arrays and default values.

    `dof_names[k]` is "<articulation>.<dof>" (e.g. "l_shoulder.rz"); `skeleton_names`,
    `shape_names`, `part_names`, `primitive_names`, `named_joint_names` index the state
    slices and outputs.  `radii` [n_prim,3] are the primitives' base radii L_i, `skeleton`
    the skeleton parameters S_skel, `shape` the high-level shape parameters (1 = as built).
    """

    data: dict
    name: str
    level: str
    dof_names: list
    dof_lower: np.ndarray
    dof_upper: np.ndarray
    skeleton_names: list
    skeleton: np.ndarray
    skeleton_lower: np.ndarray
    skeleton_upper: np.ndarray
    shape_names: list
    shape: np.ndarray
    shape_lower: np.ndarray
    shape_upper: np.ndarray
    part_names: list
    primitive_names: list
    radii: np.ndarray
    named_joint_names: list
    articulations: list  # [(name, first_dof, last_dof)] in file order
    arrays: Arrays = field(repr=False)
    default_root: np.ndarray = field(default_factory=lambda: np.zeros(6))

    @property
    def n_dof(self):
        return len(self.dof_names)

    @property
    def n_primitives(self):
        return len(self.primitive_names)

    @property
    def n_parts(self):
        return len(self.part_names)

    def bone_of(self, articulation):
        """Index of the DoF whose frame is the bone of `articulation`."""
        for name, _first, last in self.articulations:
            if name == articulation:
                return last
        raise SolverError(f"body model {self.name!r} has no joint {articulation!r}")


def _vec(value, what, n=3):
    try:
        arr = np.asarray(value, dtype=float).reshape(n)
    except (TypeError, ValueError) as err:
        raise InputError(f"body model: {what} must be {n} numbers, got {value!r}") from err
    if not np.all(np.isfinite(arr)):
        raise InputError(f"body model: {what} must be finite, got {value!r}")
    return arr


def _index(names, name, what):
    try:
        return names.index(name)
    except ValueError:
        raise InputError(f"body model: unknown {what} {name!r}") from None


def _param_index(names, name, what):
    return -1 if name in (None, "") else _index(names, name, what)


def from_dict(data, source="<dict>"):
    """Build a `BodyModel` from the file's dictionary; raises InputError naming `source`."""
    try:
        return _from_dict(data)
    except InputError as err:
        raise InputError(f"{source}: {err}", path=str(source)) from err
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{source}: malformed body model ({type(err).__name__}: {err})",
                         path=str(source)) from err


def _from_dict(data):
    if data.get("format") != FORMAT:
        raise InputError(f"body model: 'format' must be {FORMAT!r}")
    if int(data.get("version", -1)) != VERSION:
        raise InputError(f"body model: unsupported version {data.get('version')!r} "
                         f"(this code reads {VERSION})")
    skel = data["skeleton_parameters"]
    skel_names = [p["name"] for p in skel]
    shape = data.get("shape_parameters", [])
    shape_names = [p["name"] for p in shape]
    parts = list(data["body_parts"])

    # articulations -> single-DoF joints (§2.2)
    dof_names, lower, upper = [], [], []
    parent, kind, axis, rot, off, direc, sidx = [], [], [], [], [], [], []
    articulations, bone = [], {}
    for j, art in enumerate(data["joints"]):
        name = art["name"]
        if name in bone:
            raise InputError(f"body model: duplicate joint {name!r}")
        par = art.get("parent")
        if j == 0:
            if par not in (None, ""):
                raise InputError("body model: the first joint is the root and has no parent")
            if [d["type"] for d in art["dofs"]][:3] != ["translation"] * 3 or len(art["dofs"]) != 6:
                raise InputError("body model: the root joint must have 3 translations then 3 rotations")
            p = -1
        else:
            if par not in bone:
                raise InputError(f"body model: joint {name!r} has parent {par!r} not defined before it")
            p = bone[par]
        if not art["dofs"]:
            raise InputError(f"body model: joint {name!r} has no DoF")
        first = len(dof_names)
        for i, dof in enumerate(art["dofs"]):
            dkind = {"rotation": ROTATION, "translation": TRANSLATION}[dof["type"]]
            dof_names.append(f"{name}.{dof['name']}")
            parent.append(p)
            kind.append(dkind)
            axis.append(AXES[dof["axis"]])
            scale = math.pi / 180 if dkind == ROTATION else 1.0
            lo, hi = float(dof["lower"]) * scale, float(dof["upper"]) * scale
            if not lo < hi:
                raise InputError(f"body model: joint {name!r} DoF {dof['name']!r} has lower >= upper")
            lower.append(lo)
            upper.append(hi)
            if i == 0:
                rot.append(euler_xyz(_vec(art.get("rotation_deg", [0, 0, 0]), f"{name}.rotation_deg")))
                off.append(_vec(art.get("offset", [0, 0, 0]), f"{name}.offset"))
                direc.append(_vec(art.get("direction", [0, 0, 0]), f"{name}.direction"))
                sidx.append(_param_index(skel_names, art.get("parameter"), "skeleton parameter"))
            else:
                rot.append(np.eye(3))
                off.append(np.zeros(3))
                direc.append(np.zeros(3))
                sidx.append(-1)
            p = len(dof_names) - 1
        bone[name] = p
        articulations.append((name, first, p))

    prims = data["primitives"]
    if not prims:
        raise InputError("body model: no primitives")
    pb, pp, pr, pc0, pc1, ps, psh, radii = [], [], [], [], [], [], [], []
    for prim in prims:
        what = f"primitive {prim['name']!r}"
        pb.append(bone[prim["joint"]] if prim["joint"] in bone else _index([], prim["joint"], "joint"))
        pp.append(_index(parts, prim["part"], "body part"))
        pr.append(euler_xyz(_vec(prim.get("rotation_deg", [0, 0, 0]), f"{what} rotation_deg")))
        pc0.append(_vec(prim.get("center", [0, 0, 0]), f"{what} center"))
        pc1.append(_vec(prim.get("direction", [0, 0, 0]), f"{what} direction"))
        ps.append(_param_index(skel_names, prim.get("parameter"), "skeleton parameter"))
        sh = prim.get("shape", [None, None, None])
        if len(sh) != 3:
            raise InputError(f"body model: {what} 'shape' must list 3 parameter names or null")
        psh.append([_param_index(shape_names, s, "shape parameter") for s in sh])
        r = _vec(prim["radii"], f"{what} radii")
        if np.any(r < MIN_RADIUS):
            raise InputError(f"body model: {what} has a radius below {MIN_RADIUS} m")
        radii.append(r)
    used = set(pp)
    for i, part in enumerate(parts):
        if i not in used:
            raise InputError(f"body model: body part {part!r} owns no primitive")

    nb, nc0, nc1, ns, nnames = [], [], [], [], []
    for nj in data["named_joints"]:
        nnames.append(nj["name"])
        nb.append(bone[nj["joint"]] if nj["joint"] in bone else _index([], nj["joint"], "joint"))
        nc0.append(_vec(nj.get("offset", [0, 0, 0]), f"named joint {nj['name']!r} offset"))
        nc1.append(_vec(nj.get("direction", [0, 0, 0]), f"named joint {nj['name']!r} direction"))
        ns.append(_param_index(skel_names, nj.get("parameter"), "skeleton parameter"))
    missing = [n for n in NAMED_JOINTS if n not in nnames]
    if missing:
        raise InputError(f"body model: missing named joints {', '.join(missing)}")

    i64 = np.int64
    arrays = Arrays(
        dof_parent=np.array(parent, i64), dof_kind=np.array(kind, i64), dof_axis=np.array(axis, i64),
        dof_rot_ini=np.array(rot, float), dof_offset=np.array(off, float), dof_dir=np.array(direc, float),
        dof_skel=np.array(sidx, i64),
        prim_bone=np.array(pb, i64), prim_part=np.array(pp, i64), prim_rot=np.array(pr, float),
        prim_c0=np.array(pc0, float), prim_c1=np.array(pc1, float), prim_skel=np.array(ps, i64),
        prim_shape=np.array(psh, i64).reshape(-1, 3),
        named_bone=np.array(nb, i64), named_c0=np.array(nc0, float).reshape(-1, 3),
        named_c1=np.array(nc1, float).reshape(-1, 3), named_skel=np.array(ns, i64))

    def values(params, key, default):
        return np.array([float(p.get(key, default)) for p in params], float)

    model = BodyModel(
        data=data, name=str(data.get("name", "")), level=str(data.get("level", "")),
        dof_names=dof_names, dof_lower=np.array(lower), dof_upper=np.array(upper),
        skeleton_names=skel_names, skeleton=values(skel, "value", 0.0),
        skeleton_lower=values(skel, "lower", 0.0), skeleton_upper=values(skel, "upper", 10.0),
        shape_names=shape_names, shape=values(shape, "value", 1.0),
        shape_lower=values(shape, "lower", 0.3), shape_upper=values(shape, "upper", 3.0),
        part_names=parts, primitive_names=[p["name"] for p in prims], radii=np.array(radii),
        named_joint_names=nnames, articulations=articulations, arrays=arrays,
        default_root=_vec(data.get("default_root", [0, 0, 0, 0, 0, 0]), "default_root", 6))
    if np.any(model.skeleton <= 0):
        raise InputError("body model: skeleton parameters must be positive")
    return model


def load_body(path):
    """Read a body model file (JSON, format `metaball_mocap.body`, version 1)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as err:
        raise InputError(f"cannot read body model {path}: {err.strerror or err}", path=str(path)) from err
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not valid JSON ({err})", path=str(path)) from err
    return from_dict(data, source=path)


def to_dict(model, state=None):
    """The model's file dictionary; with a `state` (full state vector), its skeleton
    parameters, radii and shape parameters replace the model's (a fitted body)."""
    data = json.loads(json.dumps(model.data))
    if state is not None:
        from .state import StateLayout

        layout = StateLayout(model)
        x = np.asarray(state, float)
        for p, v in zip(data["skeleton_parameters"], x[layout.slices["skeleton"]], strict=True):
            p["value"] = round(float(v), 6)
        for p, v in zip(data.get("shape_parameters", []), x[layout.slices["shape"]], strict=True):
            p["value"] = round(float(v), 6)
        radii = x[layout.slices["radii"]].reshape(-1, 3)
        for p, r in zip(data["primitives"], radii, strict=True):
            p["radii"] = [round(float(v), 6) for v in r]
        data["fitted"] = True
    return data


def save_body(model, path, state=None):
    """Write `model` (with the fitted values of `state`, if given) as a body model file."""
    path = Path(path)
    try:
        path.write_text(json.dumps(to_dict(model, state), indent=1) + "\n")
    except OSError as err:
        raise InputError(f"cannot write body model {path}: {err.strerror or err}", path=str(path)) from err
    return path


_CACHE = {}


def default_body(level="tracking"):
    """The bundled default model: level "tracking" (54 primitives) or "shape" (~230)."""
    if level not in LEVELS:
        raise SolverError(f"unknown model level {level!r}; known: {', '.join(LEVELS)}")
    if level not in _CACHE:
        _CACHE[level] = load_body(DATA_DIR / LEVELS[level])
    return _CACHE[level]
