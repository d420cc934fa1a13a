"""Conversions between ROS 2 messages (sensor_msgs/Image, sensor_msgs/Imu, nav_msgs/Odometry) and numpy.

Time is integer nanoseconds throughout the ROS layer. Poses are 4x4 homogeneous matrices.
"""
from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CompressedImage, Image, Imu

from vift_ros.bag.compressed import decode_image
from vift_ros.geometry import extrinsic_to_matrix, matrix_to_euler, matrix_to_extrinsic
from vift_ros.pipeline.odometry import PoseRequest

NS_PER_S = 1_000_000_000

#: Image encodings the node accepts, with their channel count (all 8-bit).
CHANNELS = {'mono8': 1, 'rgb8': 3, 'bgr8': 3, 'rgba8': 4, 'bgra8': 4}


class UnsupportedEncodingError(ValueError):
    """An Image whose encoding is not one of :data:`CHANNELS`."""


def stamp_to_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` to integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds to ``builtin_interfaces/Time`` (non-negative)."""
    if ns < 0:
        raise ValueError(f'ROS time cannot be negative, got {ns} ns')
    sec, nanosec = divmod(int(ns), NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def image_to_numpy(msg: Image) -> np.ndarray:
    """Pixels of an 8-bit Image as uint8 (H, W) for mono8 or (H, W, C), honouring row padding (``step``)."""
    channels = CHANNELS.get(msg.encoding)
    if channels is None:
        raise UnsupportedEncodingError(
            f"unsupported image encoding '{msg.encoding}' (supported: {', '.join(CHANNELS)})")
    row = msg.width * channels
    if msg.step < row or len(msg.data) < msg.step * msg.height:
        raise ValueError(f'malformed {msg.encoding} Image {msg.width}x{msg.height}: step {msg.step}, '
                         f'{len(msg.data)} data bytes (need step >= {row} and {msg.step * msg.height} bytes)')
    flat = np.frombuffer(msg.data, dtype=np.uint8, count=msg.step * msg.height)
    pixels = flat.reshape(msg.height, msg.step)[:, :row]
    shape = (msg.height, msg.width) if channels == 1 else (msg.height, msg.width, channels)
    return np.ascontiguousarray(pixels).reshape(shape)


def compressed_to_numpy(msg: CompressedImage) -> tuple[np.ndarray, str]:
    """``(pixels, encoding)`` of a JPEG or PNG CompressedImage (mono8, rgb8 or bgr8); ValueError when undecodable."""
    return decode_image(msg.format, msg.data)


def numpy_to_image(pixels: np.ndarray, encoding: str, stamp_ns: int, frame_id: str = '') -> Image:
    """uint8 (H, W) or (H, W, C) pixels to an Image with the given encoding."""
    channels = CHANNELS.get(encoding)
    if channels is None:
        raise UnsupportedEncodingError(f"unsupported image encoding '{encoding}' (supported: {', '.join(CHANNELS)})")
    arr = np.ascontiguousarray(pixels, dtype=np.uint8)
    if arr.ndim != (2 if channels == 1 else 3) or (channels > 1 and arr.shape[2] != channels):
        raise ValueError(f'{encoding} needs {channels} channel(s), got pixels of shape {arr.shape}')
    msg = Image(height=arr.shape[0], width=arr.shape[1], encoding=encoding, is_bigendian=0,
                step=arr.shape[1] * channels)
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.data = arr.tobytes()
    return msg


def imu_to_numpy(msg: Imu) -> tuple[int, np.ndarray, np.ndarray]:
    """``(stamp_ns, linear_acceleration (3,), angular_velocity (3,))`` of an Imu message."""
    a, w = msg.linear_acceleration, msg.angular_velocity
    return stamp_to_ns(msg.header.stamp), np.array([a.x, a.y, a.z]), np.array([w.x, w.y, w.z])


def imu_variances(msg: Imu) -> tuple[float | None, float | None]:
    """The per-sample variances of an Imu message's acceleration and angular velocity, each the mean of its
    covariance's diagonal; None where the driver does not know it (``covariance[0] == -1``, all zero, or not a
    finite positive diagonal)."""
    def variance(covariance) -> float | None:
        diagonal = np.asarray(covariance, dtype=np.float64)[[0, 4, 8]]
        if diagonal[0] == -1.0 or not np.all(np.isfinite(diagonal)) or np.any(diagonal <= 0):
            return None
        return float(diagonal.mean())
    return variance(msg.linear_acceleration_covariance), variance(msg.angular_velocity_covariance)


def numpy_to_imu(stamp_ns: int, acc, gyro, frame_id: str = 'imu_link') -> Imu:
    """An Imu message without orientation (``orientation_covariance[0] = -1``)."""
    msg = Imu()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (float(v) for v in acc)
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (float(v) for v in gyro)
    msg.orientation_covariance[0] = -1.0
    return msg


def matrix_to_pose(transform: np.ndarray) -> Pose:
    """4x4 transform to geometry_msgs/Pose."""
    pose = Pose()
    (pose.position.x, pose.position.y, pose.position.z, pose.orientation.x, pose.orientation.y, pose.orientation.z,
     pose.orientation.w) = matrix_to_extrinsic(transform)
    return pose


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """geometry_msgs/Pose to a 4x4 transform."""
    p, o = pose.position, pose.orientation
    return extrinsic_to_matrix([p.x, p.y, p.z, o.x, o.y, o.z, o.w])


def pose_request(msg: PoseWithCovarianceStamped, odom_frame: str, source: str) -> PoseRequest:
    """A ``~/set_pose`` message as a :class:`PoseRequest` (its covariance is not used); ValueError naming what is
    wrong: a frame other than ``odom_frame``, a non-finite value, a zero quaternion."""
    frame = msg.header.frame_id
    if frame not in ('', odom_frame):
        raise ValueError(f"header.frame_id '{frame}': the pose must be in '{odom_frame}' (odom_frame) or have an "
                         'empty frame_id')
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    values = [p.x, p.y, p.z, o.x, o.y, o.z, o.w]
    try:
        transform = extrinsic_to_matrix(values)
    except ValueError:
        raise ValueError(f'pose [x, y, z, qx, qy, qz, qw] = {values}: expected finite numbers and a non-zero '
                         'quaternion') from None
    roll, pitch, yaw = matrix_to_euler(transform[:3, :3])
    return PoseRequest(transform[:3, 3].copy(), float(yaw), source, (float(roll), float(pitch)))


def odometry_message(stamp_ns: int, odom_frame: str, base_frame: str, t_odom_base: np.ndarray,
                     twist: np.ndarray, pose_covariance: np.ndarray, twist_covariance: np.ndarray) -> Odometry:
    """nav_msgs/Odometry: pose in ``odom_frame``, twist in ``base_frame``, 6x6 row-major covariances."""
    msg = Odometry()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = odom_frame
    msg.child_frame_id = base_frame
    msg.pose.pose = matrix_to_pose(t_odom_base)
    msg.pose.covariance = np.asarray(pose_covariance, dtype=np.float64).reshape(36)
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    lin.x, lin.y, lin.z, ang.x, ang.y, ang.z = (float(v) for v in twist)
    msg.twist.covariance = np.asarray(twist_covariance, dtype=np.float64).reshape(36)
    return msg


def odometry_to_matrix(msg: Odometry) -> tuple[int, np.ndarray]:
    """``(stamp_ns, T_odom_base (4, 4))`` of an Odometry message."""
    return stamp_to_ns(msg.header.stamp), pose_to_matrix(msg.pose.pose)


def transform_stamped(stamp_ns: int, parent: str, child: str, transform: np.ndarray) -> TransformStamped:
    """geometry_msgs/TransformStamped ``parent -> child`` of a 4x4 transform."""
    msg = TransformStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = parent
    msg.child_frame_id = child
    t, r = msg.transform.translation, msg.transform.rotation
    t.x, t.y, t.z, r.x, r.y, r.z, r.w = matrix_to_extrinsic(transform)
    return msg
