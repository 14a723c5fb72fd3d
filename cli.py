"""The `./mocap` command line, also registered in Blender as `blender --command mocap ...`.

Each subcommand is (module, function) imported only when it runs, so `--help` stays
instant and nothing heavy (numba, cv2, scipy) loads at start-up.  A subcommand's function
takes the parsed `argparse.Namespace` and returns an exit code.  `MocapError`s are printed
as one clear line and give exit code 2.
"""

import argparse
import importlib
import sys

from .errors import MocapError

# name -> (module relative to this package, function, help, whether it exists inside Blender)
COMMANDS = {
    "demo": ("pipeline", "demo_main", "run the whole pipeline on the bundled demo data", True),
    "calibrate": ("capture.commands", "calibrate_main",
                  "chessboard/ChArUco image pairs -> calibration.toml", True),
    "points": ("capture.commands", "points_main",
               "write per-frame 3-D points (PLY) and silhouette rays of a sequence", True),
    "track": ("pipeline", "track_main", "track and fit a sequence, write results", True),
    "bench": ("bench", "bench_main", "run benchmarks (solver, capture, track, accuracy)", False),
    "synth": ("synth.commands", "synth_main",
              "render a synthetic calibrated sequence with ground truth (bpy + Cycles)", False),
    "package": ("tools.package", "package_main",
                "download the bundled wheels and build the per-platform extension zips", False),
    "test": ("tools.devtest", "test_main", "ruff check + the whole test suite", False),
}


def _add_arguments(name, sub):
    """Arguments of each subcommand (kept here so --help needs no heavy import)."""
    if name == "demo":
        sub.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
        sub.add_argument("--quiet", action="store_true", help="no progress bars")
    elif name == "calibrate":
        sub.add_argument("images", help="folder with left*/right* (or <cam>/...) chessboard images,"
                         " or an OpenCV stereo_calib.xml image list")
        sub.add_argument("--out", required=True, help="calibration.toml to write")
        sub.add_argument("--board", default="9x6", help="inner corners, COLSxROWS (default 9x6)")
        sub.add_argument("--square", type=float, default=0.025,
                         help="square size in metres (default 0.025)")
        sub.add_argument("--charuco", default="",
                         help="ChArUco dictionary name (e.g. DICT_5X5_100) instead of a chessboard")
        sub.add_argument("--marker", type=float, default=0.0,
                         help="ChArUco marker size in metres")
        sub.add_argument("--cameras", default="left,right", help="camera names (default left,right)")
    elif name == "points":
        sub.add_argument("sequence", help="sequence folder (see README: Input)")
        sub.add_argument("--out", required=True, help="output folder")
        sub.add_argument("--frames", default="", help="A:B frame range (default: all)")
        sub.add_argument("--quiet", action="store_true", help="no progress bars")
    elif name == "track":
        sub.add_argument("sequence", help="sequence folder (see README: Input)")
        sub.add_argument("--out", required=True, help="output folder")
        sub.add_argument("--init", default="", help="initialisation JSON (default: SEQ/init.json)")
        sub.add_argument("--frames", default="", help="A:B frame range (default: all)")
        sub.add_argument("--no-fit", action="store_true", help="tracking only, no global fit")
        sub.add_argument("--quiet", action="store_true", help="no progress bars")
    elif name == "bench":
        sub.add_argument("names", nargs="*", help="benchmarks to run (default: all)")
        sub.add_argument("--json", action="store_true", help="print one JSON object")
        sub.add_argument("--quick", action="store_true", help="small CI-sized versions")
    elif name == "synth":
        sub.add_argument("--out", required=True, help="sequence folder to write")
        sub.add_argument("--motion", default="walk",
                         help="walk | arms | fast | cmu[:PATH.bvh] (default walk)")
        sub.add_argument("--frames", default="0:40", help="A:B frame range of the motion (default 0:40)")
        sub.add_argument("--fps", type=float, default=25.0, help="frame rate of the sequence (default 25)")
        sub.add_argument("--rig", default="stereo", choices=("stereo", "ring4"),
                         help="stereo: the pair (+ side camera); ring4: 4 portrait cameras 60 deg apart with"
                         " lens distortion, a second person behind, no clean plate (default stereo)")
        sub.add_argument("--resolution", default="",
                         help="WxH (default 640x480; ring4: 1080x1920)")
        sub.add_argument("--cameras", type=int, default=2, help="2 (stereo pair) or 3 (+ third camera)")
        sub.add_argument("--baseline", type=float, default=0.4, help="stereo baseline in m (default 0.4)")
        sub.add_argument("--distance", type=float, default=None,
                         help="camera distance in m (default 3.5; ring4: ring radius 3.2)")
        sub.add_argument("--noise", type=float, default=0.0, help="image noise sigma in grey levels")
        sub.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel (default 16)")
        sub.add_argument("--seed", type=int, default=0,
                         help="random seed of the true body and noise (default 0; -1: the default body)")
        sub.add_argument("--level", default="tracking", choices=("tracking", "shape"),
                         help="the body model rendered (default tracking)")
        sub.add_argument("--format", default="jpg", choices=("jpg", "png"), help="image files (default jpg)")
        sub.add_argument("--no-depth", action="store_true", help="do not write depth images")
        sub.add_argument("--quiet", action="store_true", help="no progress bars")
    elif name == "package":
        sub.add_argument("--out", default="dist", help="output folder for the zips (default dist)")
        sub.add_argument("--platforms", default="",
                         help="comma-separated subset, e.g. linux-x64 (default: all)")
    elif name == "test":
        sub.add_argument("pytest_args", nargs=argparse.REMAINDER,
                         help="extra arguments passed to pytest")


def build_parser(in_blender=False):
    parser = argparse.ArgumentParser(
        prog="blender --command mocap" if in_blender else "./mocap",
        description="Metaball Mocap: markerless motion capture with articulated metaball "
                    "bodies (Plankers & Fua 2001).")
    subs = parser.add_subparsers(dest="command", metavar="<subcommand>")
    for name, (_mod, _fn, help_text, blender_ok) in COMMANDS.items():
        if in_blender and not blender_ok:
            continue
        _add_arguments(name, subs.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv=None, in_blender=False):
    parser = build_parser(in_blender)
    args, extra = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    if extra:
        if args.command != "test":
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        args.pytest_args = list(args.pytest_args or []) + extra  # ./mocap test -x -k name
    if not args.command:
        parser.print_help()
        return 0
    module_name, function_name = COMMANDS[args.command][:2]
    module = importlib.import_module("." + module_name, __package__)
    try:
        return int(getattr(module, function_name)(args) or 0)
    except MocapError as err:
        print(f"mocap {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mocap {args.command}: cancelled", file=sys.stderr)
        return 130


def blender_command(argv):
    """Entry point for `bpy.utils.register_cli_command('mocap', ...)`."""
    try:
        return main(list(argv), in_blender=True)
    except SystemExit as exit_:  # argparse's --help and usage errors
        return exit_.code if isinstance(exit_.code, int) else 1


if __name__ == "__main__":
    sys.exit(main())
