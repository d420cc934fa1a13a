"""KITTI data layer on the real files in data/, and every error on broken copies."""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from vift_ros.data import KittiDataError, KittiSequence, read_calib, read_imu_mat, read_poses, read_times
from vift_ros.geometry import invert_se3, matrix_to_pose6

FULL_FRAMES = {'00': 4541, '01': 1101, '02': 4661, '04': 271, '05': 2761, '06': 1101, '07': 1101, '08': 4071,
               '09': 1591, '10': 1201}
COLOUR10 = Path(__file__).resolve().parents[1] / 'data' / 'kitti_colour10'  # frames 0-9 of 00 (and 08), full times.txt


def partial_colour_root(kitti_root: Path, dest: Path, images: range = range(4)) -> Path:
    """A partial download of 00: the real colour frames ``images`` (of 0-9), calib and the full times.txt of
    data/kitti_colour10, beside the full ground truth and IMU of data/kitti (all linked, nothing copied)."""
    src, seq = COLOUR10 / 'sequences' / '00', dest / 'sequences' / '00'
    (seq / 'image_2').mkdir(parents=True)
    for index in images:
        (seq / 'image_2' / f'{index:06d}.png').symlink_to(src / 'image_2' / f'{index:06d}.png')
    for name in ('calib.txt', 'times.txt'):
        (seq / name).symlink_to(src / name)
    for folder, name in (('poses', '00.txt'), ('imus', '00.mat')):
        (dest / folder).mkdir()
        (dest / folder / name).symlink_to(kitti_root / folder / name)
    return dest


def make_copy(gray51_root: Path, dest: Path, frames: int = 6, camera: str = 'image_0') -> Path:
    """A small KITTI layout with the first ``frames`` real frames of sequence 06 (images, times, poses, IMU, calib)."""
    src = gray51_root / 'sequences' / '06'
    seq = dest / 'sequences' / '06'
    (seq / camera).mkdir(parents=True)
    for i in range(frames):
        shutil.copy(src / 'image_0' / f'{i:06d}.png', seq / camera / f'{i:06d}.png')
    times = (src / 'times.txt').read_text().splitlines()[:frames]
    (seq / 'times.txt').write_text('\n'.join(times) + '\n')
    shutil.copy(src / 'calib.txt', seq / 'calib.txt')
    (dest / 'poses').mkdir()
    poses = (gray51_root / 'poses' / '06.txt').read_text().splitlines()[:frames]
    (dest / 'poses' / '06.txt').write_text('\n'.join(poses) + '\n')
    (dest / 'imus').mkdir()
    imu = read_imu_mat(gray51_root / 'imus' / '06.mat')[:10 * (frames - 1) + 1]
    scipy.io.savemat(dest / 'imus' / '06.mat', {'imu_data_interp': imu})
    return dest


# ---------------------------------------------------------------- real files

@pytest.mark.parametrize('sequence, size', [('06', (1226, 370)), ('01', (1241, 376))])
def test_gray51_sequences(gray51_root: Path, kitti_root: Path, sequence: str, size: tuple[int, int]) -> None:
    seq = KittiSequence(gray51_root, sequence, camera='image_0')
    seq.validate(require=('images', 'poses', 'imu', 'calib'), decode_images=True)
    assert seq.num_frames == len(seq) == 51 and len(seq.image_paths) == 51
    assert [p.name for p in seq.image_paths] == [f'{i:06d}.png' for i in range(51)]
    assert seq.camera == 'image_0' and seq.encoding == 'mono8' and seq.image_size == size
    assert repr(seq).endswith(f"'{sequence}': 51 frames, camera=image_0, poses, imu)")
    image = seq.load_image(50)
    assert image.dtype == np.uint8 and image.shape == (size[1], size[0])
    assert np.array_equal(image, cv2.imread(str(seq.image_paths[50]), cv2.IMREAD_GRAYSCALE))
    assert seq.times.shape == (51,) and seq.times[0] == 0.0 and np.all(np.diff(seq.times) > 0.1)
    assert seq.poses.shape == (51, 4, 4) and seq.imu.shape == (501, 6)
    assert seq.imu.dtype == np.float64 and 9.0 < seq.imu[:, 2].mean() < 10.5  # gravity on +z
    # the 51-frame copy is the start of the full sequence
    full = KittiSequence(kitti_root, sequence)
    assert np.array_equal(seq.imu, full.imu[:501]) and np.array_equal(seq.poses, full.poses[:51])
    assert np.array_equal(seq.times, full.times[:51])
    assert seq.calib['P0'].shape == (3, 4) and seq.projection is seq.calib['P0']
    assert seq.calib['P0'][0, 0] == pytest.approx(707.0912 if sequence == '06' else 718.856)


def test_full_sequences_without_images(kitti_root: Path) -> None:
    for sequence, frames in FULL_FRAMES.items():
        seq = KittiSequence(kitti_root, sequence)
        seq.validate(require=('poses', 'imu'))
        assert seq.num_frames == frames and seq.imu.shape == (10 * (frames - 1) + 1, 6)
        assert seq.poses.shape == (frames, 4, 4) and not seq.has_images and seq.camera is None
        assert seq.encoding is None and seq.calib == {}
    with pytest.raises(KittiDataError, match='has no images'):
        seq.load_image(0)
    with pytest.raises(KittiDataError, match='no image folder'):
        seq.validate(require=('images',))


def test_poses_without_final_newline_and_relative_poses(gray51_root: Path) -> None:
    path = gray51_root / 'poses' / '06.txt'
    assert not path.read_bytes().endswith(b'\n')  # as shipped
    poses = read_poses(path)
    first = [float(v) for v in path.read_text().splitlines()[1].split()]
    assert poses.shape == (51, 4, 4) and np.array_equal(poses[1, :3].ravel(), first)
    assert np.array_equal(poses[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (51, 1)))
    rel = KittiSequence(gray51_root, '06', camera='image_0').relative_poses()
    assert rel.shape == (50, 6)
    np.testing.assert_allclose(rel[7], matrix_to_pose6(invert_se3(poses[7]) @ poses[8]), atol=1e-12)
    assert 0.5 < np.linalg.norm(rel[:, 3:], axis=1).mean() < 2.0  # about 1 m per frame at the start of 06


def test_frames_slicing_and_imu_intervals(gray51_root: Path) -> None:
    whole = KittiSequence(gray51_root, '06', camera='image_0')
    part = KittiSequence(gray51_root, '06', camera='image_0', frames=(10, 21))
    assert part.num_frames == 11 and part.first_frame == 10 and part.image_paths[0].name == '000010.png'
    assert np.array_equal(part.imu, whole.imu[100:201]) and np.array_equal(part.times, whole.times[10:21])
    assert np.array_equal(part.poses, whole.poses[10:21])
    assert np.array_equal(part.load_image(0), whole.load_image(10))
    assert np.array_equal(whole.imu_interval(3), whole.imu[30:41])
    assert np.array_equal(part.imu_interval(0)[-1], part.imu_interval(1)[0])  # shared endpoint
    assert KittiSequence(gray51_root, '06', camera='image_0', frames=slice(45, None)).num_frames == 6
    with pytest.raises(IndexError):
        whole.imu_interval(50)
    with pytest.raises(KittiDataError, match=r'frames 60:70 is not a non-empty range inside the 51 frames of sequence '
                                             r'06 \(0 <= START < STOP <= 51\)'):
        KittiSequence(gray51_root, '06', camera='image_0', frames=(60, 70))
    with pytest.raises(KittiDataError, match='frames 40:60 is not a non-empty range'):  # refused, never clipped
        KittiSequence(gray51_root, '06', camera='image_0', frames=(40, 60))
    with pytest.raises(KittiDataError, match='contiguous'):
        KittiSequence(gray51_root, '06', camera='image_0', frames=slice(0, 10, 2))


def test_partial_download_opens_the_frames_it_has(kitti_root: Path, tmp_path: Path) -> None:
    root = partial_colour_root(kitti_root, tmp_path / 'kitti')
    full = KittiSequence(kitti_root, '00')
    part = KittiSequence(root, '00', camera='image_2', frames=(1, 4))
    part.validate(require=('images', 'poses', 'imu', 'calib'), decode_images=True)
    assert part.num_frames == 3 and part.first_frame == 1 and part.encoding == 'rgb8'
    assert [p.name for p in part.image_paths] == ['000001.png', '000002.png', '000003.png']
    assert part.image_size == (1241, 376) and part.projection is part.calib['P2']
    assert np.array_equal(part.times, full.times[1:4]) and np.array_equal(part.poses, full.poses[1:4])
    assert np.array_equal(part.imu, full.imu[10:31])
    bgr = cv2.imread(str(COLOUR10 / 'sequences' / '00' / 'image_2' / '000003.png'), cv2.IMREAD_COLOR)
    assert np.array_equal(part.load_image(2), bgr[:, :, ::-1])
    with pytest.raises(KittiDataError, match=r'4 images in .*image_2 but 4541 times in .*times\.txt; for part of a '
                                             r'sequence .*frames=\(start, stop\), vift_kitti_to_bag --frames'):
        KittiSequence(root, '00', camera='image_2')
    with pytest.raises(KittiDataError, match=r'frames 2:6 need 4 images, 2 missing from .*image_2 '
                                             r'\(first 000004\.png; 4 PNGs there\)'):
        KittiSequence(root, '00', camera='image_2', frames=(2, 6))
    with pytest.raises(KittiDataError, match='frames 4541:4545 is not a non-empty range inside the 4541 frames'):
        KittiSequence(root, '00', camera='image_2', frames=(4541, 4545))
    # images before the selection may be missing too
    start_missing = partial_colour_root(kitti_root, tmp_path / 'later', images=range(2, 4))
    assert KittiSequence(start_missing, '00', camera='image_2', frames=(2, 4)).num_frames == 2
    with pytest.raises(KittiDataError, match=r'frames 1:3 need 2 images, 1 missing .*first 000001\.png'):
        KittiSequence(start_missing, '00', camera='image_2', frames=(1, 3))


def test_partial_poses_and_imu_must_cover_the_selection(kitti_root: Path, tmp_path: Path) -> None:
    root = partial_colour_root(kitti_root, tmp_path / 'kitti')
    poses = (kitti_root / 'poses' / '00.txt').read_text().splitlines(True)
    (root / 'poses' / '00.txt').unlink()
    (root / 'poses' / '00.txt').write_text(''.join(poses[:3]))
    assert KittiSequence(root, '00', camera='image_2', frames=(0, 3)).poses.shape == (3, 4, 4)
    with pytest.raises(KittiDataError, match=r'3 poses in .*00\.txt but frames 1:4 need the first 4'):
        KittiSequence(root, '00', camera='image_2', frames=(1, 4))
    (root / 'poses' / '00.txt').write_text(''.join(poses + poses[:1]))
    with pytest.raises(KittiDataError, match=r'4542 poses in .*00\.txt but 4541 times'):
        KittiSequence(root, '00', camera='image_2', frames=(1, 4))
    (root / 'poses' / '00.txt').write_text(''.join(poses))

    imu = read_imu_mat(kitti_root / 'imus' / '00.mat')
    (root / 'imus' / '00.mat').unlink()
    scipy.io.savemat(root / 'imus' / '00.mat', {'imu_data_interp': imu[:21]})
    assert KittiSequence(root, '00', camera='image_2', frames=(0, 3)).imu.shape == (21, 6)
    with pytest.raises(KittiDataError, match=r'21 IMU rows in .*00\.mat but frames 1:4 need the first '
                                             r'10\*\(4-1\)\+1 = 31'):
        KittiSequence(root, '00', camera='image_2', frames=(1, 4))
    scipy.io.savemat(root / 'imus' / '00.mat', {'imu_data_interp': np.concatenate([imu, imu[:1]])})
    with pytest.raises(KittiDataError, match=r'45402 IMU rows in .*00\.mat but the 4541 frames of .*times\.txt '
                                             r'have 10\*\(4541-1\)\+1 = 45401'):
        KittiSequence(root, '00', camera='image_2', frames=(1, 4))


def test_colour_images_come_back_rgb(gray51_root: Path, tmp_path: Path) -> None:
    root = make_copy(gray51_root, tmp_path, frames=3, camera='image_2')
    folder = root / 'sequences' / '06' / 'image_2'
    bgr = np.zeros((370, 1226, 3), np.uint8)
    bgr[..., 2] = 200  # red in OpenCV's BGR order
    bgr[..., 0] = np.arange(1226, dtype=np.uint8)[None, :]  # blue ramp
    for i in range(3):
        cv2.imwrite(str(folder / f'{i:06d}.png'), bgr)
    (root / 'sequences' / '06' / 'calib.txt').write_text(
        ''.join(f'P{k}: ' + ' '.join(['1.0'] * 12) + '\n' for k in range(4)) + 'Tr: ' + ' '.join(['0.5'] * 12) + '\n')
    seq = KittiSequence(root, 6)  # int sequence, default camera image_2
    seq.validate(require=('images', 'calib'), decode_images=True)
    image = seq.load_image(1)
    assert seq.encoding == 'rgb8' and image.shape == (370, 1226, 3)
    assert np.all(image[..., 0] == 200) and np.array_equal(image[0, :, 2], bgr[0, :, 0])
    assert sorted(seq.calib) == ['P0', 'P1', 'P2', 'P3', 'Tr'] and seq.projection is seq.calib['P2']


def test_calib_tolerates_other_keys_and_unlabelled_lines(tmp_path: Path) -> None:
    path = tmp_path / 'calib.txt'
    values = ' '.join(str(float(v)) for v in range(12))
    path.write_text(f'calib_time: 09-Jan-2012 13:57:47\nS_00: 1.392e+03 5.120e+02\nP0: {values}\nTr: {values}\n\n')
    calib = read_calib(path)
    assert sorted(calib) == ['P0', 'Tr'] and np.array_equal(calib['P0'], np.arange(12.0).reshape(3, 4))
    path.write_text(f'{values}\n{values}\n')  # unlabelled P0, P1 as some copies ship them
    assert sorted(read_calib(path)) == ['P0', 'P1']


def test_inertial_only_layout(kitti_root: Path, tmp_path: Path) -> None:
    (tmp_path / 'sequences' / '04').mkdir(parents=True)
    shutil.copy(kitti_root / 'sequences' / '04' / 'times.txt', tmp_path / 'sequences' / '04' / 'times.txt')
    seq = KittiSequence(tmp_path, '04', imu_path=kitti_root / 'imus')  # a folder holding 04.mat
    assert seq.imu.shape == (2701, 6) and seq.poses is None and not seq.has_images
    with pytest.raises(KittiDataError, match='ground-truth poses not found'):
        seq.validate(require=('poses',))
    with pytest.raises(KittiDataError, match='ground-truth poses not found'):
        seq.relative_poses()


# ---------------------------------------------------------------- errors

def test_missing_folders_and_files(gray51_root: Path, tmp_path: Path) -> None:
    root = make_copy(gray51_root, tmp_path)
    with pytest.raises(KittiDataError, match=r'sequence folder not found: .*sequences/05 \(sequences there: 06\)'):
        KittiSequence(root, '05')
    with pytest.raises(KittiDataError, match=r'image folder not found: .*image_2 \(cameras there: image_0\)'):
        KittiSequence(root, '06')
    with pytest.raises(KittiDataError, match=r'IMU file not found: .*nowhere\.mat'):
        KittiSequence(root, '06', camera='image_0', imu_path=tmp_path / 'nowhere.mat')
    with pytest.raises(KittiDataError, match='unknown camera'):
        KittiSequence(root, '06', camera='image_9')
    (root / 'sequences' / '06' / 'times.txt').unlink()
    with pytest.raises(KittiDataError, match=r'06/times\.txt: no such file'):
        KittiSequence(root, '06', camera='image_0')


def test_sequence_absent_from_calib(gray51_root: Path, tmp_path: Path) -> None:
    root = make_copy(gray51_root, tmp_path, camera='image_2')
    seq = KittiSequence(root, '06')
    with pytest.raises(KittiDataError, match=r'calib\.txt has no P2 for camera image_2 \(keys: P0, P1\)'):
        seq.validate()
    (root / 'sequences' / '06' / 'calib.txt').unlink()
    with pytest.raises(KittiDataError, match=r'calibration file not found: .*06/calib\.txt'):
        KittiSequence(root, '06').validate()


def test_corrupt_and_unreadable_png(gray51_root: Path, tmp_path: Path) -> None:
    root = make_copy(gray51_root, tmp_path)
    folder = root / 'sequences' / '06' / 'image_0'
    data = (folder / '000003.png').read_bytes()
    (folder / '000003.png').write_bytes(data[:len(data) // 2])  # truncated: header fine, data cut
    seq = KittiSequence(root, '06', camera='image_0')
    with pytest.raises(KittiDataError, match=r'truncated PNG image .*000003\.png'):
        seq.validate()
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    (folder / '000003.png').write_bytes(bytes(flipped))
    with pytest.raises(KittiDataError, match=r'corrupt PNG image \(CRC mismatch in IDAT chunk.*000003\.png'):
        seq.validate()
    (folder / '000002.png').write_bytes(b'not an image at all')
    with pytest.raises(KittiDataError, match=r'unreadable image: .*000002\.png'):
        seq.load_image(2)
    with pytest.raises(KittiDataError, match=r'not a PNG image: .*000002\.png'):
        seq.validate()


def test_image_size_mismatch(gray51_root: Path, tmp_path: Path) -> None:
    root = make_copy(gray51_root, tmp_path)
    shutil.copy(gray51_root / 'sequences' / '01' / 'image_0' / '000004.png', root / 'sequences/06/image_0/000004.png')
    with pytest.raises(KittiDataError, match=r'000004\.png: 1241x376 colour type 0 differs from 1226x370'):
        KittiSequence(root, '06', camera='image_0').validate()


def test_counts_that_disagree(gray51_root: Path, tmp_path: Path) -> None:
    root = make_copy(gray51_root, tmp_path / 'a')
    (root / 'sequences' / '06' / 'image_0' / '000005.png').unlink()
    with pytest.raises(KittiDataError, match=r'5 images in .*image_0 but 6 times in .*times\.txt'):
        KittiSequence(root, '06', camera='image_0')
    (root / 'sequences' / '06' / 'image_0' / '000002.png').unlink()
    with pytest.raises(KittiDataError, match=r'image numbering broken .*expected frame 000002\.png, found 000003'):
        KittiSequence(root, '06', camera='image_0')

    root = make_copy(gray51_root, tmp_path / 'b')
    poses = root / 'poses' / '06.txt'
    poses.write_text('\n'.join(poses.read_text().splitlines()[:5]))
    with pytest.raises(KittiDataError, match=r'5 poses in .*06\.txt but 6 times'):
        KittiSequence(root, '06', camera='image_0')

    root = make_copy(gray51_root, tmp_path / 'c')
    imu = read_imu_mat(root / 'imus' / '06.mat')
    scipy.io.savemat(root / 'imus' / '06.mat', {'imu_data_interp': imu[:-1]})
    with pytest.raises(KittiDataError, match=r'50 IMU rows in .*06\.mat but 6 frames need 10\*\(6-1\)\+1 = 51'):
        KittiSequence(root, '06', camera='image_0')


def test_malformed_text_files(tmp_path: Path) -> None:
    """Poses and times are read by vift_ros.data.trajectory (the one reader), their errors as KittiDataError."""
    path = tmp_path / 'poses.txt'
    row = ' '.join(['1.0'] * 12)
    identity = ' '.join(str(v) for v in np.eye(4)[:3].ravel())
    path.write_text(f'{row}\n{row}\n1.0 2.0\n')
    with pytest.raises(KittiDataError, match=r'poses\.txt:3: expected 12 values like the first pose line, got 2'):
        read_poses(path)
    path.write_text(f'{row}\n' + ' '.join(['1.0'] * 11) + ' abc\n')
    with pytest.raises(KittiDataError, match=r"poses\.txt:2: value 12 is not a number: 'abc'"):
        read_poses(path)
    path.write_text(f'{identity}\n' + ' '.join(['nan'] * 12) + '\n')
    with pytest.raises(KittiDataError, match=r'poses\.txt:2: value 1 is nan \(not finite\)'):
        read_poses(path)
    path.write_text(f'{row}\n')
    with pytest.raises(KittiDataError, match=r'poses\.txt:1: rotation is not orthonormal'):
        read_poses(path)
    path.write_text('\n\n')
    with pytest.raises(KittiDataError, match=r'no poses'):
        read_poses(path)
    times = tmp_path / 'times.txt'
    times.write_text('0.0\n0.1\n0.1\n')
    with pytest.raises(KittiDataError, match=r'times\.txt:3: time 0\.1 does not increase'):
        read_times(times)
    times.write_text('0.0\n0.1 0.2\n')
    with pytest.raises(KittiDataError, match=r'times\.txt:2: expected 1 value'):
        read_times(times)
    calib = tmp_path / 'calib.txt'
    calib.write_text('P0: ' + ' '.join(['x'] * 12) + '\n')
    with pytest.raises(KittiDataError, match=r'calib\.txt:1: not a number'):
        read_calib(calib)


def test_bad_imu_files(tmp_path: Path) -> None:
    imu = np.ones((21, 6))
    imu[17, 4] = np.nan
    scipy.io.savemat(tmp_path / 'nan.mat', {'imu_data_interp': imu})
    with pytest.raises(KittiDataError, match=r'nan\.mat: non-finite IMU value in row 17 \(1 bad row'):
        read_imu_mat(tmp_path / 'nan.mat')
    imu[17, 4] = np.inf
    imu[3, 0] = -np.inf
    scipy.io.savemat(tmp_path / 'inf.mat', {'imu_data_interp': imu})
    with pytest.raises(KittiDataError, match=r'row 3 \(2 bad row'):
        read_imu_mat(tmp_path / 'inf.mat')
    scipy.io.savemat(tmp_path / 'key.mat', {'imu': np.ones((21, 6))})
    with pytest.raises(KittiDataError, match=r"no variable 'imu_data_interp' \(variables: imu\)"):
        read_imu_mat(tmp_path / 'key.mat')
    scipy.io.savemat(tmp_path / 'shape.mat', {'imu_data_interp': np.ones((21, 7))})
    with pytest.raises(KittiDataError, match=r'must be a numeric \(M, 6\) array, got float64 \(21, 7\)'):
        read_imu_mat(tmp_path / 'shape.mat')
    (tmp_path / 'junk.mat').write_bytes(b'\x00' * 300)
    with pytest.raises(KittiDataError, match=r'junk\.mat: not a readable MATLAB file'):
        read_imu_mat(tmp_path / 'junk.mat')
    with pytest.raises(KittiDataError, match='IMU file not found'):
        read_imu_mat(tmp_path / 'missing.mat')
