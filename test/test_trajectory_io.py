"""KITTI / TUM trajectory files: reading real files, round trips, precise errors, atomic writes, association."""
from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from vift_ros.data.trajectory import (
    Trajectory,
    TrajectoryError,
    match_frames,
    read_times,
    read_trajectory,
    write_kitti,
    write_tum,
)
from vift_ros.geometry import chain_poses
from vift_ros.io import atomic_write, atomic_write_bytes


@pytest.fixture(scope='module')
def gt07(kitti_root) -> Trajectory:
    return read_trajectory(kitti_root / 'poses' / '07.txt')


def some_poses(num: int = 40, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return chain_poses(np.concatenate([rng.normal(0, 0.05, (num - 1, 3)), rng.normal(0, 1.0, (num - 1, 3))], 1))


def test_reads_real_kitti_poses_and_times(kitti_root, gt07):
    assert gt07.poses.shape == (1101, 4, 4) and gt07.frames is None and gt07.stamps is None
    assert gt07.format == 'kitti'
    np.testing.assert_allclose(gt07.poses[0], np.eye(4), atol=1e-6)
    first_line = (kitti_root / 'poses' / '07.txt').read_text().splitlines()[1].split()
    np.testing.assert_array_equal(gt07.poses[1, :3, :].ravel(), np.array(first_line, dtype=float))
    times = read_times(kitti_root / 'sequences' / '07' / 'times.txt')
    assert times.shape == (1101,) and times[0] == 0.0 and np.all(np.diff(times) > 0)


def test_kitti_round_trip_with_and_without_frames(tmp_path):
    poses = some_poses()
    write_kitti(tmp_path / 'a.txt', poses)
    back = read_trajectory(tmp_path / 'a.txt')
    np.testing.assert_allclose(back.poses, poses, rtol=1e-9, atol=1e-9)
    frames = np.array([0, 1, 2, 5, *range(10, 46)])
    write_kitti(tmp_path / 'b.txt', poses, frames=frames)
    assert len((tmp_path / 'b.txt').read_text().splitlines()[3].split()) == 13
    back = read_trajectory(tmp_path / 'b.txt', format='kitti')
    np.testing.assert_array_equal(back.frames, frames)
    np.testing.assert_allclose(back.poses, poses, rtol=1e-9, atol=1e-9)


def test_tum_round_trip(tmp_path):
    poses = some_poses(seed=1)
    stamps = 1_700_000_000.0 + 0.1 * np.arange(len(poses))
    write_tum(tmp_path / 't.tum', stamps, poses)
    back = read_trajectory(tmp_path / 't.tum')
    assert back.format == 'tum' and back.frames is None
    np.testing.assert_allclose(back.stamps, stamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.poses, poses, atol=1e-8)


def test_comments_blank_lines_and_commas(tmp_path):
    path = tmp_path / 'c.txt'
    path.write_text('# x y z\n\n0,1 0 0 0 0 1 0 0 0 0 1 0\n  # mid\n3 1 0 0 5 0 1 0 0 0 0 1 2\n')
    traj = read_trajectory(path)
    np.testing.assert_array_equal(traj.frames, [0, 3])
    np.testing.assert_array_equal(traj.positions[1], [5, 0, 2])


IDENTITY12 = '1 0 0 0 0 1 0 0 0 0 1 0'


@pytest.mark.parametrize('text, fmt, message', [
    (f'{IDENTITY12}\n{IDENTITY12}\n1 0 0 0 0 1 0 0 0 0 1\n', 'auto', r'x\.txt:3: expected 12 values .* got 11'),
    ('1 2 3 4 5\n', 'auto', r'x\.txt:1: expected 12 or 13 \(KITTI\) or 8 \(TUM\) values per line, got 5'),
    (f'{IDENTITY12}\n', 'tum', r'x\.txt:1: expected 8 \(TUM.*got 12'),
    ('0 0 0 0 0 0 0 1\n', 'kitti', r'x\.txt:1: expected 12 or 13 \(KITTI\) values per line, got 8'),
    (f'# header\n{IDENTITY12}\n1 0 0 0 0 1 0 0 0 0 abc 0\n', 'auto', r'x\.txt:3: value 11 is not a number'),
    (f'{IDENTITY12}\n1 0 0 nan 0 1 0 0 0 0 1 0\n', 'auto', r'x\.txt:2: value 4 is nan \(not finite\)'),
    ('1 0 0 0 0 1 0 0 0 0 1.2 0\n', 'auto', r'x\.txt:1: rotation is not orthonormal'),
    ('1 0 0 0 0 1 0 0 0 0 -1 0\n', 'auto', r'x\.txt:1: rotation is not orthonormal .*det = -1'),
    (f'0 {IDENTITY12}\n2.5 {IDENTITY12}\n', 'auto', r'x\.txt:2: frame index 2\.5 is not a non-negative integer'),
    (f'4 {IDENTITY12}\n4 {IDENTITY12}\n', 'auto', r'x\.txt:2: frame index 4 does not increase \(previous line 1'),
    ('0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 2\n', 'auto', r'x\.txt:2: quaternion .* norm 2'),
    ('0.5 0 0 0 0 0 0 1\n0.2 0 0 0 0 0 0 1\n', 'auto', r'x\.txt:2: timestamp 0\.2 does not increase'),
    ('# nothing\n\n', 'auto', r'x\.txt: no poses'),
])
def test_malformed_files_name_file_and_line(tmp_path, text, fmt, message):
    path = tmp_path / 'x.txt'
    path.write_text(text)
    with pytest.raises(TrajectoryError, match=message):
        read_trajectory(path, format=fmt)


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(TrajectoryError, match=r'nope\.txt: no such file'):
        read_trajectory(tmp_path / 'nope.txt')
    with pytest.raises(TrajectoryError, match="unknown trajectory format 'euroc'"):
        read_trajectory(tmp_path / 'nope.txt', format='euroc')
    with pytest.raises(TrajectoryError, match=r'times\.txt:2: expected 1 value'):
        (tmp_path / 'times.txt').write_text('0.0\n0.1 0.2\n')
        read_times(tmp_path / 'times.txt')


def test_writes_are_atomic_and_validated(tmp_path):
    path = tmp_path / 'out.txt'
    write_kitti(path, some_poses())
    before = path.read_bytes()
    bad = some_poses()
    bad[3, 1, 1] = np.inf
    with pytest.raises(TrajectoryError, match='pose 3 is not finite'):
        write_kitti(path, bad)
    with pytest.raises(TrajectoryError, match='frames must be 40 integers'):
        write_kitti(path, some_poses(), frames=np.arange(39))
    with pytest.raises(TrajectoryError, match='stamps must be 40 finite numbers'):
        write_tum(path, np.zeros(3), some_poses())
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out.txt']  # no temporary file left behind


def test_atomic_write_keeps_the_old_file_on_error_and_sets_new_file_permissions(tmp_path):
    path = tmp_path / 'sub' / 'file.bin'
    atomic_write_bytes(path, b'old')
    with pytest.raises(RuntimeError, match='interrupted'):
        with atomic_write(path) as stream:
            stream.write(b'new, partial')
            raise RuntimeError('interrupted')
    assert path.read_bytes() == b'old' and [p.name for p in path.parent.iterdir()] == ['file.bin']
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0o600


def test_match_by_frame_index_and_by_count(gt07):
    est = Trajectory(poses=gt07.poses[[0, 1, 3]], frames=np.array([0, 1, 3]), source='est')
    est_index, gt_index = match_frames(gt07, est)
    np.testing.assert_array_equal(est_index, [0, 1, 2])
    np.testing.assert_array_equal(gt_index, [0, 1, 3])
    with pytest.raises(TrajectoryError, match=r'frame 1101 is beyond the ground truth .*frames 0\.\.1100'):
        match_frames(gt07, Trajectory(poses=gt07.poses[:2], frames=np.array([5, 1101]), source='est'))
    with pytest.raises(TrajectoryError, match='has 1100 poses but the ground truth .* has 1101'):
        match_frames(gt07, Trajectory(poses=gt07.poses[1:], source='est'))
    gt_indexed = Trajectory(poses=gt07.poses[:5], frames=np.array([10, 11, 12, 14, 15]), source='gt')
    _, gt_index = match_frames(gt_indexed, Trajectory(poses=gt07.poses[:2], frames=np.array([12, 15])))
    np.testing.assert_array_equal(gt_index, [2, 4])
    with pytest.raises(TrajectoryError, match='frame 13 is not in the ground truth gt'):
        match_frames(gt_indexed, Trajectory(poses=gt07.poses[:1], frames=np.array([13])))


def test_match_by_nearest_stamp(kitti_root, gt07):
    times = read_times(kitti_root / 'sequences' / '07' / 'times.txt')
    stamps = np.concatenate([times[1:6] + 0.002, [times[6] + 0.004, times[6] + 0.03, times[8] - 0.001]])
    est = Trajectory(poses=gt07.poses[:8], stamps=stamps, format='tum', source='est.tum')
    est_index, gt_index = match_frames(gt07, est, gt_stamps=times, max_dt=0.01)
    # est 5 and 6 both land nearest to frame 6; 6 is 0.03 s off (beyond max_dt) and dropped anyway.
    np.testing.assert_array_equal(est_index, [0, 1, 2, 3, 4, 5, 7])
    np.testing.assert_array_equal(gt_index, [1, 2, 3, 4, 5, 6, 8])
    twice = Trajectory(poses=gt07.poses[:2], stamps=np.array([times[3] + 0.004, times[3] + 0.006]), format='tum')
    np.testing.assert_array_equal(match_frames(gt07, twice, gt_stamps=times)[0], [0])  # the nearer one is kept
    with pytest.raises(TrajectoryError, match='needs ground-truth stamps'):
        match_frames(gt07, est)
    shifted = Trajectory(poses=est.poses, stamps=stamps + 1000.0, format='tum', source='est.tum')
    with pytest.raises(TrajectoryError, match=r'no pose of est\.tum .* time offset \(about 1000\.10'):
        match_frames(gt07, shifted, gt_stamps=times)
