"""rosbag2 -> numpy: read a KITTI bag (or any bag with the same message types) back into arrays.

`read_bag` collects the topics named in `TopicNames` (missing topics give empty arrays / None); images come from
the image topic, or, when the bag has none there, decoded from `<image topic>/compressed` (`CompressedImage`, as
image_transport's compressed plugin writes it); `iter_messages`
yields the raw CDR messages of a bag in time order, with `topic_infos` giving each topic's type and offered QoS, for
replaying through rclpy (`rclpy.serialization.deserialize_message(msg.rawdata, MsgType)` takes the bytes as they are).
"""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.interfaces import Qos
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.errors import ReaderError
from rosbags.typesys import Stores, get_typestore

from vift_ros.bag import topics
from vift_ros.bag.compressed import CompressedImageError, decode_image, parse_format
from vift_ros.bag.topics import TopicNames
from vift_ros.geometry import T_BASE_CAMERA_KITTI, base_to_camera, quaternion_to_matrix

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_CHANNELS = {'mono8': 1, 'rgb8': 3, 'bgr8': 3, 'rgba8': 4, 'bgra8': 4}


class BagReadError(ValueError):
    """A bag that cannot be opened or holds messages this reader cannot turn into arrays."""


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag: its message type, message count and the QoS profiles its recorder offered."""

    msgtype: str
    count: int
    offered_qos: list[Qos]


@dataclass(frozen=True)
class BagMessage:
    """One serialized message: the bag's receive stamp (ns) and the CDR bytes."""

    topic: str
    msgtype: str
    timestamp_ns: int
    rawdata: bytes

    def decode(self) -> object:
        """The message as a rosbags (Jazzy) dataclass."""
        return TYPESTORE.deserialize_cdr(self.rawdata, self.msgtype)


@dataclass
class BagData:
    """A KITTI bag as numpy arrays; stamps are header stamps in integer nanoseconds."""

    path: Path
    image_stamps: np.ndarray                       # (N,) int64
    images: list[np.ndarray] | None                # (H, W) mono or (H, W, C); None when not loaded
    image_encodings: list[str]                     # per image (compressed, not loaded: as the format names it)
    image_frame_id: str | None
    camera_info_stamps: np.ndarray                 # (N,) int64
    K: np.ndarray | None                           # (3, 3) of the first camera_info
    P: np.ndarray | None                           # (3, 4)
    image_size: tuple[int, int] | None             # (width, height) of the first camera_info
    imu_stamps: np.ndarray                         # (M,) int64
    imu: np.ndarray                                # (M, 6) [ax, ay, az, wx, wy, wz]
    imu_frame_id: str | None
    gt_stamps: np.ndarray                          # (N,) int64
    gt_poses: np.ndarray                           # (N, 4, 4) child (base_link) in header frame (odom)
    gt_frames: tuple[str, str] | None              # (frame_id, child_frame_id)
    tf_static: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)  # (parent, child) -> 4x4
    tf_static_count: int = 0
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    image_topic: str | None = None                 # where the images were read: the image or its compressed topic

    def gt_poses_camera(self, t_base_camera: np.ndarray | None = None) -> np.ndarray:
        """Ground truth back in the KITTI camera convention (camera-0 optical axes, frame 0 = identity).

        Uses the bag's `/tf_static` base -> image frame rotation when present, else `T_BASE_CAMERA_KITTI`.
        """
        if t_base_camera is None:
            key = (self.gt_frames[1], self.image_frame_id) if self.gt_frames and self.image_frame_id else None
            t_base_camera = self.tf_static.get(key, T_BASE_CAMERA_KITTI) if key else T_BASE_CAMERA_KITTI
        return base_to_camera(self.gt_poses, t_base_camera)


def topic_infos(path: str | Path) -> dict[str, TopicInfo]:
    """Topics of a bag with type, count and offered QoS."""
    with _open(path) as reader:
        return _topic_infos(reader)


def iter_messages(path: str | Path, topic_names: list[str] | None = None) -> Iterator[BagMessage]:
    """The bag's messages (all, or those on `topic_names`) in bag-time order, serialized."""
    with _open(path) as reader:
        connections = [c for c in reader.connections if topic_names is None or c.topic in topic_names]
        if not connections:  # rosbags reads every connection when given none
            return
        for conn, stamp, raw in reader.messages(connections=connections):
            yield BagMessage(conn.topic, conn.msgtype, stamp, bytes(raw))


def read_bag(path: str | Path, topic_names: TopicNames | None = None, *, load_images: bool = True) -> BagData:
    """Read images, camera info, IMU, ground truth and `/tf_static` of a bag into numpy arrays."""
    names = topic_names or TopicNames()
    compressed = topics.compressed_topic(names.image)
    expected = {names.image: topics.IMAGE_TYPE, compressed: topics.COMPRESSED_IMAGE_TYPE,
                names.camera_info: topics.CAMERA_INFO_TYPE, names.imu: topics.IMU_TYPE,
                names.ground_truth: topics.ODOMETRY_TYPE, names.tf_static: topics.TF_TYPE}
    image_stamps, images, encodings, info_stamps = [], [], [], []
    imu_stamps, imu_rows, gt_stamps, gt_poses = [], [], [], []
    image_frame = imu_frame = gt_frames = None
    info = None
    tf_static: dict[tuple[str, str], np.ndarray] = {}
    tf_count = 0
    with _open(path) as reader:
        infos = _topic_infos(reader)
        for topic, msgtype in expected.items():
            if topic in infos and infos[topic].msgtype != msgtype:
                raise BagReadError(f'{path}: topic {topic} has type {infos[topic].msgtype}, expected {msgtype}')
        image_topic = next((t for t in (names.image, compressed) if infos.get(t) and infos[t].count), None)
        expected.pop(compressed if image_topic == names.image else names.image)
        connections = [c for c in reader.connections if c.topic in expected]
        for conn, _, raw in reader.messages(connections=connections) if connections else ():
            msg = TYPESTORE.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == names.tf_static:
                tf_count += 1
                for transform in msg.transforms:
                    tf_static[(transform.header.frame_id, transform.child_frame_id)] = _transform_matrix(transform)
                continue
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            if conn.topic == image_topic:
                image_stamps.append(stamp)
                image_frame = msg.header.frame_id
                if conn.topic == names.image:
                    encodings.append(msg.encoding)
                    if load_images:
                        images.append(image_array(msg))
                elif load_images:
                    image, encoding = compressed_image_array(msg)
                    images.append(image)
                    encodings.append(encoding)
                else:
                    encodings.append(_format_encoding(msg.format))
            elif conn.topic == names.camera_info:
                info_stamps.append(stamp)
                info = info or msg
            elif conn.topic == names.imu:
                imu_stamps.append(stamp)
                imu_frame = msg.header.frame_id
                a, w = msg.linear_acceleration, msg.angular_velocity
                imu_rows.append((a.x, a.y, a.z, w.x, w.y, w.z))
            else:
                gt_stamps.append(stamp)
                gt_frames = (msg.header.frame_id, msg.child_frame_id)
                gt_poses.append(_pose_matrix(msg.pose.pose))
    return BagData(
        path=Path(path), image_stamps=np.asarray(image_stamps, dtype=np.int64),
        images=images if load_images else None, image_encodings=encodings, image_frame_id=image_frame,
        camera_info_stamps=np.asarray(info_stamps, dtype=np.int64),
        K=None if info is None else np.asarray(info.k, dtype=np.float64).reshape(3, 3),
        P=None if info is None else np.asarray(info.p, dtype=np.float64).reshape(3, 4),
        image_size=None if info is None else (int(info.width), int(info.height)),
        imu_stamps=np.asarray(imu_stamps, dtype=np.int64), imu=np.asarray(imu_rows, dtype=np.float64).reshape(-1, 6),
        imu_frame_id=imu_frame, gt_stamps=np.asarray(gt_stamps, dtype=np.int64),
        gt_poses=np.asarray(gt_poses, dtype=np.float64).reshape(-1, 4, 4), gt_frames=gt_frames,
        tf_static=tf_static, tf_static_count=tf_count, topics=infos, image_topic=image_topic)


def image_array(msg: object) -> np.ndarray:
    """A `sensor_msgs/Image` (8-bit encodings) as (H, W) or (H, W, C) uint8, honouring `step` padding."""
    channels = _CHANNELS.get(msg.encoding)
    if channels is None:
        raise BagReadError(f'unsupported image encoding {msg.encoding!r}; expected one of {", ".join(_CHANNELS)}')
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size != msg.step * msg.height or msg.step < msg.width * channels:
        raise BagReadError(f'image data of {data.size} bytes does not match {msg.height} rows of step {msg.step} '
                           f'for {msg.width}x{msg.height} {msg.encoding}')
    rows = data.reshape(msg.height, msg.step)[:, :msg.width * channels]
    return rows.reshape(msg.height, msg.width) if channels == 1 else rows.reshape(msg.height, msg.width, channels)


def compressed_image_array(msg: object) -> tuple[np.ndarray, str]:
    """A `sensor_msgs/CompressedImage` (JPEG / PNG, 8-bit) as ``(image, encoding)``, see `compressed.decode_image`."""
    try:
        return decode_image(msg.format, msg.data)
    except CompressedImageError as err:
        raise BagReadError(str(err)) from None


def _format_encoding(text: str) -> str:
    try:
        return parse_format(text)[0] or ''
    except CompressedImageError as err:
        raise BagReadError(str(err)) from None


@contextmanager
def _open(path: str | Path) -> Iterator[Reader]:
    path = Path(path)
    if not path.exists():
        raise BagReadError(f'bag not found: {path}')
    try:
        reader = Reader(path)
        reader.open()
    except ReaderError as err:
        raise BagReadError(f'cannot open bag {path}: {err}') from None
    try:
        yield reader
    finally:
        reader.close()


def _topic_infos(reader: Reader) -> dict[str, TopicInfo]:
    infos: dict[str, TopicInfo] = {}
    for conn in reader.connections:
        previous = infos.get(conn.topic)
        count = conn.msgcount + (previous.count if previous else 0)
        infos[conn.topic] = TopicInfo(conn.msgtype, count, list(conn.ext.offered_qos_profiles))
    return infos


def _pose_matrix(pose: object) -> np.ndarray:
    matrix = np.eye(4)
    q = pose.orientation
    matrix[:3, :3] = quaternion_to_matrix(np.array([q.x, q.y, q.z, q.w]))
    matrix[:3, 3] = (pose.position.x, pose.position.y, pose.position.z)
    return matrix


def _transform_matrix(transform: object) -> np.ndarray:
    matrix = np.eye(4)
    q, t = transform.transform.rotation, transform.transform.translation
    matrix[:3, :3] = quaternion_to_matrix(np.array([q.x, q.y, q.z, q.w]))
    matrix[:3, 3] = (t.x, t.y, t.z)
    return matrix
