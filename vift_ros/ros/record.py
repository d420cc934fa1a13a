"""vift_record: record nav_msgs/Odometry poses into a KITTI or TUM trajectory file (``ros2 topic echo`` for evaluation).

``--frame camera`` (default) re-expresses the ``odom -> base_link`` poses in the KITTI camera convention
(``base_to_camera`` with the node's camera extrinsic), so the file compares directly with ``poses/XX.txt`` in
``vift_eval``. KITTI files start with the identity pose of the first frame (odometry starts there and the node
publishes from the second frame on), so line i is frame i; ``--no-origin`` leaves it out. TUM lines carry the message
stamps and have no origin line.

The file is written once, atomically, when recording stops: after ``--count`` messages, after ``--idle-timeout``
seconds without a message, or on Ctrl-C / SIGTERM (what was received is kept). Nothing is written when no message came.
Each message received is logged on stdout as it comes (``message N on TOPIC, stamp S ns``).
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from vift_ros.data.trajectory import write_kitti, write_tum
from vift_ros.geometry import EXTRINSIC_BASE_CAMERA_KITTI, base_to_camera, extrinsic_to_matrix
from vift_ros.ros.conversions import NS_PER_S, odometry_to_matrix


@dataclass
class Recording:
    """Odometry received so far: stamps (int ns) and ``odom -> base`` poses, with their frame ids."""

    stamps_ns: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    frames: tuple[str, str] | None = None

    def add(self, msg: Odometry) -> None:
        stamp, pose = odometry_to_matrix(msg)
        self.stamps_ns.append(stamp)
        self.poses.append(pose)
        self.frames = (msg.header.frame_id, msg.child_frame_id)


def write_recording(recording: Recording, out: Path, fmt: str, frame: str, t_base_camera: np.ndarray,
                    origin: bool = True) -> int:
    """Write the poses (camera or base convention) as KITTI or TUM; returns the number of lines."""
    poses = np.asarray(recording.poses, dtype=np.float64).reshape(-1, 4, 4)
    if frame == 'camera':
        poses = base_to_camera(poses, t_base_camera)
    if fmt == 'tum':
        write_tum(out, np.asarray(recording.stamps_ns, dtype=np.float64) / NS_PER_S, poses)
        return len(poses)
    if origin:
        poses = np.concatenate([np.eye(4)[None], poses])
    write_kitti(out, poses)
    return len(poses)


def build_parser() -> argparse.ArgumentParser:
    intro, *details = __doc__.split('\n\n')
    parser = argparse.ArgumentParser(prog='vift_record', formatter_class=argparse.RawDescriptionHelpFormatter,
                                     description=intro, epilog='\n\n'.join(details))
    parser.add_argument('--topic', default='/odom', help='nav_msgs/Odometry topic (default /odom)')
    parser.add_argument('--out', type=Path, required=True, help='trajectory file to write')
    parser.add_argument('--format', choices=('kitti', 'tum'), default='kitti', help='file format (default kitti)')
    parser.add_argument('--frame', choices=('camera', 'base'), default='camera',
                        help='camera: KITTI camera convention, as poses/XX.txt (default); base: odom -> base_link')
    parser.add_argument('--extrinsic', type=float, nargs=7, default=list(EXTRINSIC_BASE_CAMERA_KITTI),
                        metavar=('X', 'Y', 'Z', 'QX', 'QY', 'QZ', 'QW'),
                        help="camera optical frame in base_link, as the node's camera_extrinsic (default KITTI)")
    parser.add_argument('--count', type=int, metavar='N', help='stop after N messages')
    parser.add_argument('--idle-timeout', type=float, default=10.0, metavar='S',
                        help='stop after S seconds without a message, counted from the start (default 10)')
    parser.add_argument('--no-origin', action='store_true', help='KITTI: no identity line for the first frame')
    parser.add_argument('--qos', choices=('reliable', 'sensor_data'), default='reliable',
                        help='subscription reliability (default reliable)')
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vift_record``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.frame == 'base' and args.extrinsic != parser.get_default('extrinsic'):
        parser.error('--extrinsic applies to --frame camera only (--frame base writes odom -> base_link as received)')
    if args.format == 'tum' and args.no_origin:
        parser.error('--no-origin applies to --format kitti only (TUM files have no origin line)')
    if args.count is not None and args.count < 1:
        print(f'vift_record: error: --count must be >= 1, got {args.count}', file=sys.stderr)
        return 2
    try:
        t_base_camera = extrinsic_to_matrix(args.extrinsic)
    except ValueError as err:
        print(f'vift_record: error: --extrinsic: {err}', file=sys.stderr)
        return 2
    rclpy.init(args=['vift_record'])
    node = Node('vift_record')
    recording = Recording()
    last = [time.monotonic()]

    def on_odom(msg: Odometry) -> None:
        recording.add(msg)
        last[0] = time.monotonic()
        print(f'vift_record: message {len(recording.poses)} on {args.topic}, stamp {recording.stamps_ns[-1]} ns',
              flush=True)

    reliability = ReliabilityPolicy.BEST_EFFORT if args.qos == 'sensor_data' else ReliabilityPolicy.RELIABLE

    def on_matched(info) -> None:
        if info.current_count_change > 0:
            print(f'vift_record: matched a publisher on {args.topic} ({info.current_count} in all)', flush=True)

    node.create_subscription(Odometry, args.topic, on_odom, QoSProfile(depth=1000, reliability=reliability),
                             event_callbacks=SubscriptionEventCallbacks(matched=on_matched))
    reason = 'interrupted'
    try:
        while rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
            if args.count is not None and len(recording.poses) >= args.count:
                reason = f'{args.count} messages'
                break
            if time.monotonic() - last[0] > args.idle_timeout:
                reason = f'idle for {args.idle_timeout} s'
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if not recording.poses:
        print(f'vift_record: no message on {args.topic} ({reason}); nothing written', file=sys.stderr)
        return 1
    lines = write_recording(recording, args.out, args.format, args.frame, t_base_camera, origin=not args.no_origin)
    print(f'vift_record: {len(recording.poses)} messages on {args.topic} ({recording.frames[0]} -> '
          f'{recording.frames[1]}), stopped: {reason}; wrote {lines} {args.format} poses ({args.frame} frame) '
          f'to {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
