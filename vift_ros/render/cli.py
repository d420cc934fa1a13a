"""`vift_render_kitti`: synthetic camera-2 images along real KITTI ground-truth paths, as a KITTI root."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vift_ros.render.gl import ContextError
from vift_ros.render.root import NATIVE_SIZES, RenderError, parse_frames, parse_size, render_kitti

PROG = 'vift_render_kitti'


def _argument(parse):
    def convert(text: str):
        try:
            return parse(text)
        except RenderError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
    return convert


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description='Render synthetic left colour (image_2) frames of a procedural street world along the real '
                    'ground-truth camera paths of KITTI odometry sequences, and write them with the real times, '
                    'poses and IMU as a KITTI root (readable by vift_kitti_to_bag, vift_eval, vift_train). The '
                    'seed changes the world, never the trajectory; same seed and options, same bytes.',
        epilog=f'example: {PROG} --sequences 05 07 --frames 0:300 --seed 1 --out data/kitti_render_s1 '
               '--size 320x96')
    parser.add_argument('--kitti-root', type=Path, default=Path('data/kitti'),
                        help='folder with poses/XX.txt, sequences/XX/times.txt and imus/XX.mat (default: '
                             '%(default)s)')
    parser.add_argument('--sequences', nargs='+', required=True, metavar='XX',
                        help=f'sequences to render ({", ".join(sorted(NATIVE_SIZES))}: the shipped calibrations)')
    parser.add_argument('--frames', type=_argument(parse_frames), metavar='START:STOP',
                        help='render only these frames of every sequence (renumbered from 0; times, poses and '
                             'IMU rows 10*START .. 10*(STOP-1) go with them)')
    parser.add_argument('--seed', type=int, default=0, help='world seed (default: %(default)s)')
    parser.add_argument('--out', type=Path, required=True, help='KITTI root to create')
    parser.add_argument('--size', type=_argument(parse_size), metavar='WxH',
                        help='image size; the intrinsics in calib.txt are scaled to it (default: the sequence\'s '
                             'own, 1241x376 for 00-02, 1242x375 for 03, 1226x370 for 04-10)')
    parser.add_argument('--camera-effects', type=int, metavar='SEED',
                        help='see every sequence through a camera drawn with this seed (grey or colour, exposure, '
                             'gamma, sensor noise, motion blur, vignetting, JPEG; vift_ros.render.camera_effects; '
                             'its settings in sequences/XX/camera.json); default: the frames as rendered')
    parser.add_argument('--overwrite', action='store_true', help='replace an existing non-empty --out')
    parser.add_argument('--quiet', action='store_true', help='no progress bar and no summary')
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        summaries = render_kitti(args.kitti_root, args.sequences, args.out, seed=args.seed, frames=args.frames,
                                 size=args.size, overwrite=args.overwrite, progress=not args.quiet,
                                 camera_effects=args.camera_effects)
    except (RenderError, ContextError) as err:
        print(f'{PROG}: error: {err}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'{PROG}: interrupted, nothing written to {args.out}', file=sys.stderr)
        return 130
    if not args.quiet:
        for s in summaries:
            print(f'{args.out}: sequence {s.sequence}, frames {s.frames.start}:{s.frames.stop} ({len(s.frames)}), '
                  f'{s.size[0]}x{s.size[1]}, {s.seconds:.1f} s ({s.frames_per_s:.1f} frames/s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
