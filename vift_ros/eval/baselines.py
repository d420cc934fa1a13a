"""Inertial baselines that the learned model is measured against (no learning, no images).

- :func:`strapdown`: full strapdown integration of the raw IMU (gyro -> attitude, specific force + gravity ->
  velocity -> position) from the ground-truth initial pose and velocity, with the gravity vector known.
- :func:`gyro_oracle_speed`: rotation from the gyro integrated over each frame interval, mapped into the camera
  axes; translation along the camera's forward axis with the ground-truth speed. An oracle that isolates how good the
  gyro rotation is.

Both return relative poses ``(N-1, 6)`` ``[rx, ry, rz, tx, ty, tz]`` in KITTI camera-0 axes, like the model, from an
IMU array ``(10(N-1)+1, 6)`` (row ``10 i`` = frame ``i``), frame times ``(N,)`` and ground-truth poses ``(N, 4, 4)``.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from vift_ros.data.kitti import IMU_ROWS_PER_FRAME, imu_row_times
from vift_ros.geometry import R_CAM_IMU, invert_se3, matrix_to_pose6, relative_poses


def _check(imu: np.ndarray, times: np.ndarray, poses: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    imu = np.asarray(imu, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    n = len(times)
    if n < 2:
        raise ValueError(f'need at least 2 frames, got {n}')
    if imu.shape != (IMU_ROWS_PER_FRAME * (n - 1) + 1, 6):
        raise ValueError(f'imu must have shape ({IMU_ROWS_PER_FRAME * (n - 1) + 1}, 6) for {n} frames, got {imu.shape}')
    if poses is not None and np.shape(poses) != (n, 4, 4):
        raise ValueError(f'poses must have shape ({n}, 4, 4) for {n} frames, got {np.shape(poses)}')
    if np.any(np.diff(times) <= 0):
        raise ValueError('times must be strictly increasing')
    return imu, times


def gyro_increments(imu: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Per-sample IMU-frame rotation increments (10(N-1), 3, 3) by the trapezoidal (midpoint-rate) rule."""
    imu, times = _check(imu, times)
    dt = np.diff(imu_row_times(times))
    rates = 0.5 * (imu[:-1, 3:] + imu[1:, 3:])
    return Rotation.from_rotvec(rates * dt[:, None]).as_matrix()


def gyro_frame_rotations(imu: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Relative camera rotations (N-1, 3, 3) from the gyro integrated over each frame interval."""
    inc = gyro_increments(imu, times)
    n_int = len(times) - 1
    out = np.empty((n_int, 3, 3))
    for k in range(n_int):
        rot = np.eye(3)
        for step in inc[IMU_ROWS_PER_FRAME * k:IMU_ROWS_PER_FRAME * (k + 1)]:
            rot = rot @ step
        out[k] = R_CAM_IMU @ rot @ R_CAM_IMU.T
    return out


def gyro_oracle_speed(imu: np.ndarray, times: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Gyro rotation per frame + ground-truth speed along the camera's forward (z) axis -> (N-1, 6)."""
    imu, times = _check(imu, times, poses)
    rel = np.zeros((len(times) - 1, 4, 4))
    rel[:, :3, :3] = gyro_frame_rotations(imu, times)
    rel[:, 2, 3] = np.linalg.norm(relative_poses(poses)[:, :3, 3], axis=1)
    rel[:, 3, 3] = 1.0
    return matrix_to_pose6(rel)


def known_gravity(imu: np.ndarray, times: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """The gravity vector in the ground-truth world frame, least-squares fitted to the ground truth.

    ``a_world = R_world_imu f + g``: with ``a_world`` from second differences of the ground-truth positions and
    ``R_world_imu`` from the ground-truth orientations, ``g`` is the mean of ``a_world - R_world_imu f`` over the
    frames.
    """
    imu, times = _check(imu, times, poses)
    pos, rot = poses[:, :3, 3], poses[:, :3, :3] @ R_CAM_IMU
    dt_prev, dt_next = times[1:-1] - times[:-2], times[2:] - times[1:-1]
    accel = 2.0 * ((pos[2:] - pos[1:-1]) / dt_next[:, None] - (pos[1:-1] - pos[:-2]) / dt_prev[:, None])
    accel /= (dt_prev + dt_next)[:, None]
    force = np.einsum('nij,nj->ni', rot[1:-1], imu[IMU_ROWS_PER_FRAME:-IMU_ROWS_PER_FRAME:IMU_ROWS_PER_FRAME, :3])
    return (accel - force).mean(axis=0)


def strapdown(imu: np.ndarray, times: np.ndarray, poses: np.ndarray, gravity: np.ndarray | None = None) -> np.ndarray:
    """Strapdown inertial navigation from the ground-truth initial pose and velocity -> relative poses (N-1, 6).

    Attitude integrates the gyro (trapezoidal rule) from the ground-truth orientation of frame 0; velocity and position
    integrate ``R f + g`` (``g`` from :func:`known_gravity` unless given) from the ground-truth position of frame 0 and
    the velocity ``(p_1 - p_0) / (t_1 - t_0)``. No bias or lever-arm correction: this is the raw-IMU drift baseline.
    """
    imu, times = _check(imu, times, poses)
    poses = np.asarray(poses, dtype=np.float64)
    g = known_gravity(imu, times, poses) if gravity is None else np.asarray(gravity, dtype=np.float64)
    inc = gyro_increments(imu, times)
    dt = np.diff(imu_row_times(times))
    rot = poses[0, :3, :3] @ R_CAM_IMU
    pos = poses[0, :3, 3].copy()
    vel = (poses[1, :3, 3] - poses[0, :3, 3]) / (times[1] - times[0])
    out = np.zeros((len(times), 4, 4))
    out[:, 3, 3] = 1.0
    out[0, :3, :3], out[0, :3, 3] = poses[0, :3, :3], pos
    for j, (step, h) in enumerate(zip(inc, dt)):
        acc_start = rot @ imu[j, :3] + g
        rot = rot @ step
        acc_end = rot @ imu[j + 1, :3] + g
        acc = 0.5 * (acc_start + acc_end)
        pos = pos + vel * h + 0.5 * acc * h * h
        vel = vel + acc * h
        if (j + 1) % IMU_ROWS_PER_FRAME == 0:
            k = (j + 1) // IMU_ROWS_PER_FRAME
            out[k, :3, :3], out[k, :3, 3] = rot @ R_CAM_IMU.T, pos
    return matrix_to_pose6(invert_se3(out[:-1]) @ out[1:])


BASELINES = {'strapdown': strapdown, 'gyro_oracle_speed': gyro_oracle_speed}
