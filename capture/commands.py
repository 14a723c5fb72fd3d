"""`./mocap calibrate` and `./mocap points` (wired in cli.py)."""

import numpy as np

from ..progress import TerminalProgress


def calibrate_main(args):
    """Board images -> calibration.toml; prints the stereo RMS reprojection error."""
    from . import calibrate, calibration

    board = calibrate.Board.parse(args.board, args.square, args.charuco, args.marker)
    names = [n.strip() for n in args.cameras.split(",") if n.strip()]
    rig = calibrate.calibrate(args.images, board, names, progress=TerminalProgress("calibrate"))
    calibration.save(rig, args.out)
    print(f"{args.out}: {len(rig)} cameras, stereo RMS reprojection error {rig.metadata['error']:.3f} px")
    return 0


def parse_frames(text, n_frames):
    """``A:B`` (either side optional, B exclusive, negative from the end) -> range of frame indices."""
    from ..errors import InputError

    if not text:
        return range(n_frames)
    try:
        a, _, b = text.partition(":")
        piece = slice(int(a) if a.strip() else None, int(b) if b.strip() else None) if _ else int(a)
    except ValueError:
        raise InputError(f"--frames must be A:B (got {text!r})") from None
    frames = range(n_frames)[piece] if isinstance(piece, slice) else range(n_frames)[piece:piece + 1]
    if len(frames) == 0:
        raise InputError(f"--frames {text} selects no frame of the {n_frames} in the sequence")
    return frames


def points_main(args):
    """SEQ -> OUT/points/NNNNNN.ply (world frame, metres, colour) and OUT/rays/NNNNNN.json."""
    import json
    import os

    from . import observations, sequence
    from .files import write_atomic

    seq = sequence.open(args.sequence)
    frames = parse_frames(args.frames, len(seq))
    params = observations.params_for(seq)
    os.makedirs(os.path.join(args.out, "points"), exist_ok=True)
    os.makedirs(os.path.join(args.out, "rays"), exist_ok=True)
    progress = TerminalProgress("points", args.quiet)
    counts, empty = [], []
    for obs in observations.sequence_observations(seq, frames, params, progress=progress):
        ply = os.path.join(args.out, "points", f"{obs.frame:06d}.ply")
        observations.write_ply(ply, obs.points, obs.colours)
        rays = {cam: {"origin": r.origins[0].tolist() if len(r) else None,
                      "directions": r.directions.round(7).tolist(), "pixels": r.pixels.tolist()}
                for cam, r in obs.rays.items()}
        write_atomic(os.path.join(args.out, "rays", f"{obs.frame:06d}.json"),
                     json.dumps({"frame": obs.frame, "flags": obs.flags, "cameras": rays}))
        counts.append(len(obs.points))
        if obs.empty:
            empty.append(obs.frame)
    if not args.quiet:
        print(f"{args.out}: {len(counts)} frames, {int(np.mean(counts)) if counts else 0} points per frame"
              + (f", no foreground points in frame(s) {empty[:10]}" if empty else ""))
    return 0
