"""Default topic and frame names, message types and offered QoS profiles of the KITTI bags.

The bag is the contract between the dataset and the node: `vift_node` subscribes to these topic names by default and
`ros2 bag play` publishes each topic with the QoS stored here (`offered_qos_profiles` in `metadata.yaml`).
"""
from __future__ import annotations

from dataclasses import dataclass

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

IMAGE_TYPE = 'sensor_msgs/msg/Image'
COMPRESSED_IMAGE_TYPE = 'sensor_msgs/msg/CompressedImage'
CAMERA_INFO_TYPE = 'sensor_msgs/msg/CameraInfo'
IMU_TYPE = 'sensor_msgs/msg/Imu'
ODOMETRY_TYPE = 'nav_msgs/msg/Odometry'
TF_TYPE = 'tf2_msgs/msg/TFMessage'


@dataclass(frozen=True)
class TopicNames:
    """Topic names written by the converter and read back by `read_bag`."""

    image: str = '/camera/image_raw'
    camera_info: str = '/camera/camera_info'
    imu: str = '/imu/data'
    ground_truth: str = '/ground_truth/odom'
    tf_static: str = '/tf_static'


def compressed_topic(image_topic: str) -> str:
    """Where image_transport's compressed plugin publishes an image topic: ``<image_topic>/compressed``."""
    return image_topic.rstrip('/') + '/compressed'


@dataclass(frozen=True)
class FrameNames:
    """TF frame ids (REP-103/105): `odom` is `base_link` at the first converted frame."""

    odom: str = 'odom'
    base: str = 'base_link'
    camera: str = 'camera_optical'
    imu: str = 'imu_link'


def _qos(depth: int, durability: QosDurability = QosDurability.VOLATILE) -> Qos:
    """A KEEP_LAST, RELIABLE profile: reliable publishers also serve best-effort (sensor-data) subscribers."""
    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE, durability, zero, zero,
               QosLiveliness.AUTOMATIC, zero, False)


IMAGE_QOS = _qos(10)
CAMERA_INFO_QOS = _qos(10)
IMU_QOS = _qos(1000)
GROUND_TRUTH_QOS = _qos(100)
TF_STATIC_QOS = _qos(1, QosDurability.TRANSIENT_LOCAL)
