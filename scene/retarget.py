"""Retargeting (bpy): the add-on's tracked motion onto another armature, baked as keyframes.

Mapping
  ``{source bone: target bone}``.  Presets for Rigify's human metarig (``RIGIFY``), Mixamo
  (``MIXAMO``, any ``<prefix>:`` such as ``mixamorig:``) and CMU / BVH naming (``CMU``: the
  cgspeed BVH conversion of the CMU database as imported by Blender's BVH importer), and an
  automatic mapping (`auto_mapping`) from bone names (side + role keywords) checked against
  the hierarchy (a mapped bone's target must descend from its mapped parent's target); the
  spine / chest / hips the names leave open are found from the hierarchy (chest = common
  ancestor of the clavicles, hips = common ancestor of the thighs).

Limb vector of a mapped pair (s, t)
  From the bone's head to the head of the bone its limb leads to: for the source, its child
  whose head is the source bone's tail (the next joint); for the target, the target of that
  child.  A leaf (or a child that is not mapped) uses the bone's own head -> tail.  This is
  immune to arbitrary tails (BVH zero-length bones, Rigify's disconnected bones, rolls).

Transfer (per mapped bone, world space, parents first)
  * Rest alignment: ``G`` rotates the target's rest body frame (lateral = left minus right
    thigh head, up = hips -> chest) onto the source's (identity when both face the same
    way); per bone ``A_t = arc(G r_t -> r_s) G`` — the shortest-arc swing taking the
    target's rest limb vector onto the source's, no twist — so ``A_t r_t = r_s`` and T-pose
    vs A-pose and any bone roll are compensated.
  * Pose: with the source bone's world rotation change ``Q_s = R_s(f) R_s(rest)^T`` the
    target's world rotation is ``R_t(f) = Q_s A_t R_t(rest)``; its limb vector then points
    exactly along the source's (``Q_s r_s``), and the limb's twist follows the source's.
  * Pose-bone values: ``basis = (M_parent B_parent^-1 B)^-1 M`` (B rest, M posed armature
    matrices; standard inheritance), rotation only, so bone lengths and offsets stay the
    target's; unmapped bones keep their rest (identity basis).
  * Root motion: the target root's head moves by the source root's displacement from its
    rest position times leg length ratio ``k = (thigh + shin)_target / (thigh + shin)_source``
    (the mapped legs' limb vectors, both legs averaged; hips heights when legs are unmapped).

The result is one action on the target (``"<target> Retarget"``, replaced on re-run) keyed at
every source frame: ``rotation_quaternion`` of every bone, ``location`` of the root.
"""

import re

import bpy
import numpy as np
from mathutils import Matrix

from ..errors import InputError
from . import animation

SIDES = ("l", "r")

#: Our body model's articulations -> canonical roles (side prefix l_/r_).
SOURCE_ROLES = {
    "pelvis": "hips", "spine1": "spine", "spine2": "chest", "neck": "neck", "head": "head",
    "l_clavicle": "clavicle.l", "l_shoulder": "upperarm.l", "l_elbow": "forearm.l", "l_wrist": "hand.l",
    "r_clavicle": "clavicle.r", "r_shoulder": "upperarm.r", "r_elbow": "forearm.r", "r_wrist": "hand.r",
    "l_hip": "thigh.l", "l_knee": "shin.l", "l_ankle": "foot.l",
    "r_hip": "thigh.r", "r_knee": "shin.r", "r_ankle": "foot.r",
}

PRESETS = {
    "RIGIFY": {
        "pelvis": "spine", "spine1": "spine.001", "spine2": "spine.003", "neck": "spine.004",
        "head": "spine.006",
        "l_clavicle": "shoulder.L", "l_shoulder": "upper_arm.L", "l_elbow": "forearm.L", "l_wrist": "hand.L",
        "r_clavicle": "shoulder.R", "r_shoulder": "upper_arm.R", "r_elbow": "forearm.R", "r_wrist": "hand.R",
        "l_hip": "thigh.L", "l_knee": "shin.L", "l_ankle": "foot.L",
        "r_hip": "thigh.R", "r_knee": "shin.R", "r_ankle": "foot.R",
    },
    "MIXAMO": {
        "pelvis": "Hips", "spine1": "Spine", "spine2": "Spine2", "neck": "Neck", "head": "Head",
        "l_clavicle": "LeftShoulder", "l_shoulder": "LeftArm", "l_elbow": "LeftForeArm",
        "l_wrist": "LeftHand", "r_clavicle": "RightShoulder", "r_shoulder": "RightArm",
        "r_elbow": "RightForeArm",
        "r_wrist": "RightHand",
        "l_hip": "LeftUpLeg", "l_knee": "LeftLeg", "l_ankle": "LeftFoot",
        "r_hip": "RightUpLeg", "r_knee": "RightLeg", "r_ankle": "RightFoot",
    },
}
# CMU / BVH naming is Mixamo's without the prefix, but for the spine: Spine1 (zero length: Neck
# and the shoulders start at its head) stays unmapped
PRESETS["CMU"] = dict(PRESETS["MIXAMO"], spine1="LowerBack", spine2="Spine")

MAPPINGS = ("AUTO", *PRESETS)

_EXCLUDE = {
    "finger", "fingers", "thumb", "index", "middle", "ring", "pinky", "toe", "toes", "end", "twist", "ik",
    "pole", "target", "mch", "org", "eye", "jaw", "ear", "breast", "heel", "nose", "lip", "tongue", "teeth",
    "brow", "lid", "cheek", "forehead", "temple", "chin", "palm", "hair", "tail", "prop", "roll", "tweak",
    "site", "nub", "tip", "helper", "ctrl", "control", "top", "pelvisl", "hand1", "thumb1",
}
_SIDE_TOKENS = {"l": "l", "left": "l", "r": "r", "right": "r"}


# --------------------------------------------------------------------------- naming


def _tokens(name):
    name = name.split(":")[-1].split("|")[-1]
    name = re.sub(r"([a-z0-9])([A-Z])", r"\1 \2", name)
    name = re.sub(r"([A-Z]+)([A-Z][a-z])", r"\1 \2", name)
    return [t for t in re.split(r"[^a-zA-Z0-9]+", name.lower()) if t]


def classify(name):
    """Canonical role of a bone name ("thigh.l", "chest", ...) or None."""
    toks = _tokens(name)
    if not toks or any(t in _EXCLUDE or re.fullmatch(r"(finger|thumb|index|toe)\d*", t) for t in toks):
        return None
    side = None
    rest = []
    for i, t in enumerate(toks):
        if t in _SIDE_TOKENS and (len(toks) > 1):
            side = _SIDE_TOKENS[t]
        elif re.fullmatch(r"[lr]\d*", t) and i in (0, len(toks) - 1) and len(toks) > 1:
            side = t[0]
        else:
            rest.append(t)
    # prefixes such as LHipJoint / LeftUpLeg glued to the side letter
    j = "".join(rest)
    if side is None and re.fullmatch(r"(left|right)[a-z0-9]+", j):
        side, j = j[0], re.sub(r"^(left|right)", "", j)
    j = re.sub(r"\d+$", "", j)
    if side is not None:
        if "forearm" in j or "lowerarm" in j or "elbow" in j or j == "radius":
            role = "forearm"
        elif j in ("arm", "upperarm", "humerus") or "upperarm" in j:
            role = "upperarm"
        elif j in ("hand", "wrist"):
            role = "hand"
        elif j in ("clavicle", "collar", "shoulder", "collarbone"):
            role = "clavicle"
        elif j in ("thigh", "upleg", "upperleg", "femur", "hip"):
            role = "thigh"
        elif j in ("shin", "calf", "knee", "lowerleg", "leg", "tibia", "crus"):
            role = "shin"
        elif j in ("foot", "ankle"):
            role = "foot"
        else:
            return None
        return f"{role}.{side}"
    if j in ("hips", "hip", "pelvis"):
        return "hips"
    if j.startswith("neck"):
        return "neck"
    if j == "head":
        return "head"
    if j in ("chest", "upperchest", "thorax", "upperspine"):
        return "chest"
    if j.startswith("spine") or j in ("lowerback", "back", "torso", "abdomen", "waist"):
        return "spine"
    return None


def _depth(bone):
    d = 0
    while bone.parent is not None:
        bone, d = bone.parent, d + 1
    return d


def _is_ancestor(anc, bone):
    b = bone.parent
    while b is not None:
        if b == anc:
            return True
        b = b.parent
    return False


def _common_ancestor(a, b):
    chain = []
    x = a
    while x is not None:
        chain.append(x)
        x = x.parent
    y = b
    while y is not None:
        if y in chain:
            return y
        y = y.parent
    return None


def source_roles(source):
    """{source bone: role}: our articulations' roles, else classified by name."""
    names = [b.name for b in source.data.bones]
    if all(n in names for n in ("pelvis", "l_hip", "l_shoulder")):
        return {n: SOURCE_ROLES[n] for n in names if n in SOURCE_ROLES}
    out = {}
    for b in source.data.bones:
        role = classify(b.name)
        if role is not None and role not in out.values():
            out[b.name] = role
    return out


def auto_mapping(source, target):
    """{source bone: target bone} from names and hierarchy (see the module docstring)."""
    bones = target.data.bones
    found = {}
    for b in sorted(bones, key=_depth):
        role = classify(b.name)
        if role is not None and role not in found:       # the shallowest bone of each role
            found[role] = b
    # several "spine" bones: keep them in depth order for spine / chest
    spines = [b for b in sorted(bones, key=_depth) if classify(b.name) == "spine"]
    arms = [found.get(f"clavicle.{s}") or found.get(f"upperarm.{s}") for s in SIDES]
    legs = [found.get(f"thigh.{s}") for s in SIDES]
    if "chest" not in found and all(arms):
        c = _common_ancestor(arms[0].parent or arms[0], arms[1].parent or arms[1])
        if c is not None:
            found["chest"] = c
    if "hips" not in found and all(legs):
        h = _common_ancestor(legs[0], legs[1])
        if h is not None:
            found["hips"] = h
    if "spine" in found and found.get("chest") == found["spine"]:
        del found["spine"]
    if "hips" in found and "chest" in found:
        path = []
        x = found["chest"].parent
        while x is not None and x != found["hips"]:
            path.append(x)
            x = x.parent
        if x == found["hips"] and path:
            found["spine"] = path[-1]                   # the first bone above the hips
        elif "spine" in found and not _is_ancestor(found["hips"], found["spine"]):
            del found["spine"]
    elif spines and "chest" not in found and len(spines) > 1:
        found["chest"] = spines[-1]
    if "chest" in found and ("neck" not in found or "head" not in found):
        # the chest's side-less child chain that is not an arm: neck first, head its last bone
        arm_roots = {b for b in arms if b is not None}
        for c in found["chest"].children:
            if classify(c.name) not in (None, "spine", "neck", "head") or c in arm_roots:
                continue
            if any(_is_ancestor(c, a) for a in arm_roots) or not c.children:
                continue
            chain = [c]
            while True:
                nxt = [k for k in chain[-1].children if classify(k.name) in ("spine", "neck", "head")]
                if len(nxt) != 1:
                    break
                chain.append(nxt[0])
            if len(chain) >= 2:
                found.setdefault("neck", chain[0])
                found.setdefault("head", chain[-1])
                break
    roles = source_roles(source)
    mapping = {}
    for s, role in roles.items():
        if role in found:
            mapping[s] = found[role].name
    mapping = _consistent(source, target, mapping)
    # a target whose limb vector is degenerate (e.g. a zero-length BVH chest whose children
    # start at its head): use its unmapped parent instead when that keeps the hierarchy
    size = max((b.length for b in bones), default=1.0)
    used = set(mapping.values())
    for sb, _se, t, te in limb_pairs(source, mapping):
        if np.linalg.norm(_rest_limb(target, t, te)[1]) > 1e-3 * size:
            continue
        par = bones[t].parent
        src_par = source.data.bones[sb].parent
        if par is None or par.name in used or src_par is None or src_par.name not in mapping:
            continue
        if not _is_ancestor(bones[mapping[src_par.name]], par):
            continue
        used.discard(t)
        mapping[sb] = par.name
        used.add(par.name)
    return _consistent(source, target, mapping)


def _consistent(source, target, mapping):
    """Drop pairs whose target does not descend from the target of the nearest mapped
    source ancestor, and targets used twice."""
    out, used = {}, set()
    for sb in sorted(source.data.bones, key=_depth):
        t = mapping.get(sb.name)
        if t is None or t in used or t not in target.data.bones:
            continue
        anc = sb.parent
        while anc is not None and anc.name not in out:
            anc = anc.parent
        if anc is not None and not _is_ancestor(target.data.bones[out[anc.name]], target.data.bones[t]):
            continue
        out[sb.name] = t
        used.add(t)
    return out


def preset_mapping(preset, source, target):
    """The preset's pairs present in both armatures (Mixamo: any ``prefix:`` on the target)."""
    if preset not in PRESETS:
        raise InputError(f"unknown mapping {preset!r} (use {', '.join(MAPPINGS)})")
    by_suffix = {}
    for b in target.data.bones:
        by_suffix.setdefault(b.name.split(":")[-1], b.name)
    out = {}
    for s, t in PRESETS[preset].items():
        if s not in source.data.bones:
            continue
        if t in target.data.bones:
            out[s] = t
        elif t in by_suffix:
            out[s] = by_suffix[t]
    return out


def mapping_for(mode, source, target, pairs=None):
    """The mapping of `mode` ('AUTO', a preset, or 'CUSTOM' with `pairs` [(source, target)])."""
    if mode == "AUTO":
        m = auto_mapping(source, target)
    elif mode == "CUSTOM":
        m = {s: t for s, t in (pairs or ()) if s and t}
        bad = [s for s in m if s not in source.data.bones]
        bad += [t for t in m.values() if t not in target.data.bones]
        if bad:
            raise InputError(f"mapping names bones that do not exist: {bad}")
    else:
        m = preset_mapping(mode, source, target)
    if len(m) < 2:
        raise InputError(f"{mode} mapping finds only {len(m)} bones of {source.name!r} in {target.name!r}; "
                         "pick another preset or edit the mapping")
    return m


# --------------------------------------------------------------------------- geometry helpers


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def _arc(a, b):
    """Shortest-arc rotation (3x3) taking unit vector a onto unit vector b."""
    a, b = _unit(a), _unit(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-10:
        # 180 degrees about any axis perpendicular to a
        p = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(p) < 1e-6:
            p = np.cross(a, [0.0, 1.0, 0.0])
        p = _unit(p)
        return 2.0 * np.outer(p, p) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _rot(M):
    """Rotation part of a 4x4 (scale removed)."""
    R = np.array(M, float)[:3, :3]
    return R / np.linalg.norm(R, axis=0)


def _frame(lateral, up):
    x = _unit(lateral)
    z = _unit(up - np.dot(up, x) * x)
    return np.column_stack([x, np.cross(z, x), z])


def _np(m):
    return np.array([list(r) for r in m], float)


def limb_children(source, mapping):
    """{source bone: the source bone its limb leads to (head at its tail) or None}."""
    out = {}
    for b in source.data.bones:
        if b.name not in mapping:
            continue
        best, dist = None, np.inf
        for c in b.children:
            d = (c.head_local - b.tail_local).length
            if c.name in mapping and d < dist:
                best, dist = c.name, d
        out[b.name] = best if dist < max(1e-4, 0.05 * b.length) else None
    return out


def limb_pairs(source, mapping):
    """[(source bone, source limb end, target bone, target limb end)]; an end is a bone name
    (its head) or None (the bone's own tail)."""
    ch = limb_children(source, mapping)
    return [(s, ch[s], t, mapping[ch[s]] if ch[s] is not None else None) for s, t in mapping.items()]


def _rest_limb(arm, bone, end):
    W = _np(arm.matrix_world)
    b = arm.data.bones[bone]
    head = W[:3, :3] @ np.array(b.head_local) + W[:3, 3]
    if end is None:
        tip = W[:3, :3] @ np.array(b.tail_local) + W[:3, 3]
    else:
        tip = W[:3, :3] @ np.array(arm.data.bones[end].head_local) + W[:3, 3]
    return head, tip - head


def _leg_length(arm, pairs, side_bones):
    total, n = 0.0, 0
    for hip, knee in side_bones:
        if hip in pairs and knee in pairs:
            total += np.linalg.norm(_rest_limb(arm, *pairs[hip])[1])
            total += np.linalg.norm(_rest_limb(arm, *pairs[knee])[1])
            n += 1
    return total / n if n else None


# --------------------------------------------------------------------------- retarget


def _source_frames(source, frame_range):
    if frame_range is not None:
        return list(range(int(frame_range[0]), int(frame_range[1]) + 1))
    anim = source.animation_data
    if anim is None or anim.action is None:
        raise InputError(f"source armature {source.name!r} has no animation: track first")
    a, b = animation.frame_range(anim.action, source)
    return list(range(int(a), int(b) + 1))


def retarget(source, target, mapping, *, frame_range=None, scene=None, action_name=None, scale_root=True):
    """Bake `source`'s animation onto `target` through `mapping` (see the module docstring).
    Returns (action, info) with info = {"frames", "mapped", "root", "scale"}."""
    if source is None or source.type != 'ARMATURE' or target is None or target.type != 'ARMATURE':
        raise InputError("retarget needs a source and a target armature")
    if source == target:
        raise InputError("retarget: source and target are the same armature")
    scene = scene if scene is not None else bpy.context.scene
    frames = _source_frames(source, frame_range)
    mapping = {s: t for s, t in mapping.items() if s in source.data.bones and t in target.data.bones}
    if not mapping:
        raise InputError("retarget: empty mapping")
    Ws, Wt = _np(source.matrix_world), _np(target.matrix_world)
    Ws_R, Wt_R = _rot(Ws), _rot(Wt)
    limbs = limb_pairs(source, mapping)
    src_limb = {s: (s, se) for s, se, _t, _te in limbs}
    tgt_limb = {s: (t, te) for s, _se, t, te in limbs}

    # --- rest alignment G (target body frame -> source body frame)
    G = np.eye(3)
    roles = source_roles(source)
    by_role = {r: s for s, r in roles.items() if s in mapping}
    legs_and_hips = all(k in by_role for k in ("thigh.l", "thigh.r", "hips"))
    if legs_and_hips and ("chest" in by_role or "neck" in by_role):
        up_end = by_role.get("chest") or by_role.get("neck")

        def body_frame(arm, names):
            W = _np(arm.matrix_world)
            p = {k: W[:3, :3] @ np.array(arm.data.bones[v].head_local) + W[:3, 3] for k, v in names.items()}
            return _frame(p["l"] - p["r"], p["up"] - p["hips"])

        Fs = body_frame(source, {"l": by_role["thigh.l"], "r": by_role["thigh.r"], "hips": by_role["hips"],
                                 "up": up_end})
        Ft = body_frame(target, {"l": mapping[by_role["thigh.l"]], "r": mapping[by_role["thigh.r"]],
                                 "hips": mapping[by_role["hips"]], "up": mapping[up_end]})
        G = Fs @ Ft.T

    # --- per mapped bone rest data
    src_rest_R = {s: Ws_R @ _rot(source.data.bones[s].matrix_local) for s in mapping}
    tgt_rest_R = {s: Wt_R @ _rot(target.data.bones[t].matrix_local) for s, t in mapping.items()}
    A = {}
    for s in mapping:
        rs = _rest_limb(source, *src_limb[s])[1]
        rt = _rest_limb(target, *tgt_limb[s])[1]
        if np.linalg.norm(rs) < 1e-9 or np.linalg.norm(rt) < 1e-9:
            A[s] = G
        else:
            A[s] = _arc(G @ rt, rs) @ G

    # --- root and its motion scale
    src_root = next((b.name for b in sorted(source.data.bones, key=_depth) if b.name in mapping), None)
    tgt_root = mapping[src_root]
    k = 1.0
    if scale_root:
        legs = [(f"{s}_hip", f"{s}_knee") for s in SIDES]
        if not all(n in source.data.bones for pair in legs for n in pair):
            legs = [(by_role.get(f"thigh.{s}"), by_role.get(f"shin.{s}")) for s in SIDES]
        ls = _leg_length(source, src_limb, legs)
        lt = _leg_length(target, tgt_limb, legs)
        if ls and lt:
            k = lt / ls
        else:
            hs = (Ws @ np.append(np.array(source.data.bones[src_root].head_local), 1.0))[2]
            ht = (Wt @ np.append(np.array(target.data.bones[tgt_root].head_local), 1.0))[2]
            k = ht / hs if abs(hs) > 1e-6 and ht > 0 else 1.0
    src_root_rest = (Ws @ np.append(np.array(source.data.bones[src_root].head_local), 1.0))[:3]
    tgt_root_rest = (Wt @ np.append(np.array(target.data.bones[tgt_root].head_local), 1.0))[:3]

    # --- sample the source
    F = len(frames)
    src_R = {s: np.empty((F, 3, 3)) for s in mapping}
    root_pos = np.empty((F, 3))
    current = scene.frame_current
    try:
        for i, f in enumerate(frames):
            scene.frame_set(f)
            W = _np(source.matrix_world)
            WR = _rot(W)
            for s in mapping:
                pb = source.pose.bones[s]
                src_R[s][i] = WR @ _rot(pb.matrix)
            root_pos[i] = W[:3, :3] @ np.array(source.pose.bones[src_root].head) + W[:3, 3]
    finally:
        scene.frame_set(current)

    # --- target pose-bone values, parents first
    t_to_s = {t: s for s, t in mapping.items()}
    bones = sorted(target.data.bones, key=_depth)
    B = {b.name: _np(b.matrix_local) for b in bones}
    Wt_inv = np.linalg.inv(Wt)
    rots = {b.name: np.empty((F, 4)) for b in bones}
    locs = np.zeros((F, 3))
    for i in range(F):
        M = {}
        for b in bones:
            name = b.name
            par = b.parent.name if b.parent is not None else None
            base = B[name] if par is None else M[par] @ np.linalg.inv(B[par]) @ B[name]
            s = t_to_s.get(name)
            if s is None:
                M[name] = base
                rots[name][i] = (1.0, 0.0, 0.0, 0.0)
                continue
            Q = src_R[s][i] @ src_rest_R[s].T
            R_world = Q @ A[s] @ tgt_rest_R[s]
            desired = base.copy()
            desired[:3, :3] = Wt_R.T @ R_world
            if name == tgt_root:
                p_world = tgt_root_rest + k * (root_pos[i] - src_root_rest)
                desired[:3, 3] = (Wt_inv @ np.append(p_world, 1.0))[:3]
            basis = np.linalg.inv(base) @ desired
            q = Matrix([list(map(float, r)) for r in basis[:3, :3]]).to_quaternion()
            rots[name][i] = (q.w, q.x, q.y, q.z)
            if name == tgt_root:
                locs[i] = basis[:3, 3]
            M[name] = base @ basis
    for pb in target.pose.bones:
        if pb.name != tgt_root:
            pb.location = (0.0, 0.0, 0.0)
        pb.scale = (1.0, 1.0, 1.0)
    action = animation.write_pose_keyframes(target, frames, rots, locs, root_bone=tgt_root,
                                            root_space="LOCAL",
                                            action_name=action_name or f"{target.name} Retarget")
    action["metaball_mocap"] = True
    return action, {"frames": frames, "mapped": dict(mapping), "root": (src_root, tgt_root), "scale": k}


def limb_directions(arm, limbs, frames, scene=None):
    """(F, n, 3) unit world limb vectors of `limbs` [(bone, end bone or None)] at `frames`,
    read from the evaluated pose (heads; a None end = the bone's tail)."""
    scene = scene if scene is not None else bpy.context.scene
    out = np.empty((len(frames), len(limbs), 3))
    current = scene.frame_current
    try:
        for i, f in enumerate(frames):
            scene.frame_set(int(f))
            W = _np(arm.matrix_world)
            for j, (b, e) in enumerate(limbs):
                pb = arm.pose.bones[b]
                tip = pb.tail if e is None else arm.pose.bones[e].head
                v = W[:3, :3] @ (np.array(tip) - np.array(pb.head))
                out[i, j] = _unit(v)
    finally:
        scene.frame_set(current)
    return out
