"""``vift_train``: train VIFT (paper latent recipe, inertial branch end to end, or all encoders end to end)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence

from vift_ros.model.losses import LOSSES
from vift_ros.train.config import (
    MODES,
    POSE_NETS,
    QAT_FORMATS,
    SCHEDULERS,
    SELECT,
    TEST_SEQUENCES,
    TRAIN_SEQUENCES,
    TrainConfig,
)

PROG = 'vift_train'
# Defaults that differ from the paper's latent recipe when --mode inertial is chosen (see docs/training.md).
INERTIAL_DEFAULTS = {'data_init': True}
IMAGE_ONLY = (('encoder', '--encoder'), ('camera', '--camera'), ('img_h', '--img-h'), ('img_w', '--img-w'),
              ('encoder_width', '--encoder-width'), ('lite', '--lite'))
LITE = {'encoder_width': 0.25, 'img_h': 64, 'img_w': 208}  # VIFTConfig.lite()


def build_parser() -> argparse.ArgumentParser:
    d = argparse.Namespace(**{f.name: f.default for f in dataclasses.fields(TrainConfig)
                              if f.default is not dataclasses.MISSING})
    p = argparse.ArgumentParser(
        prog=PROG,
        description='Train VIFT on KITTI. latent: the paper (frozen Visual-Selective-VIO encoders, latents cached '
                    'once, pose transformer trained on them); inertial: the inertial encoder + causal transformer '
                    'trained end to end on IMU windows (no images needed); end2end: all encoders trainable (images '
                    'needed); pairs: the encoders pretrained on single frame pairs through a linear head, for a '
                    'latent stage to take as --encoder (images needed). Validation is the last --val-fraction of '
                    'every training sequence; the test sequences are evaluated once, after training, with the best '
                    'validation checkpoint.',
        epilog='Examples:\n'
               '  vift_train --mode latent --encoder vf_512_if_256_3e-05.model --kitti-root data/kitti_full\n'
               '  vift_train --mode inertial --kitti-root data/kitti --out runs/inertial --window 32 --epochs 30\n'
               '  vift_train --mode end2end --encoder random --lite --kitti-root rendered --chunk 8 --batch-size 64\n'
               '  vift_train --mode pairs --encoder random --lite --kitti-root rendered --out runs/pairs --lr 1e-3\n'
               '  vift_train --mode latent --encoder runs/pairs/best.pt --lite --kitti-root rendered --window 11\n'
               '  torchrun --nproc_per_node 2 -m vift_ros.train.cli --mode inertial ... (DDP; gloo on CPU)\n'
               'Resume an interrupted run with the same arguments plus --resume.',
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--mode', choices=MODES, default=d.mode, help='what to train (default: %(default)s)')
    p.add_argument('--kitti-root', default=d.kitti_root, help='KITTI layout: poses/, imus/, sequences/XX/times.txt '
                   '(+ images for latent/end2end/pairs) (default: %(default)s)')
    p.add_argument('--more-roots', nargs='+', default=[], metavar='ROOT',
                   help="more KITTI roots (e.g. other rendered worlds) whose --train-sequences are added, each "
                   "sequence XX of the k-th named 'XX-wk' (not in the paper)")
    p.add_argument('--out', default=d.out, help='run directory (default: %(default)s)')
    p.add_argument('--resume', action='store_true', help='continue the run in --out from its last epoch')
    p.add_argument('--train-sequences', nargs='+', default=list(TRAIN_SEQUENCES), metavar='XX')
    p.add_argument('--test-sequences', nargs='*', default=list(TEST_SEQUENCES), metavar='XX',
                   help='evaluated once after training (none: skip)')
    p.add_argument('--val-fraction', type=float, default=d.val_fraction,
                   help='tail of every training sequence held out for validation (default: %(default)s)')
    p.add_argument('--camera', default=d.camera, help='image folder for latent/end2end/pairs (default: %(default)s)')
    p.add_argument('--encoder', help="latent/end2end/pairs: Visual-Selective-VIO encoder file, a vift_ros checkpoint "
                   "(its encoder, e.g. from vift_import_official), or 'random'")
    p.add_argument('--window', type=int, help=f'latents per window (default: {d.window} = 11 images, 1 in mode '
                   'pairs; the paper ablation uses 64)')
    p.add_argument('--epoch-fraction', type=float, default=d.epoch_fraction,
                   help='share of the training windows drawn each epoch (default: %(default)s)')
    p.add_argument('--chunk', type=int, default=d.chunk,
                   help='inertial, end2end: draw runs of this many consecutive windows and encode each latent once '
                        'per run (same windows, fewer encoder passes; default: %(default)s)')
    p.add_argument('--epochs', type=int, default=d.epochs)
    p.add_argument('--batch-size', type=int, default=d.batch_size)
    p.add_argument('--lr', type=float, default=d.lr)
    p.add_argument('--weight-decay', type=float, default=d.weight_decay)
    p.add_argument('--scheduler', choices=SCHEDULERS, default=d.scheduler,
                   help='restarts: CosineAnnealingWarmRestarts (the paper); cosine: one cosine over all epochs')
    p.add_argument('--restart-epochs', type=int, default=d.restart_epochs)
    p.add_argument('--warmup-epochs', type=int, default=d.warmup_epochs)
    p.add_argument('--loss', choices=sorted(LOSSES), default=d.loss,
                   help='rpmg: L1 + RPMG (paper); data_rpmg: with data balancing; l1 (Euler L1, weight 10); '
                        'l2 (weight 100); data_l1 (default: %(default)s)')
    p.add_argument('--angle-weight', type=float, help="rotation weight (default: the loss's paper weight)")
    p.add_argument('--speed-weight', type=float, metavar='FLOOR',
                   help="divide each frame's translation error by max(|t_gt|, FLOOR m per frame): the frame's weight "
                        'in the KITTI t_rel metric, so slow frames and stops count as much as there (not in the '
                        'paper; default: off)')
    p.add_argument('--pose-net', choices=POSE_NETS, default=d.pose_net, help='mlp: the paper\'s MLP baseline')
    for name in ('embed_dim', 'num_layers', 'nhead', 'dim_feedforward', 'inertial_dim', 'img_h', 'img_w'):
        p.add_argument('--' + name.replace('_', '-'), type=int, default=getattr(d, name))
    p.add_argument('--encoder-width', type=float, default=d.encoder_width,
                   help='image encoder channel multiplier (default: %(default)s, the paper)')
    p.add_argument('--lite', action='store_true', help='the lite image encoder (VIFTConfig.lite): '
                   + ', '.join(f'--{k.replace("_", "-")} {v}' for k, v in LITE.items()))
    p.add_argument('--imu', action=argparse.BooleanOptionalAction, default=d.use_imu,
                   help='--no-imu: the visual-only ablation (no inertial encoder; in latent mode on a visual-only '
                        '--encoder)')
    p.add_argument('--augment', action='store_true', help='end2end, pairs: photometric jitter per window')
    p.add_argument('--drop-imu', type=float, default=d.drop_imu, metavar='P',
                   help='modality dropout: zero the inertial half of each training latent with probability P, so '
                        'the images must carry the motion alone (not in the paper; default: %(default)s)')
    p.add_argument('--standstills', type=float, default=d.standstills, metavar='F',
                   help='visual-only: insert synthetic stops (a training frame repeated 1-20 times, ground truth '
                        'at rest) making up fraction F of the training frames; KITTI barely stands still (not in '
                        'the paper; default: %(default)s)')
    p.add_argument('--dropout', type=float, default=d.dropout)
    p.add_argument('--data-init', action=argparse.BooleanOptionalAction, default=None,
                   help='standardise the IMU in the first conv\'s initial weights and start the output at the mean '
                        'pose (default: on for inertial, off otherwise)')
    p.add_argument('--head-init', action='store_true',
                   help='with data init: scale the last layer\'s rows by the spread of each pose component, so the '
                        'first outputs scatter around the mean pose as the data do')
    p.add_argument('--select', choices=SELECT, default=d.select, help='model selection on the validation split')
    p.add_argument('--init', metavar='CHECKPOINT', help='start from the weights of this vift_ros checkpoint (same '
                   'dimensions): fine-tuning, e.g. with --qat')
    p.add_argument('--qat', choices=[f for f in QAT_FORMATS if f],
                   help='latent: quantisation-aware training, train and '
                   'validate through the rounding of this storage (package the run with the same --storage)')
    p.add_argument('--seed', type=int, default=d.seed)
    p.add_argument('--device', default=d.device, help='cpu or cuda (default: %(default)s)')
    p.add_argument('--threads', type=int, default=d.threads, help='torch CPU threads (0: torch default)')
    p.add_argument('--no-progress', action='store_true', help='no progress bars')
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    data_init = args.data_init if args.data_init is not None else (args.mode == 'inertial' and not args.init)
    if args.window is None:
        args.window = 1 if args.mode == 'pairs' else TrainConfig.window
    if args.lite:
        args.encoder_width, args.img_h, args.img_w = LITE['encoder_width'], LITE['img_h'], LITE['img_w']
    return TrainConfig(
        mode=args.mode, kitti_root=args.kitti_root, more_roots=tuple(args.more_roots), out=args.out,
        train_sequences=tuple(args.train_sequences),
        val_fraction=args.val_fraction, test_sequences=tuple(args.test_sequences), camera=args.camera,
        window=args.window, epoch_fraction=args.epoch_fraction, chunk=args.chunk, epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr, weight_decay=args.weight_decay, scheduler=args.scheduler, restart_epochs=args.restart_epochs,
        warmup_epochs=args.warmup_epochs, loss=args.loss, angle_weight=args.angle_weight,
        speed_weight=args.speed_weight, pose_net=args.pose_net,
        embed_dim=args.embed_dim, num_layers=args.num_layers, nhead=args.nhead,
        dim_feedforward=args.dim_feedforward, inertial_dim=args.inertial_dim, img_h=args.img_h, img_w=args.img_w,
        encoder_width=args.encoder_width, use_imu=args.imu, augment=args.augment, drop_imu=args.drop_imu,
        standstills=args.standstills,
        dropout=args.dropout,
        data_init=data_init, head_init=args.head_init, encoder=args.encoder, select=args.select, init=args.init,
        qat=args.qat, seed=args.seed, device=args.device, threads=args.threads)


def _ignored(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str | None:
    """Why an option given (away from its default) would not change this run, or None."""
    changed = [flag for dest, flag in IMAGE_ONLY if getattr(args, dest) != parser.get_default(dest)]
    if args.mode == 'inertial' and changed:
        verb = 'applies' if len(changed) == 1 else 'apply'
        return (f'{", ".join(changed)} {verb} to the image modes (latent, end2end, pairs); --mode inertial uses no '
                'images')
    sized = [flag for dest, flag in IMAGE_ONLY[2:5] if getattr(args, dest) != parser.get_default(dest)]
    if args.lite and sized:
        return f'--lite sets the encoder width and image size: drop {", ".join(sized)}'
    pose_only = [flag for dest, flag in (('loss', '--loss'), ('angle_weight', '--angle-weight'),
                                         ('pose_net', '--pose-net'), ('head_init', '--head-init'))
                 if getattr(args, dest) != parser.get_default(dest)]
    if args.mode == 'pairs' and pose_only:
        return (f'{", ".join(pose_only)}: mode pairs trains the encoders through its own head and loss '
                '(vift_ros.train.pairs), not the pose network')
    if args.scheduler != 'restarts' and args.restart_epochs != parser.get_default('restart_epochs'):
        return f'--restart-epochs applies to --scheduler restarts only (got --scheduler {args.scheduler})'
    return None


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    ignored = _ignored(parser, args)
    if ignored:
        parser.error(ignored)
    try:
        config = config_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    from vift_ros.train.loop import _distributed, train  # torch import after argument errors
    tic = time.time()
    try:
        result = train(config, resume=args.resume, progress=not args.no_progress)
    except (FileExistsError, FileNotFoundError, ValueError, KeyError) as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 1
    if _distributed()[0] != 0:
        return 0
    minutes = (time.time() - tic) / 60
    print(f'{PROG}: {len(result.history)} epochs in {result.out} ({minutes:.1f} min this call); best epoch '
          f'{result.best_epoch + 1} by {config.select}: {json.dumps(result.best)}')
    if config.test_sequences and result.model is not None and config.mode == 'inertial':
        from vift_ros.eval.evaluate import evaluate_checkpoint
        report = evaluate_checkpoint(result.out / 'best.pt', config.kitti_root, config.test_sequences,
                                     result.out / 'test', baselines=True, update_checkpoint=True)
        print(report.table)
    elif config.mode == 'pairs':
        print(f'{PROG}: the encoders of {result.out / "best.pt"} are pretrained (its pose network is untrained): '
              f'train the pose transformer on them with --mode latent --encoder {result.out / "best.pt"}')
    elif config.test_sequences and config.mode != 'inertial':
        print(f'{PROG}: test: run vift_eval --checkpoint {result.out / "best.pt"} --kitti-root ROOT --sequences '
              f'{" ".join(config.test_sequences)} on a root with the test images')
    return 0


if __name__ == '__main__':
    sys.exit(main())
