"""vift_node over real DDS: inputs and QoS, IMU resampling and gating, resets, bad input, parameters, start-up errors.

Nodes run in-process (a private rclpy context per test) unless the test is about the executable. Models are small
real VIFT networks saved to checkpoints: the inertial-only variant, and the visual-inertial one at 64x128 input.
"""
from __future__ import annotations

import subprocess
import threading
import time

import numpy as np
import pytest
import torch
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry, Path
from PIL import Image as PILImage
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_harness import (
    DEADLINE_S,
    SLOW_MACHINE_IMU_WAIT,
    T0_NS,
    Harness,
    console_script,
    kitti_stream,
    start_process,
    stop_process,
    wait_for_log,
)
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, Imu
from std_srvs.srv import Trigger

from vift_ros.checkpoints import load_checkpoint, load_model, save_checkpoint
from vift_ros.data.kitti import KittiSequence, imu_row_times
from vift_ros.engines.offline import run_streaming
from vift_ros.geometry import (
    T_BASE_CAMERA_KITTI,
    base_to_camera,
    chain_poses,
    level_pose,
    pose_covariance_to_base,
    twist_covariance_to_base,
)
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.pipeline.setup import make_engine
from vift_ros.ros.conversions import (
    matrix_to_pose,
    ns_to_stamp,
    numpy_to_image,
    numpy_to_imu,
    odometry_to_matrix,
    stamp_to_ns,
)
from vift_ros.ros.log_lines import NODE_READY
from vift_ros.ros.node import NodeConfig, parameter_table

BEST_EFFORT = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)


@pytest.fixture(scope='module')
def inertial_ckpt(tmp_path_factory):
    torch.manual_seed(1)
    return str(save_checkpoint(tmp_path_factory.mktemp('models') / 'inertial.pt', VIFT(VIFTConfig.inertial()),
                               {'note': 'random inertial-only test model'}))


@pytest.fixture(scope='module')
def visual_ckpt(tmp_path_factory):
    torch.manual_seed(2)
    return str(save_checkpoint(tmp_path_factory.mktemp('models') / 'visual.pt',
                               VIFT(VIFTConfig.paper(img_h=64, img_w=128)), {'note': 'random small visual model'}))


@pytest.fixture(scope='module')
def stream(gray51_root):
    return kitti_stream(gray51_root, 8)


def _diag_values(array: DiagnosticArray) -> dict[str, str]:
    return {kv.key: kv.value for kv in array.status[0].values}


class Sensors:
    """Publishers of one test: images (QoS chosen by the test) and a reliable IMU."""

    def __init__(self, ros: Harness, image_qos=BEST_EFFORT) -> None:
        self.image = ros.node.create_publisher(Image, '/camera/image_raw', image_qos)
        self.imu = ros.node.create_publisher(Imu, '/imu/data', QoSProfile(depth=1000))

    def imu_samples(self, stamps, rows) -> None:
        for stamp, row in zip(stamps, rows):
            self.imu.publish(numpy_to_imu(int(stamp), row[:3], row[3:]))

    def frame(self, stream, k: int, stamp_offset_ns: int = 0, imu: bool = True, image: bool = True) -> None:
        if imu:
            prev = stream.frame_ns[k - 1] if k else None
            idx = stream.imu_between(prev, stream.frame_ns[k])
            self.imu_samples(stream.imu_ns[idx] + stamp_offset_ns, stream.imu[idx])
        if not image:
            return
        self.image.publish(numpy_to_image(stream.images[k], 'mono8', int(stream.frame_ns[k]) + stamp_offset_ns,
                                          'camera_optical'))


def _listen(ros: Harness, image_qos=BEST_EFFORT) -> tuple:
    """``/odom`` and ``/diagnostics`` collectors and the test's sensors, both ends matched."""
    odom = ros.subscribe(Odometry, '/odom')
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')
    sensors = Sensors(ros, image_qos=image_qos)
    ros.wait_matched(sensors.image)
    ros.wait_matched(sensors.imu)
    return odom, diag, sensors


def test_best_effort_images_give_one_odometry_per_frame(ros, visual_ckpt, stream) -> None:
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1)
    odom = ros.subscribe(Odometry, '/odom')
    path = ros.subscribe(Path, '/vift_node/path')
    sensors = Sensors(ros, image_qos=BEST_EFFORT)
    ros.wait_matched(sensors.image)
    ros.wait_matched(sensors.imu)
    for k in range(5):
        sensors.frame(stream, k)
        if k:
            odom.wait_for(k, what='odometry')
    msgs = odom.wait_for(4)
    assert [stamp_to_ns(m.header.stamp) for m in msgs] == stream.frame_ns[1:5].tolist()
    for n, m in enumerate(msgs, start=1):
        assert (m.header.frame_id, m.child_frame_id) == ('odom', 'base_link')
        pose_cov = np.asarray(m.pose.covariance).reshape(6, 6)
        twist_cov = np.asarray(m.twist.covariance).reshape(6, 6)
        for cov, diag in ((pose_cov, np.array(NodeConfig().pose_covariance_diagonal) * n),
                          (twist_cov, np.array(NodeConfig().twist_covariance_diagonal))):
            assert np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0)
            np.testing.assert_allclose(np.diag(cov), diag * NodeConfig().warmup_covariance_scale)  # window filling
            assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0
        q = m.pose.pose.orientation
        assert abs(np.linalg.norm([q.x, q.y, q.z, q.w]) - 1) < 1e-9
        twist = m.twist.twist
        assert np.all(np.isfinite([twist.linear.x, twist.linear.y, twist.linear.z, twist.angular.z]))
    last_path = path.wait_until(lambda p: len(p.poses) == 4, what='path of 4 poses')
    assert last_path.header.frame_id == 'odom'
    # The ROS layer adds no numeric change: same poses as StreamingVIO offline on the same frames and IMU rows.
    model = load_checkpoint(visual_ckpt)
    torch.set_num_threads(1)
    expected = chain_poses(run_streaming(model, stream.images[:5], stream.imu[:41], stream.frame_ns[:5] / 1e9))[1:]
    got = base_to_camera(np.stack([odometry_to_matrix(m)[1] for m in msgs]))
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_a_burst_of_queued_imu_messages_is_taken_in_one_callback(ros) -> None:
    """take_queued: the callback of the first message takes the rest already queued, in order, each once."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from vift_ros.ros.node import take_queued

    listener = Node('burst_listener', context=ros.context)  # spun only below, by hand
    batches: list[list[int]] = []

    def on_imu(msg: Imu) -> None:
        batches.append([stamp_to_ns(m.header.stamp) for m in (msg, *take_queued(subscription, 100))])
    subscription = listener.create_subscription(Imu, '/burst/imu', on_imu, QoSProfile(depth=100))
    publisher = ros.node.create_publisher(Imu, '/burst/imu', QoSProfile(depth=100))
    ros.wait_matched(publisher)
    for k in range(20):
        publisher.publish(numpy_to_imu(T0_NS + k, np.zeros(3), np.zeros(3)))
    assert publisher.wait_for_all_acked()  # reliable: all 20 are in the listener's queue
    executor = SingleThreadedExecutor(context=ros.context)
    executor.add_node(listener)
    executor.spin_once(timeout_sec=DEADLINE_S)
    assert batches == [[T0_NS + k for k in range(20)]]
    executor.spin_once(timeout_sec=0.2)  # nothing is left to take: the executor's own take finds none
    assert len(batches) == 1
    executor.shutdown()
    listener.destroy_node()


def test_200hz_imu_is_resampled_to_the_frame_interval(ros, visual_ckpt, stream) -> None:
    yaw90 = [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]  # IMU mounted turned 90 deg left: x_imu = y_body
    node = ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, imu_orientation=yaw90)
    pushed = []
    original = node.engine.push

    def spy(stamp, imu=None, image=None, encoding=None):
        pushed.append((stamp, None if imu is None else np.array(imu)))
        return original(stamp, imu=imu, image=image, encoding=encoding)

    node.engine.push = spy
    odom = ros.subscribe(Odometry, '/odom')
    sensors = Sensors(ros)
    ros.wait_matched(sensors.image)
    ros.wait_matched(sensors.imu)
    # 200 Hz IMU, offset 2.5 ms from the frame stamps, with a smooth signal per channel.
    imu_ns = np.arange(stream.frame_ns[0] - 20_000_000, stream.frame_ns[3] + 20_000_000, 5_000_000) + 2_500_000
    t = (imu_ns - imu_ns[0]) / 1e9
    rows = np.stack([np.sin(3 * t + c) + c for c in range(6)], axis=1)
    for k in range(4):
        sel = (imu_ns <= stream.frame_ns[k] + 10_000_000) & (imu_ns > (stream.frame_ns[k - 1] + 10_000_000 if k else 0))
        sensors.imu_samples(imu_ns[sel], rows[sel])
        sensors.image.publish(numpy_to_image(stream.images[k], 'mono8', int(stream.frame_ns[k])))
        if k:
            odom.wait_for(k)
    assert pushed[0][1] is None and len(pushed) == 4
    for k in range(1, 4):
        t0, t1 = int(stream.frame_ns[k - 1]), int(stream.frame_ns[k])
        # Each of the 11 rows is the mean of the signal over its tenth of the interval (half a tenth at the ends):
        # a box filter, so that a faster IMU does not alias; exact for sin, up to the linear interpolation between
        # the 5 ms samples (~3e-5 here).
        centre = (t0 - imu_ns[0]) / 1e9 + np.arange(11) * (t1 - t0) / 10 / 1e9
        half = (t1 - t0) / 20 / 1e9
        lo = np.maximum(centre - half, (t0 - imu_ns[0]) / 1e9)[:, None]
        hi = np.minimum(centre + half, (t1 - imu_ns[0]) / 1e9)[:, None]
        phase = np.arange(6)[None, :]
        by_hand = (np.cos(3 * lo + phase) - np.cos(3 * hi + phase)) / (3 * (hi - lo)) + phase
        by_hand = by_hand[:, [1, 0, 2, 4, 3, 5]] * [-1, 1, 1, -1, 1, 1]  # rotated into the body frame
        assert pushed[k][0] == pytest.approx(t1 / 1e9, abs=1e-6)  # float64 ulp at 1.3e9 s is 2.4e-7
        np.testing.assert_allclose(pushed[k][1], by_hand, atol=1e-4)
        point = np.stack([np.sin(3 * ((t0 - imu_ns[0]) / 1e9 + j * (t1 - t0) / 10 / 1e9) + np.arange(6))
                          + np.arange(6) for j in range(11)])[:, [1, 0, 2, 4, 3, 5]] * [-1, 1, 1, -1, 1, 1]
        assert np.abs(pushed[k][1] - point).max() > 1e-4  # not the point samples


@pytest.mark.parametrize('offset', [-0.2, 0.0])
def test_imu_time_offset_realigns_late_imu_stamps(ros, visual_ckpt, stream, offset) -> None:
    """Real KITTI IMU stamped 0.2 s late: imu_time_offset=-0.2 gives exactly the odometry of the true stamps."""
    late_ns = 200_000_000
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, imu_time_offset=offset, image_qos='reliable',
                   image_queue_depth=20, max_queue=20)  # the 8 images without offset are sent back to back:
    # every one is queued, however far inference falls behind (max_queue=5 dropped frames on a loaded CI machine)
    odom = ros.subscribe(Odometry, '/odom')
    sensors = Sensors(ros, image_qos=QoSProfile(depth=10))
    ros.wait_matched(sensors.image)
    ros.wait_matched(sensors.imu)
    for k in range(8):
        idx = stream.imu_between(stream.frame_ns[k - 1] if k else None, stream.frame_ns[k])
        sensors.imu_samples(stream.imu_ns[idx] + late_ns, stream.imu[idx])
        sensors.image.publish(numpy_to_image(stream.images[k], 'mono8', int(stream.frame_ns[k])))
        if offset and k:
            odom.wait_for(k)
    odom.wait_until(lambda m: stamp_to_ns(m.header.stamp) == stream.frame_ns[7], what='odometry of the last frame')
    got = base_to_camera(np.stack([odometry_to_matrix(m)[1] for m in odom.messages]))
    torch.set_num_threads(1)
    true_stamps = chain_poses(run_streaming(load_checkpoint(visual_ckpt), stream.images, stream.imu[:71],
                                            stream.frame_ns / 1e9))[1:]
    stamps = [stamp_to_ns(m.header.stamp) for m in odom.messages]
    if offset:
        assert stamps == stream.frame_ns[1:].tolist()
        np.testing.assert_allclose(got, true_stamps, atol=1e-6)
    else:  # the late stamps leave frames 1 and 2 without IMU (window restarts) and feed later frames later motion
        assert stamps == stream.frame_ns[3:].tolist()
        assert np.abs(got - true_stamps[2:]).max() > 1e-3


def _colour_camera_at_20hz(ros, stream, odom, answered: list[int]) -> list[np.ndarray]:
    """A 640x480 colour camera at 20 Hz (real KITTI content, tinted; rgb8 frames, bgr8 50 ms after each), waiting
    after frame k for ``answered[k]`` odometry messages; returns the frames."""
    sensors = Sensors(ros)
    ros.wait_matched(sensors.image)
    ros.wait_matched(sensors.imu)
    colour = [np.array(PILImage.fromarray(g).resize((640, 480))) for g in stream.images[:4]]
    colour = [np.stack([c, c // 2, 255 - c], axis=2) for c in colour]
    for k in range(4):
        idx = stream.imu_between(stream.frame_ns[k - 1] if k else None, stream.frame_ns[k])
        sensors.imu_samples(stream.imu_ns[idx], stream.imu[idx])
        sensors.image.publish(numpy_to_image(colour[k], 'rgb8', int(stream.frame_ns[k])))
        mid = int(stream.frame_ns[k]) + 50_000_000
        sensors.image.publish(numpy_to_image(colour[k][:, :, ::-1], 'bgr8', mid))
        if answered[k]:
            odom.wait_for(answered[k])
    return colour


def test_min_frame_interval_feeds_10hz_from_a_faster_colour_camera(ros, visual_ckpt, stream) -> None:
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, min_frame_interval=0.09,
                   diagnostics_period=0.2)
    odom = ros.subscribe(Odometry, '/odom')
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')
    colour = _colour_camera_at_20hz(ros, stream, odom, [0, 1, 2, 3])  # every other frame is skipped
    # Every image is handled once 4 are skipped; the node counts 3 published: no other odometry can come.
    status = diag.wait_until(lambda a: _diag_values(a)['skipped_frames'] == '4'
                             and _diag_values(a)['frames_published'] == '3', what='4 skipped and 3 published frames')
    assert _diag_values(status)['dropped_frames'] == '0'
    assert [stamp_to_ns(m.header.stamp) for m in odom.messages] == stream.frame_ns[1:4].tolist()
    torch.set_num_threads(1)
    expected = chain_poses(run_streaming(load_checkpoint(visual_ckpt), colour, stream.imu[:31]))[1:]
    got = base_to_camera(np.stack([odometry_to_matrix(m)[1] for m in odom.messages]))
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_a_faster_camera_is_thinned_to_the_trained_interval_by_default(ros, visual_ckpt, stream) -> None:
    """min_frame_interval 0 (the default, matching the trained interval): the first three images as they come, then
    one in 2 of the 20 Hz camera."""
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, diagnostics_period=0.2)
    odom = ros.subscribe(Odometry, '/odom')
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')
    _colour_camera_at_20hz(ros, stream, odom, [0, 2, 3, 4])  # the 0.05 s image waits for the IMU of frame 1
    status = diag.wait_until(lambda a: _diag_values(a)['skipped_frames'] == '3'
                             and _diag_values(a)['frames_published'] == '4', what='3 skipped and 4 published frames')
    assert _diag_values(status)['dropped_frames'] == '0'
    used = [stream.frame_ns[0] + 50_000_000, *stream.frame_ns[1:4]]  # the 0.05 s pair, then 0.1 s apart
    assert [stamp_to_ns(m.header.stamp) for m in odom.messages] == [int(t) for t in used]


def test_image_before_its_imu_waits_and_uncovered_image_is_dropped(ros, visual_ckpt, stream) -> None:
    # max_imu_wait: the harness's long default, so that frame 1 waits for its IMU however slow the machine is.
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, diagnostics_period=0.2, image_qos='reliable',
                   min_frame_interval=0.05)
    odom, diag, sensors = _listen(ros, image_qos=QoSProfile(depth=10))
    sensors.frame(stream, 0)
    sensors.frame(stream, 1, imu=False)  # image first
    # A marker 10 ms after frame 1, skipped by min_frame_interval: once it is counted, frame 1 has been received
    # (images are handled in order), before its IMU is even sent.
    sensors.image.publish(numpy_to_image(stream.images[1], 'mono8', int(stream.frame_ns[1]) + 10_000_000))
    waiting = diag.wait_until(lambda a: _diag_values(a)['skipped_frames'] == '1', what='frame 1 received')
    assert _diag_values(waiting)['frames_published'] == '0' and odom.messages == []
    idx = stream.imu_between(stream.frame_ns[0], stream.frame_ns[1])
    sensors.imu_samples(stream.imu_ns[idx], stream.imu[idx])  # IMU arrives within max_imu_wait
    assert stamp_to_ns(odom.wait_for(1)[0].header.stamp) == stream.frame_ns[1]
    sensors.frame(stream, 2, imu=False)  # its IMU never comes: dropped after max_imu_wait, window restarts
    status = diag.wait_until(lambda a: 'IMU timeout: 1' in _diag_values(a)['drops'],
                             timeout=DEADLINE_S + SLOW_MACHINE_IMU_WAIT, what='IMU timeout drop')
    # Frame 2 was the last input and it is dropped: the node's count of published odometry is final.
    assert _diag_values(status)['resets'] == 'IMU timeout: 1' and _diag_values(status)['frames_published'] == '1'
    assert len(odom.messages) == 1


def test_backwards_time_jump_restarts_the_trajectory(ros, visual_ckpt, stream) -> None:
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, max_frame_gap=0.3, diagnostics_period=0.2)
    odom, diag, sensors = _listen(ros)
    for loop in range(2):  # a looping bag: the same 5 frames twice
        for k in range(5):
            sensors.frame(stream, k)
            if k:
                odom.wait_for(4 * loop + k)
    first, second = odom.messages[:4], odom.messages[4:]
    assert [m.header.stamp for m in first] == [m.header.stamp for m in second]
    for a, b in zip(first, second):
        np.testing.assert_allclose(odometry_to_matrix(b)[1], odometry_to_matrix(a)[1], atol=1e-9)
    status = diag.wait_until(lambda a: 'jumped back' in a.status[0].message, what='time-jump reset status')
    assert status.status[0].message.startswith('degraded') and status.status[0].level == DiagnosticStatus.WARN
    assert 'image time jumped back: ' in _diag_values(status)['resets']


JUMP_NS = 7 * 1_000_000_000  # a forward clock jump of both streams (a driver restart, a spliced bag)


def _check_resumed_after_jump(odom_msgs: list[Odometry], jump_from_ns: int) -> None:
    """Stamps strictly increase, every value is finite, and the odometry resumes within 1 s of the new stamps."""
    stamps = [stamp_to_ns(m.header.stamp) for m in odom_msgs]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    after = [s for s in stamps if s >= jump_from_ns]
    assert after and after[0] - jump_from_ns <= 1_000_000_000
    for msg in odom_msgs:
        pose, twist = odometry_to_matrix(msg)[1], msg.twist.twist
        values = [*pose.ravel(), *msg.pose.covariance, *msg.twist.covariance, twist.linear.x, twist.linear.y,
                  twist.linear.z, twist.angular.x, twist.angular.y, twist.angular.z]
        assert np.all(np.isfinite(values))


def test_a_forward_clock_jump_restarts_the_filters_window_once(ros, kitti_root) -> None:
    """The default filter, lockstep on 40 real IMU intervals of KITTI 07 whose stamps jump 7 s ahead after 20."""
    frames, jump_at = 41, 21
    seq = KittiSequence(kitti_root, '07')
    frame_ns = T0_NS + np.round(seq.times[:frames] * 1e5).astype(np.int64) * 10_000
    imu_ns, imu = imu_row_times(frame_ns), seq.imu[:10 * (frames - 1) + 1]
    imu_ns = np.where(np.arange(len(imu_ns)) >= 10 * jump_at - 9, imu_ns + JUMP_NS, imu_ns)
    ros.start_vift(model_path='default', diagnostics_period=0.2)
    odom = ros.subscribe(Odometry, '/odom')
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')
    sensors = Sensors(ros)
    ros.wait_matched(sensors.imu)
    sensors.imu_samples(imu_ns[:1], imu[:1])
    for k in range(1, frames):
        sensors.imu_samples(imu_ns[10 * k - 9:10 * k + 1], imu[10 * k - 9:10 * k + 1])
        if k != jump_at:  # the step at the first sample after the jump starts the new window: no odometry
            odom.wait_for(k - (k > jump_at), what=f'odometry of step {k}')
    _check_resumed_after_jump(odom.messages, int(imu_ns[10 * jump_at - 9]))
    assert len(odom.messages) == frames - 2
    status = diag.wait_until(lambda a: _diag_values(a)['frames_published'] == str(frames - 2), what='final counts')
    assert _diag_values(status)['resets'] == 'IMU gap: 1'


def test_a_forward_clock_jump_restarts_the_vio_window_once(ros, visual_ckpt, stream) -> None:
    """A visual model with the inertial fallback: images and IMU both jump 7 s ahead after frame 3; the IMU that
    runs ahead is not taken for a camera drop-out."""
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, diagnostics_period=0.2)
    odom, diag, sensors = _listen(ros)
    for k in range(8):
        sensors.frame(stream, k, stamp_offset_ns=JUMP_NS if k >= 4 else 0)
        if k not in (0, 4):
            odom.wait_for(k - (k > 4), what=f'odometry of frame {k}')
    _check_resumed_after_jump(odom.messages, int(stream.frame_ns[4]) + JUMP_NS)
    assert [stamp_to_ns(m.header.stamp) for m in odom.messages] == [
        *stream.frame_ns[1:4], *(stream.frame_ns[5:8] + JUMP_NS)]
    status = diag.wait_until(lambda a: _diag_values(a)['frames_published'] == '6', what='final counts')
    resets = _diag_values(status)['resets']
    assert resets in ('frame gap: 1', 'IMU gap: 1') and _diag_values(status)['bridged_frames'] == '0', resets


def test_a_silent_imu_leaves_the_vio_on_its_images_until_it_returns(ros, gray51_root) -> None:
    """vio-ekf-rendered on the 51 real frames of 06: the IMU stops for 2 s (frames 15-34) while the images go on;
    the odometry goes on from the images alone (diagnosed), and the frame the IMU covers again starts a new window
    on it, the pose carrying on: every frame but the first and that one answered, every value finite."""
    stream, silent = kitti_stream(gray51_root, 51), range(15, 35)
    ros.start_vift(model_path='vio-ekf-rendered', max_imu_wait=0.5, diagnostics_period=0.2, image_qos='reliable',
                   image_queue_depth=60, max_queue=60)
    odom, diag, sensors = _listen(ros, image_qos=QoSProfile(depth=60))
    for k in range(51):
        sensors.frame(stream, k, imu=k not in silent)
        if 0 < k < silent.stop:
            odom.wait_for(k, what=f'odometry of frame {k}')
        elif k > silent.stop + 1:  # the IMU is back at frame 35, or 36 if image 35 came before its IMU
            odom.wait_for(k - 2, what=f'odometry of frame {k}')
    time.sleep(0.5)
    stamps = [stamp_to_ns(m.header.stamp) for m in odom.messages]
    returned = next(k for k in (silent.stop, silent.stop + 1) if int(stream.frame_ns[k]) not in stamps)
    answered = [k for k in range(1, 51) if k != returned]
    assert stamps == stream.frame_ns[answered].tolist()
    _check_resumed_after_jump(odom.messages, int(stream.frame_ns[silent.stop]))  # increasing, finite
    x = [odometry_to_matrix(m)[1][0, 3] for m in odom.messages]
    moved = x[answered.index(silent.stop - 1)] - x[answered.index(silent.start - 1)]
    assert 5.0 < moved < 50.0, moved  # the car went on (about 24 m in truth), from the images alone
    status = diag.wait_until(lambda a: _diag_values(a)['frames_published'] == str(len(answered)), what='final counts')
    values = _diag_values(status)
    assert values['resets'] == 'IMU returned: 1, IMU silent: 1'
    assert values['visual_only_frames'] == str(returned - silent.start)
    assert any(a.status[0].message.startswith('IMU silent: odometry from the images alone') for a in diag.messages)


def test_a_vio_answers_on_the_imu_until_its_camera_starts(ros, gray51_root) -> None:
    """vio-ekf-rendered with its camera starting 1.1 s after the IMU (frames 0-10 IMU only, real 06): after
    max_imu_wait without an image, odometry on the IMU alone from its first sample, every 0.1 s, then from the first
    image on the fused filter carries on (no restart variance), stamps increasing, every value finite."""
    stream, first_image = kitti_stream(gray51_root, 21), 11
    ros.start_vift(model_path='vio-ekf-rendered', diagnostics_period=0.2, image_qos='reliable', max_imu_wait=0.5)
    odom, diag, sensors = _listen(ros, image_qos=QoSProfile(depth=30))
    for k in range(first_image):
        sensors.frame(stream, k, imu=True, image=False)
    start_ns = int(stream.frame_ns[first_image])
    before = odom.wait_for(8, what='odometry on the IMU alone')  # steps at 0.1 s .. 0.9 s after the first sample
    for k in range(first_image, 21):
        sensors.frame(stream, k)
        odom.wait_until(lambda m, k=k: stamp_to_ns(m.header.stamp) == stream.frame_ns[k], what=f'frame {k}')
    stamps = [stamp_to_ns(m.header.stamp) for m in odom.messages]
    assert stamps[:len(before)] == [int(stream.frame_ns[0]) + j * 100_000_000 for j in range(1, len(before) + 1)]
    assert stamps[-10:] == stream.frame_ns[first_image:21].tolist()
    _check_resumed_after_jump(odom.messages, start_ns)  # increasing, finite
    assert all(np.reshape(m.pose.covariance, (6, 6)).max() < 1e5 for m in odom.messages)  # never a restart
    status = diag.wait_until(lambda a: _diag_values(a)['frames_published'] == str(len(stamps)), what='final counts')
    assert _diag_values(status)['resets'] == 'camera not started: 1'


def test_frame_lost_upstream_restarts_the_window(ros, visual_ckpt, stream) -> None:
    # fallback_model_path:=none: no bridging (test_bridge.py), the lost frame only restarts the window
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, diagnostics_period=0.2,
                   fallback_model_path='none')
    odom, diag, sensors = _listen(ros)
    for k in range(8):
        if k == 5:  # lost: 0.2 s between frames 4 and 6 is well below max_frame_gap, but twice the usual interval
            idx = stream.imu_between(stream.frame_ns[4], stream.frame_ns[5])
            sensors.imu_samples(stream.imu_ns[idx], stream.imu[idx])
            continue
        sensors.frame(stream, k)
        if k in (1, 2, 3, 4, 7):
            odom.wait_for(min(k, 5))
    status = diag.wait_until(lambda a: 'frame skipped: 1' in _diag_values(a)['resets'], what='frame skipped reset')
    assert _diag_values(status)['dropped_frames'] == '0'
    assert [stamp_to_ns(m.header.stamp) for m in odom.messages] == stream.frame_ns[[1, 2, 3, 4, 7]].tolist()
    # The pose carries on across the restart (odom stays continuous): frame 7 starts from frame 6 = frame 4's pose.
    poses = [odometry_to_matrix(m)[1] for m in odom.messages]
    model_step = chain_poses(run_streaming(load_checkpoint(visual_ckpt), stream.images[6:8], stream.imu[60:71]))[1]
    np.testing.assert_allclose(base_to_camera(poses[4][None])[0], base_to_camera(poses[3][None])[0] @ model_step,
                               atol=1e-6)


def test_reset_service_restarts_window_and_trajectory(ros, inertial_ckpt, stream) -> None:
    ros.start_vift(model_path=inertial_ckpt, device='cpu', num_threads=1)
    odom = ros.subscribe(Odometry, '/odom')
    sensors = Sensors(ros)
    ros.wait_matched(sensors.imu)
    sensors.imu_samples(stream.imu_ns[:31], stream.imu[:31])  # steps at samples 0, 10, 20, 30
    odom.wait_for(3)
    response = ros.call(ros.node.create_client(Trigger, '/vift_node/reset'), Trigger.Request())
    assert response.success
    sensors.imu_samples(stream.imu_ns[31:71], stream.imu[31:71])  # steps at 40 (new first frame), 50, 60, 70
    after = odom.wait_for(6)[3:]
    assert [stamp_to_ns(m.header.stamp) for m in after] == stream.imu_ns[[50, 60, 70]].tolist()
    expected = chain_poses(run_streaming(load_checkpoint(inertial_ckpt), None, stream.imu[40:71]))[1:]
    got = base_to_camera(np.stack([odometry_to_matrix(m)[1] for m in after]))
    np.testing.assert_allclose(got, expected, atol=1e-6)
    # The first odometry after the reset is flagged with variances of 1e6 (RESTART_VARIANCE); no other one is.
    for msg in odom.messages:
        covs = [np.reshape(msg.pose.covariance, (6, 6)), np.reshape(msg.twist.covariance, (6, 6))]
        if msg is after[0]:
            assert all(np.array_equal(cov, np.eye(6) * 1e6) for cov in covs)
        else:
            assert all(cov.max() <= 100 for cov in covs)  # the priors, at most x warmup_covariance_scale


def test_inertial_model_steps_on_the_imu_and_reports_diagnostics(ros, inertial_ckpt, stream) -> None:
    ros.start_vift(model_path=inertial_ckpt, device='cpu', num_threads=1, window_size=3, diagnostics_period=0.2)
    odom = ros.subscribe(Odometry, '/odom')
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')
    waiting = diag.wait_until(lambda a: True, what='diagnostics')
    assert waiting.status[0].message.startswith('waiting for data')
    assert ros.node.count_subscribers('/camera/image_raw') == 0  # images are not used
    sensors = Sensors(ros)
    ros.wait_matched(sensors.imu)
    sensors.imu_samples(stream.imu_ns[:1], stream.imu[:1])
    for k in range(1, 7):  # lockstep: a burst of steps faster than inference would overflow the frame queue
        sensors.imu_samples(stream.imu_ns[10 * k - 9:10 * k + 1], stream.imu[10 * k - 9:10 * k + 1])
        odom.wait_for(k, what=f'odometry of step {k}')
    msgs = odom.wait_for(6)
    assert [stamp_to_ns(m.header.stamp) for m in msgs] == stream.imu_ns[10:61:10].tolist()
    warm = [np.asarray(m.pose.covariance)[0] / (n + 1) for n, m in enumerate(msgs)]
    np.testing.assert_allclose(warm[:2], 100 * 1e-3)  # window of 3 filling: scaled
    np.testing.assert_allclose(warm[2:], 1e-3)
    status = diag.wait_until(lambda a: a.status[0].message == 'tracking' and _diag_values(a)['frames_published'] == '6',
                             what='tracking status')
    values = _diag_values(status)
    assert values['dropped_frames'] == '0' and float(values['inference_latency_ms_mean']) > 0
    assert 0 < float(values['inference_latency_ms_median']) <= float(values['inference_latency_ms_max'])
    assert values['modality'] == 'inertial'


def test_default_filter_model_equals_the_offline_engine_with_its_covariances(ros, kitti_root) -> None:
    """model_path:=default (the inertial EKF) on 80 real frame intervals of KITTI 07: the node publishes the offline
    engine's poses, and its own covariances re-expressed in base_link axes, REP-103 order."""
    frames = 81
    seq = KittiSequence(kitti_root, '07')
    # Stamps on a 10 us grid: the IMU rows then sit exactly on the 11 resampling times of each interval (no sub-ns
    # interpolation), so the node must reproduce the engine fed the raw rows.
    frame_ns = T0_NS + np.round(seq.times[:frames] * 1e5).astype(np.int64) * 10_000
    imu_ns, imu = imu_row_times(frame_ns), seq.imu[:10 * (frames - 1) + 1]
    ros.start_vift(model_path='default', device='cpu')
    odom = ros.subscribe(Odometry, '/odom')
    sensors = Sensors(ros)
    ros.wait_matched(sensors.imu)
    sensors.imu_samples(imu_ns[:1], imu[:1])
    for k in range(1, frames):  # lockstep: the 10 rows of interval k, then its odometry
        sensors.imu_samples(imu_ns[10 * k - 9:10 * k + 1], imu[10 * k - 9:10 * k + 1])
        odom.wait_for(k, what=f'odometry of frame {k}')
    msgs = odom.messages
    assert [stamp_to_ns(m.header.stamp) for m in msgs] == frame_ns[1:].tolist()
    engine = make_engine(load_model('default'))
    stamps_s = [int(ns) / 1_000_000_000 for ns in frame_ns]  # as the node: int / int, correctly rounded
    assert engine.push(stamps_s[0]) is None
    for k, msg in enumerate(msgs, start=1):
        result = engine.push(stamps_s[k], imu=imu[10 * (k - 1):10 * k + 1])
        base_pose = odometry_to_matrix(msg)[1]
        np.testing.assert_allclose(base_to_camera(base_pose[None])[0], result.pose, atol=1e-6)
        expected_pose_cov = pose_covariance_to_base(result.pose_cov, T_BASE_CAMERA_KITTI, base_pose)
        expected_twist_cov = twist_covariance_to_base(result.rel_cov, T_BASE_CAMERA_KITTI,
                                                      (frame_ns[k] - frame_ns[k - 1]) / 1e9)
        np.testing.assert_allclose(np.reshape(msg.pose.covariance, (6, 6)), expected_pose_cov, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(np.reshape(msg.twist.covariance, (6, 6)), expected_twist_cov, rtol=1e-6,
                                   atol=1e-12)
    # REP-103 order: the forward (base x) position variance is the camera-z one, and it grows with the distance.
    last = np.reshape(msgs[-1].pose.covariance, (6, 6))
    assert last[0, 0] == pytest.approx(result.pose_cov[5, 5]) and last[0, 0] > np.reshape(msgs[0].pose.covariance,
                                                                                          (6, 6))[0, 0]


def _wait_for_log(capfd, text: str, seen: list[str], resend=None) -> str:
    """The captured stderr so far (appended to ``seen``) once ``text`` is in it; ``resend()`` every second meanwhile
    (a sample sent just after discovery can be lost, and a log line is all that says it arrived)."""
    deadline = time.monotonic() + DEADLINE_S
    next_send = time.monotonic() + 1.0
    while not any(text in chunk for chunk in seen):
        assert time.monotonic() < deadline, f'no log line with {text!r}'
        seen.append(capfd.readouterr().err)
        if resend is not None and time.monotonic() > next_send:
            resend()
            next_send += 1.0
        time.sleep(0.02)
    return ''.join(seen)


def _pose_message(frame_id: str, position, yaw: float, roll: float = 0.0) -> PoseWithCovarianceStamped:
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = frame_id
    msg.pose.pose = matrix_to_pose(level_pose(np.asarray(position, dtype=np.float64), yaw,
                                              [-0.0, np.sin(roll), np.cos(roll)]))
    return msg


def test_initial_pose_and_set_pose_move_the_odometry(ros, kitti_root, capfd) -> None:
    """The default filter on 30 real frame intervals of KITTI 07: initial_pose places the first frame, a ~/set_pose
    in another frame is refused with the reason, a valid one puts the next odometry at its position and yaw, with
    roll and pitch from the filter's gravity (a disagreeing roll is named); the motion between frames is the
    filter's throughout."""
    frames, request_at = 31, 15
    seq = KittiSequence(kitti_root, '07')
    frame_ns = T0_NS + np.round(seq.times[:frames] * 1e5).astype(np.int64) * 10_000
    imu_ns, imu = imu_row_times(frame_ns), seq.imu[:10 * (frames - 1) + 1]
    ros.start_vift(model_path='default', initial_pose=[10.0, -5.0, 2.0, 0.5])
    odom = ros.subscribe(Odometry, '/odom')
    sensors = Sensors(ros)
    set_pose = ros.node.create_publisher(PoseWithCovarianceStamped, '/vift_node/set_pose', 10)
    ros.wait_matched(sensors.imu)
    ros.wait_matched(set_pose)
    sensors.imu_samples(imu_ns[:1], imu[:1])
    logs: list[str] = []
    for k in range(1, frames):
        if k == request_at:
            refused = _pose_message('map', [0.0, 0.0, 0.0], 0.0)
            set_pose.publish(refused)
            _wait_for_log(capfd, "header.frame_id 'map'", logs, lambda: set_pose.publish(refused))
            valid = _pose_message('odom', [1.0, 2.0, 3.0], -1.0, roll=np.radians(8.0))
            set_pose.publish(valid)  # a repeat before the next frame replaces it: the same request
            _wait_for_log(capfd, 'request taken', logs, lambda: set_pose.publish(valid))
        sensors.imu_samples(imu_ns[10 * k - 9:10 * k + 1], imu[10 * k - 9:10 * k + 1])
        odom.wait_for(k, what=f'odometry of frame {k}')
    log = _wait_for_log(capfd, '~/set_pose: frame', logs)
    assert "the pose must be in 'odom'" in log and 'request ignored' in log
    assert 'initial_pose: the trajectory\'s first frame set to x 10.000, y -5.000, z 2.000 m, yaw 28.65 deg' in log
    assert 'the request said roll 8.00' in log
    poses = [odometry_to_matrix(m)[1] for m in odom.messages]
    engine = make_engine(load_model('default'))
    stamps_s = [int(ns) / 1_000_000_000 for ns in frame_ns]
    engine.push(stamps_s[0])
    plain = [T_BASE_CAMERA_KITTI @ engine.push(stamps_s[k], imu=imu[10 * (k - 1):10 * k + 1]).pose
             @ np.linalg.inv(T_BASE_CAMERA_KITTI) for k in range(1, frames)]
    # frame 1 is one interval on from the initial pose: as far from it as the filter moved from the identity
    assert np.linalg.norm(poses[0][:3, 3] - [10.0, -5.0, 2.0]) == pytest.approx(np.linalg.norm(plain[0][:3, 3]),
                                                                                abs=1e-6)
    at_request = poses[request_at - 1]
    np.testing.assert_allclose(at_request[:3, 3], [1.0, 2.0, 3.0], atol=1e-6)
    assert np.arctan2(at_request[1, 0], at_request[0, 0]) == pytest.approx(-1.0, abs=1e-6)
    for k in range(1, frames - 1):
        if k != request_at - 1:
            np.testing.assert_allclose(np.linalg.inv(poses[k - 1]) @ poses[k], np.linalg.inv(plain[k - 1]) @ plain[k],
                                       atol=1e-6)


def test_bad_images_are_refused_and_counted(ros, visual_ckpt, stream, capfd) -> None:
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, diagnostics_period=0.2, image_qos='reliable',
                   image_queue_depth=20, max_queue=20)  # images are sent back to back: none may overflow the queue
    odom, diag, sensors = _listen(ros, image_qos=QoSProfile(depth=10))
    for k in range(3):
        bad = numpy_to_image(stream.images[k], 'mono8', int(stream.frame_ns[k]))
        bad.encoding = '16UC1'
        sensors.image.publish(bad)
    sensors.frame(stream, 0)
    sensors.frame(stream, 1)
    sensors.image.publish(numpy_to_image(stream.images[1], 'mono8', int(stream.frame_ns[1])))  # duplicate stamp
    sensors.image.publish(numpy_to_image(stream.images[1], 'mono8', int(stream.frame_ns[1]) - 50_000_000))
    sensors.frame(stream, 2)
    msgs = odom.wait_for(2)
    # All images handled (the out-of-order one is the last but one, frame 2 the last): the count of 2 is final.
    status = diag.wait_until(lambda a: 'out-of-order' in _diag_values(a)['drops']
                             and _diag_values(a)['frames_published'] == '2', what='drop counts')
    assert _diag_values(status)['drops'] == 'duplicate stamp: 1, out-of-order stamp: 1, unsupported image: 3'
    assert [stamp_to_ns(m.header.stamp) for m in odom.messages] == stream.frame_ns[1:3].tolist() == \
        [stamp_to_ns(m.header.stamp) for m in msgs]
    refusals = [line for line in capfd.readouterr().err.splitlines() if "encoding '16UC1'" in line]
    assert len(refusals) == 1 and '/camera/image_raw' in refusals[0] and 'mono8' in refusals[0]


def test_queue_overflow_drops_oldest_frames_and_restarts_window(ros, visual_ckpt, stream) -> None:
    node = ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, max_queue=2, diagnostics_period=0.2)
    original = node.engine.push
    busy, release = threading.Event(), threading.Event()

    def slow_first(*args, **kwargs):
        if not busy.is_set():
            busy.set()
            assert release.wait(3 * DEADLINE_S)  # the node falls behind while frames 1..5 arrive
        return original(*args, **kwargs)

    node.engine.push = slow_first
    odom, diag, sensors = _listen(ros, image_qos=QoSProfile(depth=10))
    sensors.frame(stream, 0)
    assert busy.wait(DEADLINE_S)
    for k in range(1, 6):  # queue: [1] [1 2] [3] [3 4] [5]: frames 1-4 dropped, 5 starts a new window
        sensors.frame(stream, k)
    diag.wait_until(lambda a: _diag_values(a)['drops'] == 'queue overflow: 4', what='4 overflow drops')
    release.set()
    status = diag.wait_until(lambda a: 'queue overflow' in _diag_values(a)['resets'], what='overflow reset')
    assert _diag_values(status)['drops'] == 'queue overflow: 4'
    for k in (6, 7):
        sensors.frame(stream, k)
        odom.wait_for(k - 5)
    # Frame 7 is the last input and its odometry is in; the node counts 2 published (5 restarted the window).
    diag.wait_until(lambda a: _diag_values(a)['frames_published'] == '2', what='2 published frames')
    assert [stamp_to_ns(m.header.stamp) for m in odom.messages] == stream.frame_ns[6:8].tolist()


def test_sim_time_stamps_diagnostics_with_clock(ros, inertial_ckpt) -> None:
    ros.start_vift(model_path=inertial_ckpt, device='cpu', use_sim_time=True, diagnostics_period=0.2)
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')
    clock = ros.node.create_publisher(Clock, '/clock', 10)
    ros.wait_matched(clock)
    sim_ns = T0_NS + 123_000_000
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        clock.publish(Clock(clock=ns_to_stamp(sim_ns)))
        if any(stamp_to_ns(a.header.stamp) == sim_ns for a in diag.messages):
            break
        time.sleep(0.05)
    assert any(stamp_to_ns(a.header.stamp) == sim_ns for a in diag.messages)


# ------------------------------------------------------------------------------------------ the executable
def test_params_file_is_loaded(ros_domain, repo_root, inertial_ckpt, tmp_path) -> None:
    shipped = yaml.safe_load((repo_root / 'config' / 'vift.yaml').read_text())['vift_node']['ros__parameters']
    declared = {name: default for name, default, _ in parameter_table()}
    assert set(shipped) == set(declared)
    for name, value in shipped.items():
        assert type(value) is type(declared[name]), f'{name}: {value!r} in config/vift.yaml vs {declared[name]!r}'
    custom = tmp_path / 'custom.yaml'
    custom.write_text(yaml.safe_dump({'vift_node': {'ros__parameters': {
        **shipped, 'odom_topic': '/vio/odom', 'max_queue': 3, 'imu_qos': 'sensor_data', 'max_imu_wait': 1,
        'pose_covariance_diagonal': [1, 1, 1, 2, 2, 2]}}}))
    log = tmp_path / 'node.log'
    proc = start_process('vift_node', '--ros-args', '--params-file', str(repo_root / 'config' / 'vift.yaml'),
                         '--params-file', str(custom), '-p', f'model_path:={inertial_ckpt}', log=log)
    try:
        text = wait_for_log(log, NODE_READY, proc)  # fully started: a SIGINT now is a clean stop
    finally:
        assert stop_process(proc) == 0
    assert "odom_topic: '/vio/odom'" in text and 'max_queue: 3' in text and "imu_qos: 'sensor_data'" in text
    assert 'max_imu_wait: 1.0' in text and 'pose_covariance_diagonal: [1.0, 1.0, 1.0, 2.0, 2.0, 2.0]' in text
    assert f"model_path: '{inertial_ckpt}'" in text


def test_deprecated_undeclared_and_ignored_parameters_each_get_one_warning(ros_domain, tmp_path) -> None:
    """Old names still work, read as their replacement; a typo or a renamed parameter is named, not silently
    dropped; a parameter the loaded model does not use (the filter: precision, covariance priors, images) is named."""
    log = tmp_path / 'node.log'
    proc = start_process('vift_node', '--ros-args', '-p', 'fallback:=none', '-p', 'inertial_step_samples:=5',
                         '-p', 'imu_samples_per_step:=10', '-p', 'max_imu_wiat:=1.0', '-p', 'precision:=bf16',
                         '-p', 'pose_covariance_diagonal:=[1.0, 1.0, 1.0, 1.0, 1.0, 1.0]',
                         '-p', 'image_topic:=/cam', '-p', 'camera_height:=1.8', log=log)
    try:
        text = wait_for_log(log, NODE_READY, proc)
    finally:
        assert stop_process(proc) == 0
    warnings = [line for line in text.splitlines() if '[WARN]' in line]
    expected = ["parameter fallback is deprecated: use fallback_model_path (fallback:='none' read as "
                "fallback_model_path:='none')",
                "parameter inertial_step_samples is deprecated: use inertial_rate (inertial_step_samples:=5 read as "
                "inertial_rate:=20.0)",
                'parameter imu_samples_per_step:=10 is not a vift_node parameter and is ignored',
                'parameter max_imu_wiat:=1.0 is not a vift_node parameter and is ignored; did you mean max_imu_wait?',
                'parameter precision is set but ignored: the model is a filter, not a network',
                'parameter pose_covariance_diagonal is set but ignored: the model publishes its own covariance',
                'parameter image_topic is set but ignored: the model is inertial-only',
                'parameter camera_height is set but ignored: the model measures no road-plane speed']
    for line in expected:
        assert sum(line in w for w in warnings) == 1, (line, warnings)
    assert "fallback_model_path: 'none'" in text and 'inertial_rate: 20.0' in text
    assert '20 steps per second' in text


def test_the_imu_noise_parameters_replace_the_checkpoints_in_every_filter(ros_domain, tmp_path) -> None:
    """Kalibr's names: the filter of the default model takes them (logged); a VIFT network without a fallback runs
    no filter and names them as ignored; a bad value stops the node with the parameter named."""
    log = tmp_path / 'filter.log'
    proc = start_process('vift_node', '--ros-args', '-p', 'gyroscope_noise_density:=0.01',
                         '-p', 'accelerometer_random_walk:=0.002', log=log)
    try:
        text = wait_for_log(log, NODE_READY, proc)
    finally:
        assert stop_process(proc) == 0
    assert ('IMU noise from the parameters (the checkpoint\'s elsewhere): accelerometer_random_walk 0.002, '
            'gyroscope_noise_density 0.01') in text and 'is set but ignored' not in text
    log = tmp_path / 'vift.log'
    proc = start_process('vift_node', '--ros-args', '-p', 'model_path:=vift-inertial', '-p',
                         'gyroscope_noise_density:=0.01', log=log)
    try:
        text = wait_for_log(log, NODE_READY, proc)
    finally:
        assert stop_process(proc) == 0
    assert 'parameter gyroscope_noise_density is set but ignored: no filter runs' in text
    log = tmp_path / 'bad.log'
    proc = start_process('vift_node', '--ros-args', '-p', 'gyroscope_random_walk:=-1.0', log=log)
    assert proc.wait(60) == 1
    assert "parameter gyroscope_random_walk=-1.0: expected 0 (the checkpoint's value) or a positive number" in \
        log.read_text()


def test_imu_noise_from_the_messages_covariances_reaches_the_filter(ros, kitti_root, capfd) -> None:
    """imu_noise_from_message: a 100 Hz driver filling per-sample variances (acceleration 4e-4, angular velocity
    9e-6 on the diagonal) gives the filter densities sqrt(variance / rate), 2e-3 and 3e-4, after 50 messages; a set
    accelerometer_noise_density wins; messages saying unknown (-1) count for nothing."""
    seq = KittiSequence(kitti_root, '07')
    frame_ns = T0_NS + np.round(seq.times[:9] * 1e5).astype(np.int64) * 10_000
    imu_ns, imu = imu_row_times(frame_ns), seq.imu[:81]
    node = ros.start_vift(model_path='default', imu_noise_from_message=True, accelerometer_noise_density=0.05)
    before = node.engine.config
    odom = ros.subscribe(Odometry, '/odom')
    sensors = Sensors(ros)
    ros.wait_matched(sensors.imu)
    for k, (stamp, row) in enumerate(zip(imu_ns, imu)):
        msg = numpy_to_imu(int(stamp), row[:3], row[3:])
        if k >= 10:  # the first ten say unknown
            msg.linear_acceleration_covariance = [4e-4, 0.0, 0.0, 0.0, 4e-4, 0.0, 0.0, 0.0, 4e-4]
            msg.angular_velocity_covariance = [9e-6, 0.0, 0.0, 0.0, 9e-6, 0.0, 0.0, 0.0, 9e-6]
        else:
            msg.angular_velocity_covariance[0] = -1.0
        sensors.imu.publish(msg)
        if k and k % 10 == 0:
            odom.wait_for(k // 10, what=f'odometry of step {k // 10}')
    log = _wait_for_log(capfd, "IMU noise from the messages' covariances", [])
    assert 'gyroscope_noise_density 0.000' in log and '(set by parameter: accelerometer_noise_density)' in log
    rate = 1e9 / np.median(np.diff(imu_ns[10:60]))
    assert node.engine.config.gyro_noise == pytest.approx(np.sqrt(9e-6 / rate), rel=1e-9)
    assert node.engine.config.accel_noise == 0.05 and before.gyro_noise != node.engine.config.gyro_noise
    assert node.engine.state.config is node.engine.config  # the running filter took it


def test_camera_position_in_imu_reaches_every_filter_and_is_named_where_ignored(ros, visual_ckpt, capfd) -> None:
    node = ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, camera_position_in_imu=[1.5, 0.0, 0.3])
    np.testing.assert_array_equal(node._fallback.camera_offset, [1.5, 0.0, 0.3])  # the filter that bridges
    ros.remove(node)
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, fallback_model_path='none',
                   camera_position_in_imu=[1.5, 0.0, 0.3])
    log = _wait_for_log(capfd, 'camera_position_in_imu is set but ignored', [])
    assert "the fallback report the camera's pose from the IMU's" in log
    assert 'extrinsics from the parameters: camera_extrinsic [' in log and '(TF is not read)' in log


def test_unloadable_model_and_bad_parameter_exit_with_a_clear_error(ros_domain, tmp_path) -> None:
    log = tmp_path / 'missing.log'
    proc = start_process('vift_node', '--ros-args', '-p', 'model_path:=/nonexistent/vift.pt', log=log)
    assert proc.wait(60) == 1
    text = log.read_text()
    assert "cannot load model_path='/nonexistent/vift.pt'" in text and 'model_path:=default' in text
    log = tmp_path / 'device.log'
    proc = start_process('vift_node', '--ros-args', '-p', 'device:=tpu', log=log)
    assert proc.wait(60) == 1
    assert "parameter device='tpu': expected auto | cpu | cuda" in log.read_text()
    log = tmp_path / 'height.log'
    proc = start_process('vift_node', '--ros-args', '-p', 'camera_height:=-1.0', log=log)
    assert proc.wait(60) == 1
    assert "parameter camera_height=-1.0: expected 0 (the checkpoint's) or 0.1-10 m" in log.read_text()
    log = tmp_path / 'window.log'  # the default inertial filter has no window of latents
    proc = start_process('vift_node', '--ros-args', '-p', 'window_size:=5', log=log)
    assert proc.wait(60) == 1
    assert "parameter window_size=5 with model_path='default'" in log.read_text()
    mixed = tmp_path / 'mixed.yaml'  # rcl itself refuses lists mixing integers and floats
    mixed.write_text('vift_node:\n  ros__parameters:\n    pose_covariance_diagonal: [1, 1, 1, 0.5, 0.5, 0.5]\n')
    result = subprocess.run([console_script('vift_node'), '--ros-args', '--params-file', str(mixed)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and 'invalid --ros-args' in result.stderr and 'Traceback' not in result.stderr
    log = tmp_path / 'type.log'
    proc = start_process('vift_node', '--ros-args', '-p', 'max_queue:=2.5', log=log)
    assert proc.wait(60) == 1
    assert 'parameter max_queue=2.5: expected an integer' in log.read_text()
