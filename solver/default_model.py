"""Generator of the bundled default body models (solver/data/*.json).

Run `python -m metaball_mocap.solver.default_model` to rewrite the files; the solver only
ever *loads* them (the model is data).  Writing the shape level runs the solver's own LM
once (_match_skin: it is fitted to the tracking level's skin).  Proportions are fractions
of the stature H from Winter, "Biomechanics and Motor Control of Human Movement", 4th ed. (2009), Fig. 4.1
(segment lengths after Drillis & Contini 1966).  Joint-centre offsets that the table does
not give (pelvis height of L5/S1, hip-joint spacing, clavicle origin) and all primitive
sizes are estimates for an average adult, marked "estimate" in the file.

Primitive sizes are written as *surface* half-sizes (what the skin of a lone primitive
would measure) and converted to the radii L of Eq. 6: a lone primitive's skin
exp(-2 d) = 0.5 lies at d = ln(2)/2, i.e. at SURFACE * L with SURFACE = sqrt(ln 2 / 2).
"""

import functools
import json
import math
import sys

from .body import DATA_DIR, FORMAT, LEVELS, VERSION

H = 1.75  # default stature, m
SURFACE = math.sqrt(math.log(2.0) / 2.0)
WINTER = "Winter 2009, Fig. 4.1 (Drillis & Contini 1966)"

# name: (fraction of H, source, lower, upper fraction)
SKELETON = {
    "pelvis_height": (0.050, "estimate: hip-joint centre to L5/S1"),
    "lumbar_length": (0.100, "estimate: L5/S1 to T12, Winter trunk 0.530H..0.720H split"),
    "thorax_length": (0.150, f"estimate: T12 to C7 ({WINTER}: shoulder 0.818H)"),
    "neck_length": (0.055, f"estimate: C7 to atlas ({WINTER}: chin 0.870H)"),
    "head_length": (0.130, f"{WINTER}: head 0.130H (chin to vertex)"),
    "shoulder_width": (0.259, f"{WINTER}: shoulder width 0.259H"),
    "upper_arm_length": (0.186, f"{WINTER}: upper arm 0.186H"),
    "lower_arm_length": (0.146, f"{WINTER}: forearm 0.146H"),
    "hand_length": (0.108, f"{WINTER}: hand 0.108H"),
    "hip_width": (0.100, f"estimate: hip-joint spacing, about half of {WINTER} hip width 0.191H"),
    "thigh_length": (0.245, f"{WINTER}: thigh 0.245H"),
    "shin_length": (0.246, f"{WINTER}: leg 0.246H"),
    "ankle_height": (0.039, f"{WINTER}: ankle height 0.039H"),
    "foot_length": (0.152, f"{WINTER}: foot length 0.152H"),
}

SHAPE = {
    "head_size": "all radii of the head",
    "neck_width": "cross radii of the neck",
    "chest_width": "x radii of the chest and shoulders",
    "chest_depth": "y radii of the chest",
    "abdomen_width": "x radii of the abdomen",
    "abdomen_depth": "y radii of the abdomen",
    "pelvis_width": "x radii of the pelvis",
    "pelvis_depth": "y radii of the pelvis",
    "upper_arm_width": "cross radii of the upper arms",
    "lower_arm_width": "cross radii of the forearms",
    "hand_size": "all radii of the hands",
    "thigh_width": "cross radii of the thighs",
    "shin_width": "cross radii of the shins",
    "foot_size": "all radii of the feet",
}


def _deg(lo, hi):
    return {"lower": lo, "upper": hi}


def _joints():
    """Articulations: (name, parent, offset, direction, parameter, dofs)."""
    j = []

    def add(name, parent, dofs, offset=(0, 0, 0), direction=(0, 0, 0), parameter=None):
        j.append({"name": name, "parent": parent, "offset": list(offset), "direction": list(direction),
                  "parameter": parameter, "rotation_deg": [0, 0, 0],
                  "dofs": [dict(name=n, type="rotation", axis=n[-1], **_deg(lo, hi)) for n, lo, hi in dofs]})

    add("pelvis", None, [("rz", -180, 180), ("rx", -90, 90), ("ry", -90, 90)])
    j[0]["dofs"] = [dict(name=n, type="translation", axis=n[-1], lower=-20.0, upper=20.0)
                    for n in ("tx", "ty", "tz")] + j[0]["dofs"]
    add("spine1", "pelvis", [("rx", -45, 30), ("ry", -30, 30), ("rz", -35, 35)],
        direction=(0, 0, 1), parameter="pelvis_height")
    add("spine2", "spine1", [("rx", -40, 25), ("ry", -30, 30), ("rz", -35, 35)],
        direction=(0, 0, 1), parameter="lumbar_length")
    add("neck", "spine2", [("rx", -45, 45), ("ry", -40, 40)], direction=(0, 0, 1), parameter="thorax_length")
    add("head", "neck", [("rx", -40, 40), ("rz", -75, 75)], direction=(0, 0, 1), parameter="neck_length")
    for side, sx in (("l", 1.0), ("r", -1.0)):
        def m(lo, hi, sx=sx):  # mirror the limits of y/z rotations on the right side
            return (lo, hi) if sx > 0 else (-hi, -lo)
        add(f"{side}_clavicle", "spine2", [("ry", *m(-35, 15)), ("rz", *m(-25, 25))],
            offset=(sx * 0.02 * H, -0.01 * H, -0.025 * H), direction=(0, 0, 1), parameter="thorax_length")
        add(f"{side}_shoulder", f"{side}_clavicle", [("rz", *m(-110, 45)), ("ry", *m(-95, 100)),
                                                     ("rx", -90, 90)],
            offset=(-sx * 0.02 * H, 0.01 * H, 0.0), direction=(sx * 0.5, 0, 0), parameter="shoulder_width")
        add(f"{side}_elbow", f"{side}_shoulder", [("rz", *m(-150, 3))],
            direction=(sx, 0, 0), parameter="upper_arm_length")
        add(f"{side}_wrist", f"{side}_elbow", [("rz", *m(-80, 80)), ("ry", *m(-35, 25))],
            direction=(sx, 0, 0), parameter="lower_arm_length")
    for side, sx in (("l", 1.0), ("r", -1.0)):
        def m(lo, hi, sx=sx):
            return (lo, hi) if sx > 0 else (-hi, -lo)
        add(f"{side}_hip", "pelvis", [("rx", -120, 30), ("ry", *m(-45, 30)), ("rz", *m(-45, 45))],
            direction=(sx * 0.5, 0, 0), parameter="hip_width")
        add(f"{side}_knee", f"{side}_hip", [("rx", -3, 150)], direction=(0, 0, -1), parameter="thigh_length")
        add(f"{side}_ankle", f"{side}_knee", [("rx", -30, 50), ("ry", *m(-25, 25))],
            direction=(0, 0, -1), parameter="shin_length")
    return j


def _named():
    n = [{"name": "pelvis", "joint": "pelvis"}, {"name": "spine", "joint": "spine2"},
         {"name": "neck", "joint": "neck"},
         {"name": "head", "joint": "head", "direction": [0, 0, 0.5], "parameter": "head_length"}]
    for side in ("l", "r"):
        n += [{"name": f"{side}_{j}", "joint": f"{side}_{j}"} for j in ("shoulder", "elbow", "wrist")]
    for side in ("l", "r"):
        n += [{"name": f"{side}_{j}", "joint": f"{side}_{j}"} for j in ("hip", "knee", "ankle")]
    return n


class _Prims:
    def __init__(self):
        self.items = []

    def add(self, name, joint, part, size, center=(0, 0, 0), along=None, frac=0.0, shape=(None,) * 3,
            rotation=(0, 0, 0)):
        """`size`: surface half-sizes (m); centre = `center` + frac * direction * parameter."""
        prim = {"name": name, "joint": joint, "part": part, "center": [round(v, 6) for v in center],
                "rotation_deg": list(rotation),
                "radii": [round(s / SURFACE, 6) for s in size], "shape": list(shape)}
        if along is not None:
            direction, parameter = along
            prim["direction"] = [round(frac * v, 6) for v in direction]
            prim["parameter"] = parameter
        self.items.append(prim)


def _tracking_primitives():
    P = _Prims()
    pw, pd = "pelvis_width", "pelvis_depth"
    P.add("pelvis_mid", "pelvis", "pelvis", (0.15, 0.10, 0.08), (0, 0, 0.03), shape=(pw, pd, None))
    P.add("pelvis_l", "pelvis", "pelvis", (0.08, 0.085, 0.08), (0.085, 0, -0.02), shape=(pw, pd, None))
    P.add("pelvis_r", "pelvis", "pelvis", (0.08, 0.085, 0.08), (-0.085, 0, -0.02), shape=(pw, pd, None))
    P.add("buttocks", "pelvis", "pelvis", (0.12, 0.06, 0.075), (0, 0.055, -0.03), shape=(pw, pd, None))
    aw, ad = "abdomen_width", "abdomen_depth"
    P.add("abdomen", "spine1", "torso", (0.13, 0.095, 0.09), (0, 0, 0.06), shape=(aw, ad, None))
    P.add("lower_back", "spine1", "torso", (0.11, 0.06, 0.08), (0, 0.04, 0.09), shape=(aw, ad, None))
    P.add("belly", "spine1", "torso", (0.10, 0.06, 0.07), (0, -0.035, 0.05), shape=(aw, ad, None))
    cw, cd = "chest_width", "chest_depth"
    P.add("chest", "spine2", "torso", (0.14, 0.10, 0.11), (0, 0, 0.09), shape=(cw, cd, None))
    P.add("upper_chest", "spine2", "torso", (0.15, 0.085, 0.07), (0, 0.005, 0.19), shape=(cw, cd, None))
    P.add("pec_l", "spine2", "torso", (0.065, 0.05, 0.055), (0.065, -0.045, 0.15), shape=(cw, cd, None))
    P.add("pec_r", "spine2", "torso", (0.065, 0.05, 0.055), (-0.065, -0.045, 0.15), shape=(cw, cd, None))
    P.add("upper_back", "spine2", "torso", (0.12, 0.06, 0.09), (0, 0.05, 0.14), shape=(cw, cd, None))
    P.add("shoulder_l", "l_clavicle", "torso", (0.065, 0.06, 0.05), along=((1, 0, 0), "shoulder_width"),
          frac=0.38, shape=(cw, cd, None))
    P.add("shoulder_r", "r_clavicle", "torso", (0.065, 0.06, 0.05), along=((-1, 0, 0), "shoulder_width"),
          frac=0.38, shape=(cw, cd, None))
    P.add("neck", "neck", "torso", (0.055, 0.06, 0.07), (0, 0.005, 0.03),
          shape=("neck_width", "neck_width", None))
    hs = ("head_size",) * 3
    P.add("cranium", "head", "head", (0.075, 0.095, 0.10), (0, 0.005, 0.115), shape=hs)
    P.add("face", "head", "head", (0.055, 0.055, 0.06), (0, -0.04, 0.05), shape=hs)
    P.add("nose", "head", "head", (0.016, 0.025, 0.025), (0, -0.095, 0.085), shape=hs)
    for side, sx in (("l", 1.0), ("r", -1.0)):
        ex = (sx, 0, 0)
        uw, lw = "upper_arm_width", "lower_arm_width"
        ua = (None, uw, uw)
        P.add(f"{side}_deltoid", f"{side}_shoulder", f"{side}_upper_arm", (0.085, 0.055, 0.05), (0, 0, 0.005),
              along=(ex, "upper_arm_length"), frac=0.18, shape=ua)
        P.add(f"{side}_upper_arm", f"{side}_shoulder", f"{side}_upper_arm", (0.12, 0.043, 0.04),
              along=(ex, "upper_arm_length"), frac=0.55, shape=ua)
        P.add(f"{side}_biceps", f"{side}_shoulder", f"{side}_upper_arm", (0.07, 0.028, 0.03), (0, -0.02, 0.0),
              along=(ex, "upper_arm_length"), frac=0.52, shape=ua)
        la = (None, lw, lw)
        P.add(f"{side}_forearm_top", f"{side}_elbow", f"{side}_lower_arm", (0.085, 0.04, 0.045),
              along=(ex, "lower_arm_length"), frac=0.25, shape=la)
        P.add(f"{side}_forearm", f"{side}_elbow", f"{side}_lower_arm", (0.10, 0.03, 0.035),
              along=(ex, "lower_arm_length"), frac=0.65, shape=la)
        P.add(f"{side}_forearm_muscle", f"{side}_elbow", f"{side}_lower_arm", (0.07, 0.022, 0.03),
              (0, -0.01, 0.018), along=(ex, "lower_arm_length"), frac=0.32, shape=la)
        hs = ("hand_size",) * 3
        P.add(f"{side}_palm", f"{side}_wrist", f"{side}_hand", (0.05, 0.045, 0.018),
              along=(ex, "hand_length"), frac=0.3, shape=hs)
        P.add(f"{side}_fingers", f"{side}_wrist", f"{side}_hand", (0.05, 0.04, 0.012), (0, 0.005, -0.004),
              along=(ex, "hand_length"), frac=0.75, shape=hs)
        P.add(f"{side}_thumb", f"{side}_wrist", f"{side}_hand", (0.03, 0.012, 0.013), (0, -0.04, -0.01),
              along=(ex, "hand_length"), frac=0.28, shape=hs)
    for side, sx in (("l", 1.0), ("r", -1.0)):
        ez = (0, 0, -1)
        tw, sw = "thigh_width", "shin_width"
        th, sh = (tw, tw, None), (sw, sw, None)
        P.add(f"{side}_thigh_top", f"{side}_hip", f"{side}_thigh", (0.085, 0.09, 0.10), (sx * 0.01, 0, 0),
              along=(ez, "thigh_length"), frac=0.15, shape=th)
        P.add(f"{side}_thigh", f"{side}_hip", f"{side}_thigh", (0.072, 0.078, 0.12),
              along=(ez, "thigh_length"), frac=0.45, shape=th)
        P.add(f"{side}_thigh_low", f"{side}_hip", f"{side}_thigh", (0.055, 0.06, 0.10),
              along=(ez, "thigh_length"), frac=0.78, shape=th)
        P.add(f"{side}_quadriceps", f"{side}_hip", f"{side}_thigh", (0.05, 0.04, 0.10), (0, -0.035, 0),
              along=(ez, "thigh_length"), frac=0.55, shape=th)
        P.add(f"{side}_shin_top", f"{side}_knee", f"{side}_shin", (0.05, 0.05, 0.09),
              along=(ez, "shin_length"), frac=0.15, shape=sh)
        P.add(f"{side}_calf", f"{side}_knee", f"{side}_shin", (0.045, 0.045, 0.09), (0, 0.025, 0),
              along=(ez, "shin_length"), frac=0.33, shape=sh)
        P.add(f"{side}_shin", f"{side}_knee", f"{side}_shin", (0.035, 0.038, 0.13),
              along=(ez, "shin_length"), frac=0.7, shape=sh)
        fs = ("foot_size",) * 3
        P.add(f"{side}_heel", f"{side}_ankle", f"{side}_foot", (0.035, 0.05, 0.035), (0, 0.015, 0),
              along=((0, 0, -1), "ankle_height"), frac=0.5, shape=fs)
        P.add(f"{side}_forefoot", f"{side}_ankle", f"{side}_foot", (0.045, 0.085, 0.025), (0, 0.0, -0.05),
              along=((0, -1, 0), "foot_length"), frac=0.42, shape=fs)
    return P.items


SPLIT_SPREAD = 1.6  # split centres span +-0.8 (k-1)/k of a lone primitive's skin half-length


def _axial_field(u, k, w):
    """Sum over the k split primitives of exp(-2 ((u - c_i) / w)^2) along the long axis (u in
    units of the original radius), centres c_i spaced evenly over SPLIT_SPREAD * SURFACE."""
    return sum(math.exp(-2.0 * ((u - SPLIT_SPREAD * SURFACE * (i - (k - 1) / 2) / k) / w) ** 2)
               for i in range(k))


def _skin_radius(g, c):
    """Radius of the skin f = 0.5 across the axis where the axial field is g, for cross radii
    scaled by c (the field is separable: f = g exp(-2 (r / c)^2), Eq. 6)."""
    return c * math.sqrt(max(math.log(2.0 * g), 0.0) / 2.0)


@functools.lru_cache(maxsize=None)
def split_radii(k):
    """(long, cross) radius factors of a primitive split in k along its long axis, chosen so
    that the k primitives' summed field (Eq. 5) has the original's skin: the cross factor
    puts the skin at the original's radius at the centre, the long factor is the one whose
    skin profile along the axis is closest (least squares, 200 stations up to the tip) to the
    original ellipsoid's.  Without this the overlapping fields add up and the detailed model's
    skin lies 1.2-1.6x further out than the tracking model's."""
    if k == 1:
        return 1.0, 1.0
    stations = [SURFACE * j / 200 for j in range(200)]
    target = [_skin_radius(math.exp(-2.0 * u * u), 1.0) for u in stations]

    def cross(w):
        return math.sqrt(math.log(2.0) / math.log(2.0 * _axial_field(0.0, k, w)))

    def mismatch(w):
        c = cross(w)
        return sum((_skin_radius(_axial_field(u, k, w), c) - t) ** 2
                   for u, t in zip(stations, target, strict=True))

    lo, hi = 0.2, 1.0  # golden-section search on the long factor
    r = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - r * (hi - lo), lo + r * (hi - lo)
    fa, fb = mismatch(a), mismatch(b)
    for _ in range(60):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - r * (hi - lo)
            fa = mismatch(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + r * (hi - lo)
            fb = mismatch(b)
    w = (lo + hi) / 2.0
    return w, cross(w)


def _split(prim, k):
    """Shape level of detail: `k` smaller primitives along the primitive's longest axis, with
    the original's skin (split_radii)."""
    radii = prim["radii"]
    a = max(range(3), key=lambda i: radii[i])
    long, cross = split_radii(k)
    out = []
    for i in range(k):
        t = (i - (k - 1) / 2) / k  # -0.5..0.5 (exclusive) of the length
        q = json.loads(json.dumps(prim))
        q["name"] = f"{prim['name']}_{i}"
        q["radii"] = [round(v * (long if j == a else cross), 6) for j, v in enumerate(radii)]
        c = list(prim["center"])
        c[a] += round(SPLIT_SPREAD * t * radii[a] * SURFACE, 6)
        q["center"] = c
        out.append(q)
    return out


def _shape_primitives(tracking):
    """~230 primitives over the same skeleton (§2.4)."""
    out = []
    for prim in tracking:
        r = prim["radii"]
        aspect = max(r) / min(r)
        k = 5 if aspect > 1.8 else 4 if aspect > 1.35 else 3 if max(r) > 0.1 else 2
        if prim["name"].endswith(("nose", "thumb")):
            k = 1
        out += _split(prim, k)
    return out


def _match_skin(shape_data, tracking_data, n_points=20000):
    """The detailed model with the tracking model's skin: its 14 shape parameters (SHAPE)
    fitted by least squares (Eq. 14-15, points only) to points on the tracking skin at
    the rest state, then baked into the primitives' radii so the defaults stay 1.  The split
    keeps each lone primitive's skin (split_radii) but not the tails of its field, which
    neighbouring primitives add up differently; this fit closes that gap (to a few mm)."""
    import numpy as np

    from . import lm, synthetic
    from .body import from_dict
    from .problem import Options, make_observations
    from .state import StateLayout

    tracking, shape = from_dict(tracking_data), from_dict(shape_data)
    points = synthetic.surface_points(tracking, StateLayout(tracking).default_state(), n_points,
                                      np.random.default_rng(0))
    layout = StateLayout(shape)
    options = Options(coarse_iterations=0, restarts=0, max_iterations=100, reject_distance=0.2,
                      robust_sigma=0.0, part_weighting=False, lambda_free_space=0.0)
    result = lm.solve(shape, make_observations(points=points), layout.default_state(), free="shape",
                      options=options)
    scale = dict(zip(shape.shape_names, result.x[layout.slices["shape"]].tolist(), strict=True))
    for prim in shape_data["primitives"]:
        prim["radii"] = [round(v * (scale[g] if g else 1.0), 6)
                         for v, g in zip(prim["radii"], prim["shape"], strict=True)]
    return shape_data


def build(level):
    data = _build(level)
    return _match_skin(data, _build("tracking")) if level == "shape" else data


def _build(level):
    tracking = _tracking_primitives()
    prims = tracking if level == "tracking" else _shape_primitives(tracking)
    parts = ["pelvis", "torso", "head"]
    for side in ("l", "r"):
        parts += [f"{side}_upper_arm", f"{side}_lower_arm", f"{side}_hand"]
    for side in ("l", "r"):
        parts += [f"{side}_thigh", f"{side}_shin", f"{side}_foot"]
    hip_height = (SKELETON["ankle_height"][0] + SKELETON["shin_length"][0] + SKELETON["thigh_length"][0]) * H
    return {
        "format": FORMAT, "version": VERSION,
        "name": f"default-{level}-{len(prims)}", "level": level, "units": "m",
        "axes": "+Z up, subject faces -Y, subject's left = +X; rest state = T-pose",
        "stature": H,
        "sources": [WINTER, "Plankers & Fua, CVIU 2001, section 2 (model structure)",
                    "primitive sizes and joint limits: estimates for an average adult"],
        "default_root": [0.0, 0.0, round(hip_height, 6), 0.0, 0.0, 0.0],
        "skeleton_parameters": [
            {"name": n, "value": round(f * H, 6), "lower": round(0.5 * f * H, 6),
             "upper": round(1.6 * f * H, 6),
             "source": src} for n, (f, src) in SKELETON.items()],
        "shape_parameters": [{"name": n, "value": 1.0, "lower": 0.4, "upper": 2.5, "doc": d}
                             for n, d in SHAPE.items()],
        "body_parts": parts,
        "joints": _joints(),
        "named_joints": _named(),
        "primitives": prims,
    }


def main(argv=None):
    DATA_DIR.mkdir(exist_ok=True)
    for level, fname in LEVELS.items():
        data = build(level)
        (DATA_DIR / fname).write_text(json.dumps(data, indent=1) + "\n")
        print(f"wrote {DATA_DIR / fname}: {len(data['primitives'])} primitives", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
