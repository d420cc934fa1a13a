#!/usr/bin/env python3
"""The engine figures of ``vift_bench`` alone (no DDS runs): GEMM peaks, encoder and ``StreamingVIO.push`` times of
the paper-size model (random weights) on the real frames of 06, in fp32 and bf16. Any ``vift_bench`` option may be
added (``--precision fp32``, ``--frames 21``, ...).

    .venv/bin/python bench/bench_inference.py [vift_bench options]
"""
import sys

from vift_ros.bench.cli import main

if __name__ == '__main__':
    sys.exit(main(['--models', 'random', '--no-node', '--no-variants', '--long-frames', '0', '--realtime', '0',
                   *sys.argv[1:]]))
