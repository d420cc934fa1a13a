#!/usr/bin/env python3
"""Benchmark vift_node end to end over DDS on the real first frames of KITTI 06 (51 by default).

Converts the frames (image_0, .mat IMU) to a bag, starts ``vift_node`` (random paper-size weights unless --model),
and plays the bag with ``vift_replay --lockstep``: each image is published after its IMU, and the next one only once
its /odom has arrived. Prints throughput (frames/s over the lockstep run) and the latency from image publish to /odom
receipt (mean, p95), in separate processes on one machine, with its own ROS domain.

    .venv/bin/python bench/bench_node.py [--frames 51] [--device cpu|cuda|auto] [--threads N] [--model random]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vift_ros.bag import ConversionOptions, convert_kitti
from vift_ros.processes import claim_domain, console_script, isolated_ros_env, start_logged, stop

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--frames', type=int, default=51, help='frames of KITTI 06 to play (2-51, default 51)')
    parser.add_argument('--device', default='cpu', help='node device parameter (default cpu)')
    parser.add_argument('--threads', type=int, default=0, help='node num_threads (0 = torch default)')
    parser.add_argument('--model', default='random', help='node model_path (default random)')
    args = parser.parse_args()
    with claim_domain() as claim, tempfile.TemporaryDirectory() as tmp:
        env = isolated_ros_env(claim.domain)
        bag = Path(tmp) / 'kitti_06'
        convert_kitti(REPO / 'data' / 'kitti_gray51', '06', bag, ConversionOptions(camera='image_0',
                                                                                  frames=(0, args.frames)))
        log = Path(tmp) / 'node.log'
        node = start_logged([console_script('vift_node'), '--ros-args', '-p', f'model_path:={args.model}',
                             '-p', f'device:={args.device}', '-p', f'num_threads:={args.threads}',
                             '-p', 'image_qos:=reliable'],  # lockstep must not lose a frame at start-up
                            log, env)
        summary_path = Path(tmp) / 'summary.json'
        started = time.monotonic()
        try:
            replay = subprocess.run([console_script('vift_replay'), str(bag), '--lockstep', '--quiet',
                                     '--wait-for-subscribers', '120', '--summary-json', str(summary_path)],
                                    env=env, capture_output=True, text=True)
        finally:
            stop(node, 30)
        if replay.returncode != 0 or not summary_path.exists():
            print(replay.stdout, replay.stderr, log.read_text(errors='replace'), sep='\n')
            return 1
        summary = json.loads(summary_path.read_text())
    lat = np.asarray(summary['latencies_s']) * 1e3
    fps = summary['frames'] / summary['play_s']
    print(f'vift_node end to end, KITTI 06 frames 0-{args.frames - 1} (1241x376 mono8, .mat IMU), model '
          f'{args.model}, device {args.device}, num_threads {args.threads or "default"}:')
    print(f'  {summary["frames"]} frames, {summary["frames_answered"]} odometry answers, '
          f'{summary["lockstep_timeouts"]} timeouts, run {summary["play_s"]:.1f} s '
          f'(+{time.monotonic() - started - summary["play_s"]:.1f} s start-up and discovery)')
    print(f'  throughput {fps:.2f} frames/s')
    print(f'  latency image publish -> /odom receipt: mean {lat.mean():.0f} ms, p50 {np.percentile(lat, 50):.0f} ms, '
          f'p95 {np.percentile(lat, 95):.0f} ms, max {lat.max():.0f} ms')
    return 0


if __name__ == '__main__':
    sys.exit(main())
