"""`./mocap calibrate` and `./mocap points` (wired in cli.py)."""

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
