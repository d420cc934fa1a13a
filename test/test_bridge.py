"""vift_node over real DDS: camera drop-outs bridged by the inertial filter, and the camera_info check.

Real KITTI 06 frames and IMU (data/kitti_gray51); the visual-inertial model is a small random VIFT (64x128 input)
whose checkpoint records the KITTI camera as its training camera.
"""
from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
from ros_harness import kitti_stream
from sensor_msgs.msg import CameraInfo
from test_node import Sensors, _diag_values

from vift_ros.checkpoints import load_checkpoint, save_checkpoint
from vift_ros.data.kitti import read_poses
from vift_ros.engines.offline import run_streaming
from vift_ros.geometry import base_to_camera, chain_poses
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.ros.conversions import ns_to_stamp, odometry_to_matrix, stamp_to_ns
from vift_ros.vision.camera import Camera, camera_mismatch, image_intrinsics, model_camera

KITTI_CAMERA = {'width': 1241, 'height': 376, 'fx': 718.856}
LAST_BEFORE, FIRST_AFTER = 15, 45  # images stop after frame 15 and return at frame 45: a 3 s drop-out


@pytest.fixture(scope='module')
def visual_ckpt(tmp_path_factory):
    torch.manual_seed(2)
    return str(save_checkpoint(tmp_path_factory.mktemp('models') / 'visual.pt',
                               VIFT(VIFTConfig.paper(img_h=64, img_w=128)),
                               {'note': 'random small visual model', 'camera': KITTI_CAMERA}))


@pytest.fixture(scope='module')
def stream(gray51_root):
    return kitti_stream(gray51_root, 51)


def expected_bridges(frame_ns: np.ndarray, lead_ns: int) -> tuple[list[int], int, int]:
    """The scheduler's bridge stamps over the drop-out (the rule of its docstring, with ``lead_ns`` the most the IMU
    led an arriving image), how many come while the IMU is at the frame before the returning one, and the frame that
    resumes (it may be dropped as bridged over)."""
    nominal = round(float(np.median(np.diff(frame_ns[:LAST_BEFORE + 1]))))
    stamps, last = [], int(frame_ns[LAST_BEFORE])
    while last + nominal + round(0.5 * nominal) + lead_ns < frame_ns[FIRST_AFTER]:  # due before the returning image
        last += nominal
        stamps.append(last)
    in_gap = sum(stamp + round(0.5 * nominal) + lead_ns <= frame_ns[FIRST_AFTER - 1] for stamp in stamps)
    resume = FIRST_AFTER if frame_ns[FIRST_AFTER] > last + nominal // 2 else FIRST_AFTER + 1
    return stamps, in_gap, resume


def drop_out(ros, node, stream, while_out=lambda: None) -> tuple[list[Odometry], list[int], int]:
    """Frames 0-15, the IMU alone to frame 44 (``while_out`` called once bridged odometry came), frames 45-50; the
    odometry received, the bridge stamps and the resuming frame. Checks one odometry per frame and bridge step."""
    odom = ros.subscribe(Odometry, '/odom')
    sensors = Sensors(ros)
    ros.wait_matched(sensors.image)
    ros.wait_matched(sensors.imu)
    for k in range(LAST_BEFORE + 1):
        sensors.frame(stream, k)
        if k:
            odom.wait_for(k, what='odometry before the drop-out')
    # Frames 0 and 1 go out back to back: the node may take frame 1's IMU before image 0 (an IMU callback takes
    # every sample queued), and then waits that much longer before it declares the camera out.
    with node._cond:
        lead_ns = node._scheduler.imu_lead_ns
    assert lead_ns <= stream.frame_ns[1] - stream.frame_ns[0]
    bridges, in_gap, resume = expected_bridges(stream.frame_ns, lead_ns)
    assert 26 <= len(bridges) <= 30  # about 3 s of 10 Hz frames
    for k in range(LAST_BEFORE + 1, FIRST_AFTER):  # the camera is out, the IMU goes on
        idx = stream.imu_between(stream.frame_ns[k - 1], stream.frame_ns[k])
        sensors.imu_samples(stream.imu_ns[idx], stream.imu[idx])
    odom.wait_for(LAST_BEFORE + in_gap, what='bridged odometry')
    while_out()
    for k in range(FIRST_AFTER, 51):
        sensors.frame(stream, k)
        odom.wait_for(LAST_BEFORE + len(bridges) + k - FIRST_AFTER + (resume == FIRST_AFTER), what='odometry after')
    msgs = odom.wait_for(LAST_BEFORE + len(bridges) + 51 - resume)
    # One odometry per frame: the real ones, a bridge step per expected frame, the resuming frame on, VIO after it.
    assert [stamp_to_ns(m.header.stamp) for m in msgs] == [*stream.frame_ns[1:LAST_BEFORE + 1].tolist(), *bridges,
                                                           *stream.frame_ns[resume:].tolist()]
    return msgs, bridges, resume


def assert_no_jump(msgs: list[Odometry], gray51_root, stream) -> None:
    """Each step between consecutive odometry messages moves at most the car's top speed (06 ground truth) over its
    time."""
    gt = read_poses(gray51_root / 'poses' / '06.txt')[:51]
    top_speed = np.max(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1) / np.diff(stream.frame_ns) * 1e9)
    poses = np.stack([odometry_to_matrix(m)[1] for m in msgs])
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    seconds = np.diff(np.asarray([stamp_to_ns(m.header.stamp) for m in msgs], dtype=np.float64)) / 1e9
    assert np.all(steps < top_speed * seconds * 1.1 + 0.5), (steps, seconds, top_speed)


def test_camera_drop_out_is_bridged_by_the_inertial_filter_and_vio_resumes(ros, visual_ckpt, stream,
                                                                           gray51_root) -> None:
    node = ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, diagnostics_period=0.2)
    costs = []
    original = node._fallback.push

    def timed(*args, **kwargs):
        started = time.perf_counter()
        result = original(*args, **kwargs)
        costs.append(time.perf_counter() - started)
        return result

    node._fallback.push = timed
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')

    def while_out() -> None:
        status = diag.wait_until(lambda a: a.status[0].message.startswith('inertial fallback'),
                                 what='inertial fallback')
        assert status.status[0].level == DiagnosticStatus.WARN

    msgs, bridges, resume = drop_out(ros, node, stream, while_out)
    bridged = slice(LAST_BEFORE - 1, LAST_BEFORE + len(bridges) + 1)
    assert_no_jump(msgs[bridged], gray51_root, stream)  # over the bridge, and to the resuming frame
    poses = np.stack([odometry_to_matrix(m)[1] for m in msgs])
    for m in msgs[bridged.start + 1:bridged.stop]:  # the filter's own covariance, not the VIFT priors
        cov = np.diag(np.asarray(m.pose.covariance).reshape(6, 6))
        assert np.all(np.isfinite(cov)) and np.all(cov > 0) and np.all(cov < 1e6)
    # VIO resumes in a new window that starts at the bridged pose of the resuming frame.
    first_vio = LAST_BEFORE + len(bridges) + 1
    step = chain_poses(run_streaming(load_checkpoint(visual_ckpt), stream.images[resume:resume + 2],
                                     stream.imu[10 * resume:10 * resume + 11]))[1]
    camera = base_to_camera(poses[first_vio - 1:first_vio + 1])
    np.testing.assert_allclose(camera[1], camera[0] @ step, atol=1e-6)
    final = diag.wait_until(lambda a: _diag_values(a)['frames_published'] == str(len(msgs)), what='final counts')
    values = _diag_values(final)
    assert values['bridged_frames'] == str(len(bridges) + 1) and 'camera drop-out: 1' in values['resets']
    assert values['fallback'] == 'inertial' and final.status[0].message != 'inertial fallback'
    print(f'\nfallback engine: {1e3 * np.mean(costs):.2f} ms mean, {1e3 * np.max(costs):.2f} ms max per frame '
          f'over {len(costs)} frames')


def test_the_fused_vio_bridges_a_drop_out_with_its_own_filter(ros, stream, gray51_root) -> None:
    """vio-ekf-rendered is an inertial filter: no fallback engine is loaded, the filter steps on the IMU alone over
    the drop-out and takes the returning image without a restart (the resuming frame has odometry at once)."""
    node = ros.start_vift(model_path='vio-ekf-rendered', device='cpu', num_threads=1, diagnostics_period=0.2)
    assert node._fallback is None
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')
    msgs, bridges, _ = drop_out(ros, node, stream)
    assert_no_jump(msgs, gray51_root, stream)  # anywhere
    final = diag.wait_until(lambda a: _diag_values(a)['frames_published'] == str(len(msgs)), what='final counts')
    values = _diag_values(final)
    assert values['bridged_frames'] == str(len(bridges) + 1) and 'camera drop-out: 1' in values['resets']
    assert values['fallback'] == "the model's own filter"


def test_camera_info_of_another_camera_is_warned_about_once(ros, visual_ckpt, capfd) -> None:
    ros.start_vift(model_path=visual_ckpt, device='cpu', num_threads=1, diagnostics_period=0.2)
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')
    publisher = ros.node.create_publisher(CameraInfo, '/camera/camera_info', 10)
    ros.wait_matched(publisher)
    for width, height, binning in ((640, 480, 0), (1600, 1200, 2)):  # the second: a 2 x 2 binned sensor
        info = CameraInfo(width=width, height=height, k=[500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0],
                          binning_x=binning, binning_y=binning)
        info.header.stamp, info.header.frame_id = ns_to_stamp(1), 'camera_optical'
        publisher.publish(info)
        shown = width // max(binning, 1)
        status = diag.wait_until(lambda a, w=shown: _diag_values(a).get('camera_info', '').startswith(f'{w}x'),
                                 what=f'camera_info {width}x{height} / {binning} in diagnostics')
    assert _diag_values(status)['camera_info'] == '800x600, fx 250.0 px'  # the images' own camera
    assert _diag_values(status)['model_camera'] == '1241x376, fx 718.9 px'
    warnings = [line for line in capfd.readouterr().err.splitlines() if 'trained on' in line]
    assert len(warnings) == 1 and '640x480' in warnings[0] and 'width, height, fx' in warnings[0]


def test_camera_info_intrinsics_follow_binning_and_region_of_interest() -> None:
    k = [700.0, 1.0, 600.0, 0.0, 690.0, 180.0, 0.0, 0.0, 1.0]
    K, size = image_intrinsics(k, 1240, 376)
    np.testing.assert_array_equal(K, np.reshape(k, (3, 3)))
    assert size == (1240, 376)
    K, size = image_intrinsics(k, 1240, 376, 2, 2)  # pixel centres: x' = (x + 0.5) / 2 - 0.5
    np.testing.assert_allclose(K, [[350.0, 0.5, 299.75], [0.0, 345.0, 89.75], [0.0, 0.0, 1.0]])
    assert size == (620, 188)
    K, size = image_intrinsics(k, 1240, 376, roi=(100, 50, 640, 300))  # a region of interest shifts the centre
    np.testing.assert_allclose(K[:2, 2], [500.0, 130.0])
    assert size == (640, 300)
    for bad in (dict(roi=(700, 0, 640, 300)), dict(binning_x=-1)):
        with pytest.raises(ValueError, match='region of interest|binning'):
            image_intrinsics(k, 1240, 376, **bad)
    with pytest.raises(ValueError, match='9 finite values'):
        image_intrinsics([1.0, 2.0], 1240, 376)


def test_camera_check_needs_a_recorded_training_camera() -> None:
    trained = model_camera({'camera': KITTI_CAMERA})
    assert trained == Camera(1241, 376, 718.856) and model_camera({}) is None and model_camera(None) is None
    assert camera_mismatch(Camera(1226, 370, 707.1), trained) is None  # KITTI 00-02 calibration: within 10 %
    assert camera_mismatch(Camera(640, 480, 500.0), None) is None  # random / official models: unknown, skipped
    assert 'in width, height, fx' in camera_mismatch(Camera(640, 480, 500.0), trained)
