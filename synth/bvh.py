"""A small BVH reader: hierarchy, offsets, channels and per-frame Euler rotations, and the
world joint positions by forward kinematics (numpy, vectorised over frames).

BVH rotations are intrinsic in channel order: for ``Zrotation Yrotation Xrotation`` the
local rotation is Rz @ Ry @ Rx (degrees), and a joint's world transform is its parent's
times ``[R_local | offset]`` (the root adds its position channels to its offset).
Positions are in the file's units and axes (CMU: Y up, the Hahne conversion's units of
about 5.6 cm, see `height`).
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError


@dataclass
class BVH:
    """A parsed BVH file.  Joint lists are in file order (parents precede children).

    `end_sites` maps a joint name to the offset of its End Site (if it has one);
    `motion` is the raw [frames, channels] array; `channels[j]` lists joint j's channel
    names and `channel_start[j]` its first column in `motion`.
    """

    names: list
    parents: list            # index of the parent joint, -1 for the root
    offsets: np.ndarray      # [J, 3]
    channels: list
    channel_start: list
    motion: np.ndarray       # [F, C]
    frame_time: float
    end_sites: dict = field(default_factory=dict)

    @property
    def n_frames(self):
        return self.motion.shape[0]

    @property
    def fps(self):
        return 1.0 / self.frame_time

    def index(self, name):
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(f"BVH has no joint {name!r}") from None

    def local_rotations(self, frames=None):
        """Local rotation matrices [F, J, 3, 3] of the selected frames (all by default)."""
        m = self.motion if frames is None else self.motion[frames]
        F, J = m.shape[0], len(self.names)
        R = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
        for j, chans in enumerate(self.channels):
            start = self.channel_start[j]
            for c, ch in enumerate(chans):
                if ch.endswith("rotation"):
                    R[:, j] = R[:, j] @ _axis_rotation(ch[0].lower(), np.radians(m[:, start + c]))
        return R

    def root_positions(self, frames=None):
        """Root position channels [F, 3] (zeros when the root has none)."""
        m = self.motion if frames is None else self.motion[frames]
        pos = np.zeros((m.shape[0], 3))
        start = self.channel_start[0]
        for c, ch in enumerate(self.channels[0]):
            if ch.endswith("position"):
                pos[:, "XYZ".index(ch[0].upper())] = m[:, start + c]
        return pos

    def world_positions(self, frames=None, end_sites=False):
        """World joint positions [F, J, 3] (file axes and units).

        With `end_sites`, also returns {joint name: [F, 3]} of the End Sites.
        """
        R_local = self.local_rotations(frames)
        F, J = R_local.shape[:2]
        R = np.empty_like(R_local)
        P = np.empty((F, J, 3))
        root = self.root_positions(frames)
        for j in range(J):
            p = self.parents[j]
            if p < 0:
                R[:, j] = R_local[:, j]
                P[:, j] = root + self.offsets[j]
            else:
                R[:, j] = R[:, p] @ R_local[:, j]
                P[:, j] = P[:, p] + R[:, p] @ self.offsets[j]
        if not end_sites:
            return P
        ends = {self.names[j]: P[:, j] + R[:, j] @ off for j, off in
                ((self.index(n), o) for n, o in self.end_sites.items())}
        return P, ends

    def rest_positions(self):
        """Joint positions [J, 3] with every rotation and the root position zero."""
        P = np.zeros((len(self.names), 3))
        for j, p in enumerate(self.parents):
            P[j] = self.offsets[j] + (P[p] if p >= 0 else 0.0)
        return P

    def height(self):
        """Rest-pose height: highest End Site minus lowest (file units)."""
        P = self.rest_positions()
        tips = [P[self.index(n)] + o for n, o in self.end_sites.items()]
        pts = np.vstack([P] + tips) if tips else P
        return float(pts[:, 1].max() - pts[:, 1].min())


def _axis_rotation(axis, angle):
    """Rotation matrices [F, 3, 3] about a coordinate axis by angles [F] (radians)."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    i = "xyz".index(axis)
    a, b = (i + 1) % 3, (i + 2) % 3
    out[..., i, i] = 1.0
    out[..., a, a] = c
    out[..., a, b] = -s
    out[..., b, a] = s
    out[..., b, b] = c
    return out


def parse(text, source="<bvh>"):
    """Parse BVH text; raises InputError naming `source` when malformed."""
    tokens = text.split()
    pos = 0

    def take():
        nonlocal pos
        if pos >= len(tokens):
            raise InputError(f"{source}: unexpected end of file", path=str(source))
        pos += 1
        return tokens[pos - 1]

    def expect(word):
        tok = take()
        if tok.upper() != word.upper():
            raise InputError(f"{source}: expected {word!r}, got {tok!r}", path=str(source))

    names, parents, offsets, channels, starts, end_sites = [], [], [], [], [], {}
    n_channels = 0
    try:
        expect("HIERARCHY")
        stack = []       # joint indices of open blocks (-2 = End Site)
        tok = take()
        if tok.upper() != "ROOT":
            raise InputError(f"{source}: expected ROOT, got {tok!r}", path=str(source))
        while True:
            if tok.upper() in ("ROOT", "JOINT"):
                name = take()
                expect("{")
                parent = next((s for s in reversed(stack) if s >= 0), -1)
                names.append(name)
                parents.append(parent)
                expect("OFFSET")
                offsets.append([float(take()) for _ in range(3)])
                expect("CHANNELS")
                k = int(take())
                channels.append([take() for _ in range(k)])
                starts.append(n_channels)
                n_channels += k
                stack.append(len(names) - 1)
            elif tok.upper() == "END":
                take()  # "Site"
                expect("{")
                expect("OFFSET")
                end_sites[names[stack[-1]]] = np.array([float(take()) for _ in range(3)])
                expect("}")
            elif tok == "}":
                stack.pop()
                if not stack:
                    break
            else:
                raise InputError(f"{source}: unexpected token {tok!r} in HIERARCHY", path=str(source))
            tok = take()
        expect("MOTION")
        expect("Frames:")
        n_frames = int(take())
        expect("Frame")
        expect("Time:")
        frame_time = float(take())
        values = np.array(tokens[pos:pos + n_frames * n_channels], dtype=float)
    except ValueError as err:
        raise InputError(f"{source}: malformed number ({err})", path=str(source)) from None
    if values.size != n_frames * n_channels:
        raise InputError(f"{source}: {values.size} motion values, expected {n_frames} frames x "
                         f"{n_channels} channels", path=str(source))
    if frame_time <= 0:
        raise InputError(f"{source}: frame time must be positive", path=str(source))
    return BVH(names=names, parents=parents, offsets=np.array(offsets, float), channels=channels,
               channel_start=starts, motion=values.reshape(n_frames, n_channels), frame_time=frame_time,
               end_sites=end_sites)


def load(path):
    """Read a BVH file."""
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except OSError as err:
        raise InputError(f"cannot read BVH {path}: {err.strerror or err}", path=str(path)) from err
    return parse(text, source=path)
