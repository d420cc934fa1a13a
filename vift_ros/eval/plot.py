"""Trajectory plots like the paper's Figure 3: top view (x-z) and height (-y) over distance, a marker every 5 s."""
from __future__ import annotations

import io
import os
from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure

from vift_ros.eval.metrics import trajectory_distances
from vift_ros.io import atomic_write_bytes

GT_STYLE = dict(color='black', linewidth=1.6, linestyle='--')
COLORS = ('tab:red', 'tab:blue', 'tab:green', 'tab:orange', 'tab:purple', 'tab:brown', 'tab:pink', 'tab:olive')
MARKERS = ('o', 's', '^', 'D', 'v', 'P', 'X', '*')

Series = np.ndarray | tuple[np.ndarray, np.ndarray]


def _split(series: Series, num_gt: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Poses and their ground-truth rows from ``poses`` (one per ground-truth pose) or ``(poses, frames)``."""
    poses, frames = series if isinstance(series, tuple) else (series, None)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f'{name}: poses must have shape (N, 4, 4), got {poses.shape}')
    if frames is None:
        if len(poses) != num_gt:
            raise ValueError(f'{name}: {len(poses)} poses for {num_gt} ground-truth poses; pass (poses, frames)')
        frames = np.arange(num_gt)
    frames = np.asarray(frames, dtype=np.int64)
    if frames.shape != (len(poses),) or (len(frames) and (frames.min() < 0 or frames.max() >= num_gt)):
        raise ValueError(f'{name}: frames must be {len(poses)} ground-truth rows in 0..{num_gt - 1}')
    return poses, frames


def marker_frames(stamps: np.ndarray, every_s: float) -> np.ndarray:
    """Ground-truth rows of the first frame at or after each multiple of ``every_s`` seconds since the first."""
    stamps = np.asarray(stamps, dtype=np.float64)
    ticks = stamps[0] + every_s * np.arange(int((stamps[-1] - stamps[0]) // every_s) + 1)
    return np.unique(np.searchsorted(stamps, ticks - 1e-9))


def plot_trajectories(gt: np.ndarray, est: Series | None, out_png: str | os.PathLike,
                      stamps: np.ndarray | None = None, title: str | None = None, marker_every_s: float = 5.0,
                      extra: Mapping[str, Series] | None = None, est_label: str = 'estimate',
                      gt_label: str = 'ground truth') -> None:
    """Write a PNG: top view (camera x-z plane, KITTI convention) above height (-y) over ground-truth distance.

    ``est`` and the values of ``extra`` are poses (N, 4, 4) with one pose per ground-truth pose, or
    ``(poses, frames)`` with the ground-truth row of each pose. With ``stamps`` (N,) (ground-truth frame times,
    seconds) every trajectory gets a marker each ``marker_every_s`` seconds, at the same frames.
    """
    gt = np.asarray(gt, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4) or len(gt) < 2:
        raise ValueError(f'gt must have shape (N >= 2, 4, 4), got {gt.shape}')
    series = {gt_label: (gt, np.arange(len(gt)))}
    if est is not None:
        series[est_label] = _split(est, len(gt), est_label)
    for name, value in (extra or {}).items():
        series[name] = _split(value, len(gt), name)
    marks = None
    if stamps is not None:
        stamps = np.asarray(stamps, dtype=np.float64)
        if stamps.shape != (len(gt),):
            raise ValueError(f'stamps must have shape ({len(gt)},), got {stamps.shape}')
        marks = marker_frames(stamps, marker_every_s)
    distance = trajectory_distances(gt)

    points = np.concatenate([poses[:, :3, 3] for poses, _ in series.values()])
    extent = np.ptp(points[:, [0, 2]], axis=0) + 1e-6
    top_height = float(np.clip(6.0 * extent[1] / extent[0], 2.5, 8.0))  # top view close to its data aspect
    side_height = 2.6
    fig = Figure(figsize=(7.0, top_height + side_height + 1.2), dpi=120, layout='constrained')
    top, side = fig.subplots(2, 1, height_ratios=(top_height, side_height))
    for k, (name, (poses, frames)) in enumerate(series.items()):
        style = GT_STYLE if k == 0 else dict(color=COLORS[(k - 1) % len(COLORS)], linewidth=1.3)
        x, y, z = poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3]
        top.plot(x, z, label=name, zorder=3 if k == 0 else 2, **style)
        side.plot(distance[frames], -y, zorder=3 if k == 0 else 2, **style)
        if marks is not None:
            on = np.flatnonzero(np.isin(frames, marks))
            marker = dict(marker=MARKERS[k % len(MARKERS)], markersize=4.5, linestyle='none', color=style['color'],
                          markerfacecolor='white' if k == 0 else style['color'], zorder=4)
            top.plot(x[on], z[on], **marker)
            side.plot(distance[frames[on]], -y[on], **marker)
    top.plot(gt[0, 0, 3], gt[0, 2, 3], marker='*', markersize=13, color='gold', markeredgecolor='black',
             linestyle='none', label='start', zorder=5)
    top.set_aspect('equal', adjustable='datalim')
    top.set_xlabel('x [m]')
    top.set_ylabel('z [m]')
    top.set_title('top view' + (f' (markers every {marker_every_s:g} s)' if marks is not None else ''),
                  fontsize=10)
    top.legend(loc='best', fontsize=9, framealpha=0.9)
    side.set_xlabel('distance travelled (ground truth) [m]')
    side.set_ylabel('height −y [m]')
    side.set_title('height', fontsize=10)
    for axis in (top, side):
        axis.grid(True, linewidth=0.4, alpha=0.6)
    if title:
        fig.suptitle(title, fontsize=12)
    buffer = io.BytesIO()
    fig.savefig(buffer, format='png')
    atomic_write_bytes(out_png, buffer.getvalue())
