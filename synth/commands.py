"""`./mocap synth`: render a synthetic calibrated sequence with ground truth."""

from ..progress import TerminalProgress
from .generate import generate, parse_range, parse_resolution


def synth_main(args):
    frames = parse_range(getattr(args, "frames", "0:40"))
    info = generate(args.out, motion=args.motion, frames=frames, fps=args.fps,
                    resolution=parse_resolution(args.resolution) if args.resolution else None,
                    n_cameras=args.cameras, rig=args.rig,
                    baseline=args.baseline, distance=args.distance, noise=args.noise, samples=args.samples,
                    seed=args.seed, depth=not args.no_depth, image_ext="." + args.format, level=args.level,
                    progress=TerminalProgress("synth", quiet=args.quiet))
    if not args.quiet:
        print(f"wrote {args.out}: {info['n_frames']} frames x {len(info['cameras'])} cameras, "
              f"{info['seconds_per_image']:.2f} s per image, {info['seconds_total']:.0f} s total")
    return 0
