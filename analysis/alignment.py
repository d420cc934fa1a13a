"""Time alignment of the KITTI ``.mat`` IMU against the ground truth and against the raw OXTS stamps.

Convention used everywhere in the inertial studies: a *shift* ``s`` (in frame intervals, or seconds for
``imu_time_offset``) means that the IMU row with nominal time ``tau`` measures the motion at true time ``tau + s``.
A negative value = the IMU is *late* (the motion it describes happened earlier than its stamp says).

- :func:`gyro_gt_shift_profile`: for every candidate ``s``, integrate the gyro over ``[t_i - s, t_{i+1} - s]`` (the
  rows that measured interval ``i``) and compare with the ground-truth rotation increment of the interval (rotation
  vector, IMU axes). The minimum of the RMS error is the IMU-to-ground-truth shift.
- :func:`mat_oxts_shift_profile`: the ``.mat`` angular rates at rows ``10 i + r`` against the raw OXTS *sync* packets
  ``i`` (the packet nearest each image), as a function of the row shift ``r``.
- :func:`gt_oxts_shift_profile`: the ground-truth yaw rate (central difference) against the sync packets' ``wz``.
- :func:`oxts_frame_times`: real OXTS sync stamps vs ``times.txt`` (jitter, dropped packets).

Measured on the repository's data (best shift by a parabola through the grid minimum; frame = 0.1036-0.1042 s):

| seq | gyro vs GT (frames) | RMS deg/interval at best / at 0 | .mat rows vs sync packets | GT vs sync (frames) |
|---|---|---|---|---|
| 00 | -0.581 | 0.114 / 0.185 | +0.68 | -0.612 |
| 01 | -0.546 | 0.033 / 0.074 | +0.69 | -0.611 |
| 02 | -0.566 | 0.062 / 0.134 | +0.68 | -0.606 |
| 04 | -0.531 | 0.031 / 0.072 | +0.67 | -0.622 |
| 05 | -0.564 | 0.050 / 0.113 | +0.68 | -0.605 |
| 06 | -0.559 | 0.032 / 0.082 | +0.69 | -0.604 |
| 07 | -0.588 | 0.039 / 0.115 | +0.67 | -0.595 |
| 08 | -0.571 | 0.046 / 0.123 | +0.69 | -0.599 |
| 09 | -0.554 | 0.043 / 0.101 | +0.67 | -0.610 |
| 10 | -0.561 | 0.054 / 0.143 | +0.68 | -0.605 |

So the ``.mat`` IMU is late against the ground truth by 0.56 frame (mean of the training sequences 00 01 02 04 06
08 09: -0.558 frame = -0.058 s; the spread over all sequences is 0.53-0.59): ``imu_time_offset = -0.058``. Against
the raw sync packets the ``.mat`` rows are late by only ~0.7 row (7 ms), and the ground truth's rates match the
packets' at -0.6 frame: the half-frame lies between the OXTS rate stream and the ground-truth poses, not in the
resampling. Real stamps: the sync stamps step 0.10 / 0.11 s (OXTS quantised to 10 ms) and follow ``times.txt``
within 6-33 ms on 01 02 04 05 07 08 09 10; on 00 and 06 they drift to -79 ms / -144 ms (mean -59 / -118 ms), i.e.
``times.txt`` is not the OXTS clock there; a live node should take stamps from the driver and keep the offset.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vift_ros.data.kitti import imu_row_times
from vift_ros.data.raw_oxts import drive_for_sequence, read_oxts_record, read_timestamps
from vift_ros.geometry import R_CAM_IMU, relative_poses

SAMPLES_PER_FRAME = 10


@dataclass(frozen=True)
class ShiftProfile:
    """Error as a function of a shift; ``best`` refined by a parabola through the minimum and its neighbours."""

    shifts: np.ndarray
    errors: np.ndarray
    best: float
    best_error: float
    zero_error: float  # error at shift 0

    def as_dict(self) -> dict[str, float]:
        return {'best': self.best, 'best_error': self.best_error, 'zero_error': self.zero_error}


def _refine(shifts: np.ndarray, errors: np.ndarray) -> ShiftProfile:
    k = int(np.argmin(errors))
    best = float(shifts[k])
    best_error = float(errors[k])
    if 0 < k < len(shifts) - 1:
        y0, y1, y2 = errors[k - 1:k + 2]
        denom = y0 - 2 * y1 + y2
        if denom > 0:
            step = shifts[k + 1] - shifts[k]
            offset = 0.5 * (y0 - y2) / denom
            best = float(shifts[k] + offset * step)
            best_error = float(y1 - 0.25 * (y0 - y2) * offset)
    zero = float(np.interp(0.0, shifts, errors))
    return ShiftProfile(shifts, errors, best, best_error, zero)


def _cumulative_rotvec(imu: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample times and the trapezoidal running integral of the angular rate (small-angle, IMU axes)."""
    stamps = imu_row_times(times)
    rates = imu[:, 3:]
    steps = 0.5 * (rates[1:] + rates[:-1]) * np.diff(stamps)[:, None]
    return stamps, np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])


def gt_rotation_increments_imu(poses: np.ndarray) -> np.ndarray:
    """Ground-truth per-interval rotation vectors (N-1, 3) in IMU axes (x forward, y left, z up)."""
    rel = relative_poses(poses)[:, :3, :3]
    rel_imu = R_CAM_IMU.T @ rel @ R_CAM_IMU
    return Rotation.from_matrix(rel_imu).as_rotvec()


def gyro_gt_shift_profile(imu: np.ndarray, times: np.ndarray, poses: np.ndarray,
                          shifts: np.ndarray | None = None, margin: int = 5) -> ShiftProfile:
    """RMS (deg per interval) of gyro-integrated minus ground-truth rotation increments vs shift ``s`` (frames)."""
    shifts = np.arange(-2.0, 2.0001, 0.05) if shifts is None else np.asarray(shifts, dtype=np.float64)
    stamps, cum = _cumulative_rotvec(imu, times)
    gt = gt_rotation_increments_imu(poses)
    frame_dt = float(np.median(np.diff(times)))
    idx = np.arange(margin, len(times) - 1 - margin)
    errors = []
    for s in shifts:
        lo = times[idx] - s * frame_dt
        hi = times[idx + 1] - s * frame_dt
        inc = np.stack([np.interp(hi, stamps, cum[:, j]) - np.interp(lo, stamps, cum[:, j]) for j in range(3)], 1)
        errors.append(np.degrees(np.sqrt(np.mean(np.sum((inc - gt[idx]) ** 2, axis=1)))))
    return _refine(shifts, np.asarray(errors))


# --- raw OXTS (sync product, 10 Hz) --------------------------------------------------------------------------------

def read_oxts_sync(drive_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(stamps_s (K,), records (K, 30))`` of a raw ``<drive>_oxts`` folder (stamps relative to the first packet),
    each file read by :func:`vift_ros.data.raw_oxts.read_oxts_record`."""
    drive_dir = Path(drive_dir)
    stamps = read_timestamps(drive_dir / 'timestamps.txt')
    records = np.array([read_oxts_record(f) for f in sorted((drive_dir / 'data').glob('*.txt'))])
    return (stamps - stamps[0]) * 1e-9, records


def sequence_oxts(oxts_root: str | Path, sequence: str, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The sync packets of the frames of ``sequence`` (stamps relative to frame 0, records)."""
    drive = drive_for_sequence(sequence)
    stamps, records = read_oxts_sync(Path(oxts_root) / f'{drive.name}_oxts')
    sel = slice(drive.first_frame, drive.first_frame + num_frames)
    return stamps[sel] - stamps[sel][0], records[sel]


def mat_oxts_shift_profile(imu: np.ndarray, records: np.ndarray, row_shifts: np.ndarray | None = None,
                           margin: int = 3) -> ShiftProfile:
    """RMS (rad/s) of ``.mat`` rates at rows ``10 i + r`` minus sync packet ``i`` rates (fields 17-19) vs ``r``."""
    row_shifts = np.arange(-15.0, 15.01, 0.25) if row_shifts is None else np.asarray(row_shifts, np.float64)
    n = len(records)
    rows = np.arange(len(imu), dtype=np.float64)
    idx = np.arange(margin, n - margin)
    oxts = records[idx][:, 17:20]
    errors = []
    for r in row_shifts:
        where = SAMPLES_PER_FRAME * idx + r
        mat = np.stack([np.interp(where, rows, imu[:, 3 + j]) for j in range(3)], 1)
        errors.append(np.sqrt(np.mean(np.sum((mat - oxts) ** 2, axis=1))))
    return _refine(row_shifts, np.asarray(errors))


def gt_oxts_shift_profile(times: np.ndarray, poses: np.ndarray, records: np.ndarray,
                          shifts: np.ndarray | None = None, margin: int = 5) -> ShiftProfile:
    """RMS (deg/s) of the ground-truth angular rate (central difference, IMU axes) at frame time ``t_i + s`` minus
    the sync packet ``i`` rates, vs ``s`` (frames). Positive best ``s``: the packet describes the motion later."""
    shifts = np.arange(-2.0, 2.0001, 0.05) if shifts is None else np.asarray(shifts, dtype=np.float64)
    inc = gt_rotation_increments_imu(poses)
    mid = 0.5 * (times[1:] + times[:-1])
    rate = inc / np.diff(times)[:, None]
    frame_dt = float(np.median(np.diff(times)))
    idx = np.arange(margin, len(times) - margin)
    oxts = records[idx][:, 17:20]
    errors = []
    for s in shifts:
        at = times[idx] + s * frame_dt
        gt = np.stack([np.interp(at, mid, rate[:, j]) for j in range(3)], 1)
        errors.append(np.degrees(np.sqrt(np.mean(np.sum((gt - oxts) ** 2, axis=1)))))
    return _refine(shifts, np.asarray(errors))


def oxts_frame_times(times: np.ndarray, oxts_stamps: np.ndarray) -> dict[str, float]:
    """How the real sync stamps differ from ``times.txt``: max / mean |difference| (s), interval stats."""
    diff = oxts_stamps - times
    steps = np.diff(oxts_stamps)
    return {'max_abs_diff_s': float(np.max(np.abs(diff))), 'mean_diff_s': float(np.mean(diff)),
            'end_diff_s': float(diff[-1]), 'median_step_s': float(np.median(steps)),
            'max_step_s': float(np.max(steps)), 'times_median_step_s': float(np.median(np.diff(times)))}


__all__ = ['ShiftProfile', 'gt_oxts_shift_profile', 'gt_rotation_increments_imu', 'gyro_gt_shift_profile',
           'mat_oxts_shift_profile', 'oxts_frame_times', 'read_oxts_sync', 'sequence_oxts']
