#!/usr/bin/env python3
"""Benchmark `vift_kitti_to_bag` on the real 51-frame sequences: frames/s, bag size, peak memory.

Each conversion runs in a fresh child process so that its peak RSS (`ru_maxrss`) is its own; the peak of Python/numpy
allocations is measured with `tracemalloc` in a second child (it slows conversion, so it is not timed). Converting 11
and 51 frames shows whether memory stays flat with the sequence length.

    .venv/bin/python bench/bench_kitti_to_bag.py [--kitti-root data/kitti_gray51] [--repeat 3]
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import tracemalloc
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CASES = [('06', 'sqlite3', None), ('06', 'mcap', None), ('06', 'sqlite3', 'zstd'), ('06', 'mcap', 'zstd'),
         ('01', 'sqlite3', None), ('01', 'mcap', None), ('01', 'sqlite3', 'zstd'), ('01', 'mcap', 'zstd')]


def child(args: argparse.Namespace) -> None:
    from vift_ros.bag.convert import ConversionOptions, convert_kitti
    frames = (0, args.frames) if args.frames else None
    options = ConversionOptions(storage=args.storage, compress=args.compress, frames=frames)
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        if args.trace:
            tracemalloc.start()
        summary = convert_kitti(args.kitti_root, args.sequence, Path(tmp) / 'bag', options)
        peak = tracemalloc.get_traced_memory()[1] if args.trace else None
        print(json.dumps({'elapsed_s': summary.elapsed_s, 'frames': summary.num_frames, 'size': summary.size_bytes,
                          'rss_before_kb': rss_before,
                          'rss_peak_kb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, 'traced_peak': peak}))


def run_child(kitti_root: Path, sequence: str, storage: str, compress: str | None, frames: int | None,
              trace: bool, tmp: Path) -> dict:
    command = [sys.executable, __file__, '--child', '--kitti-root', str(kitti_root), '--sequence', sequence,
               '--storage', storage, '--tmp', str(tmp)]
    command += ['--compress', compress] if compress else []
    command += ['--frames', str(frames)] if frames else []
    command += ['--trace'] if trace else []
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--kitti-root', type=Path, default=REPO / 'data' / 'kitti_gray51')
    parser.add_argument('--repeat', type=int, default=3, help='timed runs per case (the best is reported)')
    parser.add_argument('--tmp', type=Path, default=None, help='folder for the temporary bags')
    parser.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--sequence', help=argparse.SUPPRESS)
    parser.add_argument('--storage', help=argparse.SUPPRESS)
    parser.add_argument('--compress', help=argparse.SUPPRESS)
    parser.add_argument('--frames', type=int, help=argparse.SUPPRESS)
    parser.add_argument('--trace', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    tmp = args.tmp or Path(tempfile.gettempdir())
    print(f'{"case":<22} {"frames/s":>9} {"s":>6} {"size MB":>8} {"RSS peak MB":>12} {"+conv MB":>9} '
          f'{"traced MB":>10}')
    for sequence, storage, compress in CASES:
        runs = [run_child(args.kitti_root, sequence, storage, compress, None, False, tmp) for _ in range(args.repeat)]
        best = min(runs, key=lambda r: r['elapsed_s'])
        traced = run_child(args.kitti_root, sequence, storage, compress, None, True, tmp)['traced_peak']
        name = f'{sequence} {storage}{"+" + compress if compress else ""}'
        print(f'{name:<22} {best["frames"] / best["elapsed_s"]:>9.1f} {best["elapsed_s"]:>6.2f} '
              f'{best["size"] / 1e6:>8.1f} {best["rss_peak_kb"] / 1024:>12.1f} '
              f'{(best["rss_peak_kb"] - best["rss_before_kb"]) / 1024:>9.1f} {traced / 1e6:>10.2f}')
    print('flat memory (06 sqlite3, tracemalloc peak of the conversion):')
    for frames in (11, 51):
        traced = run_child(args.kitti_root, '06', 'sqlite3', None, frames, True, tmp)['traced_peak']
        print(f'  {frames:>3} frames: {traced / 1e6:.2f} MB')


if __name__ == '__main__':
    main()
