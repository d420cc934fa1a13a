"""Run a checkpoint over whole KITTI sequences in both protocols, with the inertial baselines, and report.

- ``sequences``: the streaming protocol of the node: for VIFT :func:`vift_ros.engines.offline.run_streaming` (one frame
  at a time, rolling window, newest output); for the inertial filter its engine, one push per frame, with the IMU time
  offset ``imu_time_offset`` (default: the KITTI ``.mat`` offset, ``KITTI_MAT_IMU_TIME_OFFSET_S``).
- ``offline_sequences``: VIFT's test protocol (:func:`vift_ros.engines.offline.run_vift_protocol`); the filter has no
  other protocol, so there it holds the streaming run's metrics (``offline_is_streaming``).
- ``baselines``: :mod:`vift_ros.eval.baselines` on the same sequences (they need the IMU and the ground truth); for
  the filter also the packaged VIFT inertial branch (``vift-inertial``, streaming).

``precision`` ('fp32', 'bf16', 'auto'; ``vift_ros.engines.precision``) is the streaming engine's, as the node's
``precision`` parameter: ``metrics['precision']`` records what it resolved to and why. The offline protocol and the
baselines stay fp32, and the inertial filter runs in float64 whatever is asked, so comparing an fp32 and a bf16 run
of the same checkpoint gives what bf16 costs the node in accuracy.

Every sequence row has ``nees`` / ``nees_pose`` (the filter's covariance consistency, ``None`` for VIFT) and
``standstill_drift_m`` (:mod:`vift_ros.eval.metrics`).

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

from vift_ros.checkpoints import ALIASES, PACKAGED, default_model_path, kind_of, load_model, make_engine, save_model
from vift_ros.data import KittiSequence
from vift_ros.data.kitti import KITTI_MAT_IMU_TIME_OFFSET_S
from vift_ros.data.trajectory import write_kitti
from vift_ros.engines.offline import run_engine, run_streaming, run_vift_protocol
from vift_ros.engines.precision import check_precision
from vift_ros.eval.baselines import BASELINES
from vift_ros.eval.metrics import METRIC_KEYS, evaluate, nees, standstill_drift, update_counts
from vift_ros.eval.plot import plot_trajectories
from vift_ros.geometry import chain_poses

TABLE_KEYS = ('t_rel', 'r_rel', 't_rmse', 'r_rmse', 'ate', 'nees', 'nees_pose', 'standstill_drift_m')
HEADERS = {'t_rel': 't_rel (%)', 'r_rel': 'r_rel (°/100 m)', 't_rmse': 't_rmse (m)', 'r_rmse': 'r_rmse (°)',
           'ate': 'ATE (m)', 'nees': 'NEES', 'nees_pose': 'NEES pose', 'standstill_drift_m': 'standstill drift (m)'}
BASELINE_MODEL = 'vift-inertial'  # the packaged VIFT inertial branch, a baseline row of the filter
# 'sequences' is computed by StreamingVIO (run_streaming), the node's engine; test_demo and test_node check that
# the node over ROS publishes the same poses, hence the label.
METHOD_NAMES = {'sequences': 'model, streaming (StreamingVIO = node)',
                'offline_sequences': 'model, VIFT offline protocol',
                'strapdown': 'baseline: strapdown (GT init, gravity known)',
                'gyro_oracle_speed': 'baseline: gyro integral rotation + GT speed (oracle; r_rel = the gyro integral)',
                BASELINE_MODEL: 'baseline: VIFT inertial branch (vift-inertial, streaming)'}
FILTER_NAMES = {'inertial_ekf': {'sequences': 'model, streaming (InertialOdometry = node)',
                                 'offline_sequences': 'model, offline (= streaming: the filter has one protocol)'},
                'visual_ekf': {'sequences': 'model, streaming (FusedOdometry = node)',
                               'offline_sequences': 'model, offline (= streaming: the filter has one protocol)'}}


@dataclass
class EvalReport:
    """What :func:`evaluate_checkpoint` computed and wrote."""

    metrics: dict[str, Any]
    table: str
    out: Path
    files: dict[str, Path] = field(default_factory=dict)


def _clean(metrics: dict[str, float | None]) -> dict[str, float | None]:
    return {k: (float(v) if v is not None and math.isfinite(v) else None) for k, v in metrics.items()}


def _score(gt: np.ndarray, est: np.ndarray, rel_cov: np.ndarray | None = None,
           pos_cov: np.ndarray | None = None) -> dict[str, float | None]:
    """:func:`evaluate`'s metrics plus ``nees`` / ``nees_pose`` (``None`` without covariances) and the standstill
    drift."""
    values: dict[str, float | None] = dict(evaluate(gt, est))
    values['nees'], values['nees_pose'] = (None, None) if rel_cov is None else nees(gt, est, rel_cov, pos_cov)
    values['standstill_drift_m'] = standstill_drift(gt, est)[0]
    return _clean(values)


def _cell(value: float | None) -> str:
    return 'n/a' if value is None else f'{value:.2f}'


def format_tables(metrics: dict[str, Any]) -> str:
    """Markdown: the paper's Table 1 layout (t_rel / r_rel per sequence), then all metrics per sequence."""
    names_of = {**METHOD_NAMES, **(FILTER_NAMES.get(metrics.get('engine')) or {})}
    rows = [('sequences', metrics['sequences']), ('offline_sequences', metrics['offline_sequences'])]
    rows += [(name, values) for name, values in metrics.get('baselines', {}).items()]
    names = list(metrics['sequences'])
    head = '| method | ' + ' | '.join(f'{s} t_rel | {s} r_rel' for s in names) + ' |'
    lines = [head, '|' + '---|' * (1 + 2 * len(names))]
    for key, values in rows:
        cells = [f'{_cell(values[s]["t_rel"])} | {_cell(values[s]["r_rel"])}' for s in names]
        lines.append(f'| {names_of.get(key, key)} | ' + ' | '.join(cells) + ' |')
    lines += ['', '| method | sequence | ' + ' | '.join(HEADERS[k] for k in TABLE_KEYS) + ' |',
              '|' + '---|' * (2 + len(TABLE_KEYS))]
    for key, values in rows:
        for s in names:
            lines.append(f'| {names_of.get(key, key)} | {s} | '
                         + ' | '.join(_cell(values[s].get(k)) for k in TABLE_KEYS) + ' |')
    precision = metrics.get('precision')
    if precision and precision.get('requested', 'fp32') != 'fp32':
        lines += ['', f"Precision of the streaming engine: {precision['streaming']} ({precision['reason']}); the "
                      f"offline protocol and the baselines: {precision['offline']}."]
    if metrics.get('imu_time_offset_s') is not None:
        lines += ['', f"IMU time offset applied to the filter: {metrics['imu_time_offset_s']:+.3f} s."]
    return '\n'.join(lines) + '\n'


def _open(root: str | os.PathLike, name: str, model: Any) -> KittiSequence:
    camera = None if model.modality == 'inertial' else \
        model.metadata.get('train_config', {}).get('camera', 'image_2')  # the images it was trained on
    seq = KittiSequence(root, name, camera=camera)
    if seq.poses is None or seq.imu is None:
        raise ValueError(f'sequence {name} in {root} needs poses/{name}.txt and imus/{name}.mat for evaluation')
    if camera is not None and not seq.image_paths:
        raise ValueError(f'the checkpoint is visual-inertial, but sequence {name} in {root} has no images')
    return seq


def evaluate_checkpoint(checkpoint: str | os.PathLike, kitti_root: str | os.PathLike, sequences: Sequence[str],
                        out: str | os.PathLike, *, baselines: bool = True, plots: bool = True,
                        update_checkpoint: bool = False, device: str = 'cpu', progress: bool = True,
                        imu_time_offset: float = KITTI_MAT_IMU_TIME_OFFSET_S, precision: str = 'fp32') -> EvalReport:
    """Evaluate ``checkpoint`` (a path, ``'default'`` or ``'vift-inertial'``) on ``sequences`` of ``kitti_root``;
    write into ``out``. ``imu_time_offset`` (s) is the data's IMU offset given to the filter engine (VIFT models take
    none: they learnt the data's timing); ``precision`` is the streaming engine's (module docstring).
    ``update_checkpoint`` stores the test metrics in the checkpoint's metadata (``test``) and rewrites it.
    """
    check_precision(precision)
    model = load_model(str(checkpoint), device=device)
    if model.metadata.get('random'):
        raise ValueError('refusing to report metrics of random weights; pass a trained checkpoint')
    kind = kind_of(model)
    is_filter = kind.is_filter  # streaming is a filter's only protocol, with its own covariances
    network = kind.network(model)  # the VIFT network it runs, if any
    offset = imu_time_offset if is_filter else 0.0  # VIFT learnt the data's timing

    def fresh_engine():
        return make_engine(model, device=device, imu_time_offset=offset, precision=precision)

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics: dict[str, Any] = {
        'sequences': {}, 'offline_sequences': {}, 'baselines': {}, 'checkpoint': str(checkpoint),
        'engine': kind.key,
        'window': None if network is None else network.config.window,
        'modality': model.modality, 'kitti_root': str(kitti_root),
        'imu_time_offset_s': float(imu_time_offset) if is_filter else None, 'offline_is_streaming': is_filter}
    resolved = fresh_engine().precision
    metrics['precision'] = {'requested': precision, 'streaming': resolved.name, 'reason': resolved.reason,
                            'offline': resolved.name if is_filter else 'fp32'}
    reference = load_model(BASELINE_MODEL, device=device) if is_filter and baselines else None
    files: dict[str, Path] = {}
    for name in tqdm(list(sequences), desc='sequences', unit='seq', disable=not progress):
        seq = _open(kitti_root, name, model)
        gt = seq.poses
        if is_filter:
            engine = fresh_engine()
            images = None if model.modality == 'inertial' else seq.load_image
            if images is not None:
                engine.set_camera(seq.projection[:, :3])  # the road-plane speed, where the engine uses it
            run = run_engine(engine, seq.times, seq.imu, images)
            streamed = chain_poses(run['rel'], start=gt[0])
            metrics['sequences'][name] = metrics['offline_sequences'][name] = {
                **_score(gt, streamed, run['rel_cov'], run['pos_cov']), 'update_counts': update_counts(engine)}
            chained = {'sequences': streamed, 'offline_sequences': streamed}
        else:
            images = seq if model.config.modality != 'inertial' else None
            chained = {'sequences': chain_poses(run_streaming(model, images, seq.imu, stamps=seq.times,
                                                              device=device, precision=precision), start=gt[0]),
                       'offline_sequences': chain_poses(run_vift_protocol(model, images, seq.imu, device=device),
                                                        start=gt[0])}
            for key, poses in chained.items():
                metrics[key][name] = _score(gt, poses)
        for key, poses in chained.items():
            path = out / (f'{name}.txt' if key == 'sequences' else f'{name}_offline.txt')
            write_kitti(path, poses)
            files[f'{key}/{name}'] = path
        extra = {} if is_filter else {'VIFT offline protocol': chained['offline_sequences']}
        if baselines:
            runs = {base: (lambda f=function: f(seq.imu, seq.times, gt)) for base, function in BASELINES.items()}
            if reference is not None:
                runs[BASELINE_MODEL] = lambda: run_streaming(reference, None, seq.imu, stamps=seq.times, device=device)
            for base, run_baseline in runs.items():
                poses = chain_poses(run_baseline(), start=gt[0])
                metrics['baselines'].setdefault(base, {})[name] = _score(gt, poses)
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
        model.metadata['test'] = {k: metrics[k] for k in ('sequences', 'offline_sequences', 'baselines', 'engine',
                                                          'imu_time_offset_s')}
        model.metadata.pop('checkpoint', None)
        is_packaged = isinstance(checkpoint, str) and (checkpoint in PACKAGED or checkpoint in ALIASES)
        save_model(default_model_path(checkpoint) if is_packaged else checkpoint, model)
    return EvalReport(metrics, table, out, files)


__all__ = ['EvalReport', 'METRIC_KEYS', 'evaluate_checkpoint', 'format_tables']
