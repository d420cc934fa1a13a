"""``vift_bench``: one benchmark run, every figure set against the machine's own limit (measured in the same run).

Prints the Markdown table and writes ``--json OUT`` (and the table next to it, ``OUT`` with ``.md``).
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from vift_ros.bench.report import format_report
from vift_ros.bench.suite import BenchOptions, run_bench
from vift_ros.bench.timing import DEFAULT_MODELS
from vift_ros.engines.precision import PRECISIONS
from vift_ros.io import atomic_write_bytes

PROG = 'vift_bench'


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter, description=__doc__.split('\n\n')[0],
        epilog='Examples:\n'
               '  vift_bench --json out/bench.json          # the full run (about 15 min on 2 cores)\n'
               '  vift_bench --quick --json out/quick.json  # every key, fewer repeats, no long runs (about 7 min)\n'
               '  vift_bench --models random --precision bf16 --no-node\n'
               'Exit status: 0 on success, 1 when a measurement failed, 2 for bad options.')
    parser.add_argument('--models', nargs='+', default=list(DEFAULT_MODELS), metavar='M',
                        help="random, default, vift-inertial, vio-rendered, random-lite or a checkpoint path "
                             f"(default: {' '.join(DEFAULT_MODELS)}; a packaged model whose file is missing is "
                             'skipped with a message)')
    parser.add_argument('--precision', nargs='+', default=['fp32', 'bf16', 'int8'], choices=PRECISIONS, metavar='P',
                        help='fp32, bf16, int8, auto (default: fp32 bf16 int8)')
    parser.add_argument('--quick', action='store_true',
                        help='21 frames, 5 encoder repeats, GEMM 2048², no variants, no long or real-time run')
    parser.add_argument('--json', type=Path, metavar='OUT', help='write the JSON document (and OUT.md: the table)')
    parser.add_argument('--device', default='cpu', help='cpu, cuda or auto (default: cpu)')
    parser.add_argument('--threads', type=int, default=0, help='torch threads, here and in the node (0: default)')
    parser.add_argument('--frames', type=int, help='real frames of 06 for the engine and node runs (2-51)')
    parser.add_argument('--warmup-frames', type=int, help="real frames of the node's warm-up replay")
    parser.add_argument('--encoder-repeats', type=int,
                        help='timed encoder passes per model and precision (round-robin over the precisions)')
    parser.add_argument('--gemm-size', type=int, help='GEMM peak matrix size')
    parser.add_argument('--no-node', action='store_true', help='engine figures only (no DDS runs)')
    parser.add_argument('--lockstep-depth', type=int, default=1, metavar='N',
                        help='frames in flight in the lockstep node runs (default 1: each frame waits for the '
                             "odometry of the one before; 2: the node receives a frame while it infers the last)")
    parser.add_argument('--variants', action=argparse.BooleanOptionalAction, default=None,
                        help="the tables of the image encoder's and the pose transformer's forms tried "
                             '(default: on, off with --quick)')
    parser.add_argument('--compile', action=argparse.BooleanOptionalAction, default=None,
                        help="torch.compile variants in the image encoder's table (default: on, off with --quick)")
    parser.add_argument('--long-frames', type=int, metavar='N',
                        help='long lockstep run of N frames (RSS at frame 100 and N; default 1000, 0 with --quick)')
    parser.add_argument('--realtime', type=float, metavar='S',
                        help='seconds of a 10 Hz bag replayed at rate 1 (default 60, 0 with --quick)')
    parser.add_argument('--long-model', default='random', help='model of the long and real-time runs (default random)')
    parser.add_argument('--long-precision', default='auto', choices=PRECISIONS,
                        help='precision of the long and real-time runs (default auto)')
    parser.add_argument('--no-precision-table', action='store_true',
                        help='do not save the paper-size encoder times for precision:=auto (by default saved in '
                             '~/.cache/vift_ros/precision_table.json or $VIFT_ROS_PRECISION_TABLE)')
    parser.add_argument('--render-dir', type=Path,
                        help='KITTI root the long stretch of 05 is rendered into, reused when there '
                             '(default out/bench/render_05)')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.frames is not None and not 2 <= args.frames <= 51:
        parser.error(f'--frames must be 2-51 (the real frames of 06), got {args.frames}')
    if args.warmup_frames is not None and not 2 <= args.warmup_frames <= 51:
        parser.error(f'--warmup-frames must be 2-51, got {args.warmup_frames}')
    if args.lockstep_depth < 1:
        parser.error(f'--lockstep-depth must be at least 1, got {args.lockstep_depth}')
    options = BenchOptions(models=args.models, precisions=list(dict.fromkeys(args.precision)), quick=args.quick,
                           device=args.device, threads=args.threads, frames=args.frames,
                           warmup_frames=args.warmup_frames, encoder_repeats=args.encoder_repeats,
                           gemm_size=args.gemm_size, node=not args.no_node, lockstep_depth=args.lockstep_depth,
                           variants=args.variants,
                           compile=args.compile, long_frames=args.long_frames, realtime_s=args.realtime,
                           long_model=args.long_model, long_precision=args.long_precision, render_dir=args.render_dir,
                           precision_table=not args.no_precision_table)
    try:
        doc = run_bench(options)
    except (RuntimeError, ValueError, OSError) as err:
        print(f'{PROG}: error: {err}', file=sys.stderr)
        return 1
    report = format_report(doc)
    print(report, end='')
    if args.json:
        atomic_write_bytes(args.json, (json.dumps(doc, indent=2) + '\n').encode())
        table = args.json.with_suffix('.md')
        atomic_write_bytes(table, report.encode())
        print(f'json: {args.json}\ntable: {table}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
