#!/usr/bin/env python3
"""Inertial odometry study: train the learned cues, run the EKF variants on KITTI sequences, print the table.

    tools/inertial_study.py train --work /tmp/cuenet --out vift_ros/models/inertial_cues.json   # 00 01 02 08 09, val 04 06
    tools/inertial_study.py run --sequences 00 01 02 08 09 04 06 --variants fixed noise noise_stop
    tools/inertial_study.py run --sequences 05 07 10 --config vift_ros/models/inertial_ekf.json

Columns: t_rel (%), r_rel (deg/100 m), the gyro integral's r_rel, nees (per-frame relative pose), nees_pose (absolute
position), standstill drift (m), stop recall / false stops (frames moving > 0.3 m flagged stopped).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault('OMP_NUM_THREADS', '1')
os.environ.setdefault('MKL_NUM_THREADS', '1')
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vift_ros.inertial import study  # noqa: E402
from vift_ros.inertial.ekf import EKFConfig  # noqa: E402
from vift_ros.inertial.learn import sequence_features, sequence_labels, train, train_stop  # noqa: E402

MODELS = Path(__file__).resolve().parents[1] / 'vift_ros' / 'models'


def cmd_train(args) -> None:
    def data(names):
        out = []
        for name in names:
            seq = study.load(args.kitti_root, name)
            out.append((sequence_features(seq.imu), sequence_labels(seq.poses, seq.times)))
        return out

    train_data = data(args.train)
    params = train(train_data, data(args.val), args.work, epochs=args.epochs)
    params['stop_lr'] = train_stop(train_data)
    params['train_sequences'], params['val_sequences'] = list(args.train), list(args.val)
    Path(args.out).write_text(json.dumps(params))
    print(f'wrote {args.out} (best validation loss {params["best_val_loss"]:.4f})')


def cmd_run(args) -> None:
    config_values = json.loads(Path(args.config).read_text()) if args.config else {}
    scales = config_values.pop('cue_scales', {})
    config = EKFConfig.from_dict(config_values)
    params = json.loads(Path(args.cues).read_text()) if args.cues and Path(args.cues).is_file() else None
    rows, results = [], {}
    for name in args.sequences:
        seq = study.load(args.kitti_root, name)
        feats = sequence_features(seq.imu) if params is not None else None
        gyro = study.gyro_r_rel(seq)
        for variant in args.variants:
            cues = study.make_cues(variant, params, feats, scales)
            result, _ = study.run_and_score(seq, config, cues)
            result['gyro_r_rel'] = gyro
            rows.append((variant, name, result))
            results.setdefault(variant, {})[name] = result
            print(f'{variant} {name}: ' + ', '.join(f'{k} {result[k]:.3f}' for k in ('t_rel', 'r_rel', 'nees',
                  'nees_pose', 'standstill_drift_m', 'seconds')), flush=True)
    print(study.format_table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


def cmd_calibrate(args) -> None:
    """Scale the output covariances so that the mean NEES is 1 on the validation sequences; rewrite --config."""
    config_values = json.loads(Path(args.config).read_text())
    scales = config_values.pop('cue_scales', {})
    config = EKFConfig.from_dict(config_values)
    params = json.loads(Path(args.cues).read_text()) if args.cues else None
    parts = []
    for name in args.sequences:
        seq = study.load(args.kitti_root, name)
        cues = study.make_cues(args.variant, params, sequence_features(seq.imu) if params else None, scales)
        _, out = study.run_and_score(seq, config, cues)
        parts.append(study.nees_parts(seq, out))
        print(name, parts[-1])
    new = study.calibrate_scales(parts, config.to_dict())
    config_values.update(new)
    config_values['cue_scales'] = scales
    config_values.setdefault('extras', {})['calibrated_on'] = list(args.sequences)
    Path(args.config).write_text(json.dumps(config_values, indent=1) + '\n')
    print('wrote', args.config, new)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--kitti-root', default='data/kitti')
    sub = parser.add_subparsers(dest='command', required=True)
    p = sub.add_parser('train', help='train the learned cues (resumable in --work)')
    p.add_argument('--work', required=True)
    p.add_argument('--out', default=str(MODELS / 'inertial_cues.json'))
    p.add_argument('--train', nargs='+', default=list(study.TRAIN_SEQUENCES))
    p.add_argument('--val', nargs='+', default=list(study.VALIDATION_SEQUENCES))
    p.add_argument('--epochs', type=int, default=25)
    p.set_defaults(func=cmd_train)
    p = sub.add_parser('run', help='run variants and print the table')
    p.add_argument('--sequences', nargs='+', default=list(study.TRAIN_SEQUENCES + study.VALIDATION_SEQUENCES))
    p.add_argument('--variants', nargs='+', default=list(study.VARIANTS), choices=list(study.VARIANTS))
    p.add_argument('--config', default=str(MODELS / 'inertial_ekf.json'))
    p.add_argument('--cues', default=str(MODELS / 'inertial_cues.json'))
    p.add_argument('--json', default=None)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser('calibrate', help='covariance scales from the validation NEES (rewrites --config)')
    p.add_argument('--sequences', nargs='+', default=list(study.VALIDATION_SEQUENCES))
    p.add_argument('--variant', default='noise_stop', choices=list(study.VARIANTS))
    p.add_argument('--config', default=str(MODELS / 'inertial_ekf.json'))
    p.add_argument('--cues', default=str(MODELS / 'inertial_cues.json'))
    p.set_defaults(func=cmd_calibrate)
    args = parser.parse_args(argv)
    args.func(args)


if __name__ == '__main__':
    main()
