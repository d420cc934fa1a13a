"""The road-plane speed (``vift_ros.vision.road_plane``) on rendered frames, and the gated metric speed it feeds the
inertial filter (``metric_speed`` of ``InertialOdometry.push``)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vift_ros.checkpoints import load_model
from vift_ros.data import KittiSequence
from vift_ros.engines.fused import SpeedNoise, ground_measurement, run_fused
from vift_ros.engines.inertial import InertialOdometry
from vift_ros.geometry import so3_log
from vift_ros.render import render_kitti
from vift_ros.vision.road_plane import GroundConfig, GroundSpeed, GroundStep, _jacobian, _sample, _warp, half_intrinsics
from vift_ros.vision.standstill import grey_half


@pytest.fixture(scope='module')
def road(kitti_root, tmp_path_factory) -> KittiSequence:
    """Frames 1000-1012 of 05 rendered (the car at about 9 m/s on a straight street)."""
    root = tmp_path_factory.mktemp('road') / 'kitti'
    render_kitti(kitti_root, ['05'], root, seed=3, frames=(1000, 1013), progress=False)
    return KittiSequence(root, '05')


def _speeds(seq: KittiSequence, predicted: float, config: GroundConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The road plane's speed of each interval (the true rotation given, the search started at ``predicted``
    times the true speed) and the true speed."""
    ground = GroundSpeed(half_intrinsics(seq.projection[:, :3]), config)
    poses, times = seq.poses, np.asarray(seq.times)
    ground.push(grey_half(seq.load_image(0), 'rgb8'))
    measured, true = [], []
    for k in range(1, seq.num_frames):
        dt = times[k] - times[k - 1]
        rotation = poses[k - 1][:3, :3].T @ poses[k][:3, :3]
        true.append(np.linalg.norm(poses[k][:3, 3] - poses[k - 1][:3, 3]) / dt)
        ground.push(grey_half(seq.load_image(k), 'rgb8'))
        step = ground.step(rotation, dt, predicted * true[-1])
        measured.append(np.nan if step is None else step.speed)
    return np.array(measured), np.array(true)


@pytest.mark.parametrize('predicted', [0.25, 0.6, 1.0, 1.5, 3.0])
def test_the_road_plane_gives_the_metric_speed_whatever_the_prediction(road, predicted) -> None:
    measured, true = _speeds(road, predicted)
    assert true.min() > 5.0 and not np.isnan(measured).any()
    ratio = measured / true
    assert abs(np.median(ratio) - 1.0) < 0.03 and np.abs(ratio - 1.0).max() < 0.1


def test_a_wrong_camera_height_scales_the_speed(road) -> None:
    """The scale comes from the height: the same frames with the camera said to be 10 % higher read 10 % faster."""
    measured, true = _speeds(road, 1.0, GroundConfig(height=1.65 * 1.1))
    assert abs(np.median(measured / true) - 1.1) < 0.035


def test_no_step_without_two_frames_of_one_size_or_below_walking_pace(road) -> None:
    ground = GroundSpeed(half_intrinsics(road.projection[:, :3]))
    grey = grey_half(road.load_image(0), 'rgb8')
    assert ground.step(np.eye(3), 0.1, 10.0) is None
    ground.push(grey)
    ground.push(grey[:-2])
    assert ground.step(np.eye(3), 0.1, 10.0) is None
    ground.push(None)
    ground.push(grey)
    assert ground.step(np.eye(3), 0.1, 10.0) is None
    ground.push(grey)
    assert ground.step(np.eye(3), 0.1, 0.3) is None
    step = ground.step(np.eye(3), 0.1, 5.0)  # the same frame twice: the car stood
    assert step is not None and abs(step.speed) < 0.3
    with pytest.raises(ValueError, match='forward'):
        ground.step(np.eye(3), 0.1, 5.0, forward=np.zeros(3))


@pytest.mark.parametrize('matrix', [np.eye(2), np.diag([0.0, 1.0, 1.0]), np.full((3, 3), np.nan)])
def test_a_bad_camera_matrix_is_refused(matrix) -> None:
    with pytest.raises(ValueError, match='camera matrix'):
        GroundSpeed(matrix)


def test_the_road_plane_skips_frames_its_camera_matrix_is_not_for(road) -> None:
    """camera_info of another size (an unscaled matrix for resized images, say): no road-plane speed, and a note
    that names both sizes; with the right size it runs."""
    engine = load_model('vio-ekf-rendered').engine(0.0)
    height, width = road.load_image(0).shape[:2]
    assert engine.set_camera(road.projection[:, :3], (2 * width, 2 * height))
    run = run_fused(engine, road.load_image, road.imu, road.times)
    assert np.isnan(run['ground_speed']).all()
    note = engine.camera_note
    assert f'images are {width}x{height} px' in note and f'for {2 * width}x{2 * height}' in note
    assert engine.set_camera(road.projection[:, :3], (width, height))
    run = run_fused(engine, road.load_image, road.imu, road.times)
    assert np.count_nonzero(~np.isnan(run['ground_speed'])) >= road.num_frames - 2 and engine.camera_note is None
    with pytest.raises(ValueError, match='image size'):
        engine.set_camera(road.projection[:, :3], (0, height))


def test_the_alignment_derivatives_are_those_of_the_warp() -> None:
    """The analytic Jacobian with a unit gradient along x (y) is d u (d v) by the five parameters: against central
    differences on a tilted plane, a turning camera and a skewed camera matrix."""
    rng = np.random.default_rng(0)
    K = np.array([[350.0, 2.0, 300.0], [0.0, 340.0, 90.0], [0.0, 0.0, 1.0]])
    R = Rotation.from_rotvec([0.01, -0.03, 0.005]).as_matrix()
    rays = np.stack([rng.uniform(-0.8, 0.8, 50), rng.uniform(0.1, 0.4, 50)])
    params = np.array([0.05, -0.02, -1.1, 0.03, -0.02])
    warp = _warp(params, R, K, rays, 1.65)
    ones, zeros = np.ones(50), np.zeros(50)
    for grad, name in (((ones, zeros), 'u'), ((zeros, ones), 'v')):
        J = _jacobian(warp, params, K, rays, 1.65, *grad)
        for i in range(5):
            step = np.eye(5)[i] * 1e-6
            numeric = (getattr(_warp(params + step, R, K, rays, 1.65), name)
                       - getattr(_warp(params - step, R, K, rays, 1.65), name)) / 2e-6
            np.testing.assert_allclose(J[i], numeric, rtol=1e-5, atol=1e-4)


def test_sampling_takes_more_points_than_one_remap_row() -> None:
    image = np.add.outer(np.arange(100.0), 2.0 * np.arange(120.0)).astype(np.float32)  # 2 x + y
    u, v = np.random.default_rng(1).uniform(0, 98, (2, 3, 20000))
    np.testing.assert_allclose(_sample(image, u, v), 2.0 * u + v, atol=1e-3)


def test_the_noise_needs_a_floor_for_the_road_plane() -> None:
    with pytest.raises(ValueError, match='ground_floor'):
        SpeedNoise(ground_scale=1.0)
    step = GroundStep(np.zeros(3), 8.0, 0.05, 1000)
    assert ground_measurement(step, SpeedNoise(ground_scale=2.0, ground_floor=0.5, ground_gate=9.0)) == (8.0, 0.6, 9.0)
    assert ground_measurement(step, SpeedNoise(ground_scale=2.0, ground_floor=0.5))[2] is None


def _drive(metric_speed, frames: int = 56, yaw_rate: float = 0.0) -> tuple[float, list[np.ndarray]]:
    """The default filter on a car at a steady speed on a level road (IMU: gravity and ``yaw_rate`` rad/s, no
    centripetal force), ``metric_speed(k, rotation, filter_speed)`` measuring frame ``k``. Returns the final speed
    and the rotations and forward axes the filter passed."""
    config = dataclasses.replace(load_model('default').config, speed_gate=False)
    engine = InertialOdometry(config)
    imu = np.zeros((11, 6))
    imu[:, 2], imu[:, 5] = 9.81, yaw_rate
    rotations, forwards = [], []
    engine.push(0.0)
    out = None
    for k in range(1, frames):
        def measure(rotation, filter_speed, forward, k=k):
            rotations.append(rotation)
            forwards.append(forward)
            return metric_speed(k, rotation, filter_speed)
        out = engine.push(0.1 * k, imu, metric_speed=measure)
    return out.speed, rotations, forwards


def test_the_filter_takes_the_metric_speed_and_its_gate_rejects_outliers() -> None:
    speed, rotations, _ = _drive(lambda k, rotation, filter_speed: (10.0, 0.2, None))
    assert abs(speed - 10.0) < 0.1 and all(np.allclose(r, np.eye(3), atol=1e-6) for r in rotations)
    # every 5th frame reads 30 m/s (the last one too): without a gate (inf) it drags the speed up; the measurement's
    # own gate and the filter's default chi-square test (None) reject it
    outliers = lambda gate: lambda k, rotation, filter_speed: (30.0 if k % 5 == 0 else 10.0, 0.2, gate)  # noqa: E731
    ungated = _drive(outliers(float('inf')))[0]
    gated = _drive(outliers(9.0))[0]
    default = _drive(outliers(None))[0]
    assert ungated > 13.0 and abs(gated - 10.0) < 0.1 and abs(default - 10.0) < 0.1


def test_the_metric_speed_gets_the_camera_rotation_and_the_direction_of_travel_of_the_interval() -> None:
    """Turning left at 0.1 rad/s: each 0.1 s interval the camera (y down, z ahead) turns 0.01 rad about its -y axis,
    and halfway through it the car points 0.005 rad left of where the camera looked at its start."""
    _, rotations, forwards = _drive(lambda k, rotation, filter_speed: None, frames=20, yaw_rate=0.1)
    for rotation, forward in zip(rotations[2:], forwards[2:]):
        np.testing.assert_allclose(so3_log(rotation), [0.0, -0.01, 0.0], atol=2e-4)
        np.testing.assert_allclose(forward, [-np.sin(0.005), 0.0, np.cos(0.005)], atol=2e-4)


def test_the_road_plane_reads_a_reversing_car_as_a_negative_speed(road) -> None:
    """The frames played backwards (the car reversing along the same street): the same speeds, negative, from a
    search started on the filter's negative prediction (within 8 %: it reads about 6 % fast backwards, 1 % forwards)."""
    ground = GroundSpeed(half_intrinsics(road.projection[:, :3]))
    poses, times = road.poses, np.asarray(road.times)
    last = road.num_frames - 1
    ground.push(grey_half(road.load_image(last), 'rgb8'))
    ratios = []
    for k in range(last - 1, -1, -1):
        dt = times[k + 1] - times[k]
        rotation = poses[k + 1][:3, :3].T @ poses[k][:3, :3]
        true = np.linalg.norm(poses[k + 1][:3, 3] - poses[k][:3, 3]) / dt
        ground.push(grey_half(road.load_image(k), 'rgb8'))
        step = ground.step(rotation, dt, -0.8 * true)
        ratios.append(step.speed / -true)
        assert step.translation[2] < 0  # the new camera behind the previous one
    assert abs(np.median(ratios) - 1.0) < 0.08 and np.abs(np.array(ratios) - 1.0).max() < 0.12


def test_a_road_whose_image_does_not_change_with_the_speed_measures_nothing(road) -> None:
    """Contrast: high on the rendered street; about 0 on a textureless road (one grey level) and on lane lines along
    the direction of travel only (columns of a fixed pattern), where any speed fits; the filter then gets no
    measurement."""
    K = half_intrinsics(road.projection[:, :3])
    ground = GroundSpeed(K)
    for k in range(3):
        ground.push(grey_half(road.load_image(k), 'rgb8'))
        if k:
            step = ground.step(np.eye(3), 0.1, 9.0)
            assert step.contrast > 0.3
    noise = SpeedNoise(ground_scale=1.0, ground_floor=0.4, ground_contrast=0.025)
    height, width = grey_half(road.load_image(0), 'rgb8').shape
    lines = np.zeros((height, width), np.uint8)
    ys, xs = np.mgrid[0:height, 0:width]
    vanishing = K[0, 2] + (xs - K[0, 2]) / np.maximum(ys - K[1, 2], 1.0) * 40.0  # lines through the vanishing point
    lines[(np.floor(vanishing / 12.0) % 2 == 0) & (ys > K[1, 2])] = 200
    for image in (np.full((height, width), 128, np.uint8), lines):
        ground = GroundSpeed(K)
        ground.push(image)
        ground.push(image.copy())
        step = ground.step(np.eye(3), 0.1, 9.0)
        assert step is not None and not step.contrast > 0.02
        assert ground_measurement(dataclasses.replace(step, contrast=min(step.contrast, 0.0)), noise) is None
    step = GroundStep(np.zeros(3), 8.0, 0.05, 1000, contrast=0.5)
    assert ground_measurement(step, noise) == pytest.approx((8.0, 0.4 + 0.05 + 0.025 * 8.0 / 0.5, None))
    assert ground_measurement(dataclasses.replace(step, contrast=float('nan')), noise) is None
