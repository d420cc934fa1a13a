"""Trajectory files: KITTI (12 values, or 13 with a leading frame index) and TUM (``t x y z qx qy qz qw``).

Reading validates every line (column count, numbers, NaN/inf, orthonormal rotations, unit quaternions, increasing
frame indices and stamps) and names the file and line of the first problem. Writing is atomic: a temporary file in
the target folder is renamed over the target only once it is complete.

Association to a ground truth (:func:`match_frames`): an estimate with frame indices is matched by index, one with
stamps (TUM) by the nearest ground-truth stamp within ``max_dt``, and a plain 12-column estimate must have one pose per
ground-truth pose.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vift_ros.geometry import matrix_to_quaternion, quaternion_to_matrix
from vift_ros.io import atomic_write_bytes

FORMATS = ('auto', 'kitti', 'tum')
_COLUMNS = {12: 'kitti', 13: 'kitti', 8: 'tum'}
_SPLIT = re.compile(r'[\s,]+')


class TrajectoryError(ValueError):
    """A trajectory file or array that cannot be used, with the file and line (or index) at fault."""


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Absolute poses with optional frame indices (KITTI 13-column files) or stamps in seconds (TUM files)."""

    poses: np.ndarray  # (N, 4, 4) float64
    frames: np.ndarray | None = None  # (N,) int64, strictly increasing
    stamps: np.ndarray | None = None  # (N,) float64 seconds, strictly increasing
    format: str = 'kitti'
    source: str = '<array>'

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) positions."""
        return self.poses[:, :3, 3]


def read_trajectory(path: str | os.PathLike, format: str = 'auto', rot_tol: float = 1e-3) -> Trajectory:
    """Read a KITTI or TUM trajectory file; ``format='auto'`` decides by the column count (12/13 KITTI, 8 TUM).

    Blank lines and lines starting with ``#`` are skipped; values may be separated by spaces, tabs or commas.
    ``rot_tol`` bounds ``max|R^T R - I|`` (KITTI) and ``| |q| - 1 |`` (TUM); quaternions are normalised.
    """
    if format not in FORMATS:
        raise TrajectoryError(f'unknown trajectory format {format!r}; expected one of {", ".join(FORMATS)}')
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f'{path}: no such file')
    rows, line_numbers = [], []
    ncols = None
    with path.open('r', encoding='utf-8', errors='replace') as handle:
        for number, line in enumerate(handle, start=1):
            text = line.strip()
            if not text or text.startswith('#'):
                continue
            tokens = _SPLIT.split(text)
            if ncols is None:
                ncols = len(tokens)
                detected = _COLUMNS.get(ncols)
                if detected is None or (format != 'auto' and detected != format):
                    expected = {'auto': '12 or 13 (KITTI) or 8 (TUM)', 'kitti': '12 or 13 (KITTI)',
                                'tum': '8 (TUM: t x y z qx qy qz qw)'}[format]
                    raise TrajectoryError(f'{path}:{number}: expected {expected} values per line, got {ncols}')
            elif len(tokens) != ncols:
                raise TrajectoryError(f'{path}:{number}: expected {ncols} values like the first pose line, '
                                      f'got {len(tokens)}')
            rows.append(_parse_numbers(tokens, path, number))
            line_numbers.append(number)
    if not rows:
        raise TrajectoryError(f'{path}: no poses (only blank or comment lines)')
    data = np.asarray(rows, dtype=np.float64)
    lines = np.asarray(line_numbers)
    if ncols == 8:
        return _tum_from_rows(data, lines, path, rot_tol)
    return _kitti_from_rows(data, lines, path, rot_tol)


def _parse_numbers(tokens: list[str], path: Path, number: int) -> list[float]:
    values = []
    for column, token in enumerate(tokens, start=1):
        try:
            value = float(token)
        except ValueError:
            raise TrajectoryError(f'{path}:{number}: value {column} is not a number: {token!r}') from None
        if not np.isfinite(value):
            raise TrajectoryError(f'{path}:{number}: value {column} is {token} (not finite)')
        values.append(value)
    return values


def _kitti_from_rows(data: np.ndarray, lines: np.ndarray, path: Path, rot_tol: float) -> Trajectory:
    frames = None
    if data.shape[1] == 13:
        index = data[:, 0]
        bad = np.flatnonzero((index != np.round(index)) | (index < 0))
        if bad.size:
            raise TrajectoryError(f'{path}:{lines[bad[0]]}: frame index {index[bad[0]]:.9g} is not a non-negative '
                                  'integer (13-column KITTI lines start with the frame index)')
        frames = index.astype(np.int64)
        _check_increasing(frames, lines, path, 'frame index')
        data = data[:, 1:]
    poses = np.zeros((len(data), 4, 4))
    poses[:, :3, :] = data.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    rot = poses[:, :3, :3]
    ortho = np.abs(np.swapaxes(rot, 1, 2) @ rot - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((ortho > rot_tol) | (np.linalg.det(rot) <= 0))
    if bad.size:
        k = bad[0]
        raise TrajectoryError(f'{path}:{lines[k]}: rotation is not orthonormal (max|R^T R - I| = {ortho[k]:.3g}, '
                              f'det = {np.linalg.det(rot[k]):.6g}, tolerance {rot_tol:g})')
    return Trajectory(poses=poses, frames=frames, format='kitti', source=str(path))


def _tum_from_rows(data: np.ndarray, lines: np.ndarray, path: Path, rot_tol: float) -> Trajectory:
    stamps = data[:, 0]
    _check_increasing(stamps, lines, path, 'timestamp')
    quat = data[:, 4:8]
    norm = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > rot_tol)
    if bad.size:
        k = bad[0]
        raise TrajectoryError(f'{path}:{lines[k]}: quaternion (qx qy qz qw) has norm {norm[k]:.6g}, not 1 '
                              f'(tolerance {rot_tol:g})')
    poses = np.zeros((len(data), 4, 4))
    poses[:, :3, :3] = quaternion_to_matrix(quat)
    poses[:, :3, 3] = data[:, 1:4]
    poses[:, 3, 3] = 1.0
    return Trajectory(poses=poses, stamps=stamps, format='tum', source=str(path))


def _check_increasing(values: np.ndarray, lines: np.ndarray, path: Path, what: str) -> None:
    bad = np.flatnonzero(np.diff(values) <= 0)
    if bad.size:
        k = bad[0] + 1
        raise TrajectoryError(f'{path}:{lines[k]}: {what} {values[k]:.9g} does not increase '
                              f'(previous line {lines[k - 1]}: {values[k - 1]:.9g})')


def read_times(path: str | os.PathLike) -> np.ndarray:
    """Frame times in seconds, one per line (KITTI ``times.txt``), strictly increasing."""
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f'{path}: no such file')
    values, lines = [], []
    for number, line in enumerate(path.read_text(encoding='utf-8', errors='replace').splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith('#'):
            continue
        tokens = _SPLIT.split(text)
        if len(tokens) != 1:
            raise TrajectoryError(f'{path}:{number}: expected 1 value (a time in seconds), got {len(tokens)}')
        values.extend(_parse_numbers(tokens, path, number))
        lines.append(number)
    if not values:
        raise TrajectoryError(f'{path}: no times')
    times = np.asarray(values)
    _check_increasing(times, np.asarray(lines), path, 'time')
    return times


def match_frames(gt: Trajectory, est: Trajectory, gt_stamps: np.ndarray | None = None,
                 max_dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Pair estimate poses with ground-truth poses: returns ``(est_index, gt_index)``, both strictly increasing.

    - estimate with frame indices (13-column KITTI): by index; a ground truth without indices has frame ``i`` on row
      ``i``. An estimated frame the ground truth lacks is an error.
    - estimate with stamps (TUM): each pose goes to the ground-truth pose with the nearest stamp (``gt.stamps``, or
      ``gt_stamps`` for a KITTI ground truth, e.g. ``times.txt`` plus the bag's start time) if it is within
      ``max_dt`` seconds; unmatched poses are dropped; of several poses on one ground-truth pose the nearest is kept.
    - plain 12-column KITTI estimate: row ``i`` is ground-truth row ``i``; the counts must agree.
    """
    if est.frames is not None:
        if gt.frames is None:
            outside = np.flatnonzero(est.frames >= len(gt))
            if outside.size:
                raise TrajectoryError(f'{est.source}: frame {est.frames[outside[0]]} is beyond the ground truth '
                                      f'{gt.source} (frames 0..{len(gt) - 1})')
            return np.arange(len(est)), est.frames.copy()
        gt_index = np.searchsorted(gt.frames, est.frames)
        found = (gt_index < len(gt)) & (gt.frames[np.minimum(gt_index, len(gt) - 1)] == est.frames)
        if not found.all():
            missing = est.frames[~found][0]
            raise TrajectoryError(f'{est.source}: frame {missing} is not in the ground truth {gt.source}')
        return np.arange(len(est)), gt_index
    if est.stamps is not None:
        reference = gt.stamps if gt_stamps is None else np.asarray(gt_stamps, dtype=np.float64)
        if reference is None:
            raise TrajectoryError(f'{est.source}: a TUM estimate needs ground-truth stamps: give a TUM ground truth '
                                  f'or the frame times of the KITTI ground truth {gt.source} (--gt-times)')
        if len(reference) != len(gt):
            raise TrajectoryError(f'{len(reference)} ground-truth stamps for {len(gt)} poses in {gt.source}')
        return _match_stamps(reference, est.stamps, max_dt, gt.source, est.source)
    if len(est) != len(gt):
        raise TrajectoryError(f'{est.source} has {len(est)} poses but the ground truth {gt.source} has {len(gt)}; '
                              'a 12-column KITTI estimate needs one pose per frame (write a leading frame index, '
                              '13 columns, or stamps, TUM, when frames are missing)')
    return np.arange(len(est)), np.arange(len(gt))


def _match_stamps(reference: np.ndarray, stamps: np.ndarray, max_dt: float, gt_source: str,
                  est_source: str) -> tuple[np.ndarray, np.ndarray]:
    right = np.clip(np.searchsorted(reference, stamps), 1, len(reference) - 1) if len(reference) > 1 else \
        np.zeros(len(stamps), dtype=np.int64)
    left = np.maximum(right - 1, 0)
    nearest = np.where(np.abs(reference[left] - stamps) <= np.abs(reference[right] - stamps), left, right)
    gap = np.abs(reference[nearest] - stamps)
    keep = np.flatnonzero(gap <= max_dt)
    if keep.size == 0:
        raise TrajectoryError(
            f'no pose of {est_source} (stamps {stamps[0]:.6f}..{stamps[-1]:.6f} s) lies within {max_dt:g} s of a '
            f'ground-truth stamp ({reference[0]:.6f}..{reference[-1]:.6f} s, {gt_source}); if the stamps differ by '
            f'a constant (a bag start time), pass it as the ground-truth time offset '
            f'(about {stamps[0] - reference[0]:.6f} s if both start at the same frame)')
    order = keep[np.lexsort((gap[keep], nearest[keep]))]  # by gt index, nearest first
    first = np.ones(len(order), dtype=bool)
    first[1:] = nearest[order][1:] != nearest[order][:-1]
    est_index = np.sort(order[first])
    return est_index, nearest[est_index]


def _as_poses(poses: np.ndarray) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] not in ((4, 4), (3, 4)):
        raise TrajectoryError(f'poses must have shape (N, 4, 4) or (N, 3, 4), got {p.shape}')
    bad = np.flatnonzero(~np.isfinite(p).all(axis=(1, 2)))
    if bad.size:
        raise TrajectoryError(f'pose {bad[0]} is not finite')
    return p


def write_kitti(path: str | os.PathLike, poses: np.ndarray, frames: np.ndarray | None = None) -> None:
    """Write poses (N, 4, 4) as KITTI lines (3x4 row-major), with a leading frame index when ``frames`` is given."""
    p = _as_poses(poses)
    values = p[:, :3, :].reshape(len(p), 12)
    if frames is None:
        lines = [' '.join(f'{v:.9e}' for v in row) for row in values]
    else:
        f = np.asarray(frames)
        if f.shape != (len(p),) or not np.issubdtype(f.dtype, np.integer):
            raise TrajectoryError(f'frames must be {len(p)} integers, got shape {f.shape} dtype {f.dtype}')
        lines = [f'{int(i)} ' + ' '.join(f'{v:.9e}' for v in row) for i, row in zip(f, values)]
    atomic_write_bytes(path, ('\n'.join(lines) + '\n').encode())


def write_tum(path: str | os.PathLike, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write poses (N, 4, 4) with stamps (N,) seconds as TUM lines ``t x y z qx qy qz qw``."""
    p = _as_poses(poses)
    t = np.asarray(stamps, dtype=np.float64)
    if t.shape != (len(p),) or not np.isfinite(t).all():
        raise TrajectoryError(f'stamps must be {len(p)} finite numbers, got shape {t.shape}')
    quat = matrix_to_quaternion(p[:, :3, :3])
    lines = [f'{s:.9f} ' + ' '.join(f'{v:.9e}' for v in (*xyz, *q)) for s, xyz, q in zip(t, p[:, :3, 3], quat)]
    atomic_write_bytes(path, ('\n'.join(lines) + '\n').encode())
