"""``vift_import_official``: the paper's model (Visual-Selective-VIO encoder + VIFT checkpoint) as one vift_ros
checkpoint for ``vift_node``, ``vift_eval`` and ``vift_train``."""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

PROG = 'vift_import_official'


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'not an integer: {text!r}') from None
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be >= 1, got {value}')
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description='Convert the published VIFT weights into one vift_ros checkpoint (config, weights and the '
                    'source files with their SHA-256; it loads without unpickling). The files are read with '
                    'torch.load(weights_only=True): one that needs arbitrary unpickling, which can run code from '
                    'the file, is refused and what it would unpickle is named, unless --allow-pickle.',
        epilog=f'example: {PROG} --encoder vf_512_if_256_3e-05.model --pose epoch_199.ckpt --out vift_paper.pt\n'
               'then:    ros2 run vift_ros vift_node --ros-args -p model_path:=vift_paper.pt\n'
               'Exit status: 0 on success, 1 for a missing, unsafe or unfitting file, 2 for bad options.',
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--encoder', type=Path, required=True, metavar='ENC',
                        help="Visual-Selective-VIO's encoder file (e.g. vf_512_if_256_3e-05.model): its "
                             'Feature_net.* keys')
    parser.add_argument('--pose', type=Path, required=True, metavar='CKPT',
                        help="a VIFT Lightning checkpoint (e.g. epoch_199.ckpt): the net.* keys of its state_dict")
    parser.add_argument('--out', type=Path, required=True, metavar='OUT.pt', help='checkpoint file to write')
    parser.add_argument('--allow-pickle', action='store_true',
                        help='unpickle files that need it (VIFT checkpoints pickle optimizer partials and their '
                             'loss in hyper_parameters); only for files you trust')
    parser.add_argument('--window', type=_positive, default=10, metavar='N',
                        help='latents in the pose window (default: %(default)s, what VIFT checkpoints were '
                             'trained with)')
    parser.add_argument('--force', action='store_true', help='replace an existing --out')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vift_import_official``; returns the exit status."""
    args = build_parser().parse_args(argv)
    from vift_ros.checkpoints import CheckpointError  # torch only after the argument errors
    from vift_ros.checkpoints.official import import_official
    try:
        model = import_official(args.encoder, args.pose, args.out, window=args.window,
                                allow_pickle=args.allow_pickle, force=args.force)
    except CheckpointError as error:
        print(f'{PROG}: error: {error}', file=sys.stderr)
        if not args.allow_pickle and 'allow_pickle=True' in str(error):
            print(f'{PROG}: if you trust these files, run again with --allow-pickle', file=sys.stderr)
        return 1
    imported = model.metadata['imported']
    parameters = sum(p.numel() for p in model.parameters())
    epoch = model.metadata.get('epoch')
    print(f'wrote {args.out}: VIFT {model.config.modality}, window {model.config.window}, {parameters:,} parameters'
          + (f', VIFT epoch {epoch}' if epoch is not None else ''))
    for role in ('encoder', 'pose'):
        print(f'  {role}: {imported[role]["path"]} ({imported[role]["bytes"]:,} bytes, '
              f'sha256 {imported[role]["sha256"]})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
