#!/usr/bin/env python3
"""Package a vift_train run as vift_ros/models/vio_rendered.pt (compact storage, what it was trained on)."""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vift_ros.model.checkpoint import STORAGES  # noqa: E402
from vift_ros.train.package import package_run  # noqa: E402

TRAINED_ON = ('KITTI odometry 00 01 02 04 06 08 09 (last 10 % of each held out for validation): camera-2 images '
              'rendered by vift_render_kitti (world seed {seed}) along the real ground-truth camera paths, with the '
              'real KITTI IMU (imus/XX.mat). Synthetic pixels: it will not work on a real camera.')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('run', type=Path, help='vift_train --out folder')
    parser.add_argument('--out', type=Path, default=Path('vift_ros/models/vio_rendered.pt'))
    parser.add_argument('--seed', type=int, required=True, help='world seed of the rendered training images')
    parser.add_argument('--storage', default='int4', choices=STORAGES)
    parser.add_argument('--first-stage', metavar='TEXT',
                        help='for a latent run: the end2end run whose frozen encoder it used, in words (metadata)')
    args = parser.parse_args()
    extra = {'render_seed': args.seed, **({'first_stage': args.first_stage} if args.first_stage else {})}
    try:
        path = package_run(args.run, args.out, TRAINED_ON.format(seed=args.seed), args.storage, extra)
    except (FileNotFoundError, ValueError) as exc:
        parser.error(str(exc))
    print(f'wrote {path} ({path.stat().st_size / 2 ** 20:.1f} MiB)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
