"""KITTI raw "extract" OXTS reader: ~100 Hz IMU for an odometry sequence, with timestamp repair.

The odometry sequences were cut from raw drives (devkit `readme.txt`, table below: sequence -> drive, first and last
raw frame). The IMU of sequence frame k is the OXTS stream around raw image frame `first + k`:

- `oxts/timestamps.txt` holds local-time strings (`2011-09-30 12:40:59.105483264`). They are parsed to integer
  nanoseconds exactly and read as UTC (no timezone interpretation: the bag clock is the recording's wall clock).
- `oxts/data/NNNNNNNNNN.txt` holds 30 values per sample; the IMU is `ax, ay, az` (fields 11-13, vehicle x forward,
  y left, z up, with gravity) and `wx, wy, wz` (fields 17-19), i.e. VIFT's `[ax, ay, az, wx, wy, wz]`.
- Repair: a sample whose stamp is not strictly later than the last kept one (exact duplicate or a step back) is
  dropped; gaps are kept as they are (no invented samples) and reported, the node's IMU buffer detects them.
- Alignment: the raw image stamps (`image_00/timestamps.txt` of the `_sync` drive, else of the given drive folder)
  give the raw time of sequence frame 0; the converter maps raw time t to bag time `start + (t - t_frame0)`.
"""
from __future__ import annotations

import calendar
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

OXTS_FIELDS = 30
IMU_FIELDS = (11, 12, 13, 17, 18, 19)  # ax, ay, az, wx, wy, wz
_STAMP = re.compile(r'(\d{4})-(\d{2})-(\d{2}) (\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?')


class RawOxtsError(ValueError):
    """A raw drive folder, timestamp or OXTS record that cannot be used."""


@dataclass(frozen=True)
class RawDrive:
    """The raw drive an odometry sequence was cut from, with its first and last raw frame (inclusive)."""

    date: str
    drive: str
    first_frame: int
    last_frame: int

    @property
    def name(self) -> str:
        return f'{self.date}_drive_{self.drive}'


SEQUENCE_DRIVES: dict[str, RawDrive] = {
    '00': RawDrive('2011_10_03', '0027', 0, 4540),
    '01': RawDrive('2011_10_03', '0042', 0, 1100),
    '02': RawDrive('2011_10_03', '0034', 0, 4660),
    '04': RawDrive('2011_09_30', '0016', 0, 270),
    '05': RawDrive('2011_09_30', '0018', 0, 2760),
    '06': RawDrive('2011_09_30', '0020', 0, 1100),
    '07': RawDrive('2011_09_30', '0027', 0, 1100),
    '08': RawDrive('2011_09_30', '0028', 1100, 5170),
    '09': RawDrive('2011_09_30', '0033', 0, 1590),
    '10': RawDrive('2011_09_30', '0034', 0, 1200),
}
NOT_IN_RAW_RELEASE = {'03': '2011_09_26_drive_0067'}


@dataclass(frozen=True)
class RawImu:
    """IMU samples of one sequence on the raw clock, after repair and selection."""

    stamps_ns: np.ndarray      # (M,) int64, strictly increasing, raw clock (UTC-read)
    values: np.ndarray         # (M, 6) float64 [ax, ay, az, wx, wy, wz]
    frame0_ns: int             # raw stamp of sequence frame 0
    drive_dir: Path
    image_stamps_file: Path
    dropped_duplicates: int    # samples dropped for a stamp equal to the previous one
    dropped_backwards: int     # samples dropped for a stamp earlier than the previous one
    max_gap_s: float           # largest interval between kept, selected samples
    max_frame_time_mismatch_s: float  # max |raw image time - times.txt| over the sequence frames


def drive_for_sequence(sequence: str) -> RawDrive:
    """The raw drive of an odometry sequence ('00'..'10'), or a clear error (03 and 11-21 have none)."""
    if sequence in NOT_IN_RAW_RELEASE:
        raise RawOxtsError(f'sequence {sequence} was cut from {NOT_IN_RAW_RELEASE[sequence]}, which is not in the '
                           f'KITTI raw release: no raw OXTS exists for it (use --imu none)')
    if sequence not in SEQUENCE_DRIVES:
        raise RawOxtsError(f'sequence {sequence!r} has no raw drive in the devkit table '
                           f'(known: {", ".join(sorted(SEQUENCE_DRIVES))})')
    return SEQUENCE_DRIVES[sequence]


def parse_timestamp_ns(text: str) -> int:
    """`2011-09-30 12:40:59.105483264` -> integer nanoseconds since the epoch, the clock read as UTC."""
    match = _STAMP.fullmatch(text.strip())
    if match is None:
        raise RawOxtsError(f'bad timestamp {text.strip()!r}: expected "YYYY-MM-DD HH:MM:SS.fffffffff"')
    year, month, day, hour, minute, second = (int(g) for g in match.groups()[:6])
    fraction = (match.group(7) or '').ljust(9, '0')
    seconds = calendar.timegm((year, month, day, hour, minute, second, 0, 0, 0))
    return seconds * 1_000_000_000 + int(fraction)


def read_timestamps(path: Path) -> np.ndarray:
    """A KITTI raw `timestamps.txt` as (K,) int64 nanoseconds; blank lines are ignored."""
    if not path.is_file():
        raise RawOxtsError(f'{path}: timestamps file not found')
    stamps = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip():
            try:
                stamps.append(parse_timestamp_ns(line))
            except RawOxtsError as err:
                raise RawOxtsError(f'{path}:{line_no}: {err}') from None
    if not stamps:
        raise RawOxtsError(f'{path}: no timestamps')
    return np.asarray(stamps, dtype=np.int64)


def read_oxts_record(path: Path) -> np.ndarray:
    """One `oxts/data/*.txt` file as (30,) float64."""
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (OSError, ValueError) as err:
        raise RawOxtsError(f'{path}: unreadable OXTS record ({err})') from None
    if values.shape != (OXTS_FIELDS,):
        raise RawOxtsError(f'{path}: expected {OXTS_FIELDS} values, got {values.size}')
    return values


def repair_stamps(stamps_ns: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Indices of the samples to keep (each strictly later than the last kept), and the duplicate/backward counts."""
    keep, duplicates, backwards = [], 0, 0
    last = None
    for index, stamp in enumerate(stamps_ns.tolist()):
        if last is not None and stamp <= last:
            if stamp == last:
                duplicates += 1
            else:
                backwards += 1
            continue
        keep.append(index)
        last = stamp
    return np.asarray(keep, dtype=np.int64), duplicates, backwards


def find_drive_dir(path: Path, drive: RawDrive) -> Path:
    """The drive folder holding `oxts/`: `path` itself, or `path[/DATE]/NAME_extract` (then `_sync`)."""
    candidates = [path]
    for suffix in ('_extract', '_sync'):
        candidates += [path / drive.date / f'{drive.name}{suffix}', path / f'{drive.name}{suffix}']
    for candidate in candidates:
        if (candidate / 'oxts').is_dir():
            return candidate
    raise RawOxtsError(f'{path}: no oxts/ folder of raw drive {drive.name} (looked in '
                       f'{", ".join(str(c) for c in candidates)})')


def find_image_stamps(drive_dir: Path, drive: RawDrive) -> Path:
    """The raw image timestamps that the odometry frame offsets index: the `_sync` drive's first, then this drive's."""
    folders = [drive_dir.parent / f'{drive.name}_sync', drive_dir]
    for folder in folders:
        for camera in range(4):
            candidate = folder / f'image_{camera:02d}' / 'timestamps.txt'
            if candidate.is_file():
                return candidate
    raise RawOxtsError(f'no raw image timestamps (image_00..03/timestamps.txt) in {" or ".join(map(str, folders))}: '
                       f'they are needed to align the OXTS stream with the odometry frames')


def load_raw_imu(path: Path, sequence: str, times_s: np.ndarray, frames: range) -> RawImu:
    """Raw OXTS IMU covering `frames` of `sequence`, whose `times.txt` is `times_s`.

    Keeps the samples from the last one at or before the first frame to the first one at or after the last frame, so
    every frame interval is covered.
    """
    drive = drive_for_sequence(sequence)
    drive_dir = find_drive_dir(Path(path), drive)
    image_file = find_image_stamps(drive_dir, drive)
    image_ns = read_timestamps(image_file)
    needed = drive.first_frame + len(times_s)
    if image_ns.size < needed:
        raise RawOxtsError(f'{image_file}: {image_ns.size} image stamps, sequence {sequence} ({len(times_s)} frames '
                           f'from raw frame {drive.first_frame} of {drive.name}) needs {needed}')
    seq_image_ns = image_ns[drive.first_frame:needed]
    frame0_ns = int(seq_image_ns[0])
    mismatch = np.abs((seq_image_ns - frame0_ns) * 1e-9 - times_s)
    first_ns = frame0_ns + round(float(times_s[frames.start]) * 1e9)
    last_ns = frame0_ns + round(float(times_s[frames.stop - 1]) * 1e9)

    oxts_file = drive_dir / 'oxts' / 'timestamps.txt'
    stamps = read_timestamps(oxts_file)
    data_dir = drive_dir / 'oxts' / 'data'
    record_paths = sorted(data_dir.glob('*.txt'))
    if len(record_paths) != stamps.size:
        raise RawOxtsError(f'{data_dir}: {len(record_paths)} OXTS records but {stamps.size} lines in {oxts_file}')
    keep, duplicates, backwards = repair_stamps(stamps)
    kept = stamps[keep]
    lo = int(np.searchsorted(kept, first_ns, side='right')) - 1
    hi = int(np.searchsorted(kept, last_ns, side='left'))
    if lo < 0 or hi >= kept.size:
        raise RawOxtsError(f'{oxts_file}: OXTS covers {kept[0] * 1e-9:.3f}..{kept[-1] * 1e-9:.3f} s, frames '
                           f'{frames.start}..{frames.stop - 1} of sequence {sequence} span '
                           f'{first_ns * 1e-9:.3f}..{last_ns * 1e-9:.3f} s')
    selected = keep[lo:hi + 1]
    values = np.empty((selected.size, len(IMU_FIELDS)), dtype=np.float64)
    for row, index in enumerate(selected.tolist()):
        record = read_oxts_record(record_paths[index])
        values[row] = record[list(IMU_FIELDS)]
        if not np.isfinite(values[row]).all():
            raise RawOxtsError(f'{record_paths[index]}: non-finite IMU value in fields 11-13/17-19: {values[row]}')
    selected_ns = stamps[selected]
    gaps = np.diff(selected_ns) * 1e-9
    return RawImu(stamps_ns=selected_ns, values=values, frame0_ns=frame0_ns, drive_dir=drive_dir,
                  image_stamps_file=image_file, dropped_duplicates=duplicates, dropped_backwards=backwards,
                  max_gap_s=float(gaps.max()) if gaps.size else 0.0,
                  max_frame_time_mismatch_s=float(mismatch.max()))
