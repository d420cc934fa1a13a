"""KITTI odometry -> rosbag2 (ROS 2 Jazzy types, metadata version 9) with the pure-Python `rosbags` library.

Everything is read and checked before the bag is opened; frames are then streamed one at a time into a temporary
folder next to the target, which is moved into place only when the bag is complete (an error or Ctrl-C leaves
nothing that looks like a bag).

Stamps (integer nanoseconds): frame k is at `start + times[k]` (`times.txt`), for image, camera_info and ground truth
alike. `start` is `--start-time`, else the raw drive's stamp of frame 0 with `--imu raw`, else
`DEFAULT_START_TIME_NS` (1317380000 s = 2011-09-30 10:53:20 UTC, in the KITTI recording period). With the `.mat` IMU,
row `10 i + j` is at `t_i + (t_{i+1} - t_i) j / 10` (integer division), so 10 (N-1) + 1 strictly increasing stamps.

Images are `sensor_msgs/Image` on the image topic, or with `image_format` jpeg / png `sensor_msgs/CompressedImage` on
`<image topic>/compressed` as image_transport's compressed plugin publishes them (`vift_ros.bag.compressed`).
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from vift_ros.bag import topics
from vift_ros.bag.compressed import CompressedImageError, encode_image
from vift_ros.bag.topics import FrameNames, TopicNames
from vift_ros.data import raw_oxts
from vift_ros.data.kitti import CAMERAS, KittiDataError, KittiSequence, imu_row_times, parse_frame_range, read_times
from vift_ros.geometry import T_BASE_CAMERA_KITTI, camera_to_base, invert_se3, matrix_to_extrinsic

DEFAULT_START_TIME_NS = 1_317_380_000 * 10**9
STORAGES = {'sqlite3': StoragePlugin.SQLITE3, 'mcap': StoragePlugin.MCAP}
COMPRESSION_MODES = {'message': CompressionMode.MESSAGE, 'file': CompressionMode.FILE,
                     'storage': CompressionMode.STORAGE}
DEFAULT_COMPRESSION_MODE = {'sqlite3': 'message', 'mcap': 'storage'}
IMU_SOURCES = ('mat', 'raw', 'none')
IMAGE_FORMATS = ('raw', 'jpeg', 'png')
DEFAULT_JPEG_QUALITY = 95
AUTO_CAMERAS = ('image_2', 'image_0')  # VIFT's colour camera first, then the grey one
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


class ConversionError(ValueError):
    """The input cannot be converted (the message names the file and the problem)."""


@dataclass(frozen=True)
class ConversionOptions:
    """How to convert one sequence. Defaults give the layout `vift_node` subscribes to."""

    storage: str = 'sqlite3'                # 'sqlite3' | 'mcap'
    camera: str | None = 'auto'             # 'auto' (image_2, else image_0, else none), 'image_0'..'image_3', None
    imu: str = 'mat'                        # 'mat' (Visual-Selective-VIO .mat), 'raw' (KITTI raw OXTS), 'none'
    imu_path: Path | None = None            # .mat file or folder of XX.mat; raw: the drive folder or the raw root
    frames: tuple[int | None, int | None] | None = None  # START:STOP (Python slice) of the sequence's frames
    start_time_ns: int | None = None        # bag time of frame 0 (times.txt = 0)
    compress: str | None = None             # None | 'zstd'
    compress_mode: str | None = None        # None = 'message' for sqlite3, 'storage' (MCAP chunks) for mcap
    ground_truth: bool = True               # write /ground_truth/odom (needs poses/XX.txt)
    force: bool = False                     # replace an existing bag
    accel_std: float = 0.05                 # m/s^2, nominal 1-sigma -> linear_acceleration_covariance diagonal
    gyro_std: float = 0.005                 # rad/s, nominal 1-sigma -> angular_velocity_covariance diagonal
    image_format: str = 'raw'               # 'raw' (Image), 'jpeg' / 'png' (CompressedImage on <image>/compressed)
    jpeg_quality: int | None = None         # 0..100, image_format 'jpeg' only; None = DEFAULT_JPEG_QUALITY
    topics: TopicNames = field(default_factory=TopicNames)
    frame_ids: FrameNames = field(default_factory=FrameNames)


@dataclass
class ConversionSummary:
    """What was written."""

    path: Path
    sequence: str
    storage: str
    compression: str
    camera: str | None
    encoding: str | None
    image_format: str
    imu_source: str
    num_frames: int
    message_counts: dict[str, int]
    start_ns: int
    end_ns: int
    size_bytes: int
    elapsed_s: float
    notes: list[str] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9

    @property
    def frames_per_s(self) -> float:
        return self.num_frames / self.elapsed_s if self.elapsed_s > 0 else float('inf')

    def format(self) -> str:
        """A human-readable table for the end of a conversion."""
        lines = [f'wrote {self.path} ({self.storage}, {self.compression}): sequence {self.sequence}, '
                 f'{self.num_frames} frames, camera {self.camera or "none"} ({self.encoding or "no images"}'
                 + (f', {self.image_format} compressed' if self.image_format != 'raw' else '')
                 + f'), IMU {self.imu_source}']
        width = max(len(t) for t in self.message_counts)
        lines += [f'  {topic:<{width}}  {count:>7d} msgs' for topic, count in self.message_counts.items()]
        lines.append(f'  duration {self.duration_s:.3f} s (start {self.start_ns} ns), '
                     f'size {self.size_bytes / 1e6:.1f} MB, took {self.elapsed_s:.2f} s '
                     f'({self.frames_per_s:.1f} frames/s)')
        lines += [f'  note: {note}' for note in self.notes]
        return '\n'.join(lines)


@dataclass
class _Plan:
    """Everything checked and loaded before writing; images are the only thing read while writing."""

    sequence: KittiSequence
    frame_ns: np.ndarray                  # (N,) int64
    imu_ns: np.ndarray | None             # (M,) int64 strictly increasing
    imu: np.ndarray | None                # (M, 6)
    gt_base: np.ndarray | None            # (N, 4, 4) odom -> base_link, odom = base at the first converted frame
    gt_twist: np.ndarray | None           # (N, 6) [vx, vy, vz, wx, wy, wz] in base_link
    projection: np.ndarray | None         # (3, 4)
    imu_source: str
    notes: list[str]

    @property
    def first_ns(self) -> int:
        return int(self.frame_ns[0] if self.imu_ns is None else min(self.frame_ns[0], self.imu_ns[0]))

    @property
    def last_ns(self) -> int:
        return int(self.frame_ns[-1] if self.imu_ns is None else max(self.frame_ns[-1], self.imu_ns[-1]))


def convert_kitti(kitti_root: str | Path, sequence: str | int, out: str | Path,
                  options: ConversionOptions | None = None, *, progress: bool = False) -> ConversionSummary:
    """Convert one KITTI odometry sequence into the rosbag2 folder `out`; see the module docstring for the stamps."""
    options = options or ConversionOptions()
    started = time.perf_counter()
    out = Path(out)
    sequence = f'{sequence:02d}' if isinstance(sequence, int) else str(sequence)
    storage, mode = _check_options(options, out)
    plan = _prepare(Path(kitti_root), sequence, options)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f'.{out.name}.', suffix='.partial', dir=out.parent))
    try:
        bag = staging / out.name
        counts = _write(plan, bag, storage, mode, options, progress)
        if out.exists() or out.is_symlink():
            os.replace(out, staging / 'previous')
        os.replace(bag, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return ConversionSummary(
        path=out, sequence=sequence, storage=options.storage,
        compression=f'zstd/{mode}' if options.compress else 'uncompressed',
        camera=plan.sequence.camera, encoding=plan.sequence.encoding,
        image_format=options.image_format if plan.sequence.camera is not None else 'raw', imu_source=plan.imu_source,
        num_frames=plan.sequence.num_frames, message_counts=counts,
        start_ns=plan.first_ns, end_ns=plan.last_ns,
        size_bytes=sum(p.stat().st_size for p in out.rglob('*') if p.is_file()),
        elapsed_s=time.perf_counter() - started, notes=plan.notes)


def parse_frames(text: str) -> tuple[int | None, int | None]:
    """`START:STOP` (either may be empty, Python slice semantics) -> `(start, stop)`."""
    try:
        return parse_frame_range(text)
    except ValueError as err:
        raise ConversionError(str(err)) from None


def _check_options(options: ConversionOptions, out: Path) -> tuple[StoragePlugin, str]:
    if options.storage not in STORAGES:
        raise ConversionError(f'unknown storage {options.storage!r}; expected one of {", ".join(STORAGES)}')
    if options.imu not in IMU_SOURCES:
        raise ConversionError(f'unknown IMU source {options.imu!r}; expected one of {", ".join(IMU_SOURCES)}')
    if options.camera not in (None, 'auto', *CAMERAS):
        raise ConversionError(f'unknown camera {options.camera!r}; expected auto, none or one of {", ".join(CAMERAS)}')
    if options.compress not in (None, 'zstd'):
        raise ConversionError(f'unknown compression {options.compress!r}; only zstd is supported')
    if options.compress_mode is not None and not options.compress:
        raise ConversionError(f'compression mode {options.compress_mode} without compression: pass --compress zstd '
                              '(compress="zstd") too, or leave the mode out')
    if options.imu_path is not None and options.imu == 'none':
        raise ConversionError(f'an IMU path ({options.imu_path}) is given but the IMU source is none')
    if options.image_format not in IMAGE_FORMATS:
        raise ConversionError(f'unknown image format {options.image_format!r}; expected one of '
                              f'{", ".join(IMAGE_FORMATS)}')
    if options.image_format != 'raw' and options.camera is None:
        raise ConversionError(f'image format {options.image_format} needs images, but the camera is none')
    if options.jpeg_quality is not None:
        if options.image_format != 'jpeg':
            raise ConversionError(f'a JPEG quality applies to image format jpeg only (image format is '
                                  f'{options.image_format})')
        if not 0 <= options.jpeg_quality <= 100:
            raise ConversionError(f'JPEG quality must be 0..100, got {options.jpeg_quality}')
    mode = options.compress_mode or DEFAULT_COMPRESSION_MODE[options.storage]
    if mode not in COMPRESSION_MODES:
        raise ConversionError(f'unknown compression mode {mode!r}; expected one of {", ".join(COMPRESSION_MODES)}')
    if options.compress and options.storage == 'sqlite3' and mode == 'storage':
        raise ConversionError('sqlite3 has no storage-side compression: use compression mode message or file')
    if options.accel_std <= 0 or options.gyro_std <= 0:
        raise ConversionError(f'IMU standard deviations must be positive, got accel {options.accel_std}, '
                              f'gyro {options.gyro_std}')
    if (out.exists() or out.is_symlink()) and not options.force:
        raise ConversionError(f'{out} exists already; pass --force (force=True) to replace it')
    return STORAGES[options.storage], mode


def _pick_camera(root: Path, sequence: str, camera: str | None) -> str | None:
    if camera != 'auto':
        return camera
    folder = root / 'sequences' / sequence
    return next((c for c in AUTO_CAMERAS if (folder / c).is_dir()),
                next((c for c in CAMERAS if (folder / c).is_dir()), None))


def _prepare(root: Path, sequence: str, options: ConversionOptions) -> _Plan:
    camera = _pick_camera(root, sequence, options.camera)
    imu_path = options.imu_path if options.imu == 'mat' else None
    notes: list[str] = []
    try:
        seq = KittiSequence(root, sequence, camera=camera, imu_path=imu_path, frames=options.frames)
        require = tuple(part for part, wanted in (('images', camera is not None), ('poses', options.ground_truth),
                                                  ('imu', options.imu == 'mat')) if wanted)
        seq.validate(require=require)
    except KittiDataError as err:
        raise ConversionError(str(err)) from None
    if seq.camera is None:
        if options.image_format != 'raw':
            raise ConversionError(f'image format {options.image_format} needs images, but {seq.sequence_dir} has no '
                                  'image_0..image_3 folder')
        notes.append(f'no images: no image_0..image_3 folder in {seq.sequence_dir}')
    rel_ns = np.rint(seq.times * 1e9).astype(np.int64)

    imu_ns = imu = None
    imu_source = 'none'
    start_ns = options.start_time_ns
    if options.imu == 'mat':
        assert seq.imu is not None and seq.imu_path is not None
        imu, imu_source = seq.imu, f'mat ({seq.imu_path})'
    elif options.imu == 'raw':
        if options.imu_path is None:
            raise ConversionError('--imu raw needs --imu-path: the raw drive folder (with oxts/) or the raw root')
        frames = range(seq.first_frame, seq.first_frame + seq.num_frames)
        try:
            raw = raw_oxts.load_raw_imu(Path(options.imu_path), sequence, read_times(seq.times_path), frames)
        except raw_oxts.RawOxtsError as err:
            raise ConversionError(str(err)) from None
        start_ns = raw.frame0_ns if start_ns is None else start_ns
        imu_ns = start_ns + (raw.stamps_ns - raw.frame0_ns)
        imu = raw.values
        imu_source = f'raw OXTS ({raw.drive_dir})'
        notes.append(f'raw OXTS: {raw.dropped_duplicates} duplicate and {raw.dropped_backwards} backward stamps '
                     f'dropped in the drive, largest gap {raw.max_gap_s * 1e3:.1f} ms, frame times vs '
                     f'{raw.image_stamps_file.name} differ by up to {raw.max_frame_time_mismatch_s * 1e3:.2f} ms')
    start_ns = DEFAULT_START_TIME_NS if start_ns is None else start_ns
    frame_ns = start_ns + rel_ns
    if options.imu == 'mat':
        imu_ns = imu_row_times(frame_ns)

    gt_base = gt_twist = None
    if options.ground_truth:
        assert seq.poses is not None
        gt_base = camera_to_base(invert_se3(seq.poses[0]) @ seq.poses)
        gt_twist = _body_twists(gt_base, frame_ns * 1e-9)
    return _Plan(sequence=seq, frame_ns=frame_ns, imu_ns=imu_ns, imu=imu, gt_base=gt_base, gt_twist=gt_twist,
                 projection=seq.projection if seq.camera is not None else None, imu_source=imu_source, notes=notes)


def _body_twists(poses: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Central-difference velocities (N, 6) `[v, w]` in the child (base) frame; zero for a single frame."""
    n = len(poses)
    twist = np.zeros((n, 6))
    if n < 2:
        return twist
    prev, nxt = np.maximum(np.arange(n) - 1, 0), np.minimum(np.arange(n) + 1, n - 1)
    dt = (t[nxt] - t[prev])[:, None]
    rot = poses[:, :3, :3]
    rot_t = np.transpose(rot, (0, 2, 1))
    twist[:, :3] = np.einsum('nij,nj->ni', rot_t, poses[nxt, :3, 3] - poses[prev, :3, 3]) / dt
    delta = Rotation.from_matrix(np.transpose(rot[prev], (0, 2, 1)) @ rot[nxt]).as_rotvec()  # in frame prev
    twist[:, 3:] = np.einsum('nij,nj->ni', rot_t @ rot[prev], delta) / dt
    return twist


def _write(plan: _Plan, bag: Path, storage: StoragePlugin, mode: str, options: ConversionOptions,
           progress: bool) -> dict[str, int]:
    names, frames = options.topics, options.frame_ids
    seq = plan.sequence
    writer = Writer(bag, version=9, storage_plugin=storage)
    if options.compress:
        writer.set_compression(COMPRESSION_MODES[mode], CompressionFormat.ZSTD)
    counts: dict[str, int] = {}
    with writer:
        def connection(topic: str, msgtype: str, qos: topics.Qos):
            counts[topic] = 0
            return writer.add_connection(topic, msgtype, typestore=TYPESTORE, offered_qos_profiles=[qos])

        def write(conn, stamp_ns: int, msg: object) -> None:
            writer.write(conn, stamp_ns, TYPESTORE.serialize_cdr(msg, conn.msgtype))
            counts[conn.topic] += 1

        tf_conn = connection(names.tf_static, topics.TF_TYPE, topics.TF_STATIC_QOS)
        image_conn = info_conn = imu_conn = gt_conn = None
        raw = options.image_format == 'raw'
        if seq.camera is not None:
            image_conn = connection(names.image if raw else topics.compressed_topic(names.image),
                                    topics.IMAGE_TYPE if raw else topics.COMPRESSED_IMAGE_TYPE, topics.IMAGE_QOS)
            info_conn = connection(names.camera_info, topics.CAMERA_INFO_TYPE, topics.CAMERA_INFO_QOS)
        if plan.imu is not None:
            imu_conn = connection(names.imu, topics.IMU_TYPE, topics.IMU_QOS)
        if plan.gt_base is not None:
            gt_conn = connection(names.ground_truth, topics.ODOMETRY_TYPE, topics.GROUND_TRUTH_QOS)

        write(tf_conn, plan.first_ns, _tf_static(plan.first_ns, frames))
        imu_cov = _imu_covariances(options)
        next_imu = 0
        bar = tqdm(total=seq.num_frames, unit='frame', disable=not progress, desc=f'{seq.sequence} -> {bag.name}')
        with bar:
            for k, stamp in enumerate(plan.frame_ns.tolist()):
                if imu_conn is not None:
                    while next_imu < len(plan.imu_ns) and plan.imu_ns[next_imu] <= stamp:
                        write(imu_conn, int(plan.imu_ns[next_imu]),
                              _imu_msg(int(plan.imu_ns[next_imu]), plan.imu[next_imu], frames.imu, imu_cov))
                        next_imu += 1
                if image_conn is not None:
                    image = _load_image(seq, k)
                    write(image_conn, stamp, _image_msg(stamp, image, seq.encoding, frames.camera) if raw
                          else _compressed_msg(stamp, image, seq.encoding, frames.camera, options))
                    write(info_conn, stamp, _camera_info_msg(stamp, plan.projection, image, frames.camera))
                if gt_conn is not None:
                    write(gt_conn, stamp, _odometry_msg(stamp, plan.gt_base[k], plan.gt_twist[k], frames))
                bar.update()
            if imu_conn is not None:
                for index in range(next_imu, len(plan.imu_ns)):
                    stamp = int(plan.imu_ns[index])
                    write(imu_conn, stamp, _imu_msg(stamp, plan.imu[index], frames.imu, imu_cov))
    return counts


def _load_image(seq: KittiSequence, index: int) -> np.ndarray:
    try:
        image = seq.load_image(index)
    except KittiDataError as err:
        raise ConversionError(f'frame {index}: {err}') from None
    expected = seq.image_size
    if expected is not None and (image.shape[1], image.shape[0]) != expected:
        raise ConversionError(f'{seq.image_paths[index]}: {image.shape[1]}x{image.shape[0]} differs from '
                              f'{expected[0]}x{expected[1]} of the first image')
    return image


# --- message construction (rosbags Jazzy classes; every array field is a numpy array of the exact dtype) ---
_types = TYPESTORE.types
Header, Time = _types['std_msgs/msg/Header'], _types['builtin_interfaces/msg/Time']
Vector3, Quaternion, Point, Pose, PoseWithCovariance, Twist, TwistWithCovariance, Transform, TransformStamped = (
    _types[f'geometry_msgs/msg/{name}'] for name in ('Vector3', 'Quaternion', 'Point', 'Pose', 'PoseWithCovariance',
                                                     'Twist', 'TwistWithCovariance', 'Transform', 'TransformStamped'))
RegionOfInterest = _types['sensor_msgs/msg/RegionOfInterest']


def _header(stamp_ns: int, frame_id: str):
    return Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id)


def _pose(transform: np.ndarray):
    x, y, z, qx, qy, qz, qw = matrix_to_extrinsic(transform)
    return Pose(position=Point(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def _tf_static(stamp_ns: int, frames: FrameNames):
    def make(child: str, t_parent_child: np.ndarray):
        x, y, z, qx, qy, qz, qw = matrix_to_extrinsic(t_parent_child)
        return TransformStamped(header=_header(stamp_ns, frames.base), child_frame_id=child,
                                transform=Transform(translation=Vector3(x=x, y=y, z=z),
                                                    rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)))

    return _types[topics.TF_TYPE](transforms=[make(frames.camera, T_BASE_CAMERA_KITTI), make(frames.imu, np.eye(4))])


def _imu_covariances(options: ConversionOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    orientation = np.zeros(9)
    orientation[0] = -1.0  # no orientation estimate (sensor_msgs/Imu convention)
    return (orientation, (np.eye(3) * options.gyro_std ** 2).ravel(), (np.eye(3) * options.accel_std ** 2).ravel())


def _imu_msg(stamp_ns: int, row: np.ndarray, frame_id: str, cov: tuple[np.ndarray, np.ndarray, np.ndarray]):
    ax, ay, az, wx, wy, wz = row.tolist()
    return _types[topics.IMU_TYPE](
        header=_header(stamp_ns, frame_id), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=cov[0], angular_velocity=Vector3(x=wx, y=wy, z=wz),
        angular_velocity_covariance=cov[1], linear_acceleration=Vector3(x=ax, y=ay, z=az),
        linear_acceleration_covariance=cov[2])


def _image_msg(stamp_ns: int, image: np.ndarray, encoding: str | None, frame_id: str):
    channels = 1 if image.ndim == 2 else image.shape[2]
    expected = {'mono8': 1, 'rgb8': 3}[encoding or '']
    if channels != expected:
        raise ConversionError(f'image with {channels} channel(s) for encoding {encoding}')
    height, width = image.shape[:2]
    return _types[topics.IMAGE_TYPE](
        header=_header(stamp_ns, frame_id), height=height, width=width, encoding=encoding, is_bigendian=0,
        step=width * channels, data=np.ascontiguousarray(image, dtype=np.uint8).reshape(-1))


def _compressed_msg(stamp_ns: int, image: np.ndarray, encoding: str | None, frame_id: str,
                    options: ConversionOptions):
    quality = DEFAULT_JPEG_QUALITY if options.jpeg_quality is None else options.jpeg_quality
    try:
        fmt, data = encode_image(image, encoding or '', options.image_format, quality)
    except CompressedImageError as err:
        raise ConversionError(str(err)) from None
    return _types[topics.COMPRESSED_IMAGE_TYPE](header=_header(stamp_ns, frame_id), format=fmt, data=data)


def _camera_info_msg(stamp_ns: int, projection: np.ndarray, image: np.ndarray, frame_id: str):
    roi = RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _types[topics.CAMERA_INFO_TYPE](
        header=_header(stamp_ns, frame_id), height=image.shape[0], width=image.shape[1],
        distortion_model='plumb_bob', d=np.zeros(5),
        k=np.ascontiguousarray(projection[:, :3], dtype=np.float64).ravel(), r=np.eye(3).ravel(),
        p=np.ascontiguousarray(projection, dtype=np.float64).ravel(), binning_x=0, binning_y=0, roi=roi)


def _odometry_msg(stamp_ns: int, pose: np.ndarray, twist: np.ndarray, frames: FrameNames):
    vx, vy, vz, wx, wy, wz = twist.tolist()
    return _types[topics.ODOMETRY_TYPE](
        header=_header(stamp_ns, frames.odom), child_frame_id=frames.base,
        pose=PoseWithCovariance(pose=_pose(pose), covariance=np.zeros(36)),
        twist=TwistWithCovariance(twist=Twist(linear=Vector3(x=vx, y=vy, z=vz), angular=Vector3(x=wx, y=wy, z=wz)),
                                  covariance=np.zeros(36)))
