"""Helpers for the converter tests: small KITTI copies built from the real data, and a raw OXTS drive fixture."""
from __future__ import annotations

import shutil
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import scipy.io

from vift_ros.data.kitti import imu_row_times, read_imu_mat, read_times

RAW_FRAME0 = '2011-09-30 12:40:00.000000000'  # raw clock (read as UTC) of sequence frame 0 in the fixture


def format_stamp(ns: int) -> str:
    """Integer ns -> KITTI raw timestamp string (UTC), nanosecond digits included."""
    seconds, fraction = divmod(int(ns), 10**9)
    return datetime.fromtimestamp(seconds, tz=timezone.utc).strftime('%Y-%m-%d %H:%M:%S') + f'.{fraction:09d}'


def kitti_copy(src_root: Path, dst_root: Path, sequence: str, frames: int, camera: str = 'image_0') -> Path:
    """The first `frames` frames of a real sequence: images linked, times/calib/poses/IMU truncated copies."""
    src, dst = src_root / 'sequences' / sequence, dst_root / 'sequences' / sequence
    (dst / camera).mkdir(parents=True)
    for k in range(frames):
        (dst / camera / f'{k:06d}.png').symlink_to((src / camera / f'{k:06d}.png').resolve())
    shutil.copy(src / 'calib.txt', dst / 'calib.txt')
    (dst / 'times.txt').write_text(''.join(src.joinpath('times.txt').read_text().splitlines(True)[:frames]))
    (dst_root / 'poses').mkdir()
    poses = (src_root / 'poses' / f'{sequence}.txt').read_text().splitlines(True)[:frames]
    (dst_root / 'poses' / f'{sequence}.txt').write_text(''.join(poses))
    (dst_root / 'imus').mkdir()
    imu = read_imu_mat(src_root / 'imus' / f'{sequence}.mat')[:10 * (frames - 1) + 1]
    scipy.io.savemat(dst_root / 'imus' / f'{sequence}.mat', {'imu_data_interp': imu})
    return dst_root


def oxts_line(imu_row: np.ndarray) -> str:
    """A 30-value OXTS record with the IMU in fields 11-13 / 17-19 and distinct decoys everywhere else."""
    ax, ay, az, wx, wy, wz = imu_row.tolist()
    record = [49.0, 8.4, 112.8, 0.02, 0.001, -1.2, 3.3, 1.1, 100 + ax, 100 + ay, 100 + az,
              ax, ay, az, 50 + ax, 50 + ay, 50 + az, wx, wy, wz, 7 + wx, 7 + wy, 7 + wz, 0.49, 0.07, 4, 10, 4, 4, 0]
    return ' '.join(repr(float(v)) for v in record)


def write_raw_drive(raw_root: Path, gray51_root: Path, sequence: str = '06', date: str = '2011_09_30',
                    drive: str = '0020') -> dict[str, np.ndarray]:
    """A raw extract drive (`oxts/`) plus a `_sync` sibling with image stamps, from the real .mat rows of `sequence`.

    OXTS runs at the .mat spacing (~100 Hz), shifted by +3 ms against the frames, with 5 extra samples before frame 0
    and after the last frame, one exact duplicate (after row 100), one sample stepping back (after row 150) and a
    0.3 s gap (rows 250-279 removed). Returns the stamps/rows as written and as the converter must keep them.
    """
    times = read_times(gray51_root / 'sequences' / sequence / 'times.txt')
    imu = read_imu_mat(gray51_root / 'imus' / f'{sequence}.mat')
    frame0 = int(np.datetime64(RAW_FRAME0.replace(' ', 'T'), 'ns').astype(np.int64))
    frame_ns = frame0 + np.rint(times * 1e9).astype(np.int64)
    mat_ns = imu_row_times(frame_ns)
    shift = 3_000_000
    before = mat_ns[0] + shift - 10_000_000 * np.arange(5, 0, -1)
    after = mat_ns[-1] + shift + 10_000_000 * np.arange(1, 6)
    clean_ns = np.concatenate([before, mat_ns + shift, after])
    clean_rows = np.concatenate([np.repeat(imu[:1], 5, 0), imu, np.repeat(imu[-1:], 5, 0)])
    gap = np.arange(5 + 250, 5 + 280)
    keep = np.setdiff1d(np.arange(len(clean_ns)), gap)
    clean_ns, clean_rows = clean_ns[keep], clean_rows[keep]

    written_ns, written_rows = list(clean_ns), list(clean_rows)
    dup_at = 5 + 100 + 1
    written_ns.insert(dup_at, clean_ns[dup_at - 1])
    written_rows.insert(dup_at, clean_rows[dup_at - 1])
    back_at = 5 + 150 + 2
    written_ns.insert(back_at, written_ns[back_at - 1] - 4_000_000)
    written_rows.insert(back_at, clean_rows[0] * 0 + 99.0)

    name = f'{date}_drive_{drive}'
    extract = raw_root / date / f'{name}_extract'
    (extract / 'oxts' / 'data').mkdir(parents=True)
    (extract / 'oxts' / 'timestamps.txt').write_text(''.join(format_stamp(t) + '\n' for t in written_ns))
    for index, row in enumerate(written_rows):
        (extract / 'oxts' / 'data' / f'{index:010d}.txt').write_text(oxts_line(row) + '\n')
    sync_images = raw_root / date / f'{name}_sync' / 'image_00'
    sync_images.mkdir(parents=True)
    (sync_images / 'timestamps.txt').write_text(''.join(format_stamp(t) + '\n' for t in frame_ns))

    # the converter keeps the last sample at/before the first frame .. the first at/after the last frame
    lo = int(np.searchsorted(clean_ns, frame_ns[0], side='right')) - 1
    hi = int(np.searchsorted(clean_ns, frame_ns[-1], side='left'))
    return {'frame_ns': frame_ns, 'kept_ns': clean_ns[lo:hi + 1], 'kept_rows': clean_rows[lo:hi + 1],
            'drive_dir': extract}
