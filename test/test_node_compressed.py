"""vift_node with image_transport:=compressed over real DDS: real KITTI 06 frames as PNG and JPEG CompressedImage.

PNG is lossless, so the odometry is bit-for-bit that of the same frames as raw Images; JPEG (quality 95, what
vift_kitti_to_bag writes) moves it by a measured amount; a corrupt payload is dropped, counted and logged once.
"""
from __future__ import annotations

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile
from ros_harness import Harness, kitti_stream
from sensor_msgs.msg import CompressedImage, Image, Imu

from vift_ros.bag.compressed import encode_image
from vift_ros.ros.conversions import numpy_to_image, numpy_to_imu, odometry_to_matrix, stamp_to_ns

FRAMES = 6
# Largest pose-matrix entry difference JPEG vs raw allowed: measured 6.3e-7 on these 5 poses (random paper-size
# model, whose poses move by up to 2.1 here), so 1e-5 leaves a margin for other torch / OpenCV builds.
JPEG_TOLERANCE = 1e-5
CORRUPT_BEFORE = 3  # the corrupt message comes just before this frame


@pytest.fixture(scope='module')
def stream(gray51_root):
    return kitti_stream(gray51_root, FRAMES)


def compressed(pixels: np.ndarray, codec: str, stamp_ns: int) -> CompressedImage:
    fmt, data = encode_image(pixels, 'mono8', codec)
    msg = CompressedImage(format=fmt, data=data.tobytes())
    msg.header.stamp = numpy_to_image(pixels[:1, :1], 'mono8', stamp_ns).header.stamp
    return msg


def run(ros: Harness, stream, transport: str, codec: str | None = None, corrupt: bool = False):
    """The poses of the node fed the stream in lockstep, and its last /diagnostics values."""
    node = ros.start_vift(model_path='random', device='cpu', num_threads=1, image_transport=transport,
                          image_qos='reliable', diagnostics_period=0.2)
    odom = ros.subscribe(Odometry, '/odom')
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')
    topic = '/camera/image_raw' + ('/compressed' if transport == 'compressed' else '')
    images = ros.node.create_publisher(CompressedImage if codec else Image, topic, QoSProfile(depth=10))
    imu = ros.node.create_publisher(Imu, '/imu/data', QoSProfile(depth=1000))
    ros.wait_matched(images)
    ros.wait_matched(imu)
    for k in range(FRAMES):
        stamp = int(stream.frame_ns[k])
        for i in stream.imu_between(stream.frame_ns[k - 1] if k else None, stamp):
            imu.publish(numpy_to_imu(int(stream.imu_ns[i]), stream.imu[i, :3], stream.imu[i, 3:]))
        if corrupt and k == CORRUPT_BEFORE:
            bad = compressed(stream.images[k], codec, stamp)
            bad.data = bad.data[:200]  # a truncated file: header only
            images.publish(bad)
        images.publish(compressed(stream.images[k], codec, stamp) if codec else
                       numpy_to_image(stream.images[k], 'mono8', stamp))
        if k:
            odom.wait_for(k, what='odometry')
    status = diag.wait_until(lambda a: {kv.key: kv.value for kv in a.status[0].values}['frames_published']
                             == str(FRAMES - 1), what='diagnostics after the last frame')
    poses = np.stack([odometry_to_matrix(m)[1] for m in odom.messages])
    assert [stamp_to_ns(m.header.stamp) for m in odom.messages] == stream.frame_ns[1:].tolist()
    ros.remove(node)
    return poses, {kv.key: kv.value for kv in status.status[0].values}


def test_png_is_exactly_raw_jpeg_is_close_and_corrupt_data_is_dropped(ros, stream, capfd) -> None:
    raw, raw_diag = run(ros, stream, 'raw')
    png, png_diag = run(ros, stream, 'compressed', 'png', corrupt=True)
    np.testing.assert_array_equal(png, raw)  # lossless: the same pixels, the same odometry, bit for bit
    assert raw_diag['drops'] == 'none' and png_diag['drops'] == 'undecodable image: 1'
    errors = [line for line in capfd.readouterr().err.splitlines() if 'cannot decode' in line]
    assert len(errors) == 1 and '/camera/image_raw/compressed' in errors[0] and 'image dropped' in errors[0]
    jpeg, jpeg_diag = run(ros, stream, 'compressed', 'jpeg')
    difference = np.abs(jpeg - raw).max()
    motion = np.abs(raw - np.eye(4)).max()
    print(f'JPEG (quality 95) vs raw: largest pose difference {difference:.2e} '
          f'(largest pose entry change {motion:.2e})')
    assert 0 < difference < JPEG_TOLERANCE and jpeg_diag['drops'] == 'none'
