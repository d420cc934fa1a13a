#!/usr/bin/env python3
"""Benchmark the inference engine on the real 51 frames of KITTI 06 (paper-size model, random weights).

Prints per-frame times of preprocessing, one encoder pass (one frame pair), one pose-transformer pass over a full
window, a whole ``StreamingVIO.push``, and VIFT's offline protocol, as medians over the frames.

    .venv/bin/python bench/bench_inference.py [--device cpu|cuda|auto] [--threads N] [--frames 51]
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from vift_ros.data import KittiSequence
from vift_ros.inference import StreamingVIO, preprocess_image, resolve_device, run_vift_protocol
from vift_ros.model import load_model

REPO = Path(__file__).resolve().parents[1]


def timed(fn, device: torch.device) -> float:
    """Wall time of ``fn()`` in seconds, synchronising CUDA around it."""
    if device.type == 'cuda':
        torch.cuda.synchronize()
    start = time.perf_counter()
    fn()
    if device.type == 'cuda':
        torch.cuda.synchronize()
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--kitti-root', type=Path, default=REPO / 'data' / 'kitti_gray51')
    parser.add_argument('--sequence', default='06')
    parser.add_argument('--device', default='cpu', help='cpu, cuda or auto (default cpu)')
    parser.add_argument('--threads', type=int, default=None, help='torch intra-op threads (default: torch default)')
    parser.add_argument('--frames', type=int, default=51, help='frames to use from the start of the sequence')
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    seq = KittiSequence(args.kitti_root, args.sequence, camera='image_0', frames=(0, args.frames))
    model = load_model('random', device=device)
    images = [seq.load_image(i) for i in range(seq.num_frames)]
    print(f'device {device}, torch threads {torch.get_num_threads()}, {seq.num_frames} frames of '
          f'{seq.image_size[0]}x{seq.image_size[1]} {seq.encoding}, window {model.config.window}')

    prep = [timed(lambda img=img: preprocess_image(img, 'mono8'), device) for img in images]
    tensors = [preprocess_image(img, 'mono8').to(device) for img in images]
    encode, poses = [], []
    window = torch.zeros(1, model.config.window, model.latent_dim, device=device)
    with torch.inference_mode():
        for i in range(1, len(tensors)):
            pair = torch.cat((tensors[i - 1], tensors[i])).unsqueeze(0)
            imu = torch.from_numpy(seq.imu_interval(i - 1)).float().unsqueeze(0).to(device)
            encode.append(timed(lambda: model.encode(pair, imu), device))
            poses.append(timed(lambda: model.poses(window), device))

    engine = StreamingVIO(model, device=device)
    push = []
    for i, img in enumerate(images):
        imu = seq.imu_interval(i - 1) if i else None
        result = engine.push(seq.times[i], imu=imu, image=img)
        if result is not None:
            push.append(result.latency_s)
    offline = timed(lambda: run_vift_protocol(model, seq, seq.imu, device=device), device) / (seq.num_frames - 1)

    def ms(values: list[float]) -> str:
        return f'{statistics.median(values) * 1e3:8.1f} ms (min {min(values) * 1e3:.1f}, max {max(values) * 1e3:.1f})'

    print(f'preprocess one image (PIL resize):  {ms(prep)}')
    print(f'encode one frame pair:              {ms(encode)}')
    print(f'pose transformer, full window:      {ms(poses)}')
    print(f'StreamingVIO.push (raw uint8 in):   {ms(push)}  -> {1 / statistics.median(push):.1f} frames/s')
    print(f'offline VIFT protocol per frame:    {offline * 1e3:8.1f} ms')


if __name__ == '__main__':
    main()
