#!/usr/bin/env python3
"""The node figures of ``vift_bench`` for the paper-size model (random weights): ``vift_node`` end to end over DDS,
``vift_replay --lockstep`` of the real frames of 06 after a warm-up replay, beside the engine figures it is set
against. Any ``vift_bench`` option may be added (``--precision bf16``, ``--models default``, ...).

    .venv/bin/python bench/bench_node.py [vift_bench options]
"""
import sys

from vift_ros.bench.cli import main

if __name__ == '__main__':
    sys.exit(main(['--models', 'random', '--no-variants', '--long-frames', '0', '--realtime', '0', *sys.argv[1:]]))
