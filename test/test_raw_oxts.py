"""KITTI raw OXTS reader: timestamp parsing, repair, drive table, selection, errors (fixtures in the raw format)."""
from __future__ import annotations

import calendar
import time
from datetime import datetime, timezone

import numpy as np
import pytest
from bag_fixtures import format_stamp, oxts_line, write_raw_drive

from vift_ros.data import raw_oxts
from vift_ros.data.kitti import read_times
from vift_ros.data.raw_oxts import RawOxtsError


def test_timestamp_is_exact_nanoseconds_read_as_utc(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv('TZ', 'America/Los_Angeles')
    time.tzset()
    try:
        ns = raw_oxts.parse_timestamp_ns('2011-09-30 12:40:59.105483264')
    finally:
        monkeypatch.undo()
        time.tzset()
    utc = calendar.timegm(datetime(2011, 9, 30, 12, 40, 59, tzinfo=timezone.utc).timetuple())
    assert ns == utc * 10**9 + 105483264
    assert raw_oxts.parse_timestamp_ns('2011-09-30 12:40:59.1') == utc * 10**9 + 100_000_000
    assert raw_oxts.parse_timestamp_ns(format_stamp(ns)) == ns
    with pytest.raises(RawOxtsError, match='bad timestamp'):
        raw_oxts.parse_timestamp_ns('2011/09/30 12:40:59')


def test_repair_drops_duplicates_and_backward_steps_keeps_gaps() -> None:
    stamps = np.array([0, 10, 10, 20, 15, 30, 500, 510], dtype=np.int64)
    keep, duplicates, backwards = raw_oxts.repair_stamps(stamps)
    assert keep.tolist() == [0, 1, 3, 5, 6, 7]
    assert (duplicates, backwards) == (1, 1)
    assert np.all(np.diff(stamps[keep]) > 0)


def test_drive_table_matches_devkit() -> None:
    assert raw_oxts.drive_for_sequence('00').name == '2011_10_03_drive_0027'
    drive = raw_oxts.drive_for_sequence('08')
    assert (drive.name, drive.first_frame, drive.last_frame) == ('2011_09_30_drive_0028', 1100, 5170)
    lengths = {s: d.last_frame - d.first_frame + 1 for s, d in raw_oxts.SEQUENCE_DRIVES.items()}
    assert lengths == {'00': 4541, '01': 1101, '02': 4661, '04': 271, '05': 2761, '06': 1101, '07': 1101,
                       '08': 4071, '09': 1591, '10': 1201}  # = frames per sequence (data/kitti/README_imus.md)
    with pytest.raises(RawOxtsError, match='2011_09_26_drive_0067.*not in the KITTI raw release'):
        raw_oxts.drive_for_sequence('03')
    with pytest.raises(RawOxtsError, match="'11' has no raw drive"):
        raw_oxts.drive_for_sequence('11')


def test_load_raw_imu_on_fixture(tmp_path, gray51_root) -> None:
    fixture = write_raw_drive(tmp_path / 'raw', gray51_root)
    times = read_times(gray51_root / 'sequences' / '06' / 'times.txt')
    raw = raw_oxts.load_raw_imu(tmp_path / 'raw', '06', times, range(51))
    assert raw.drive_dir == fixture['drive_dir']
    assert raw.image_stamps_file.parent.parent.name == '2011_09_30_drive_0020_sync'
    assert raw.frame0_ns == fixture['frame_ns'][0]
    np.testing.assert_array_equal(raw.stamps_ns, fixture['kept_ns'])
    np.testing.assert_array_equal(raw.values, fixture['kept_rows'])
    assert (raw.dropped_duplicates, raw.dropped_backwards) == (1, 1)
    assert raw.stamps_ns[0] <= fixture['frame_ns'][0] < raw.stamps_ns[1]
    assert raw.stamps_ns[-2] < fixture['frame_ns'][-1] <= raw.stamps_ns[-1]
    assert 0.3 < raw.max_gap_s < 0.35
    assert raw.max_frame_time_mismatch_s < 1e-9
    # the drive folder itself also works as --imu-path
    again = raw_oxts.load_raw_imu(fixture['drive_dir'], '06', times, range(10, 20))
    assert again.stamps_ns[0] <= fixture['frame_ns'][10] and again.stamps_ns[-1] >= fixture['frame_ns'][19]
    assert again.stamps_ns.size < raw.stamps_ns.size


def test_frame_offset_of_sequence_08(tmp_path) -> None:
    """Sequence 08 starts at raw frame 1100: its frame 0 is the 1101st raw image stamp."""
    drive_dir = tmp_path / '2011_09_30_drive_0028_extract'
    (drive_dir / 'oxts' / 'data').mkdir(parents=True)
    (drive_dir / 'image_00').mkdir()
    t0 = raw_oxts.parse_timestamp_ns('2011-09-30 13:00:00.000000000')
    image_ns = t0 + np.arange(1110, dtype=np.int64) * 103_000_000
    (drive_dir / 'image_00' / 'timestamps.txt').write_text(''.join(format_stamp(t) + '\n' for t in image_ns))
    oxts_ns = image_ns[1098] + np.arange(80, dtype=np.int64) * 10_300_000
    (drive_dir / 'oxts' / 'timestamps.txt').write_text(''.join(format_stamp(t) + '\n' for t in oxts_ns))
    rows = np.arange(80 * 6, dtype=np.float64).reshape(80, 6)
    for k, row in enumerate(rows):
        (drive_dir / 'oxts' / 'data' / f'{k:010d}.txt').write_text(oxts_line(row))
    times = (image_ns[1100:1105] - image_ns[1100]) * 1e-9
    raw = raw_oxts.load_raw_imu(drive_dir, '08', times, range(5))
    assert raw.frame0_ns == image_ns[1100]
    assert raw.stamps_ns[0] <= image_ns[1100] and raw.stamps_ns[-1] >= image_ns[1104]
    np.testing.assert_array_equal(raw.values, rows[np.isin(oxts_ns, raw.stamps_ns)])
    with pytest.raises(RawOxtsError, match='1110 image stamps, sequence 08 .* needs 1120'):
        raw_oxts.load_raw_imu(drive_dir, '08', np.arange(20) * 0.103, range(20))


def test_raw_errors_name_the_file(tmp_path, gray51_root) -> None:
    times = read_times(gray51_root / 'sequences' / '06' / 'times.txt')
    with pytest.raises(RawOxtsError, match='no oxts/ folder of raw drive 2011_09_30_drive_0020'):
        raw_oxts.load_raw_imu(tmp_path, '06', times, range(51))
    fixture = write_raw_drive(tmp_path / 'raw', gray51_root)
    drive_dir = fixture['drive_dir']
    record = drive_dir / 'oxts' / 'data' / '0000000200.txt'
    record.write_text('1.0 2.0 3.0')
    with pytest.raises(RawOxtsError, match=r'0000000200\.txt: expected 30 values, got 3'):
        raw_oxts.load_raw_imu(drive_dir, '06', times, range(51))
    record.write_text(oxts_line(np.array([np.nan, 0, 9.8, 0, 0, 0])))
    with pytest.raises(RawOxtsError, match=r'0000000200\.txt: non-finite IMU value'):
        raw_oxts.load_raw_imu(drive_dir, '06', times, range(51))
    record.unlink()
    with pytest.raises(RawOxtsError, match='OXTS records but .* lines in'):
        raw_oxts.load_raw_imu(drive_dir, '06', times, range(51))
    stamps = drive_dir.parent / '2011_09_30_drive_0020_sync' / 'image_00' / 'timestamps.txt'
    stamps.write_text('2011-09-30 12:40:00.0\nyesterday\n')
    with pytest.raises(RawOxtsError, match=r'timestamps\.txt:2: bad timestamp'):
        raw_oxts.load_raw_imu(drive_dir, '06', times, range(51))
    stamps.unlink()
    with pytest.raises(RawOxtsError, match='no raw image timestamps'):
        raw_oxts.load_raw_imu(drive_dir, '06', times, range(51))
