#!/usr/bin/env python3
"""Package a vift_train run as vift_ros/checkpoints/packaged/vio_rendered.pt (compact storage, what it was trained
on), or with --speed-noise a visual-only run as the speed sensor of the inertial filter:
vift_ros/checkpoints/packaged/vio_ekf_rendered.pt (--refit: a packaged fused VIO, its filter and network as stored,
with new noise)."""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vift_ros.checkpoints.format import STORAGES  # noqa: E402
from vift_ros.engines.fused import SpeedNoise  # noqa: E402
from vift_ros.train.package import package_fused, package_run, refit_fused  # noqa: E402

TRAINED_ON = ('KITTI odometry 00 01 02 04 06 08 09 (last 10 % of each held out for validation): camera-2 images '
              'rendered by vift_render_kitti (world seed{plural} {seed}) along the real ground-truth camera paths, '
              'with the real KITTI IMU (imus/XX.mat). Synthetic pixels: it will not work on a real camera.')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('run', type=Path, nargs='?', help='vift_train --out folder')
    parser.add_argument('--refit', metavar='CHECKPOINT',
                        help='instead of a run: a packaged fused VIO (name or path) given the new --speed-noise')
    parser.add_argument('--out', type=Path,
                        help='default: vift_ros/checkpoints/packaged/vio_rendered.pt, with --speed-noise '
                        'vift_ros/checkpoints/packaged/vio_ekf_rendered.pt')
    parser.add_argument('--seed', type=int, nargs='+', help='world seed(s) of the rendered training images')
    parser.add_argument('--storage', default='int4', choices=STORAGES)
    parser.add_argument('--first-stage', metavar='TEXT',
                        help='for a latent run: the end2end run whose frozen encoder it used, in words (metadata)')
    parser.add_argument('--speed-noise', nargs=3, type=float, metavar=('BASE', 'PER_SPEED', 'STOP_BELOW'),
                        help='package the fused VIO: the run (visual-only) measures the speed of the packaged '
                             'inertial filter with std BASE m/s + PER_SPEED x speed, a stop below STOP_BELOW m/s')
    parser.add_argument('--scale', nargs=2, type=float, default=(0.0, 0.0), metavar=('SIGMA', 'WALK'),
                        help="with --speed-noise: the network's scale as a filter state, initial std SIGMA and "
                             'random walk WALK per sqrt(s) (default: 0 0, the speed taken as metric)')
    parser.add_argument('--still-below', type=float, default=0.0, metavar='PX',
                        help='with --speed-noise: a standstill where the corners tracked between frames move less '
                             'than PX pixels at half size (default 0: off)')
    parser.add_argument('--ground', nargs=3, type=float, default=(0.0, 0.0, 0.0), metavar=('SCALE', 'FLOOR', 'GATE'),
                        help="with --speed-noise: the road-plane speed measured too, std FLOOR m/s + SCALE x its "
                             "fit's, rejected above NIS GATE (0: never); default 0 0 0: off")
    parser.add_argument('--ground-contrast', type=float, default=0.0, metavar='K',
                        help="with --ground: its std grows by K x the speed over the fit's contrast, no measurement "
                             'where the contrast is not above 0 (default 0: the contrast unused)')
    parser.add_argument('--covariance', nargs=3, type=float, metavar=('ROT', 'TRANS', 'POS'),
                        help='with --refit: new output covariance scales (tools/fused_study.py '
                             '--calibrate-covariance); needs --covariance-on')
    parser.add_argument('--covariance-on', metavar='TEXT', help='with --covariance: the data they were calibrated on')
    parser.add_argument('--tuned-on', metavar='TEXT', help='with --speed-noise: where the noise was chosen (metadata)')
    args = parser.parse_args()
    if (args.run is None) == (args.refit is None):
        parser.error('give a run folder or --refit CHECKPOINT')
    if args.refit is not None:
        if args.speed_noise is None or not args.tuned_on:
            parser.error('--refit needs --speed-noise and --tuned-on')
        try:
            noise = SpeedNoise(*args.speed_noise, *args.scale, still_below=args.still_below,
                               ground_scale=args.ground[0], ground_floor=args.ground[1], ground_gate=args.ground[2],
                               ground_contrast=args.ground_contrast)
            covariance = (None if args.covariance is None else
                          dict(zip(('cov_scale_rot', 'cov_scale_trans', 'cov_scale_pos'), args.covariance)))
            path = refit_fused(args.refit, args.out or Path('vift_ros/checkpoints/packaged/vio_ekf_rendered.pt'), noise,
                               args.tuned_on, args.storage, covariance, args.covariance_on)
        except (FileNotFoundError, ValueError) as exc:
            parser.error(str(exc))
        print(f'wrote {path} ({path.stat().st_size / 2 ** 20:.1f} MiB)')
        return 0
    if not args.seed:
        parser.error('--seed is required with a run folder')
    trained_on = TRAINED_ON.format(seed=' and '.join(str(seed) for seed in args.seed),
                                   plural='s' if len(args.seed) > 1 else '')
    extra = {'render_seed': args.seed[0] if len(args.seed) == 1 else args.seed,
             **({'first_stage': args.first_stage} if args.first_stage else {})}
    fused = args.speed_noise is not None
    out = args.out or Path('vift_ros/checkpoints/packaged') / ('vio_ekf_rendered.pt' if fused else 'vio_rendered.pt')
    try:
        if fused:
            tuned = {'noise_tuned_on': args.tuned_on} if args.tuned_on else {}
            noise = SpeedNoise(*args.speed_noise, *args.scale, still_below=args.still_below,
                               ground_scale=args.ground[0], ground_floor=args.ground[1], ground_gate=args.ground[2],
                               ground_contrast=args.ground_contrast)
            path = package_fused(args.run, out, trained_on, noise, args.storage, {**extra, **tuned})
        else:
            path = package_run(args.run, out, trained_on, args.storage, extra)
    except (FileNotFoundError, ValueError) as exc:
        parser.error(str(exc))
    print(f'wrote {path} ({path.stat().st_size / 2 ** 20:.1f} MiB)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
