#!/usr/bin/env python3
"""Choose the speed noise of the fused VIO on validation data: the visual network runs once per sequence, then every
setting of the grid replays its steps through the fused filter; prints t_rel / r_rel per setting, best first.

    tools/fused_study.py --visual runs/vis_stop_pq/best.pt --data R7/s7_tails_08:08 R7/s7_tails_00:00 \
        --base 0.3 1 2 --per-speed 0 0.05 0.1 --stop-below 0 1 --still-below 0 0.5 --json out/fused_study.json
    tools/fused_study.py --disparity-table --data R1:00 R1:08    # to choose --still-below
    tools/fused_study.py --calibrate-covariance vio-ekf-rendered --data V7/00:00 ...   # output covariance scales
    tools/fused_study.py --calibrate-noise vio-ekf-rendered --camera-effects 1 --data V7/00:00 ...  # measurement noise
    ... --ground-scale 3 --ground-floor 1 2 --ground-gate 0 9    # with the road-plane speed
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tqdm import tqdm  # noqa: E402

from analysis import fused_study as fused_study  # noqa: E402
from vift_ros.checkpoints import load_model  # noqa: E402
from vift_ros.data import KittiSequence  # noqa: E402
from vift_ros.data.kitti import KITTI_MAT_IMU_TIME_OFFSET_S  # noqa: E402
from vift_ros.engines.fused import VisualInertialFilter  # noqa: E402


def open_sequence(parser: argparse.ArgumentParser, item: str, camera: str) -> KittiSequence:
    root, _, name = item.rpartition(':')
    if not root or not name:
        parser.error(f'--data {item!r}: expected ROOT:SEQ')
    return KittiSequence(root, name, camera=camera)


def print_disparity_table(parser: argparse.ArgumentParser, data: list[str]) -> int:
    sequences = [(seq, fused_study.disparities(seq)) for seq in
                 tqdm([open_sequence(parser, item, 'image_2') for item in data], desc='disparity', unit='seq')]
    print('| true speed (m/s) | frames | disparity (px): min / p10 / median / p90 / max |\n|---|---|---|')
    for row in fused_study.disparity_table(sequences):
        low, high = row['speed']
        print(f"| {low:g}-{high:g} | {row['frames']} | {' / '.join(f'{v:.2f}' for v in row['percentiles'])} |")
    return 0


def calibrate(parser: argparse.ArgumentParser, args: argparse.Namespace, option: str, checkpoint: str,
              study: Callable[[VisualInertialFilter, Iterable[KittiSequence]], dict]) -> int:
    """One calibration of a fused VIO checkpoint on --data: printed, and written to --json where given."""
    model = load_model(checkpoint)
    if not isinstance(model, VisualInertialFilter):
        parser.error(f'{option} {checkpoint}: not a fused VIO checkpoint')
    sequences = [open_sequence(parser, item, 'image_2') for item in args.data]
    result = study(model, tqdm(sequences, desc='fused VIO', unit='seq'))
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + '\n')
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--visual', help='visual-only vift_train checkpoint (the speed network), or a '
                        'fused VIO checkpoint (its network)')
    parser.add_argument('--inertial', default='default', help='inertial filter (default: the packaged one)')
    parser.add_argument('--data', nargs='+', required=True, metavar='ROOT:SEQ', help='KITTI root and sequence')
    parser.add_argument('--base', nargs='+', type=float, default=[1.0], help='speed std at rest (m/s)')
    parser.add_argument('--per-speed', nargs='+', type=float, default=[0.1], help='speed std per m/s')
    parser.add_argument('--stop-below', nargs='+', type=float, default=[0.0], help='visual stop threshold (m/s)')
    parser.add_argument('--scale-sigma', nargs='+', type=float, default=[0.0],
                        help="initial std of the network's scale as a filter state (0: taken as metric)")
    parser.add_argument('--scale-walk', nargs='+', type=float, default=[0.0], help='its random walk (1/sqrt(s))')
    parser.add_argument('--still-below', nargs='+', type=float, default=[0.0],
                        help='standstill where tracked corners move less than this (pixels at half size; 0: off)')
    parser.add_argument('--ground-scale', nargs='+', type=float, default=[0.0],
                        help="road-plane speed: std this times its fit's (0: off; needs each root's calib.txt)")
    parser.add_argument('--ground-floor', nargs='+', type=float, default=[1.0], help='... plus this (m/s)')
    parser.add_argument('--ground-gate', nargs='+', type=float, default=[0.0],
                        help='... rejected above this NIS (0: never)')
    parser.add_argument('--ground-contrast', nargs='+', type=float, default=[0.0],
                        help="... plus this times the speed over the fit's contrast (0: the contrast unused)")
    parser.add_argument('--disparity-table', action='store_true',
                        help="only print how the standstill detector's disparity follows the true speed on --data "
                             '(to choose --still-below) and exit')
    parser.add_argument('--calibrate-covariance', metavar='CHECKPOINT',
                        help='only print (and --json) the output covariance scales that bring the mean NEES of this '
                             'fused VIO on --data (validation worlds) to 1, and exit')
    parser.add_argument('--calibrate-noise', metavar='CHECKPOINT',
                        help="only print (and --json) the road plane's ground_floor and ground_contrast and the "
                             "network's speed base and per_speed fitted to their errors on --data (validation worlds) "
                             'by this fused VIO, and exit')
    parser.add_argument('--camera-effects', type=int, metavar='SEED',
                        help='with --calibrate-noise or --calibrate-covariance: each --data sequence seen through a '
                             'camera drawn from '
                             'vift_ros.render.camera_effects.RANGES with this seed (grey, exposure, gamma, noise, '
                             'blur, vignetting, JPEG)')
    parser.add_argument('--imu-time-offset', type=float, default=KITTI_MAT_IMU_TIME_OFFSET_S)
    parser.add_argument('--json', type=Path, help='write every row here')
    args = parser.parse_args(argv)
    if args.disparity_table:
        return print_disparity_table(parser, args.data)
    if args.calibrate_noise:
        return calibrate(parser, args, '--calibrate-noise', args.calibrate_noise,
                         lambda model, seqs: fused_study.measurement_noise(model, seqs, args.imu_time_offset,
                                                                           camera_seed=args.camera_effects))
    if args.calibrate_covariance:
        return calibrate(parser, args, '--calibrate-covariance', args.calibrate_covariance,
                         lambda model, seqs: fused_study.covariance_scales(model, seqs, args.imu_time_offset,
                                                                           args.camera_effects))
    if not args.visual:
        parser.error('--visual is required (but for --disparity-table)')
    visual, inertial = load_model(args.visual), load_model(args.inertial)
    if isinstance(visual, VisualInertialFilter):  # a packaged fused VIO: its network, as stored
        visual = visual.visual
    grid = fused_study.noise_grid(args.base, args.per_speed, args.stop_below, args.scale_sigma, args.scale_walk,
                                  args.still_below, args.ground_scale, args.ground_floor, args.ground_gate,
                                  args.ground_contrast)
    with_ground = [noise for noise in grid if noise.ground_scale > 0]
    sequences = []
    for item in tqdm(args.data, desc='visual network, road plane', unit='seq'):
        seq = open_sequence(parser, item, visual.metadata.get('train_config', {}).get('camera', 'image_2'))
        disparity = fused_study.disparities(seq) if max(args.still_below) > 0 else None
        steps = fused_study.visual_steps(visual, seq)
        ground = (fused_study.ground_steps(inertial, seq, steps, disparity, with_ground[0], args.imu_time_offset)
                  if with_ground else None)  # its steps barely depend on the noise: one run, the first setting's
        sequences.append((item, seq, steps, disparity, ground))
    rows = fused_study.study(inertial, sequences, grid, args.imu_time_offset)
    rows.sort(key=lambda row: row['t_rel'])
    for row in rows:
        cells = ' '.join(f"{name} {v['t_rel']:.2f}/{v['r_rel']:.2f}" for name, v in row['sequences'].items())
        print(f"base {row['base']:g} per_speed {row['per_speed']:g} stop_below {row['stop_below']:g} scale_sigma "
              f"{row['scale_sigma']:g} scale_walk {row['scale_walk']:g} still_below {row['still_below']:g} "
              f"ground {row['ground_scale']:g} {row['ground_floor']:g} {row['ground_gate']:g} "
              f"{row['ground_contrast']:g}: "
              f"mean t_rel {row['t_rel']:.2f} r_rel {row['r_rel']:.2f} | {cells}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
