"""The inertial baselines: exact on synthetic motion, the expected order of magnitude on real KITTI."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vift_ros.data import KittiSequence
from vift_ros.data.kitti import imu_row_times
from vift_ros.eval.baselines import R_CAM_IMU, gyro_frame_rotations, gyro_oracle_speed, known_gravity, strapdown
from vift_ros.eval.metrics import evaluate
from vift_ros.geometry import T_BASE_CAMERA_KITTI, chain_poses


def test_camera_axes_mapping():
    # cam x = -imu y, cam y = -imu z, cam z = imu x
    np.testing.assert_array_equal(R_CAM_IMU @ [0, 1, 0], [-1, 0, 0])
    np.testing.assert_array_equal(R_CAM_IMU @ [0, 0, 1], [0, -1, 0])
    np.testing.assert_array_equal(R_CAM_IMU @ [1, 0, 0], [0, 0, 1])
    np.testing.assert_array_equal(R_CAM_IMU, T_BASE_CAMERA_KITTI[:3, :3].T)  # the IMU axes are the base axes


def test_imu_row_times_spread_the_rows_over_each_interval():
    np.testing.assert_allclose(imu_row_times(np.array([0.0, 0.1, 0.3])),
                               np.concatenate([np.arange(10) * 0.01, 0.1 + np.arange(10) * 0.02, [0.3]]), atol=1e-15)
    stamps = imu_row_times(np.array([10**18, 10**18 + 103_000_007], dtype=np.int64))  # ns: exact integers
    assert stamps.dtype == np.int64 and stamps[3] == 10**18 + 103_000_007 * 3 // 10
    assert stamps[-1] == 10**18 + 103_000_007
    assert np.all(np.diff(stamps) > 0)


def test_constant_yaw_rate_gives_exact_camera_rotation():
    n, rate, dt = 6, 0.3, 0.1  # rad/s about the vehicle's up axis = about camera -y
    times = np.arange(n) * dt
    imu = np.zeros((10 * (n - 1) + 1, 6))
    imu[:, 5] = rate
    rotations = gyro_frame_rotations(imu, times)
    expected = Rotation.from_rotvec([0, -rate * dt, 0]).as_matrix()
    np.testing.assert_allclose(rotations, np.broadcast_to(expected, rotations.shape), atol=1e-12)


def test_strapdown_is_exact_on_a_constant_velocity_straight_line():
    n, dt, speed = 21, 0.1, 5.0
    times = np.arange(n) * dt
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = speed * times            # forward along camera z
    imu = np.zeros((10 * (n - 1) + 1, 6))
    imu[:, 2] = 9.81                          # at rest in the vehicle frame the specific force is +g up
    gravity = np.array([0.0, 9.81, 0.0])      # camera y points down
    rel = strapdown(imu, times, poses, gravity=gravity)
    np.testing.assert_allclose(chain_poses(rel, start=poses[0]), poses, atol=1e-9)
    np.testing.assert_allclose(known_gravity(imu, times, poses), gravity, atol=1e-9)


def test_bad_shapes_are_reported():
    with pytest.raises(ValueError, match=r'imu must have shape \(21, 6\)'):
        gyro_oracle_speed(np.zeros((20, 6)), np.arange(3.0), np.tile(np.eye(4), (3, 1, 1)))
    with pytest.raises(ValueError, match='poses must have shape'):
        strapdown(np.zeros((21, 6)), np.arange(3.0), np.tile(np.eye(4), (2, 1, 1)))


@pytest.mark.parametrize('name', ['07', '10'])
def test_real_kitti_order_of_magnitude(kitti_root, name):
    seq = KittiSequence(kitti_root, name, camera=None)
    oracle = evaluate(seq.poses, chain_poses(gyro_oracle_speed(seq.imu, seq.times, seq.poses), start=seq.poses[0]))
    assert oracle['r_rel'] < 1.0          # the gyro alone: about 0.6 (07) and 0.4 (10) deg/100 m
    assert oracle['t_rel'] < 4.0          # with the true speed only heading errors remain
    inertial = evaluate(seq.poses, chain_poses(strapdown(seq.imu, seq.times, seq.poses), start=seq.poses[0]))
    assert inertial['r_rel'] == pytest.approx(oracle['r_rel'], rel=1e-3)  # same attitude integration
    assert inertial['t_rel'] > 20.0       # double integration of raw accelerations drifts away
