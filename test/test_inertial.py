"""Fast tests of the inertial EKF engine (vift_ros.engines.inertial, vift_ros.filter): synthetic drives with known
motion, levelling, zero-velocity updates, covariance sanity, and a short real KITTI stretch without ground truth."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from analysis.alignment import gyro_gt_shift_profile
from vift_ros.engines.inertial import R_CAM_IMU, InertialOdometry, run_inertial
from vift_ros.filter.config import EKFConfig
from vift_ros.filter.cues import Cues
from vift_ros.filter.state import FilterState
from vift_ros.geometry import chain_poses, orthonormalise, so3_exp

G = 9.81
KITTI = Path(__file__).resolve().parents[1] / 'data' / 'kitti'


def synthetic_drive(seconds=30.0, frame_dt=0.1, still=1.0, accel=1.0, accel_s=8.0, turn_start=14.0,
                    yaw_rate=0.15, turn_s=8.0):
    """Flat drive: still, accelerate along x, cruise, turn at constant rate, cruise. Returns imu rows
    (10(N-1)+1, 6), frame times (N,), true positions (N, 3) and headings (N,) (world z up, start at origin)."""
    n = int(round(seconds / frame_dt)) + 1
    times = np.arange(n) * frame_dt
    fine = np.arange(10 * (n - 1) + 1) * frame_dt / 10

    def speed_rate(t):
        moving = (t > still) & (t < still + accel_s)
        v = np.clip(t - still, 0, accel_s) * accel
        return v, np.where(moving, accel, 0.0)

    def yaw_rate_at(t):
        return np.where((t >= turn_start) & (t < turn_start + turn_s), yaw_rate, 0.0)

    v, dv = speed_rate(fine)
    w = yaw_rate_at(fine)
    imu = np.zeros((len(fine), 6))
    imu[:, 0] = dv
    imu[:, 1] = v * w  # centripetal
    imu[:, 2] = G
    imu[:, 5] = w
    # ground truth by fine integration (exact for piecewise-constant inputs at this resolution)
    sub = 200
    tt = np.linspace(0, fine[-1], (len(fine) - 1) * sub + 1)
    vv, _ = speed_rate(tt)
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (yaw_rate_at(tt[1:]) + yaw_rate_at(tt[:-1])) * np.diff(tt))])
    vel = np.stack([vv * np.cos(psi), vv * np.sin(psi)], 1)
    pos = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * np.diff(tt)[:, None], axis=0)])
    pick = np.arange(0, len(tt), 10 * sub)
    return imu, times, np.column_stack([pos[pick], np.zeros(len(pick))]), psi[pick]


def test_orthonormalise_is_the_polar_factor_on_both_paths():
    rng = np.random.default_rng(0)
    rot = so3_exp(rng.normal(size=3)) @ so3_exp(rng.normal(size=3))
    for noise in (1e-9, 1e-2):  # the Newton step (nearly orthonormal) and the SVD
        bent = rot + noise * rng.normal(size=(3, 3))
        u, _, vt = np.linalg.svd(bent)
        fixed = orthonormalise(bent)
        np.testing.assert_allclose(fixed, u @ vt, atol=1e-12)
        np.testing.assert_allclose(fixed.T @ fixed, np.eye(3), atol=1e-14)
        assert np.linalg.det(fixed) == pytest.approx(1.0)


def test_levelling_from_gravity():
    roll, pitch = np.radians(3.0), np.radians(-2.0)
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    rot = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    f = rot.T @ np.array([0.0, 0.0, G])
    level = FilterState.level(np.tile(f, (11, 1)))
    np.testing.assert_allclose(level @ f, [0, 0, G], atol=1e-9)
    np.testing.assert_allclose(level, rot, atol=1e-9)


@pytest.mark.parametrize('offset', [0.0])
def test_synthetic_drive_trajectory(offset):
    imu, times, pos, psi = synthetic_drive()
    out = run_inertial(imu, times, EKFConfig(imu_time_offset=offset))
    est = out['poses']
    # camera axes of the first frame: cam = R_CAM_IMU @ imu, the first IMU frame is the world frame (level, yaw 0)
    true_cam = pos @ R_CAM_IMU.T
    distance = np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1))
    err = np.linalg.norm(est[:, :3, 3] - true_cam, axis=1)
    assert distance > 150
    assert err[-1] < 0.005 * distance, (err[-1], distance)
    # heading: camera yaw is a rotation about -cam y
    yaw_est = np.arctan2(est[-1, 0, 2], est[-1, 2, 2])  # cam z axis in cam0 x/z
    assert abs(-yaw_est - psi[-1]) < np.radians(0.2)
    # chaining the relative poses gives the same absolute poses
    np.testing.assert_allclose(chain_poses(out['rel'])[:, :3, 3], est[:, :3, 3], atol=1e-6)
    assert np.all(np.abs(out['speed'][-20:] - 8.0) < 0.05)


class _AlwaysStopped:
    def predict(self, rows, dt):
        return Cues(p_stop=1.0)


def test_zero_velocity_update_stops_drift():
    rng = np.random.default_rng(0)
    n = 301
    imu = np.zeros((10 * (n - 1) + 1, 6))
    imu[:, 2] = G
    imu[:, :3] += rng.normal(0, 0.05, (len(imu), 3)) + [0.03, -0.02, 0.0]  # noise + accelerometer bias
    imu[:, 3:] += rng.normal(0, 1e-3, (len(imu), 3)) + [0, 0, 2e-3]  # gyro noise + bias
    times = np.arange(n) * 0.1
    free = run_inertial(imu, times, EKFConfig())
    stopped = run_inertial(imu, times, EKFConfig(), cues=_AlwaysStopped())
    drift_free = np.linalg.norm(free['poses'][-1, :3, 3])
    drift_zupt = np.linalg.norm(stopped['poses'][-1, :3, 3])
    assert stopped['stopped'].all()
    assert drift_zupt < 0.02
    assert drift_free > 10 * drift_zupt
    # the gyro bias is learnt while standing: the heading stays put
    yaw = np.degrees(np.arctan2(stopped['poses'][-1, 0, 2], stopped['poses'][-1, 2, 2]))
    assert abs(yaw) < 0.1


def test_covariances_symmetric_positive_definite():
    imu, times, _, _ = synthetic_drive(seconds=20.0)
    out = run_inertial(imu, times, EKFConfig())
    for cov in (out['rel_cov'], out['pos_cov']):
        np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), atol=1e-12)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
    # position uncertainty grows while driving
    assert np.trace(out['pos_cov'][-1]) > np.trace(out['pos_cov'][10])


def test_push_api_and_errors():
    engine = InertialOdometry()
    assert engine.push(0.0) is None
    rows = np.zeros((11, 6))
    rows[:, 2] = G
    step = engine.push(0.1, rows)
    assert step.rel_pose.shape == (6,) and step.pose.shape == (4, 4)
    assert step.rel_cov.shape == (6, 6) and step.position_cov.shape == (3, 3)
    with pytest.raises(ValueError):
        engine.push(0.1, rows)  # stamp not increasing
    for bad in (rows[:1], rows[:, :5], np.zeros((202, 6)), np.full((11, 6), np.nan)):  # any 2-201 rows of 6
        with pytest.raises(ValueError, match='imu'):
            engine.push(0.2, bad)
    with pytest.raises(ValueError):
        engine.push(0.2)
    assert engine.push(0.2, np.repeat(rows, 4, axis=0)[:41]).rel_pose.shape == (6,)  # a 400 Hz interval


def test_a_camera_offset_reports_the_cameras_pose_from_the_imus():
    """A car turning on the spot at 1 rad/s for 1.5 s: the filter's state is the same with and without
    set_camera_offset, and the pose it reports moves by (R - I) r for a camera r = 1 m ahead of the IMU."""
    rows = np.zeros((11, 6))
    rows[:, 2], rows[:, 5] = G, 1.0
    plain, moved = InertialOdometry(), InertialOdometry()
    assert moved.set_camera_offset([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match='camera offset'):
        moved.set_camera_offset([1.0, np.nan, 0.0])
    for k in range(16):
        a, b = plain.push(0.1 * k, None if k == 0 else rows), moved.push(0.1 * k, None if k == 0 else rows)
    np.testing.assert_allclose(b.pose[:3, :3], a.pose[:3, :3], atol=1e-12)
    offset_in_camera = R_CAM_IMU @ np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(b.pose[:3, 3] - a.pose[:3, 3], a.pose[:3, :3] @ offset_in_camera - offset_in_camera,
                               atol=1e-12)
    assert np.linalg.norm(b.pose[:3, 3] - a.pose[:3, 3]) > 1.0  # turned by about 1.5 rad: a metre and more


@pytest.mark.skipif(not (KITTI / 'imus' / '07.mat').is_file(), reason='KITTI data not present')
def test_real_kitti_stretch_without_ground_truth():
    from vift_ros.data import KittiSequence

    seq = KittiSequence(KITTI, '07', camera=None, frames=(0, 60))
    out = run_inertial(seq.imu.copy(), seq.times.copy(), EKFConfig())  # the engine gets IMU and stamps only
    assert np.all(np.isfinite(out['rel'])) and np.all(np.isfinite(out['rel_cov']))
    travelled = np.sum(np.linalg.norm(out['rel'][:, 3:], axis=1))
    gt_travelled = np.sum(np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1))
    assert abs(travelled - gt_travelled) < 0.5 * gt_travelled + 2.0
    # the .mat gyro is late against the ground truth by about half a frame (see analysis.alignment)
    profile = gyro_gt_shift_profile(seq.imu, seq.times, seq.poses, np.arange(-1.5, 0.51, 0.05))
    assert -1.0 < profile.best < -0.2


@pytest.mark.parametrize('offset', [-0.058, 0.03])
def test_time_offset_reports_poses_on_the_motion_timeline(offset):
    """With ``imu_time_offset = s`` the pose of frame k is the motion at IMU time ``t_k - s``: on a straight
    constant-speed finish the last position is the true one shifted by ``-s * speed``."""
    imu, times, pos, _ = synthetic_drive()
    out = run_inertial(imu, times, EKFConfig(imu_time_offset=offset))
    vel = (pos[-1] - pos[-2]) / (times[-1] - times[-2])
    expected = (pos[-1] - offset * vel) @ R_CAM_IMU.T  # the start is still, so the reference pose is the origin
    distance = np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1))
    assert np.linalg.norm(out['poses'][-1, :3, 3] - expected) < 0.005 * distance
    assert abs(np.linalg.norm(out['poses'][-1, :3, 3] - out['poses'][-2, :3, 3]) - 0.8) < 0.01


def test_shipped_learned_cues_predict():
    from vift_ros.checkpoints import load_model
    from vift_ros.filter.cues import LearnedCues

    cues = LearnedCues(load_model('default').cues)
    rows = np.zeros((11, 6))
    rows[:, 2] = G
    out = cues.predict(rows, 0.1)
    assert out.sigma_lat > 0 and out.sigma_up > 0 and out.speed >= 0 and out.speed_sigma > 0
    assert out.p_stop in (0.0, 1.0)
    engine = InertialOdometry(EKFConfig(), cues)
    engine.push(0.0)
    for k in range(1, 15):
        step = engine.push(0.1 * k, rows)
    assert np.all(np.isfinite(step.pose))


def test_packaged_filter_engine_matches_batch_run():
    from vift_ros.checkpoints import load_model

    imu, times, _, _ = synthetic_drive(seconds=5.0)
    model = load_model('default')
    assert model.config.imu_time_offset == 0.0 and model.variant == 'fixed'
    engine = model.engine()
    assert engine.push(times[0]) is None
    for k in range(1, len(times)):
        step = engine.push(times[k], imu[10 * (k - 1):10 * k + 1], image=None, encoding='mono8')
    batch = run_inertial(imu, times, model.config, model.engine().cues)
    np.testing.assert_allclose(step.pose, batch['poses'][-1], atol=1e-9)
    assert np.all(np.isfinite(step.pose)) and np.all(np.linalg.eigvalsh(step.rel_cov) > 0)
    assert np.all(np.linalg.eigvalsh(step.pose_cov) > 0)
    np.testing.assert_allclose(step.pose_cov[3:, 3:], step.position_cov)


def test_every_update_is_gated_and_counted_and_a_speed_never_rotates_the_car() -> None:
    """A speed observes the forward velocity only: its gain leaves attitude, gyro bias and misalignment alone even
    where the covariance couples them; a measurement far outside the filter's prediction is rejected, counted."""
    from vift_ros.filter.propagator import propagate
    from vift_ros.filter.updaters.speed import update_speed

    state = FilterState(EKFConfig())
    state.initialise(np.eye(3), speed=10.0, speed_sigma=2.0)
    w, f = np.array([0.0, 0.02, 0.3]), np.array([0.5, 3.0, 9.81])  # turning, accelerating: couples TH and VE
    for _ in range(50):
        propagate(state, w, w, f, f, 0.01)
    attitude, gyro_bias, misalignment = state.R.copy(), state.bg.copy(), state.C.copy()
    assert np.abs(state.P[0:3, 3:6]).max() > 1e-6  # attitude and velocity errors are correlated now
    speed = state.forward_speed
    update_speed(state, speed + 1.0, 0.5)
    assert state.counts['speed'] == [1, 0] and abs(state.forward_speed - speed) > 0.1
    np.testing.assert_allclose(state.R, attitude, atol=1e-12)  # to rounding of the re-orthonormalisation
    np.testing.assert_array_equal(state.bg, gyro_bias)
    np.testing.assert_allclose(state.C, misalignment, atol=1e-12)
    before = state.v.copy()
    update_speed(state, speed + 50.0, 0.5, cue='visual_speed')  # 50 m/s off: an outlier
    assert state.counts['visual_speed'] == [0, 1]
    np.testing.assert_array_equal(state.v, before)


def test_imu_noise_by_kalibr_names_replaces_the_configs_and_is_checked() -> None:
    config = EKFConfig()
    noisy = config.with_imu_noise({'gyroscope_noise_density': 0.02, 'accelerometer_noise_density': 0.4,
                                   'gyroscope_random_walk': 1e-4, 'accelerometer_random_walk': 2e-3})
    assert (noisy.gyro_noise, noisy.accel_noise, noisy.gyro_bias_walk, noisy.accel_bias_walk) == (0.02, 0.4, 1e-4, 2e-3)
    assert noisy.nhc_lat == config.nhc_lat and config.with_imu_noise({}) == config
    with pytest.raises(ValueError, match="unknown IMU noise 'gyro_noise'"):
        config.with_imu_noise({'gyro_noise': 0.1})
    with pytest.raises(ValueError, match='gyroscope_noise_density must be a positive number, got 0.0'):
        config.with_imu_noise({'gyroscope_noise_density': 0.0})
