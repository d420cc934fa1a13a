#!/usr/bin/env python3
"""Soak: one vift_node over a whole KITTI sequence in lockstep; every frame answered, restarts, memory.

    tools/soak.py --json docs/results/soak.json          # the default model over all 2761 frames of 05's IMU
    tools/soak.py --model vio-ekf-rendered --kitti-root out/render_05 --camera image_2 --frames 0:1000

The bag is converted from ``--kitti-root`` (``vift_kitti_to_bag``'s converter; IMU only unless ``--camera``), played
once by ``vift_replay --lockstep`` into a ``vift_node`` child process in a DDS domain of its own, the node's RSS
sampled every second (``vift_ros.bench.node.soak_run``). Exit status 1 when a frame went unanswered or the window
restarted.
"""
import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vift_ros.bench.node import make_bag, soak_run  # noqa: E402
from vift_ros.engines.precision import cpu_info  # noqa: E402
from vift_ros.processes import claim_domain, dds_profile_env, isolated_ros_env  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def frames_arg(text: str) -> tuple[int, int] | None:
    try:
        start, stop = (int(v) for v in text.split(':'))
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected START:STOP frame numbers, got {text!r}') from None
    if not 0 <= start < stop - 1:
        raise argparse.ArgumentTypeError(f'expected 0 <= START < STOP - 1, got {text!r}')
    return start, stop


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='soak', description=__doc__.split('\n\n')[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split('\n\n', 1)[1])
    parser.add_argument('--model', default='default', help="the node's model_path (default: default)")
    parser.add_argument('--precision', default='fp32', help="the node's precision (default fp32)")
    parser.add_argument('--kitti-root', type=Path, default=REPO / 'data' / 'kitti',
                        help='KITTI root of the sequence (default: data/kitti, real IMU and ground truth)')
    parser.add_argument('--sequence', default='05', help='sequence (default 05)')
    parser.add_argument('--frames', type=frames_arg, help='START:STOP frames (default: all)')
    parser.add_argument('--camera', help="image folder to play (e.g. image_2 of a rendered root); default: IMU only "
                                         "(the inertial models use no images)")
    parser.add_argument('--json', type=Path, metavar='OUT', help='write the result here')
    parser.add_argument('--work', type=Path, default=REPO / 'out' / 'soak', help='bag and logs (default out/soak)')
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    try:
        bag = make_bag(args.kitti_root, args.sequence, args.work / 'bag', args.frames, args.camera)
    except (OSError, ValueError) as err:
        print(f'soak: cannot build the bag: {err}', file=sys.stderr)
        return 2
    print(f'soak: bag of {args.sequence} built in {time.monotonic() - started:.0f} s; replaying in lockstep ...',
          flush=True)
    with claim_domain() as claim:
        env = dds_profile_env(isolated_ros_env(claim.domain))
        result = soak_run(args.model, bag, env, args.work, args.precision)
    cpu = cpu_info()
    frames = f'frames {args.frames[0]}-{args.frames[1] - 1}' if args.frames else 'every frame'
    doc = {'command': 'tools/soak.py ' + ' '.join(argv if argv is not None else sys.argv[1:]),
           'model': args.model, 'precision': args.precision,
           'stream': f'{args.kitti_root.name} {args.sequence}, {frames}, '
                     + (f'{args.camera} + IMU' if args.camera else 'IMU (no images)'),
           'machine': {'cpu': cpu.model, 'flags': cpu.reported_flags(), 'cpu_count': os.cpu_count(),
                       'python': platform.python_version()}, **result}
    print(f"soak: {doc['answered']} of {doc['frames']} frames answered ({doc['timeouts']} timed out), window "
          f"restarts {doc['window_restarts']}, node counts {json.dumps(doc['node_counts'])}; RSS "
          f"{doc['rss_warm_mb']:.1f} MiB after warm-up, {doc['rss_end_mb']:.1f} MiB at the end "
          f"({doc['rss_growth_pct']:+.2f} %); {doc['node_fps']:.1f} frames/s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1) + '\n')
        print(f'soak: wrote {args.json}')
    return 0 if doc['answered'] == doc['frames'] - 1 and not doc['timeouts'] and doc['window_restarts'] == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
