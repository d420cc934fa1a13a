"""`vift_kitti_to_bag`: convert a KITTI odometry sequence into a ROS 2 bag (sqlite3 or MCAP) for `vift_node`."""
from __future__ import annotations

import argparse
import signal
import sys
from decimal import Decimal, InvalidOperation
from pathlib import Path

from vift_ros.bag.convert import (
    COMPRESSION_MODES,
    DEFAULT_JPEG_QUALITY,
    DEFAULT_START_TIME_NS,
    IMAGE_FORMATS,
    IMU_SOURCES,
    STORAGES,
    ConversionError,
    ConversionOptions,
    convert_kitti,
    parse_frames,
)
from vift_ros.bag.topics import FrameNames, TopicNames
from vift_ros.data.kitti import CAMERAS

PROG = 'vift_kitti_to_bag'


def _start_time_ns(text: str) -> int:
    """Seconds since the epoch, parsed exactly (decimal string) to integer nanoseconds."""
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise argparse.ArgumentTypeError(f'not a number of seconds: {text!r}') from None
    if not value.is_finite() or value < 0:
        raise argparse.ArgumentTypeError(f'start time must be a finite, non-negative number of seconds: {text!r}')
    return int(value * 10**9)


def _frames(text: str) -> tuple[int | None, int | None]:
    try:
        return parse_frames(text)
    except ConversionError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def build_parser() -> argparse.ArgumentParser:
    topics, frames = TopicNames(), FrameNames()
    parser = argparse.ArgumentParser(
        prog=PROG,
        description='Convert a KITTI odometry sequence (images, times, calib, ground truth, IMU) into a rosbag2 '
                    'folder with ROS 2 Jazzy message types, for replay through vift_node. Everything is checked '
                    'before writing; the bag appears only when complete.',
        epilog=f'example: {PROG} --kitti-root data/kitti_gray51 --sequence 06 --out bags/kitti_06 --storage mcap')
    parser.add_argument('--kitti-root', type=Path, required=True,
                        help='folder holding sequences/XX/{image_N,times.txt,calib.txt}, poses/XX.txt, imus/XX.mat')
    parser.add_argument('--sequence', required=True, help='sequence name, e.g. 05')
    parser.add_argument('--out', type=Path, help='bag folder to create (default: bags/kitti_<sequence>)')
    parser.add_argument('--storage', choices=sorted(STORAGES), default='sqlite3',
                        help='rosbag2 storage plugin (default: %(default)s)')
    parser.add_argument('--camera', choices=['auto', 'none', *CAMERAS], default='auto',
                        help='image folder: image_0/1 grey -> mono8, image_2/3 colour -> rgb8; auto = image_2 if '
                             'present, else image_0, else no images (default: %(default)s)')
    parser.add_argument('--imu', choices=IMU_SOURCES, default='mat',
                        help='IMU source: mat = Visual-Selective-VIO imus/XX.mat (what VIFT was trained on), '
                             'raw = KITTI raw extract OXTS (~100 Hz, repaired stamps), none = no IMU topic '
                             '(default: %(default)s)')
    parser.add_argument('--imu-path', type=Path,
                        help='mat: a .mat file or a folder of XX.mat (default <kitti-root>/imus/XX.mat); raw: the '
                             'raw drive folder (with oxts/) or the raw root (DATE/DATE_drive_NNNN_extract)')
    parser.add_argument('--frames', type=_frames, metavar='START:STOP',
                        help='convert only these frames (Python slice); stamps still come from times.txt. Only '
                             'their images, poses and IMU rows need to be there (a partial download)')
    parser.add_argument('--start-time', type=_start_time_ns, metavar='SECONDS', dest='start_time_ns',
                        help=f'bag time of frame 0 (times.txt = 0); default: the raw drive\'s stamp of frame 0 with '
                             f'--imu raw, else {DEFAULT_START_TIME_NS / 1e9:.0f} (2011-09-30 10:53:20 UTC)')
    parser.add_argument('--image-format', choices=IMAGE_FORMATS, default='raw',
                        help='raw: sensor_msgs/Image on the image topic; jpeg / png: sensor_msgs/CompressedImage '
                             'on <image topic>/compressed, as image_transport\'s compressed plugin publishes it '
                             '(default: %(default)s)')
    parser.add_argument('--jpeg-quality', type=int, metavar='Q',
                        help=f'JPEG quality 0..100 with --image-format jpeg (default: {DEFAULT_JPEG_QUALITY})')
    parser.add_argument('--compress', choices=['zstd'], help='compress the bag with zstd')
    parser.add_argument('--compress-mode', choices=sorted(COMPRESSION_MODES),
                        help='default: message for sqlite3 (per-message), storage for mcap (zstd MCAP chunks)')
    parser.add_argument('--no-ground-truth', dest='ground_truth', action='store_false',
                        help='do not write ground truth (sequences 11-21 have no poses)')
    parser.add_argument('--accel-std', type=float, default=0.05,
                        help='nominal accelerometer noise (m/s^2) for linear_acceleration_covariance '
                             '(default: %(default)s)')
    parser.add_argument('--gyro-std', type=float, default=0.005,
                        help='nominal gyro noise (rad/s) for angular_velocity_covariance (default: %(default)s)')
    parser.add_argument('--force', action='store_true', help='replace an existing bag at --out')
    parser.add_argument('--quiet', action='store_true', help='no progress bar and no summary')
    names = parser.add_argument_group('topic and frame names')
    for field, default in vars(topics).items():
        names.add_argument(f'--{field.replace("_", "-")}-topic', dest=f'topic_{field}', default=default,
                           metavar='TOPIC', help=f'{field.replace("_", " ")} topic (default: {default})')
    for field, default in vars(frames).items():
        names.add_argument(f'--{field}-frame', dest=f'frame_{field}', default=default, metavar='FRAME',
                           help=f'{field} frame id (default: {default})')
    return parser


def _unused_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[str]:
    """Options given (away from their defaults) that apply only to something this bag will not have."""
    no_images, no_imu, no_gt = args.camera == 'none', args.imu == 'none', not args.ground_truth
    checks = (('accel_std', '--accel-std', no_imu), ('gyro_std', '--gyro-std', no_imu),
              ('topic_imu', '--imu-topic', no_imu), ('topic_image', '--image-topic', no_images),
              ('topic_camera_info', '--camera-info-topic', no_images),
              ('topic_ground_truth', '--ground-truth-topic', no_gt), ('frame_odom', '--odom-frame', no_gt))
    return [flag for dest, flag, unused in checks if unused and getattr(args, dest) != parser.get_default(dest)]


class Terminated(KeyboardInterrupt):
    """SIGTERM during a conversion: unwinds like Ctrl-C, so nothing is left at or beside the output."""


def _terminate(signum: int, frame) -> None:
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    unused = _unused_options(parser, args)
    if unused:
        parser.error(f'{", ".join(unused)} would be ignored: the bag has no topic it applies to (--camera '
                     f'{args.camera}, --imu {args.imu}{", --no-ground-truth" if not args.ground_truth else ""})')
    options = ConversionOptions(
        storage=args.storage, camera=None if args.camera == 'none' else args.camera, imu=args.imu,
        imu_path=args.imu_path, frames=args.frames, start_time_ns=args.start_time_ns, compress=args.compress,
        compress_mode=args.compress_mode, ground_truth=args.ground_truth, force=args.force,
        accel_std=args.accel_std, gyro_std=args.gyro_std, image_format=args.image_format,
        jpeg_quality=args.jpeg_quality,
        topics=TopicNames(**{f: getattr(args, f'topic_{f}') for f in vars(TopicNames())}),
        frame_ids=FrameNames(**{f: getattr(args, f'frame_{f}') for f in vars(FrameNames())}))
    out = args.out or Path('bags') / f'kitti_{args.sequence}'
    previous = signal.signal(signal.SIGTERM, _terminate)  # as Ctrl-C: the staging folder is removed on the way out
    try:
        summary = convert_kitti(args.kitti_root, args.sequence, out, options, progress=not args.quiet)
    except ConversionError as err:
        print(f'{PROG}: error: {err}', file=sys.stderr)
        return 2
    except Terminated:
        print(f'{PROG}: terminated (SIGTERM), no bag written to {out}', file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print(f'{PROG}: interrupted, no bag written to {out}', file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    if not args.quiet:
        print(summary.format())
    return 0


if __name__ == '__main__':
    sys.exit(main())
