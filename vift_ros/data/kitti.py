"""KITTI odometry reader: times, calibration, ground-truth poses, Visual-Selective-VIO IMU files and images.

Layout (``root`` is the folder that holds ``sequences/``)::

    sequences/XX/{image_0,image_1,image_2,image_3}/NNNNNN.png, times.txt, calib.txt
    poses/XX.txt    12 floats per line, 3x4 row-major camera-0 pose
    imus/XX.mat     ``imu_data_interp`` (10*(N-1)+1, 6), row 10*i = frame i

Everything but the images is read when a :class:`KittiSequence` is opened (a few MB at most) and the counts are
checked then; images are listed but decoded one at a time by :meth:`KittiSequence.load_image`. A selection of frames
(``frames=``) needs only its own images, poses and IMU rows, so a partial download (some images, the full
``times.txt``) opens too.
"""
from __future__ import annotations

import re
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from vift_ros.data import trajectory
from vift_ros.data.trajectory import TrajectoryError
from vift_ros.geometry import matrix_to_pose6, relative_poses

IMU_KEY = 'imu_data_interp'
IMU_ROWS_PER_FRAME = 10
# The .mat IMU (imu_data_interp) is late against the ground-truth poses: a row stamped t measures the motion at
# t - 0.058 s. Measured by analysis.alignment.gyro_gt_shift_profile (the shift minimising the RMS gap
# between the integrated gyro and the ground-truth rotation per interval): -0.558 frame on average over the training
# and validation sequences 00 01 02 04 06 08 09 (spread over all sequences -0.53 .. -0.59 frame). A property of
# this data, not of any model: engines take it as imu_time_offset (vift_eval, the demo on KITTI bags).
KITTI_MAT_IMU_TIME_OFFSET_S = -0.058
KITTI_CAMERA_HEIGHT = 1.65  # m: KITTI's cameras over the road (the rendered worlds' too)
CAMERAS = ('image_0', 'image_1', 'image_2', 'image_3')
_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
_IMAGE_NAME = re.compile(r'^\d+\.png$')
_PARTIAL_HINT = ('; for part of a sequence (a partial download), select its frames: frames=(start, stop), '
                 'vift_kitti_to_bag --frames START:STOP')


class KittiDataError(ValueError):
    """A KITTI file or folder is missing, unreadable, malformed, or disagrees with the others."""


def _data_lines(path: Path, what: str) -> Iterator[tuple[int, list[str]]]:
    """Yield ``(line_number, fields)`` of a text file; trailing blank lines are allowed, inner ones are not."""
    path = Path(path)
    if not path.is_file():
        raise KittiDataError(f'{what} file not found: {path}')
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise KittiDataError(f'cannot read {what} file {path}: {err}') from err
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise KittiDataError(f'{what} file is empty: {path}')
    for number, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields:
            raise KittiDataError(f'{path}:{number}: blank line inside the {what} file')
        yield number, fields


def _floats(path: Path, number: int, fields: list[str], expected: int, what: str) -> list[float]:
    if len(fields) != expected:
        raise KittiDataError(f'{path}:{number}: expected {expected} values in the {what} file, got {len(fields)}')
    try:
        values = [float(f) for f in fields]
    except ValueError as err:
        raise KittiDataError(f'{path}:{number}: not a number in the {what} file ({err})') from err
    if not np.all(np.isfinite(values)):
        raise KittiDataError(f'{path}:{number}: non-finite value in the {what} file')
    return values


def read_times(path: str | Path) -> np.ndarray:
    """Frame times (N,) float64 seconds from a KITTI ``times.txt`` (one strictly increasing value per line), read
    by :func:`vift_ros.data.trajectory.read_times`; its errors as :class:`KittiDataError`."""
    try:
        return trajectory.read_times(path)
    except TrajectoryError as err:
        raise KittiDataError(str(err)) from None


def read_poses(path: str | Path) -> np.ndarray:
    """Absolute camera-0 poses (N, 4, 4) float64 from a KITTI ``poses/XX.txt`` (12 row-major values per line), read
    by :func:`vift_ros.data.trajectory.read_trajectory`; its errors as :class:`KittiDataError`."""
    try:
        return trajectory.read_trajectory(path, 'kitti').poses
    except TrajectoryError as err:
        raise KittiDataError(str(err)) from None


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """3x4 matrices of a KITTI ``calib.txt``: ``{'P0': (3, 4), ..., 'Tr': (3, 4)}``.

    Lines are ``KEY: 12 values``; keys with another number of values are skipped. Unlabelled lines of 12 values (as
    some copies ship them) are named ``P0``, ``P1``, ... in order.
    """
    path = Path(path)
    calib: dict[str, np.ndarray] = {}
    unlabelled = 0
    for number, fields in _data_lines(path, 'calib'):
        if fields[0].endswith(':'):
            key, values = fields[0][:-1], fields[1:]
            if len(values) != 12:
                continue
        else:
            key, values = f'P{unlabelled}', fields
            unlabelled += 1
        calib[key] = np.asarray(_floats(path, number, values, 12, 'calib')).reshape(3, 4)
    return calib


def read_imu_mat(path: str | Path, key: str = IMU_KEY) -> np.ndarray:
    """IMU rows (M, 6) float64 ``[ax, ay, az, wx, wy, wz]`` from a Visual-Selective-VIO ``imus/XX.mat``."""
    path = Path(path)
    if not path.is_file():
        raise KittiDataError(f'IMU file not found: {path}')
    try:
        content = scipy.io.loadmat(path, variable_names=[key])
        present = [name for name, _, _ in scipy.io.whosmat(path)]
    except NotImplementedError as err:  # MATLAB v7.3 (HDF5)
        raise KittiDataError(f'{path}: MATLAB v7.3 files are not supported, save it with -v7 ({err})') from err
    except (scipy.io.matlab.MatReadError, ValueError, TypeError, OSError) as err:
        raise KittiDataError(f'{path}: not a readable MATLAB file ({err})') from err
    if key not in content:
        raise KittiDataError(f'{path}: no variable {key!r} (variables: {", ".join(present) or "none"})')
    imu = np.asarray(content[key])
    if imu.ndim != 2 or imu.shape[1] != 6 or not np.issubdtype(imu.dtype, np.number):
        raise KittiDataError(f'{path}: {key!r} must be a numeric (M, 6) array, got {imu.dtype} {imu.shape}')
    imu = imu.astype(np.float64)
    bad_rows = np.flatnonzero(~np.all(np.isfinite(imu), axis=1))
    if bad_rows.size:
        raise KittiDataError(f'{path}: non-finite IMU value in row {bad_rows[0]} '
                             f'({bad_rows.size} bad row(s)): {imu[bad_rows[0]].tolist()}')
    return imu


def imu_rows_for(num_frames: int) -> int:
    """IMU rows that cover ``num_frames`` frames: ``10*(N-1)+1`` (10 per interval plus the shared endpoint)."""
    return IMU_ROWS_PER_FRAME * (num_frames - 1) + 1


def imu_row_times(frame_times: np.ndarray) -> np.ndarray:
    """Stamps (10(N-1)+1,) of the ``.mat`` IMU rows: row ``10 i`` at frame ``i``, the 9 rows between spread evenly
    over the interval. Integer stamps (ns) stay integers, ``t_i + (t_{i+1} - t_i) j // 10``; floats (s) are
    ``t_i + (t_{i+1} - t_i) (j / 10)``."""
    times = np.asarray(frame_times)
    if times.ndim != 1 or len(times) < 1:
        raise ValueError(f'frame times must be a non-empty 1-d array, got shape {times.shape}')
    steps = np.arange(IMU_ROWS_PER_FRAME)
    span = np.diff(times)[:, None]
    if np.issubdtype(times.dtype, np.integer):
        inner = times[:-1, None] + span * steps // IMU_ROWS_PER_FRAME
    else:
        inner = times[:-1, None] + span * (steps / IMU_ROWS_PER_FRAME)
    return np.concatenate([inner.ravel(), times[-1:]])


def png_header(path: Path, check_crc: bool = False) -> tuple[int, int, int, int]:
    """``(width, height, bit_depth, colour_type)`` of a PNG; with ``check_crc`` every chunk's CRC and IEND are checked.

    Raises :class:`KittiDataError` for a missing, truncated or corrupt file.
    """
    try:
        with path.open('rb') as file:
            data = file.read() if check_crc else file.read(33)
    except OSError as err:
        raise KittiDataError(f'cannot read image {path}: {err}') from err
    if data[:8] != _PNG_SIGNATURE or data[12:16] != b'IHDR' or len(data) < 33:
        raise KittiDataError(f'not a PNG image: {path}')
    width, height, depth, colour = struct.unpack('>IIBB', data[16:26])
    if check_crc:
        offset = 8
        while True:
            if offset + 12 > len(data):
                raise KittiDataError(f'truncated PNG image (no IEND chunk): {path}')
            (length,) = struct.unpack('>I', data[offset:offset + 4])
            end = offset + 8 + length
            if end + 4 > len(data):
                raise KittiDataError(f'truncated PNG image (chunk at byte {offset} runs past the end): {path}')
            (crc,) = struct.unpack('>I', data[end:end + 4])
            if zlib.crc32(data[offset + 4:end]) != crc:
                kind = data[offset + 4:offset + 8].decode('latin-1')
                raise KittiDataError(f'corrupt PNG image (CRC mismatch in {kind} chunk at byte {offset}): {path}')
            if data[offset + 4:offset + 8] == b'IEND':
                break
            offset = end + 4
    return width, height, depth, colour


def parse_frame_range(text: str) -> tuple[int | None, int | None]:
    """``START:STOP`` of a command line (either may be empty, Python slice semantics) -> ``(start, stop)``;
    ValueError naming the expected form otherwise."""
    start, sep, stop = text.partition(':')
    try:
        if not sep:
            raise ValueError
        return (int(start) if start.strip() else None, int(stop) if stop.strip() else None)
    except ValueError:
        raise ValueError(f'--frames must be START:STOP (e.g. 0:100, 100:, :50), got {text!r}') from None


def select_frames(frames: slice | tuple[int | None, int | None] | None, count: int, sequence: str) -> range:
    """The frames ``start .. stop-1`` of a sequence of ``count`` (``None``: all; a slice or ``(start, stop)``,
    either end ``None`` for the sequence's): the one rule of every ``--frames``. Anything outside
    ``0 <= start < stop <= count``, empty, or with a step is refused (KittiDataError), never clipped."""
    if frames is None:
        return range(count)
    if isinstance(frames, slice):
        if frames.step not in (None, 1):
            raise KittiDataError(f'frames must be a contiguous slice or (start, stop), got {frames!r}')
        frames = (frames.start, frames.stop)
    if not isinstance(frames, tuple) or len(frames) != 2:
        raise KittiDataError(f'frames must be a contiguous slice or (start, stop), got {frames!r}')
    start, stop = 0 if frames[0] is None else int(frames[0]), count if frames[1] is None else int(frames[1])
    if not 0 <= start < stop <= count:
        raise KittiDataError(f'frames {start}:{stop} is not a non-empty range inside the {count} frames of '
                             f'sequence {sequence} (0 <= START < STOP <= {count})')
    return range(start, stop)


class KittiSequence:
    """One KITTI odometry sequence: times, optional ground truth, IMU and calibration, images loaded lazily.

    ``camera`` picks the image folder (``image_0``/``image_1`` grey, ``image_2``/``image_3`` colour); ``None`` or a
    sequence without any image folder gives an image-less (inertial-only) sequence. ``imu_path`` is a ``.mat`` file
    or a folder holding ``XX.mat`` (default ``root/imus/XX.mat``; absent -> ``imu is None``). ``frames`` selects a
    contiguous range of frames (``slice`` or ``(start, stop)``) of ``times.txt``. Without it the images, poses and
    IMU rows must cover the whole sequence, exactly; with it they must cover the selected frames (images outside
    the selection may be missing, poses and IMU rows may end after the selection, never beyond ``times.txt``).
    """

    def __init__(self, root: str | Path, sequence: str | int, camera: str | None = 'image_2',
                 imu_path: str | Path | None = None, frames: slice | tuple[int, int] | None = None) -> None:
        self.root = Path(root)
        self.sequence = f'{sequence:02d}' if isinstance(sequence, int) else str(sequence)
        if camera is not None and camera not in CAMERAS:
            raise KittiDataError(f'unknown camera {camera!r}; expected one of {", ".join(CAMERAS)} or None')
        self.sequence_dir = self.root / 'sequences' / self.sequence
        if not self.sequence_dir.is_dir():
            sequences = self.root / 'sequences'
            found = sorted(p.name for p in sequences.iterdir() if p.is_dir()) if sequences.is_dir() else []
            raise KittiDataError(f'sequence folder not found: {self.sequence_dir} '
                                 f'(sequences there: {", ".join(found) or "none"})')
        self.times_path = self.sequence_dir / 'times.txt'
        self.calib_path = self.sequence_dir / 'calib.txt'
        self.poses_path = self.root / 'poses' / f'{self.sequence}.txt'
        self.imu_path = self._imu_file(imu_path)

        times = read_times(self.times_path)
        count = len(times)
        selected = select_frames(frames, count, self.sequence)
        part = selected if frames is not None else None
        self.calib: dict[str, np.ndarray] = read_calib(self.calib_path) if self.calib_path.is_file() else {}
        self.camera, image_paths = self._list_images(camera, part)
        poses = read_poses(self.poses_path) if self.poses_path.is_file() else None
        imu = read_imu_mat(self.imu_path) if self.imu_path is not None else None
        if part is None:
            self._check_counts(count, image_paths, poses, imu)
        else:
            self._check_cover(count, part, poses, imu)

        self.first_frame = selected.start
        stop = selected.stop
        self.times = times[selected.start:stop]
        self.image_paths = image_paths if part is not None else image_paths[selected.start:stop]
        self.poses = poses[selected.start:stop] if poses is not None else None
        self.imu = (imu[IMU_ROWS_PER_FRAME * selected.start:IMU_ROWS_PER_FRAME * (stop - 1) + 1]
                    if imu is not None else None)
        self._header = png_header(self.image_paths[0]) if self.image_paths else None

    def __repr__(self) -> str:
        parts = [f'{self.num_frames} frames', f'camera={self.camera}',
                 'poses' if self.poses is not None else 'no poses', 'imu' if self.imu is not None else 'no imu']
        return f'KittiSequence({str(self.root)!r}, {self.sequence!r}: {", ".join(parts)})'

    def _imu_file(self, imu_path: str | Path | None) -> Path | None:
        if imu_path is None:
            default = self.root / 'imus' / f'{self.sequence}.mat'
            return default if default.is_file() else None
        path = Path(imu_path)
        if path.is_dir():
            path = path / f'{self.sequence}.mat'
        if not path.is_file():
            raise KittiDataError(f'IMU file not found: {path}')
        return path

    def _list_images(self, camera: str | None, part: range | None) -> tuple[str | None, list[Path]]:
        """The camera and its image paths: every frame's (numbered 0..N-1), or those of the frames in ``part``."""
        if camera is None:
            return None, []
        folder = self.sequence_dir / camera
        if not folder.is_dir():
            available = [c for c in CAMERAS if (self.sequence_dir / c).is_dir()]
            if not available:
                return None, []
            raise KittiDataError(f'image folder not found: {folder} (cameras there: {", ".join(available)})')
        if part is not None:
            paths = [folder / f'{index:06d}.png' for index in part]
            missing = [path.name for path in paths if not path.is_file()]
            if missing:
                present = sum(1 for p in folder.iterdir() if p.suffix == '.png')
                raise KittiDataError(f'frames {part.start}:{part.stop} need {len(paths)} images, {len(missing)} '
                                     f'missing from {folder} (first {missing[0]}; {present} PNGs there)')
            return camera, paths
        paths = sorted(p for p in folder.iterdir() if p.suffix == '.png')
        if not paths:
            raise KittiDataError(f'no PNG images in {folder}')
        for index, path in enumerate(paths):
            if not _IMAGE_NAME.match(path.name) or int(path.stem) != index:
                raise KittiDataError(f'image numbering broken in {folder}: expected frame {index:06d}.png, '
                                     f'found {path.name}')
        return camera, paths

    def _check_counts(self, count: int, image_paths: list[Path], poses: np.ndarray | None,
                      imu: np.ndarray | None) -> None:
        if image_paths and len(image_paths) != count:
            raise KittiDataError(f'{len(image_paths)} images in {image_paths[0].parent} but {count} times in '
                                 f'{self.times_path}{_PARTIAL_HINT}')
        if poses is not None and len(poses) != count:
            raise KittiDataError(f'{len(poses)} poses in {self.poses_path} but {count} times in {self.times_path}'
                                 + (_PARTIAL_HINT if len(poses) < count else ''))
        if imu is not None and len(imu) != imu_rows_for(count):
            raise KittiDataError(f'{len(imu)} IMU rows in {self.imu_path} but {count} frames need '
                                 f'10*({count}-1)+1 = {imu_rows_for(count)}'
                                 + (_PARTIAL_HINT if len(imu) < imu_rows_for(count) else ''))

    def _check_cover(self, count: int, part: range, poses: np.ndarray | None, imu: np.ndarray | None) -> None:
        """Poses and IMU rows reach the end of ``part`` and do not run past ``times.txt``."""
        span = f'frames {part.start}:{part.stop}'
        if poses is not None and len(poses) > count:
            raise KittiDataError(f'{len(poses)} poses in {self.poses_path} but {count} times in {self.times_path}')
        if poses is not None and len(poses) < part.stop:
            raise KittiDataError(f'{len(poses)} poses in {self.poses_path} but {span} need the first {part.stop}')
        if imu is not None and len(imu) > imu_rows_for(count):
            raise KittiDataError(f'{len(imu)} IMU rows in {self.imu_path} but the {count} frames of '
                                 f'{self.times_path} have 10*({count}-1)+1 = {imu_rows_for(count)}')
        if imu is not None and len(imu) < imu_rows_for(part.stop):
            raise KittiDataError(f'{len(imu)} IMU rows in {self.imu_path} but {span} need the first '
                                 f'10*({part.stop}-1)+1 = {imu_rows_for(part.stop)}')

    @property
    def num_frames(self) -> int:
        """Frames in the (selected part of the) sequence."""
        return len(self.times)

    def __len__(self) -> int:
        return self.num_frames

    @property
    def has_images(self) -> bool:
        """Whether the sequence has an image folder for the chosen camera."""
        return bool(self.image_paths)

    @property
    def encoding(self) -> str | None:
        """ROS encoding of :meth:`load_image`'s output: ``'mono8'`` for grey PNGs, ``'rgb8'`` otherwise."""
        if self._header is None:
            return None
        return 'mono8' if self._header[3] == 0 else 'rgb8'

    @property
    def image_size(self) -> tuple[int, int] | None:
        """``(width, height)`` of the first image, from its PNG header."""
        return None if self._header is None else self._header[:2]

    @property
    def projection(self) -> np.ndarray:
        """The chosen camera's 3x4 rectified projection matrix ``P<k>`` from ``calib.txt``."""
        if self.camera is None:
            raise KittiDataError(f'sequence {self.sequence} has no camera selected, so no projection matrix')
        key = 'P' + self.camera[-1]
        if not self.calib_path.is_file():
            raise KittiDataError(f'calibration file not found: {self.calib_path} (needed for {key} of {self.camera})')
        if key not in self.calib:
            raise KittiDataError(f'{self.calib_path} has no {key} for camera {self.camera} '
                                 f'(keys: {", ".join(self.calib) or "none"})')
        return self.calib[key]

    def load_image(self, index: int) -> np.ndarray:
        """Image ``index`` as uint8: (H, W) for grey PNGs, (H, W, 3) RGB for colour ones (alpha dropped)."""
        if not self.image_paths:
            raise KittiDataError(f'sequence {self.sequence} in {self.root} has no images')
        if not -self.num_frames <= index < self.num_frames:
            raise IndexError(f'frame {index} out of range for {self.num_frames} frames')
        path = self.image_paths[index]
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise KittiDataError(f'unreadable image: {path}')
        if image.dtype != np.uint8:
            raise KittiDataError(f'{path}: expected an 8-bit image, got {image.dtype}')
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
        return image

    def imu_interval(self, index: int) -> np.ndarray:
        """The 11 IMU rows (11, 6) of the interval from frame ``index`` to ``index + 1`` (both endpoints)."""
        if self.imu is None:
            raise KittiDataError(f'sequence {self.sequence} has no IMU file')
        if not 0 <= index < self.num_frames - 1:
            raise IndexError(f'interval {index} out of range for {self.num_frames} frames')
        start = IMU_ROWS_PER_FRAME * index
        return self.imu[start:start + IMU_ROWS_PER_FRAME + 1]

    def relative_poses(self) -> np.ndarray:
        """Ground-truth relative poses (N-1, 6) ``[rx, ry, rz, tx, ty, tz]`` in camera frame i (VIFT's targets)."""
        if self.poses is None:
            raise KittiDataError(f'ground-truth poses not found: {self.poses_path}')
        return matrix_to_pose6(relative_poses(self.poses))

    def validate(self, *, require: tuple[str, ...] = (), decode_images: bool = False) -> None:
        """Check everything up front; raise :class:`KittiDataError` naming the first problem.

        ``require`` lists parts that must exist: ``'images'``, ``'poses'``, ``'imu'``, ``'calib'``. When the sequence
        has images, the camera's projection matrix must be in ``calib.txt`` and every PNG must be whole (chunk CRCs
        and IEND) with the size and colour type of the first; ``decode_images`` also decodes each one.
        """
        unknown = set(require) - {'images', 'poses', 'imu', 'calib'}
        if unknown:
            raise ValueError(f'unknown parts in require: {sorted(unknown)}')
        if 'images' in require and not self.image_paths:
            raise KittiDataError(f'no image folder {self.camera or "image_*"} in {self.sequence_dir}')
        if 'poses' in require and self.poses is None:
            raise KittiDataError(f'ground-truth poses not found: {self.poses_path}')
        if 'imu' in require and self.imu is None:
            raise KittiDataError(f'IMU file not found: {self.root / "imus" / f"{self.sequence}.mat"}')
        if 'calib' in require and not self.calib_path.is_file():
            raise KittiDataError(f'calibration file not found: {self.calib_path}')
        if not self.image_paths:
            return
        _ = self.projection  # raises when the camera's P matrix is missing
        first = png_header(self.image_paths[0], check_crc=True)
        for index, path in enumerate(self.image_paths):
            header = png_header(path, check_crc=True)
            if header[0:2] != first[0:2] or header[3] != first[3]:
                raise KittiDataError(f'{path}: {header[0]}x{header[1]} colour type {header[3]} differs from '
                                     f'{first[0]}x{first[1]} colour type {first[3]} of {self.image_paths[0].name}')
            if header[2] != 8:
                raise KittiDataError(f'{path}: expected an 8-bit PNG, got bit depth {header[2]}')
            if decode_images:
                self.load_image(index)
