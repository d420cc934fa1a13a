"""Run a checkpoint over whole KITTI sequences in both protocols, with the inertial baselines, and report.

- ``sequences``: the streaming protocol of the node (:func:`vift_ros.inference.run_streaming`: one frame at a time,
  rolling window, newest output).
- ``offline_sequences``: VIFT's test protocol (:func:`vift_ros.inference.run_vift_protocol`).
- ``baselines``: :mod:`vift_ros.eval.baselines` on the same sequences (they need the IMU and the ground truth).

An inertial checkpoint needs only ``poses/XX.txt``, ``imus/XX.mat`` and ``sequences/XX/times.txt`` under the root.
Outputs in ``out``: ``XX.txt`` (streaming) and ``XX_offline.txt`` KITTI trajectories, ``metrics.json``,
``table.md`` and ``XX.png`` plots (ground truth, both protocols and the baselines, a marker every 5 s).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from vift_ros.data import KittiSequence
from vift_ros.eval.baselines import BASELINES
from vift_ros.eval.metrics import METRIC_KEYS, evaluate
from vift_ros.eval.plot import plot_trajectories
from vift_ros.eval.trajectory import write_kitti
from vift_ros.geometry import chain_poses
from vift_ros.inference import run_streaming, run_vift_protocol
from vift_ros.model import VIFT, default_model_path, load_model, save_checkpoint

TABLE_KEYS = ('t_rel', 'r_rel', 't_rmse', 'r_rmse', 'ate')
HEADERS = {'t_rel': 't_rel (%)', 'r_rel': 'r_rel (°/100 m)', 't_rmse': 't_rmse (m)', 'r_rmse': 'r_rmse (°)',
           'ate': 'ATE (m)'}
# 'sequences' is computed by StreamingVIO (run_streaming), the node's engine; test_demo and test_node check that
# the node over ROS publishes the same poses, hence the label.
METHOD_NAMES = {'sequences': 'model, streaming (StreamingVIO = node)',
                'offline_sequences': 'model, VIFT offline protocol',
                'strapdown': 'baseline: strapdown (GT init, gravity known)',
                'gyro_oracle_speed': 'baseline: gyro rotation + GT speed (oracle)'}


@dataclass
class EvalReport:
    """What :func:`evaluate_checkpoint` computed and wrote."""

    metrics: dict[str, Any]
    table: str
    out: Path
    files: dict[str, Path] = field(default_factory=dict)


def _clean(metrics: dict[str, float]) -> dict[str, float | None]:
    return {k: (float(v) if math.isfinite(v) else None) for k, v in metrics.items()}


def _cell(value: float | None) -> str:
    return 'n/a' if value is None else f'{value:.2f}'


def format_tables(metrics: dict[str, Any]) -> str:
    """Markdown: the paper's Table 1 layout (t_rel / r_rel per sequence), then all metrics per sequence."""
    rows = [('sequences', metrics['sequences']), ('offline_sequences', metrics['offline_sequences'])]
    rows += [(name, values) for name, values in metrics.get('baselines', {}).items()]
    names = list(metrics['sequences'])
    head = '| method | ' + ' | '.join(f'{s} t_rel | {s} r_rel' for s in names) + ' |'
    lines = [head, '|' + '---|' * (1 + 2 * len(names))]
    for key, values in rows:
        cells = [f'{_cell(values[s]["t_rel"])} | {_cell(values[s]["r_rel"])}' for s in names]
        lines.append(f'| {METHOD_NAMES.get(key, key)} | ' + ' | '.join(cells) + ' |')
    lines += ['', '| method | sequence | ' + ' | '.join(HEADERS[k] for k in TABLE_KEYS) + ' |',
              '|' + '---|' * (2 + len(TABLE_KEYS))]
    for key, values in rows:
        for s in names:
            lines.append(f'| {METHOD_NAMES.get(key, key)} | {s} | '
                         + ' | '.join(_cell(values[s][k]) for k in TABLE_KEYS) + ' |')
    return '\n'.join(lines) + '\n'


def _open(root: str | os.PathLike, name: str, model: VIFT) -> KittiSequence:
    camera = None if model.config.modality == 'inertial' else \
        model.metadata.get('train_config', {}).get('camera', 'image_2')  # the images it was trained on
    seq = KittiSequence(root, name, camera=camera)
    if seq.poses is None or seq.imu is None:
        raise ValueError(f'sequence {name} in {root} needs poses/{name}.txt and imus/{name}.mat for evaluation')
    if camera is not None and not seq.image_paths:
        raise ValueError(f'the checkpoint is visual-inertial, but sequence {name} in {root} has no images')
    return seq


def evaluate_checkpoint(checkpoint: str | os.PathLike, kitti_root: str | os.PathLike, sequences: Sequence[str],
                        out: str | os.PathLike, *, baselines: bool = True, plots: bool = True,
                        update_checkpoint: bool = False, device: str = 'cpu', progress: bool = True) -> EvalReport:
    """Evaluate ``checkpoint`` (a path or ``'default'``) on ``sequences`` of ``kitti_root``; write into ``out``.

    ``update_checkpoint`` stores the test metrics in the checkpoint's metadata (``test``) and rewrites it.
    """
    model = load_model(str(checkpoint), device=device)
    if model.metadata.get('random'):
        raise ValueError('refusing to report metrics of random weights; pass a trained checkpoint')
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics: dict[str, Any] = {'sequences': {}, 'offline_sequences': {}, 'baselines': {},
                               'checkpoint': str(checkpoint), 'window': model.config.window,
                               'modality': model.config.modality, 'kitti_root': str(kitti_root)}
    files: dict[str, Path] = {}
    for name in tqdm(list(sequences), desc='sequences', unit='seq', disable=not progress):
        seq = _open(kitti_root, name, model)
        images = seq if model.config.modality != 'inertial' else None
        gt = seq.poses
        estimates = {
            'sequences': run_streaming(model, images, seq.imu, stamps=seq.times, device=device),
            'offline_sequences': run_vift_protocol(model, images, seq.imu, device=device),
        }
        chained = {}
        for key, rel in estimates.items():
            chained[key] = chain_poses(rel, start=gt[0])
            metrics[key][name] = _clean(evaluate(gt, chained[key]))
            path = out / (f'{name}.txt' if key == 'sequences' else f'{name}_offline.txt')
            write_kitti(path, chained[key])
            files[f'{key}/{name}'] = path
        extra = {'VIFT offline protocol': chained['offline_sequences']}
        if baselines:
            for base, function in BASELINES.items():
                poses = chain_poses(function(seq.imu, seq.times, gt), start=gt[0])
                metrics['baselines'].setdefault(base, {})[name] = _clean(evaluate(gt, poses))
                if base != 'strapdown':  # strapdown drifts by kilometres and would squash the plot
                    extra[METHOD_NAMES[base].replace('baseline: ', '')] = poses
        if plots:
            png = out / f'{name}.png'
            plot_trajectories(gt, chained['sequences'], png, stamps=seq.times, extra=extra,
                              title=f'KITTI {name}: {Path(str(checkpoint)).name}', est_label='model (streaming)')
            files[f'plot/{name}'] = png
    table = format_tables(metrics)
    (out / 'metrics.json').write_text(json.dumps(metrics, indent=2) + '\n')
    (out / 'table.md').write_text(table)
    files['json'], files['table'] = out / 'metrics.json', out / 'table.md'
    if update_checkpoint:
        model.metadata['test'] = {k: metrics[k] for k in ('sequences', 'offline_sequences', 'baselines')}
        model.metadata.pop('checkpoint', None)
        save_checkpoint(default_model_path() if str(checkpoint) == 'default' else checkpoint, model.cpu())
    return EvalReport(metrics, table, out, files)


__all__ = ['EvalReport', 'METRIC_KEYS', 'evaluate_checkpoint', 'format_tables']
