"""OdometryPipeline and in_base_frame: the node's per-frame policy without DDS, on the real frames and IMU of KITTI 06.

A lite VIFT with random weights answers the frames; the packaged inertial filter runs beside it and bridges a camera
drop-out. The scheduler's clock is never consulted: every step is handed out on IMU progress.
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

from vift_ros.checkpoints import load_model
from vift_ros.data import KittiSequence
from vift_ros.data.kitti import KITTI_MAT_IMU_TIME_OFFSET_S, imu_row_times
from vift_ros.eval.metrics import evaluate
from vift_ros.geometry import (
    EXTRINSIC_BASE_CAMERA_KITTI,
    extrinsic_to_matrix,
    pose6_to_matrix,
    pose_covariance_to_base,
    twist_covariance_to_base,
)
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.pipeline.odometry import (
    RESTART_VARIANCE,
    CovariancePriors,
    FrameOdometry,
    OdometryPipeline,
    PoseRequest,
    in_base_frame,
)
from vift_ros.pipeline.scheduler import FrameScheduler, SchedulerConfig, Step
from vift_ros.pipeline.setup import make_engine

NS = 1_000_000_000
T0_NS = 1_317_384_000 * NS
IMAGES = 5  # frames 0-4 with images, then the IMU alone to frame 10: a camera drop-out
T_BC = extrinsic_to_matrix(EXTRINSIC_BASE_CAMERA_KITTI)
PRIORS = CovariancePriors(np.array([1e-3] * 3 + [1e-5] * 3), np.array([4e-2] * 3 + [1e-3] * 3), 100.0)


@pytest.fixture(scope='module')
def kitti06(gray51_root):
    seq = KittiSequence(gray51_root, '06', camera='image_0', frames=(0, 11))
    stamps = T0_NS + np.round(np.asarray(seq.times) * NS).astype(np.int64)
    return seq, stamps, imu_row_times(stamps)


@pytest.fixture(scope='module')
def lite_model() -> VIFT:
    return VIFT(VIFTConfig.lite()).eval()


def run_pipeline(kitti06, torch_model: VIFT) -> tuple[list[Step], list[FrameOdometry | None], OdometryPipeline]:
    """Frames 0-4 with images, the IMU of frames 0-10; every step through one pipeline, in the node's order."""
    scheduler = FrameScheduler(SchedulerConfig(max_queue=100, bridge=True))
    pipeline = OdometryPipeline(make_engine(torch_model), scheduler, threading.Condition(),
                                make_engine(load_model('default')))
    steps, outputs = drive(kitti06, scheduler, pipeline, range(IMAGES))
    return steps, outputs, pipeline


def drive(kitti06, scheduler: FrameScheduler, pipeline: OdometryPipeline,
          with_image) -> tuple[list[Step], list[FrameOdometry | None]]:
    """The IMU of frames 0-10 and the images of the frames in ``with_image``; every step through ``pipeline``."""
    seq, stamps, imu_stamps = kitti06
    steps, outputs = [], []
    rows = iter(zip(imu_stamps, seq.imu))

    def feed_imu(until_ns: int) -> None:
        for stamp, row in rows:
            scheduler.add_imu(int(stamp), row[:3], row[3:])
            if stamp >= until_ns:
                return

    for k, stamp in enumerate(stamps):
        feed_imu(stamp + NS // 20)  # the IMU runs half an interval ahead of the camera, as on a real rig
        if k in with_image:
            scheduler.add_image(int(stamp), seq.load_image(k), 'mono8')
        while isinstance(step := scheduler.next(), Step):
            steps.append(step)
            outputs.append(pipeline.infer(step))
            pipeline.finish(step)
    return steps, outputs


def test_model_steps_are_chained_and_a_drop_out_is_bridged_by_the_fallback(kitti06, lite_model) -> None:
    seq, _, _ = kitti06
    steps, outputs, _ = run_pipeline(kitti06, lite_model)
    bridged = [s.bridged for s in steps]
    assert bridged[:IMAGES] == [False] * IMAGES and any(bridged[IMAGES:]) and all(bridged[IMAGES:])
    assert outputs[0] is None  # the first frame only starts the window
    assert [o.stamp_ns for o in outputs[1:]] == [s.frame.stamp_ns for s in steps[1:]]
    assert [o.bridged for o in outputs[1:]] == bridged[1:]

    # The model's part: its own engine, fed the same frames, gives the same poses (the window starts at identity).
    engine = make_engine(lite_model)
    for k, (step, out) in enumerate(zip(steps[:IMAGES], outputs[:IMAGES])):
        result = engine.push(step.frame.stamp_ns / NS, imu=step.imu, image=seq.load_image(k), encoding='mono8')
        if out is not None:
            np.testing.assert_allclose(out.camera_pose, result.pose, atol=1e-9)
            assert out.frames == k and out.result.pose_cov is None

    # The bridge: the filter was stepped once per step on the scheduler's rows, and its motion is chained on.
    fallback = make_engine(load_model('default'))
    last = outputs[IMAGES - 1].camera_pose
    for step, out in zip(steps, outputs):
        if step.fallback_imu is None:
            fallback.reset()
        result = fallback.push(step.frame.stamp_ns / NS, imu=step.fallback_imu)
        if step.bridged:
            last = last @ pose6_to_matrix(np.asarray(result.rel_pose, dtype=np.float64))
            np.testing.assert_allclose(out.camera_pose, last, atol=1e-9)
            np.testing.assert_allclose(out.result.rel_cov, result.rel_cov)
    assert np.linalg.norm(last[:3, 3] - outputs[IMAGES - 1].camera_pose[:3, 3]) > 1.0  # the car kept moving


def test_an_engine_that_bridges_itself_carries_its_filter_over_a_drop_out(kitti06) -> None:
    """The fused VIO (an inertial filter) needs no fallback: it takes the bridge steps without images and the first
    image after them without a restart, so the trajectory is its own unbroken pose."""
    model = load_model('vio-ekf-rendered')
    scheduler = FrameScheduler(SchedulerConfig(max_queue=100, bridge=True))
    pipeline = OdometryPipeline(model.engine(0.0), scheduler, threading.Condition())
    steps, outputs = drive(kitti06, scheduler, pipeline, [*range(IMAGES), *range(IMAGES + 3, 11)])
    resumed = [k for k, s in enumerate(steps) if s.imu is None and s.fallback_imu is not None and not s.bridged]
    assert len(resumed) == 1 and any(s.bridged for s in steps[:resumed[0]]) and len(steps) - resumed[0] >= 2
    reference = model.engine(0.0)  # fed as the pipeline feeds it, never reset
    for k, (step, out) in enumerate(zip(steps, outputs)):
        stamp = step.frame.stamp_ns / NS
        result = (reference.bridge(stamp, step.fallback_imu) if step.bridged else
                  reference.push(stamp, imu=step.fallback_imu, image=step.frame.pixels, encoding='mono8'))
        if k == 0:
            assert out is None and result is None
            continue
        np.testing.assert_allclose(out.camera_pose, result.pose, atol=1e-9)
        assert out.bridged == (step.bridged or k in resumed) and out.result.pose_cov is not None
        assert not out.restarted  # the filter carried on: its own covariance, no restart variance
    assert np.linalg.norm(outputs[-1].camera_pose[:3, 3] - outputs[IMAGES - 1].camera_pose[:3, 3]) > 1.0


def test_in_base_frame_restart_engine_and_prior_covariances(kitti06, lite_model) -> None:
    _, outputs, _ = run_pipeline(kitti06, lite_model)
    model_out, bridge_out = outputs[2], outputs[IMAGES + 1]
    base_pose, twist, pose_cov, twist_cov = in_base_frame(model_out, T_BC, PRIORS)
    np.testing.assert_allclose(base_pose, T_BC @ model_out.camera_pose @ np.linalg.inv(T_BC), atol=1e-12)
    np.testing.assert_allclose(pose_cov, np.diag(PRIORS.pose_diagonal * model_out.frames * PRIORS.warmup_scale))
    np.testing.assert_allclose(twist_cov, np.diag(PRIORS.twist_diagonal * PRIORS.warmup_scale))  # warming up
    assert model_out.result.warming_up and twist.shape == (6,)

    base_pose, _, pose_cov, twist_cov = in_base_frame(bridge_out, T_BC, PRIORS)  # the filter's own uncertainty
    np.testing.assert_allclose(pose_cov, pose_covariance_to_base(bridge_out.result.pose_cov, T_BC, base_pose,
                                                                 bridge_out.r_origin))
    np.testing.assert_allclose(twist_cov, twist_covariance_to_base(bridge_out.result.rel_cov, T_BC, bridge_out.dt_s))

    restarted = FrameOdometry(**{**vars(bridge_out), 'restarted': True})
    _, _, pose_cov, twist_cov = in_base_frame(restarted, T_BC, PRIORS)
    np.testing.assert_array_equal(pose_cov, np.eye(6) * RESTART_VARIANCE)
    np.testing.assert_array_equal(twist_cov, np.eye(6) * RESTART_VARIANCE)


def test_twist_of_a_known_motion_is_in_base_axes() -> None:
    """1 m along the camera's optical axis (z) in 0.1 s is 10 m/s forward (base x) with the KITTI extrinsic."""

    class Result:
        rel_pose, pose_cov, rel_cov, warming_up = np.array([0, 0, 0, 0, 0, 1.0]), None, None, False

    out = FrameOdometry(0, pose6_to_matrix(Result.rel_pose), Result(), np.eye(3), 0.1, 3, False, False)
    base_pose, twist, _, _ = in_base_frame(out, T_BC, PRIORS)
    np.testing.assert_allclose(twist, [10.0, 0, 0, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(base_pose[:3, 3], [1.0, 0, 0], atol=1e-9)


def _run_with_requests(kitti06, engine, requests: dict[int, PoseRequest], initial: PoseRequest | None = None,
                       images: bool = False) -> list[FrameOdometry]:
    """Every step of frames 0-10 through a pipeline; ``requests[k]`` is made before step k."""
    seq, stamps, imu_stamps = kitti06
    config = SchedulerConfig(max_queue=100) if images else SchedulerConfig(max_queue=100, inertial_step_ns=NS // 10)
    scheduler = FrameScheduler(config)
    pipeline = OdometryPipeline(engine, scheduler, threading.Condition(), t_base_camera=T_BC, initial_pose=initial)
    outputs, rows = [], iter(zip(imu_stamps, seq.imu))
    for k, stamp in enumerate(stamps):
        for imu_stamp, row in rows:
            scheduler.add_imu(int(imu_stamp), row[:3], row[3:])
            if imu_stamp >= stamp:
                break
        if images:
            scheduler.add_image(int(stamp), seq.load_image(k), 'mono8')
        while isinstance(step := scheduler.next(), Step):
            if len(outputs) in requests:
                pipeline.request_pose(requests[len(outputs)])
            outputs.append(pipeline.infer(step))
            pipeline.finish(step)
    return outputs


def _base(out: FrameOdometry) -> np.ndarray:
    return T_BC @ out.camera_pose @ np.linalg.inv(T_BC)


def test_a_pose_request_moves_the_trajectory_levelled_on_the_filters_gravity(kitti06) -> None:
    """initial_pose places the first frame, ~/set_pose a later one: at the requested position and yaw, with roll and
    pitch from the filter's gravity (its up is odom's z), the motion between frames unchanged."""
    plain = _run_with_requests(kitti06, make_engine(load_model('default')), {})
    initial = PoseRequest(np.array([10.0, -5.0, 2.0]), np.radians(30.0), 'initial_pose')
    asked = PoseRequest(np.array([1.0, 2.0, 3.0]), np.radians(-100.0), '~/set_pose', (np.radians(10.0), 0.0))
    moved = _run_with_requests(kitti06, make_engine(load_model('default')), {6: asked}, initial)
    assert plain[0] is None and moved[0] is None and len(moved) == len(plain) == 11
    assert moved[1].anchored is not None and not moved[1].anchored[1] and 'initial_pose' in moved[1].anchored[0]
    line, disagrees = moved[6].anchored
    assert disagrees and 'roll 10.00' in line and all(o.anchored is None for o in moved[2:6] + moved[7:])
    # the first frame (identity before) is where initial_pose says; the frames before the request follow it
    first = moved[1].camera_pose @ np.linalg.inv(plain[1].camera_pose)
    first_base = T_BC @ first @ np.linalg.inv(T_BC)
    np.testing.assert_allclose(first_base[:3, 3], initial.position, atol=1e-9)
    for k in range(1, 11):
        up_odom = T_BC[:3, :3] @ moved[k].up
        np.testing.assert_allclose(up_odom, [0.0, 0.0, 1.0], atol=1e-9)  # odom is level on the filter's gravity
        if k not in (1, 6):
            np.testing.assert_allclose(np.linalg.inv(moved[k - 1].camera_pose) @ moved[k].camera_pose,
                                       np.linalg.inv(plain[k - 1].camera_pose) @ plain[k].camera_pose, atol=1e-9)
        np.testing.assert_allclose(moved[k].result.pose_cov, plain[k].result.pose_cov)
    heading = _base(moved[1])[:3, 0]
    assert np.degrees(np.arctan2(heading[1], heading[0])) == pytest.approx(30.0, abs=3.0)  # roughly straight ahead
    at_request = _base(moved[6])
    np.testing.assert_allclose(at_request[:3, 3], asked.position, atol=1e-9)
    assert np.arctan2(at_request[1, 0], at_request[0, 0]) == pytest.approx(asked.yaw, abs=1e-9)
    assert np.linalg.norm(_base(moved[10])[:3, 3] - asked.position) == pytest.approx(  # the way on from there
        np.linalg.norm(_base(plain[10])[:3, 3] - _base(plain[6])[:3, 3]), abs=1e-9)
    assert np.linalg.norm(asked.position - _base(plain[6])[:3, 3]) > 1.0  # it did move the car


def test_a_pose_request_to_a_network_keeps_the_estimated_roll_and_pitch(kitti06, lite_model) -> None:
    plain = _run_with_requests(kitti06, make_engine(lite_model), {}, images=True)
    asked = PoseRequest(np.array([4.0, 0.0, 0.0]), np.radians(45.0), '~/set_pose', (0.0, 0.0))
    moved = _run_with_requests(kitti06, make_engine(lite_model), {3: asked}, images=True)
    assert moved[3].up is None and 'the estimate in odom' in moved[3].anchored[0]
    before, after = _base(plain[3]), _base(moved[3])
    np.testing.assert_allclose(after[:3, 3], asked.position, atol=1e-9)
    np.testing.assert_allclose(after[2, :3], before[2, :3], atol=1e-9)  # odom's up in the base axes: unchanged
    assert np.arctan2(after[1, 0], after[0, 0]) == pytest.approx(asked.yaw, abs=1e-9)
    for k in range(4, len(plain)):
        np.testing.assert_allclose(np.linalg.inv(moved[k - 1].camera_pose) @ moved[k].camera_pose,
                                   np.linalg.inv(plain[k - 1].camera_pose) @ plain[k].camera_pose, atol=1e-9)


def _odometry_at_rate(seq: KittiSequence, per_row: int, own_rate: bool = True) -> tuple[np.ndarray, set[int]]:
    """The default filter through the scheduler and pipeline on ``seq``'s real IMU, upsampled ``per_row`` times
    (real rows and linear interpolation between them), with each frame's image after its IMU: the camera poses and
    the row counts the engine was given."""
    stamps = T0_NS + np.round(np.asarray(seq.times) * 1e5).astype(np.int64) * 10_000
    real = imu_row_times(stamps)
    imu_ns = np.append((real[:-1, None] + (np.diff(real)[:, None] * np.arange(per_row)) // per_row).ravel(), real[-1])
    x, query = (real - real[0]).astype(np.float64), (imu_ns - real[0]).astype(np.float64)
    rows = np.stack([np.interp(query, x, np.asarray(seq.imu)[:len(real), c]) for c in range(6)], axis=1)
    scheduler = FrameScheduler(SchedulerConfig(max_queue=10 ** 6, imu_own_rate=own_rate))
    pipeline = OdometryPipeline(make_engine(load_model('default'), imu_time_offset=KITTI_MAT_IMU_TIME_OFFSET_S),
                                scheduler, threading.Condition())
    poses, lengths, i, pixels = [np.eye(4)], set(), 0, np.zeros((2, 2), np.uint8)
    for stamp in stamps:
        while i < len(imu_ns) and imu_ns[i] <= stamp:
            scheduler.add_imu(int(imu_ns[i]), rows[i, :3], rows[i, 3:])
            i += 1
        scheduler.add_image(int(stamp), pixels, 'mono8')
        while isinstance(step := scheduler.next(), Step):
            lengths |= {len(step.imu)} if step.imu is not None else set()
            out = pipeline.infer(step)
            pipeline.finish(step)
            poses.append(out.camera_pose) if out is not None else None
    assert scheduler.counts.resets == {} and len(poses) == len(stamps)
    return np.stack(poses), lengths


def test_the_filter_integrates_every_sample_of_a_200_and_400_hz_imu(kitti_root) -> None:
    """KITTI 10 (1201 frames, real IMU): at 200 and 400 Hz the filter gets one row per IMU sample period (21, 41 a
    frame interval) and its t_rel / r_rel stay within 0.1 % / 0.05 deg/100 m of the 100 Hz figures, which equal
    the offline engine's."""
    seq = KittiSequence(kitti_root, '10')
    gt = np.asarray(seq.poses)
    base, lengths = _odometry_at_rate(seq, 1)
    assert lengths == {11}
    reference = evaluate(gt, base)
    engine = make_engine(load_model('default'), imu_time_offset=KITTI_MAT_IMU_TIME_OFFSET_S)
    stamps_s = (T0_NS + np.round(np.asarray(seq.times) * 1e5).astype(np.int64) * 10_000) / NS
    engine.push(stamps_s[0])
    for k in range(1, len(stamps_s), 100):  # the offline engine on the 100 Hz rows: the same poses
        for j in range(k, min(k + 100, len(stamps_s))):
            pose = engine.push(stamps_s[j], imu=np.asarray(seq.imu)[10 * (j - 1):10 * j + 1]).pose
        np.testing.assert_allclose(base[j], pose, atol=1e-4)  # metres after hundreds of metres
    for per_row, rows in ((2, 21), (4, 41)):
        poses, lengths = _odometry_at_rate(seq, per_row)
        assert lengths == {rows}
        metrics = evaluate(gt, poses)
        assert abs(metrics['t_rel'] - reference['t_rel']) <= 0.1
        assert abs(metrics['r_rel'] - reference['r_rel']) <= 0.05
