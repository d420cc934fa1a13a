"""KITTI -> rosbag2 converter on the real frames of 06 and 01: counts, stamps, values, storages, errors, evo."""
from __future__ import annotations

import re
import signal
import struct
import subprocess
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from bag_fixtures import kitti_copy, write_raw_drive
from ruamel.yaml import YAML
from test_kitti_data import COLOUR10, partial_colour_root

from vift_ros.bag import cli, convert
from vift_ros.bag.convert import DEFAULT_START_TIME_NS, ConversionError, ConversionOptions, convert_kitti
from vift_ros.bag.reader import iter_messages, read_bag, topic_infos
from vift_ros.bag.topics import TopicNames
from vift_ros.data.kitti import read_calib, read_imu_mat, read_poses, read_times
from vift_ros.geometry import T_BASE_CAMERA_KITTI, camera_to_base, invert_se3
from vift_ros.processes import console_script

CONFIGS = {  # name: (sequence, storage, compress)
    '06-sqlite3': ('06', 'sqlite3', None),
    '06-mcap-zstd': ('06', 'mcap', 'zstd'),
    '01-mcap': ('01', 'mcap', None),
    '01-sqlite3-zstd': ('01', 'sqlite3', 'zstd'),
}


@pytest.fixture(scope='module', params=list(CONFIGS))
def converted(request, tmp_path_factory, gray51_root):
    sequence, storage, compress = CONFIGS[request.param]
    out = tmp_path_factory.mktemp('bags') / f'kitti_{request.param}'
    summary = convert_kitti(gray51_root, sequence, out, ConversionOptions(storage=storage, compress=compress))
    return sequence, summary, read_bag(out)


def _sequence_files(root: Path, sequence: str):
    return (read_times(root / 'sequences' / sequence / 'times.txt'), read_poses(root / 'poses' / f'{sequence}.txt'),
            read_imu_mat(root / 'imus' / f'{sequence}.mat'), read_calib(root / 'sequences' / sequence / 'calib.txt'))


def test_counts_metadata_and_qos(converted) -> None:
    sequence, summary, data = converted
    assert summary.message_counts == {'/tf_static': 1, '/camera/image_raw': 51, '/camera/camera_info': 51,
                                      '/imu/data': 501, '/ground_truth/odom': 51}
    assert len(data.images) == len(data.image_stamps) == len(data.camera_info_stamps) == 51
    assert data.imu.shape == (501, 6) and data.gt_poses.shape == (51, 4, 4) and data.tf_static_count == 1
    meta = YAML(typ='safe').load((summary.path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == summary.storage
    assert meta['message_count'] == 655
    infos = topic_infos(summary.path)
    assert {t: i.msgtype for t, i in infos.items()} == {
        '/tf_static': 'tf2_msgs/msg/TFMessage', '/camera/image_raw': 'sensor_msgs/msg/Image',
        '/camera/camera_info': 'sensor_msgs/msg/CameraInfo', '/imu/data': 'sensor_msgs/msg/Imu',
        '/ground_truth/odom': 'nav_msgs/msg/Odometry'}
    tf_qos = infos['/tf_static'].offered_qos[0]
    assert (tf_qos.durability.name, tf_qos.reliability.name) == ('TRANSIENT_LOCAL', 'RELIABLE')
    assert all(i.offered_qos[0].durability.name == 'VOLATILE' for t, i in infos.items() if t != '/tf_static')
    assert summary.size_bytes > 0 and summary.duration_s == pytest.approx(5.2, abs=0.05)


def test_stamps(converted, gray51_root) -> None:
    sequence, summary, data = converted
    times = read_times(gray51_root / 'sequences' / sequence / 'times.txt')
    expected = DEFAULT_START_TIME_NS + np.rint(times * 1e9).astype(np.int64)
    np.testing.assert_array_equal(data.image_stamps, expected)
    np.testing.assert_array_equal(data.camera_info_stamps, expected)
    np.testing.assert_array_equal(data.gt_stamps, expected)
    assert np.all(np.diff(data.imu_stamps) > 0)
    np.testing.assert_array_equal(data.imu_stamps[::10], expected)
    interval = np.diff(expected)
    np.testing.assert_array_equal(data.imu_stamps[3:-1:10], expected[:-1] + interval * 3 // 10)
    stamps = [m.timestamp_ns for m in iter_messages(summary.path)]
    assert stamps == sorted(stamps) and stamps[0] == expected[0]


def test_values_equal_kitti_files(converted, gray51_root) -> None:
    sequence, summary, data = converted
    times, poses, imu, calib = _sequence_files(gray51_root, sequence)
    np.testing.assert_array_equal(data.imu, imu)
    np.testing.assert_array_equal(data.K, calib['P0'][:, :3])
    np.testing.assert_array_equal(data.P, calib['P0'])
    np.testing.assert_allclose(data.gt_poses_camera(), poses, atol=1e-5)
    np.testing.assert_allclose(data.gt_poses, camera_to_base(poses), atol=1e-5)
    assert set(data.image_encodings) == {'mono8'}
    for k in (0, 50):
        png = cv2.imread(str(gray51_root / 'sequences' / sequence / 'image_0' / f'{k:06d}.png'), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(data.images[k], png)
    assert data.image_size == (data.images[0].shape[1], data.images[0].shape[0])


def test_message_fields_and_frames(converted) -> None:
    _, summary, data = converted
    assert data.image_frame_id == 'camera_optical' and data.imu_frame_id == 'imu_link'
    assert data.gt_frames == ('odom', 'base_link')
    np.testing.assert_allclose(data.tf_static[('base_link', 'camera_optical')], T_BASE_CAMERA_KITTI, atol=1e-12)
    np.testing.assert_allclose(data.tf_static[('base_link', 'imu_link')], np.eye(4), atol=1e-12)
    info = next(m for m in iter_messages(summary.path, ['/camera/camera_info'])).decode()
    assert info.distortion_model == 'plumb_bob' and info.d.tolist() == [0.0] * 5
    assert info.r.tolist() == np.eye(3).ravel().tolist()
    imu = next(m for m in iter_messages(summary.path, ['/imu/data'])).decode()
    assert imu.orientation_covariance[0] == -1.0
    np.testing.assert_allclose(imu.angular_velocity_covariance, np.diag([0.005 ** 2] * 3).ravel())
    np.testing.assert_allclose(imu.linear_acceleration_covariance, np.diag([0.05 ** 2] * 3).ravel())
    # REP-103: the car drives forward along +x of base_link, and the twist is in the child frame
    step = data.gt_poses[1, :3, 3]
    assert step[0] > 0.5 and abs(step[1]) < 0.1 * step[0] and abs(step[2]) < 0.1 * step[0]
    odom = [m.decode() for m in iter_messages(summary.path, ['/ground_truth/odom'])]
    vx = np.array([o.twist.twist.linear.x for o in odom])
    speed = np.linalg.norm(np.diff(data.gt_poses[:, :3, 3], axis=0), axis=1) / np.diff(data.gt_stamps * 1e-9)
    assert np.all(vx > 0) and abs(np.median(vx) - np.median(speed)) < 0.05


def test_evo_reads_ground_truth(converted, tmp_path, repo_root) -> None:
    _, summary, data = converted
    result = subprocess.run([str(repo_root / '.venv' / 'bin' / 'evo_traj'), 'bag2', str(summary.path),
                             '/ground_truth/odom', '--save_as_kitti'], cwd=tmp_path, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert '51 poses' in result.stdout
    saved = np.loadtxt(tmp_path / 'ground_truth_odom.kitti').reshape(-1, 3, 4)
    np.testing.assert_allclose(saved, data.gt_poses[:, :3, :], atol=1e-9)


def test_frames_subset_and_start_time_are_deterministic(tmp_path, gray51_root) -> None:
    options = ConversionOptions(frames=(10, 30), start_time_ns=1234_500_000_000)
    first = convert_kitti(gray51_root, '06', tmp_path / 'a', options)
    convert_kitti(gray51_root, '06', tmp_path / 'b', options)
    assert [(m.topic, m.timestamp_ns, m.rawdata) for m in iter_messages(tmp_path / 'a')] == \
           [(m.topic, m.timestamp_ns, m.rawdata) for m in iter_messages(tmp_path / 'b')]
    data = read_bag(first.path)
    times, poses, imu, _ = _sequence_files(gray51_root, '06')
    np.testing.assert_array_equal(data.image_stamps, 1234_500_000_000 + np.rint(times[10:30] * 1e9).astype(np.int64))
    np.testing.assert_array_equal(data.imu, imu[100:291])
    np.testing.assert_allclose(data.gt_poses_camera(), invert_se3(poses[10]) @ poses[10:30], atol=1e-5)
    assert first.message_counts['/imu/data'] == 191 and first.message_counts['/camera/image_raw'] == 20


def test_raw_oxts_imu_on_fixture(tmp_path, gray51_root) -> None:
    fixture = write_raw_drive(tmp_path / 'raw', gray51_root)
    code = cli.main(['--kitti-root', str(gray51_root), '--sequence', '06', '--out', str(tmp_path / 'bag'),
                     '--imu', 'raw', '--imu-path', str(tmp_path / 'raw'), '--storage', 'mcap', '--quiet'])
    assert code == 0
    data = read_bag(tmp_path / 'bag')
    np.testing.assert_array_equal(data.image_stamps, fixture['frame_ns'])  # start = raw stamp of frame 0
    np.testing.assert_array_equal(data.imu_stamps, fixture['kept_ns'])
    np.testing.assert_array_equal(data.imu, fixture['kept_rows'])
    assert np.all(np.diff(data.imu_stamps) > 0) and np.diff(data.imu_stamps).max() > 300_000_000
    assert data.imu_stamps[0] <= data.image_stamps[0] and data.imu_stamps[-1] >= data.image_stamps[-1]
    stamps = [m.timestamp_ns for m in iter_messages(tmp_path / 'bag')]
    assert stamps == sorted(stamps)


def test_colour_sequence_of_another_size(tmp_path, gray51_root) -> None:
    """An unseen layout: image_2 only, 320x96 colour PNGs -> rgb8 with P2, channels in RGB order."""
    root = tmp_path / 'kitti'
    seq_dir = root / 'sequences' / '42'
    (seq_dir / 'image_2').mkdir(parents=True)
    expected = []
    for k in range(6):
        grey = cv2.imread(str(gray51_root / 'sequences' / '06' / 'image_0' / f'{k:06d}.png'), cv2.IMREAD_GRAYSCALE)
        grey = cv2.resize(grey, (320, 96), interpolation=cv2.INTER_AREA)
        rgb = np.dstack([grey, 255 - grey, grey // 2])
        cv2.imwrite(str(seq_dir / 'image_2' / f'{k:06d}.png'), rgb[:, :, ::-1])
        expected.append(rgb)
    p2 = np.array([[180.0, 0, 160, 12.5], [0, 180.0, 48, 0.1], [0, 0, 1, 0.003]])
    (seq_dir / 'calib.txt').write_text(''.join(f'P{i}: ' + ' '.join(f'{v:.12e}' for v in (p2 + i).ravel()) + '\n'
                                               for i in (0, 1)) + 'P2: ' + ' '.join(f'{v:.12e}' for v in p2.ravel()))
    times, poses, imu, _ = _sequence_files(gray51_root, '06')
    (seq_dir / 'times.txt').write_text(''.join(f'{t:.6e}\n' for t in times[:6]))
    (root / 'poses').mkdir()
    (root / 'poses' / '42.txt').write_text(''.join(' '.join(f'{v:.9e}' for v in p[:3].ravel()) + '\n'
                                                   for p in poses[:6]))
    (root / 'imus').mkdir()
    scipy.io.savemat(root / 'imus' / '42.mat', {'imu_data_interp': imu[:51]})
    summary = convert_kitti(root, '42', tmp_path / 'bag')
    data = read_bag(summary.path)
    assert summary.camera == 'image_2' and set(data.image_encodings) == {'rgb8'}
    for got, want in zip(data.images, expected):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(data.P, p2)
    np.testing.assert_array_equal(data.K, p2[:, :3])
    assert data.image_size == (320, 96) and len(data.imu) == 51


def test_partial_download_converts_the_frames_it_has(tmp_path, kitti_root, capsys) -> None:
    """Real colour frames 0-3 of 00 with the full times.txt, poses and IMU: --frames needs only its own frames."""
    root = partial_colour_root(kitti_root, tmp_path / 'kitti')
    out = tmp_path / 'bags' / 'kitti_00'
    args = ['--kitti-root', str(root), '--sequence', '00', '--out', str(out), '--quiet']
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert re.search(r'4 images in .*image_2 but 4541 times in .*times\.txt; .*--frames START:STOP', err), err
    assert cli.main([*args, '--frames', '2:6']) == 2
    assert 'frames 2:6 need 4 images, 2 missing' in capsys.readouterr().err
    assert not (tmp_path / 'bags').exists()
    assert cli.main([*args, '--frames', '1:4']) == 0
    data = read_bag(out)
    times, poses, imu, calib = _sequence_files(root, '00')
    np.testing.assert_array_equal(data.image_stamps, DEFAULT_START_TIME_NS + np.rint(times[1:4] * 1e9).astype(np.int64))
    assert data.image_encodings == ['rgb8'] * 3 and data.image_size == (1241, 376)
    for k, image in enumerate(data.images, start=1):
        bgr = cv2.imread(str(COLOUR10 / 'sequences' / '00' / 'image_2' / f'{k:06d}.png'), cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(image, bgr[:, :, ::-1])
    np.testing.assert_array_equal(data.imu, imu[10:31])
    np.testing.assert_array_equal(data.P, calib['P2'])
    np.testing.assert_allclose(data.gt_poses_camera(), invert_se3(poses[1]) @ poses[1:4], atol=1e-5)


def test_sequence_without_images(tmp_path, kitti_root) -> None:
    summary = convert_kitti(kitti_root, '05', tmp_path / 'bag', ConversionOptions(frames=(0, 21)))
    assert summary.message_counts == {'/tf_static': 1, '/imu/data': 201, '/ground_truth/odom': 21}
    assert summary.camera is None and 'no images' in summary.notes[0]


def test_refuses_to_overwrite_without_force(tmp_path, gray51_root, capsys) -> None:
    args = ['--kitti-root', str(gray51_root), '--sequence', '06', '--out', str(tmp_path / 'bag'), '--frames', '0:3']
    assert cli.main(args) == 0
    assert '/imu/data                 21 msgs' in capsys.readouterr().out
    before = (tmp_path / 'bag' / 'metadata.yaml').read_text()
    assert cli.main(args + ['--frames', '0:5']) == 2
    assert 'exists already; pass --force' in capsys.readouterr().err
    assert (tmp_path / 'bag' / 'metadata.yaml').read_text() == before
    assert cli.main(args + ['--frames', '0:5', '--force', '--quiet']) == 0
    assert read_bag(tmp_path / 'bag', load_images=False).image_stamps.size == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bag']


def _corrupt_png_data(path: Path) -> None:
    """Scramble the compressed pixels of a PNG but keep its chunk CRCs valid: only decoding can notice."""
    data = bytearray(path.read_bytes())
    offset = 8
    while data[offset + 4:offset + 8] != b'IDAT':
        offset += 12 + struct.unpack('>I', data[offset:offset + 4])[0]
    length = struct.unpack('>I', data[offset:offset + 4])[0]
    data[offset + 8:offset + 8 + length] = bytes(length)
    crc = zlib.crc32(bytes(data[offset + 4:offset + 8 + length]))
    data[offset + 8 + length:offset + 12 + length] = struct.pack('>I', crc)
    path.unlink()
    path.write_bytes(bytes(data))


def test_error_mid_way_leaves_no_bag_and_keeps_the_old_one(tmp_path, gray51_root) -> None:
    root = kitti_copy(gray51_root, tmp_path / 'kitti', '06', 12)
    _corrupt_png_data(root / 'sequences' / '06' / 'image_0' / '000007.png')
    out = tmp_path / 'bags' / 'kitti_06'
    with pytest.raises(ConversionError, match=r'frame 7: unreadable image: .*000007\.png'):
        convert_kitti(root, '06', out)
    assert not (tmp_path / 'bags').exists() or list((tmp_path / 'bags').iterdir()) == []
    convert_kitti(gray51_root, '06', out, ConversionOptions(frames=(0, 2)))
    with pytest.raises(ConversionError, match='frame 7'):
        convert_kitti(root, '06', out, ConversionOptions(storage='mcap', force=True))
    assert [p.name for p in out.parent.iterdir()] == ['kitti_06']
    assert read_bag(out, load_images=False).image_stamps.size == 2


def test_ctrl_c_leaves_no_bag(tmp_path, gray51_root, monkeypatch, capsys) -> None:
    calls = []

    def interrupt(self, index):
        calls.append(index)
        if index == 5:
            raise KeyboardInterrupt
        return original(self, index)

    original = convert.KittiSequence.load_image
    monkeypatch.setattr(convert.KittiSequence, 'load_image', interrupt)
    assert cli.main(['--kitti-root', str(gray51_root), '--sequence', '06', '--out', str(tmp_path / 'bag')]) == 130
    assert 'interrupted, no bag written' in capsys.readouterr().err
    assert calls == [0, 1, 2, 3, 4, 5] and list(tmp_path.iterdir()) == []


def _break(root: Path, what: str) -> str:
    """Damage a 12-frame copy of 06 in one way; return the message the converter must give."""
    seq = root / 'sequences' / '06'
    if what == 'missing sequence':
        return 'sequence folder not found: .*sequences/07'
    if what == 'missing calib key':
        (seq / 'calib.txt').write_text((seq / 'calib.txt').read_text().replace('P0:', 'Q0:'))
        return r'calib\.txt has no P0 for camera image_0'
    if what == 'missing poses':
        (root / 'poses' / '06.txt').unlink()
        return r'ground-truth poses not found: .*poses/06\.txt'
    if what == 'images vs times':
        (seq / 'image_0' / '000011.png').unlink()
        return r'11 images in .*image_0 but 12 times in .*times\.txt'
    if what == 'poses vs times':
        lines = (root / 'poses' / '06.txt').read_text().splitlines(True)
        (root / 'poses' / '06.txt').write_text(''.join(lines[:-1]))
        return r'11 poses in .*06\.txt but 12 times'
    if what == 'imu rows':
        scipy.io.savemat(root / 'imus' / '06.mat', {'imu_data_interp': np.zeros((100, 6))})
        return r'100 IMU rows in .*06\.mat but 12 frames need 10\*\(12-1\)\+1 = 111'
    if what == 'unreadable png':
        (seq / 'image_0' / '000004.png').unlink()
        (seq / 'image_0' / '000004.png').write_bytes(b'not a png at all')
        return r'not a PNG image: .*000004\.png'
    if what == 'nan imu':
        imu = scipy.io.loadmat(root / 'imus' / '06.mat')['imu_data_interp']
        imu[37, 4] = np.nan
        scipy.io.savemat(root / 'imus' / '06.mat', {'imu_data_interp': imu})
        return r'06\.mat: non-finite IMU value in row 37'
    raise AssertionError(what)


@pytest.mark.parametrize('what', ['missing sequence', 'missing calib key', 'missing poses', 'images vs times',
                                  'poses vs times', 'imu rows', 'unreadable png', 'nan imu'])
def test_validation_errors_before_writing(what, tmp_path, gray51_root, capsys) -> None:
    root = kitti_copy(gray51_root, tmp_path / 'kitti', '06', 12)
    message = _break(root, what)
    sequence = '07' if what == 'missing sequence' else '06'
    out = tmp_path / 'out' / 'bag'
    code = cli.main(['--kitti-root', str(root), '--sequence', sequence, '--out', str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith('vift_kitti_to_bag: error: ') and 'Traceback' not in err and len(err.splitlines()) == 1
    assert re.search(message, err), err
    assert not (tmp_path / 'out').exists()  # nothing was created, not even the staging folder


def test_option_errors(tmp_path, gray51_root) -> None:
    with pytest.raises(ConversionError, match='sqlite3 has no storage-side compression'):
        convert_kitti(gray51_root, '06', tmp_path / 'b', ConversionOptions(compress='zstd', compress_mode='storage'))
    with pytest.raises(ConversionError, match='--imu raw needs --imu-path'):
        convert_kitti(gray51_root, '06', tmp_path / 'b', ConversionOptions(imu='raw'))
    with pytest.raises(ConversionError, match='image folder not found: .*image_2 \\(cameras there: image_0\\)'):
        convert_kitti(gray51_root, '06', tmp_path / 'b', ConversionOptions(camera='image_2'))
    with pytest.raises(ConversionError, match='frames 60:70 is not a non-empty range inside the 51 frames'):
        convert_kitti(gray51_root, '06', tmp_path / 'b', ConversionOptions(frames=(60, 70)))
    assert not (tmp_path / 'b').exists()


def test_options_that_would_be_ignored_are_refused(tmp_path, gray51_root, capsys) -> None:
    base = ['--kitti-root', str(gray51_root), '--sequence', '06', '--out', str(tmp_path / 'bag'), '--quiet']
    for extra, message in (
            (['--compress-mode', 'file'], 'compression mode file without compression: pass --compress zstd'),
            (['--imu', 'none', '--imu-path', str(gray51_root / 'imus')], (r'an IMU path \(.*imus\) is given but the '
                                                                          'IMU source is none'))):
        assert cli.main([*base, *extra]) == 2
        assert re.search(message, capsys.readouterr().err)
    for extra, flags in ((['--imu', 'none', '--accel-std', '0.1', '--imu-topic', '/imu'], '--accel-std, --imu-topic'),
                         (['--camera', 'none', '--camera-info-topic', '/info'], '--camera-info-topic'),
                         (['--no-ground-truth', '--odom-frame', 'world'], '--odom-frame')):
        with pytest.raises(SystemExit) as exit_info:
            cli.main([*base, *extra])
        assert exit_info.value.code == 2
        assert f'{flags} would be ignored: the bag has no topic it applies to' in capsys.readouterr().err
    assert not (tmp_path / 'bag').exists()
    # the same options where they apply, and defaults given explicitly, are accepted
    assert cli.main([*base, '--frames', '0:2', '--compress', 'zstd', '--compress-mode', 'file', '--imu', 'none',
                     '--gyro-std', '0.005', '--image-topic', '/cam/image', '--odom-frame', 'world']) == 0
    data = read_bag(tmp_path / 'bag', TopicNames(image='/cam/image'))
    assert len(data.images) == 2 and data.imu.shape == (0, 6) and data.gt_frames[0] == 'world'


def test_sigterm_leaves_nothing_beside_the_output_and_the_next_run_succeeds(tmp_path, gray51_root) -> None:
    """A real vift_kitti_to_bag process, terminated while it writes: exit 143, no bag and no .partial folder, and
    the same command then converts."""
    out = tmp_path / 'bags' / 'kitti_06'
    command = [console_script('vift_kitti_to_bag'), '--kitti-root', str(gray51_root), '--sequence', '06', '--out',
               str(out), '--image-format', 'png', '--quiet']
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not any(p.name.endswith('.partial') for p in out.parent.glob('.*')) and proc.poll() is None:
        assert time.monotonic() < deadline, 'the conversion never started writing'
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 143, proc.stderr.read()
    assert 'terminated (SIGTERM), no bag written' in proc.stderr.read()
    assert list(out.parent.iterdir()) == []
    assert subprocess.run(command, capture_output=True, timeout=120).returncode == 0
    assert read_bag(out, load_images=False).image_stamps.size == 51
