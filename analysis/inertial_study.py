"""Measuring the inertial engine on KITTI: t_rel / r_rel, covariance consistency (NEES), standstill drift.

Ground truth is used here only to *score* a run (and, in :mod:`vift_ros.filter.cues`, as training labels on the
training sequences); the engine itself never sees it.

- ``nees``, ``nees_pose``, ``standstill_drift_m``: :func:`vift_ros.eval.metrics.nees` / ``standstill_drift``.
- ``gyro_r_rel``: r_rel of the gyro integral (rotation of :func:`vift_ros.eval.baselines.gyro_oracle_speed`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from vift_ros.data import KittiSequence
from vift_ros.engines.inertial import run_inertial
from vift_ros.eval.baselines import gyro_oracle_speed
from vift_ros.eval.metrics import STANDSTILL_M, evaluate, nees, standstill_drift
from vift_ros.filter.cues import VARIANTS, make_cues  # noqa: F401 (re-exported for the study CLI)
from vift_ros.geometry import chain_poses, pose6_to_matrix, relative_poses

TRAIN_SEQUENCES = ('00', '01', '02', '08', '09')  # tuning / training
VALIDATION_SEQUENCES = ('04', '06')  # selection and covariance calibration
TEST_SEQUENCES = ('05', '07', '10')  # report only


@dataclass
class SequenceData:
    name: str
    imu: np.ndarray
    times: np.ndarray
    poses: np.ndarray


def load(root: str, name: str) -> SequenceData:
    seq = KittiSequence(root, name, camera=None)
    if seq.poses is None or seq.imu is None:
        raise ValueError(f'sequence {name} needs poses and imu under {root}')
    return SequenceData(name, seq.imu, seq.times, seq.poses)


def score(data: SequenceData, out: dict[str, np.ndarray]) -> dict[str, float]:
    gt = data.poses
    est = chain_poses(out['rel'], start=gt[0])
    metrics = evaluate(gt, est)
    nees_rel, nees_pos = nees(gt, est, out['rel_cov'], out['pos_cov'])
    drift, still_frames = standstill_drift(gt, est)
    gt_step = np.linalg.norm(relative_poses(gt)[:, :3, 3], axis=1)
    still = gt_step < STANDSTILL_M
    return {'t_rel': metrics['t_rel'], 'r_rel': metrics['r_rel'], 'ate': metrics['ate'],
            'nees': nees_rel, 'nees_pose': nees_pos, 'standstill_drift_m': drift, 'standstill_frames': still_frames,
            'stop_frames_detected': int(np.sum(out['stopped'])),
            'stop_recall': float(np.mean(out['stopped'][still])) if still.any() else math.nan,
            'stop_false': int(np.sum(out['stopped'] & (gt_step > 0.3)))}


def gyro_r_rel(data: SequenceData) -> float:
    rel = gyro_oracle_speed(data.imu, data.times, data.poses)
    return evaluate(data.poses, chain_poses(rel, start=data.poses[0]))['r_rel']


def run_and_score(data: SequenceData, config, cues=None) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    started = time.perf_counter()
    out = run_inertial(data.imu, data.times, config, cues)
    result = score(data, out)
    result['seconds'] = time.perf_counter() - started
    return result, out


COLUMNS = ('t_rel', 'r_rel', 'gyro_r_rel', 'nees', 'nees_pose', 'standstill_drift_m', 'stop_recall', 'stop_false')


def format_table(rows: list[tuple[str, str, dict[str, float]]]) -> str:
    head = '| variant | seq | ' + ' | '.join(COLUMNS) + ' |'
    lines = [head, '|' + '---|' * (2 + len(COLUMNS))]
    for variant, seq, values in rows:
        cells = []
        for key in COLUMNS:
            v = values.get(key)
            cells.append('n/a' if v is None or (isinstance(v, float) and not math.isfinite(v)) else
                         (f'{v:.2f}' if isinstance(v, float) else str(v)))
        lines.append(f'| {variant} | {seq} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


__all__ = ['COLUMNS', 'SequenceData', 'TEST_SEQUENCES', 'TRAIN_SEQUENCES', 'VALIDATION_SEQUENCES', 'format_table',
           'gyro_r_rel', 'load', 'run_and_score', 'score']


# --------------------------------------------------------------------------------------------------- variants
def nees_parts(data: SequenceData, out: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean NEES per dof of the rotation block, the translation block (of ``rel_cov``) and the position."""
    gt = data.poses
    rel_gt = relative_poses(gt)
    rel_est = pose6_to_matrix(out['rel'])
    e_rot = Rotation.from_matrix(np.swapaxes(rel_est[:, :3, :3], 1, 2) @ rel_gt[:, :3, :3]).as_rotvec()
    e_t = rel_gt[:, :3, 3] - rel_est[:, :3, 3]
    rot = np.einsum('ni,ni->n', e_rot, np.linalg.solve(out['rel_cov'][:, :3, :3], e_rot[..., None])[..., 0])
    tra = np.einsum('ni,ni->n', e_t, np.linalg.solve(out['rel_cov'][:, 3:, 3:], e_t[..., None])[..., 0])
    _, pos = nees(gt, chain_poses(out['rel'], start=gt[0]), out['rel_cov'], out['pos_cov'])
    return {'rot': float(rot.mean() / 3), 'trans': float(tra.mean() / 3), 'pos': pos}


def calibrate_scales(parts: list[dict[str, float]], current: dict[str, float]) -> dict[str, float]:
    """New ``cov_scale_*`` that bring the mean per-dof NEES of the given (validation) runs to 1: each block's
    covariance scale times its NEES (frames of all runs weighted equally per run)."""
    return {'cov_scale_rot': current['cov_scale_rot'] * float(np.mean([p['rot'] for p in parts])),
            'cov_scale_trans': current['cov_scale_trans'] * float(np.mean([p['trans'] for p in parts])),
            'cov_scale_pos': current['cov_scale_pos'] * float(np.mean([p['pos'] for p in parts]))}
