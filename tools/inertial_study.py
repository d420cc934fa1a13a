#!/usr/bin/env python3
"""Inertial odometry study: train the learned cues, tune / calibrate the EKF, run the variants on KITTI sequences,
package the filter as vift_ros/checkpoints/packaged/inertial.pt.

    tools/inertial_study.py train --work out/inertial/cuenet --out out/inertial/cues.json    # 00 01 02 08 09, val 04 06
    tools/inertial_study.py calibrate --config out/inertial/ekf.json --cues out/inertial/cues.json   # on 04 06
    tools/inertial_study.py package --config out/inertial/ekf.json --cues out/inertial/cues.json --variant fixed
    tools/inertial_study.py run --sequences 05 07 10 --variants fixed fixed_v0 noise   # the packaged filter's

``run`` and ``calibrate`` take the configuration and cues of ``--model`` (default: the packaged filter) unless
``--config`` / ``--cues`` (the study's JSON files) are given; runs on KITTI apply ``--imu-time-offset`` (default the
KITTI .mat offset, vift_ros.data.kitti.KITTI_MAT_IMU_TIME_OFFSET_S); the packaged config keeps its own offset at 0.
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

from analysis import inertial_study as study  # noqa: E402
from vift_ros.checkpoints import default_model_path, load_model  # noqa: E402
from vift_ros.data.kitti import KITTI_MAT_IMU_TIME_OFFSET_S  # noqa: E402
from vift_ros.filter.config import EKFConfig  # noqa: E402
from vift_ros.filter.cues import sequence_features, sequence_labels, train, train_stop  # noqa: E402
from vift_ros.train.package import package_filter  # noqa: E402

WORK = Path('out') / 'inertial'


def _inputs(args) -> tuple[dict, dict | None, dict]:
    """(config values, cue parameters, cue scales) from --config / --cues JSON files, else from --model."""
    if args.config:
        values = json.loads(Path(args.config).read_text())
        scales = values.pop('cue_scales', {})
    else:
        model = load_model(args.model)
        values, scales = model.config.to_dict(), model.cue_scales
    if args.cues:
        params = json.loads(Path(args.cues).read_text())
    else:
        params = None if args.config else load_model(args.model).cues
    return values, params, scales


def _kitti(values: dict, offset: float) -> EKFConfig:
    return EKFConfig.from_dict({**values, 'imu_time_offset': offset})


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
    values, params, scales = _inputs(args)
    config = _kitti(values, args.imu_time_offset)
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
    """Scale the output covariances so that the mean NEES is 1 on the validation sequences; write --out."""
    values, params, scales = _inputs(args)
    config = _kitti(values, args.imu_time_offset)
    parts = []
    for name in args.sequences:
        seq = study.load(args.kitti_root, name)
        cues = study.make_cues(args.variant, params, sequence_features(seq.imu) if params else None, scales)
        _, out = study.run_and_score(seq, config, cues)
        parts.append(study.nees_parts(seq, out))
        print(name, parts[-1])
    new = study.calibrate_scales(parts, config.to_dict())
    values.update(new)
    values['cue_scales'] = scales
    values.setdefault('extras', {})['calibrated_on'] = list(args.sequences)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(values, indent=1) + '\n')
    print('wrote', args.out, new)


def cmd_package(args) -> None:
    """The filter checkpoint from the study's JSON files; the config's time offset is set to 0 (a property of the
    data, applied by whoever runs it on KITTI)."""
    values = json.loads(Path(args.config).read_text())
    scales = values.pop('cue_scales', {})
    config = EKFConfig.from_dict(values)
    params = json.loads(Path(args.cues).read_text()) if study.VARIANTS[args.variant] else None
    train_seqs = (params or {}).get('train_sequences', list(study.TRAIN_SEQUENCES))
    metadata = {
        'source': 'inertial_ekf',
        'description': 'error-state EKF inertial odometry: strapdown with estimated gyro/accelerometer biases, '
                       'IMU-car misalignment and lever arm, non-holonomic constraints, zero-velocity updates; '
                       f'learned cues of variant {args.variant!r} '
                       f'({", ".join(study.VARIANTS[args.variant]) or "none"})',
        'variant': args.variant,
        'cue_train_sequences': train_seqs,
        'cue_val_sequences': (params or {}).get('val_sequences', list(study.VALIDATION_SEQUENCES)),
        'tuned_on': values.get('extras', {}).get('tuned_on', list(study.TRAIN_SEQUENCES)),
        'calibrated_on': values.get('extras', {}).get('calibrated_on', list(study.VALIDATION_SEQUENCES)),
        'test_sequences': list(study.TEST_SEQUENCES),
        'command': f'tools/inertial_study.py package --config {args.config} --cues {args.cues} '
                   f'--variant {args.variant}',
        'time_offsets_s': {'config_imu_time_offset': 0.0, 'kitti_mat_imu': KITTI_MAT_IMU_TIME_OFFSET_S,
                           'note': 'the KITTI .mat IMU is late by 58 ms against the ground truth '
                                   '(analysis.alignment); vift_eval and the demo apply it on KITTI data'},
    }
    package_filter(args.out, config, args.variant, params, scales, metadata)
    print('wrote', args.out)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--kitti-root', default='data/kitti')
    sub = parser.add_subparsers(dest='command', required=True)
    p = sub.add_parser('train', help='train the learned cues (resumable in --work)')
    p.add_argument('--work', required=True)
    p.add_argument('--out', default=str(WORK / 'cues.json'))
    p.add_argument('--train', nargs='+', default=list(study.TRAIN_SEQUENCES))
    p.add_argument('--val', nargs='+', default=list(study.VALIDATION_SEQUENCES))
    p.add_argument('--epochs', type=int, default=25)
    p.set_defaults(func=cmd_train)

    def inputs(p) -> None:
        p.add_argument('--model', default='default', help='checkpoint whose config / cues are used (default: packaged)')
        p.add_argument('--config', default=None, help='EKF config JSON instead of the model\'s')
        p.add_argument('--cues', default=None, help='cue parameter JSON instead of the model\'s')
        p.add_argument('--imu-time-offset', type=float, default=KITTI_MAT_IMU_TIME_OFFSET_S,
                       help='IMU time offset (s) of the data (default: the KITTI .mat offset)')

    p = sub.add_parser('run', help='run variants and print the table')
    p.add_argument('--sequences', nargs='+', default=list(study.TRAIN_SEQUENCES + study.VALIDATION_SEQUENCES))
    p.add_argument('--variants', nargs='+', default=list(study.VARIANTS), choices=list(study.VARIANTS))
    p.add_argument('--json', default=None)
    inputs(p)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser('calibrate', help='covariance scales from the validation NEES (writes --out)')
    p.add_argument('--sequences', nargs='+', default=list(study.VALIDATION_SEQUENCES))
    p.add_argument('--variant', default='noise_stop', choices=list(study.VARIANTS))
    p.add_argument('--out', default=str(WORK / 'ekf.json'))
    inputs(p)
    p.set_defaults(func=cmd_calibrate)
    p = sub.add_parser('package', help='write the filter checkpoint (vift_ros/checkpoints/packaged/inertial.pt)')
    p.add_argument('--config', default=str(WORK / 'ekf.json'))
    p.add_argument('--cues', default=str(WORK / 'cues.json'))
    p.add_argument('--variant', default='fixed', choices=list(study.VARIANTS))
    p.add_argument('--out', default=str(default_model_path()))
    p.set_defaults(func=cmd_package)
    args = parser.parse_args(argv)
    args.func(args)


if __name__ == '__main__':
    main()
