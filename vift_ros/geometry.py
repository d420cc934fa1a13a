"""Rigid-body geometry in VIFT's conventions, plus the KITTI camera <-> REP-103 base-frame mapping.

Pose 6-vectors are ``[rx, ry, rz, tx, ty, tz]`` (radians, metres) with ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``, as in
Visual-Selective-VIO and VIFT. All numpy functions broadcast over leading dimensions and return float64.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

if TYPE_CHECKING:  # torch is imported lazily so that tools which never touch a network start fast
    import torch

# Camera optical axes (x right, y down, z forward) expressed in REP-103 base axes (x forward, y left, z up):
# base x = cam z, base y = -cam x, base z = -cam y. The default extrinsic is this pure rotation (no offset).
R_BASE_CAMERA_KITTI = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BASE_CAMERA_KITTI = np.eye(4)
T_BASE_CAMERA_KITTI[:3, :3] = R_BASE_CAMERA_KITTI
T_BASE_CAMERA_KITTI.setflags(write=False)
# KITTI IMU / vehicle axes (x forward, y left, z up: the base axes) into camera axes: cam x = -imu y,
# cam y = -imu z, cam z = imu x.
R_CAM_IMU = R_BASE_CAMERA_KITTI.T


# ---------------------------------------------------------------- SO(3) of single rotations (the filter's hot path)
_I3 = np.eye(3)


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix (3, 3) of a 3-vector: ``skew(a) @ b == cross(a, b)``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (3,) -> matrix (3, 3)."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    angle = math.sqrt(x * x + y * y + z * z)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    if angle < 1e-8:
        return _I3 + k + 0.5 * (k @ k)
    return _I3 + (math.sin(angle) / angle) * k + ((1.0 - math.cos(angle)) / (angle * angle)) * (k @ k)


def so3_log(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,)."""
    cos = np.clip((np.trace(rot) - 1.0) * 0.5, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if angle < 1e-6:
        return 0.5 * w
    if np.pi - angle < 1e-4:  # near pi: from the diagonal
        axis = np.sqrt(np.maximum((np.diag(rot) + 1.0) * 0.5, 0.0))
        axis *= np.sign(w + (w == 0))
        return angle * axis / np.linalg.norm(axis)
    return angle / (2.0 * np.sin(angle)) * w


def orthonormalise(rot: np.ndarray) -> np.ndarray:
    """The nearest rotation (polar factor) of ``rot``: one Newton step where it is orthonormal to 1e-6 (as after a
    product of rotations; exact to rounding there), else the SVD."""
    gram = rot.T @ rot
    if np.abs(gram - _I3).max() < 1e-6:
        return rot @ (1.5 * _I3 - 0.5 * gram)
    u, _, vt = np.linalg.svd(rot)
    return u @ vt


def rotation_angle(t_first: np.ndarray, t_last: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) of inv(T_first) @ T_last for (..., 4, 4) poses: arccos(clip((tr R - 1) / 2))."""
    relative = np.linalg.inv(t_first) @ t_last
    cosine = 0.5 * (np.trace(relative[..., :3, :3], axis1=-2, axis2=-1) - 1.0)
    return np.arccos(np.clip(cosine, -1.0, 1.0))


# ---------------------------------------------------------------- VIFT's Euler pose 6-vectors
def euler_to_matrix(euler: np.ndarray) -> np.ndarray:
    """Euler angles ``[rx, ry, rz]`` (..., 3) to rotation matrices (..., 3, 3), ``R = Rz @ Ry @ Rx``."""
    e = np.asarray(euler, dtype=np.float64)
    cx, cy, cz = np.cos(e[..., 0]), np.cos(e[..., 1]), np.cos(e[..., 2])
    sx, sy, sz = np.sin(e[..., 0]), np.sin(e[..., 1]), np.sin(e[..., 2])
    rot = np.empty(e.shape[:-1] + (3, 3))
    rot[..., 0, 0] = cz * cy
    rot[..., 0, 1] = cz * sy * sx - sz * cx
    rot[..., 0, 2] = cz * sy * cx + sz * sx
    rot[..., 1, 0] = sz * cy
    rot[..., 1, 1] = sz * sy * sx + cz * cx
    rot[..., 1, 2] = sz * sy * cx - cz * sx
    rot[..., 2, 0] = -sy
    rot[..., 2, 1] = cy * sx
    rot[..., 2, 2] = cy * cx
    return rot


def matrix_to_euler(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to ``[rx, ry, rz]`` (..., 3), upstream's ``euler_from_matrix``.

    ``ry = atan2(-R20, hypot(R00, R10))``, ``rx = atan2(R21, R22)``, ``rz = atan2(R10, R00)``; at gimbal lock
    (``hypot < 1e-6``) ``rz = 0`` and ``rx`` absorbs the remaining rotation.
    """
    r = np.asarray(rot, dtype=np.float64)
    cy = np.hypot(r[..., 0, 0], r[..., 1, 0])
    singular = cy < 1e-6
    ry = np.arctan2(-r[..., 2, 0], cy)
    rx = np.where(singular, np.arctan2(-r[..., 1, 2], r[..., 1, 1]), np.arctan2(r[..., 2, 1], r[..., 2, 2]))
    rz = np.where(singular, 0.0, np.arctan2(r[..., 1, 0], r[..., 0, 0]))
    return np.stack([rx, ry, rz], axis=-1)


def level_pose(position: np.ndarray, yaw: float, up_body: np.ndarray) -> np.ndarray:
    """The pose (4, 4) at ``position`` (3,) heading ``yaw`` (rad) whose roll and pitch put ``up_body`` (the up
    direction in the body's axes, any length) on the world z axis: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    up = np.asarray(up_body, dtype=np.float64)
    up = up / np.linalg.norm(up)
    pose = np.eye(4)
    pose[:3, :3] = euler_to_matrix(np.array([math.atan2(up[1], up[2]), -math.asin(np.clip(up[0], -1.0, 1.0)), yaw]))
    pose[:3, 3] = position
    return pose


def pose6_to_matrix(pose: np.ndarray) -> np.ndarray:
    """``[rx, ry, rz, tx, ty, tz]`` (..., 6) to homogeneous transforms (..., 4, 4)."""
    p = np.asarray(pose, dtype=np.float64)
    out = np.zeros(p.shape[:-1] + (4, 4))
    out[..., :3, :3] = euler_to_matrix(p[..., :3])
    out[..., :3, 3] = p[..., 3:]
    out[..., 3, 3] = 1.0
    return out


def matrix_to_pose6(transform: np.ndarray) -> np.ndarray:
    """Homogeneous transforms (..., 4, 4) (or (..., 3, 4)) to ``[rx, ry, rz, tx, ty, tz]`` (..., 6)."""
    t = np.asarray(transform, dtype=np.float64)
    return np.concatenate([matrix_to_euler(t[..., :3, :3]), t[..., :3, 3]], axis=-1)


def invert_se3(transform: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) using ``R^T``."""
    t = np.asarray(transform, dtype=np.float64)
    rot_t = np.swapaxes(t[..., :3, :3], -1, -2)
    out = np.zeros(t.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum('...ij,...j->...i', rot_t, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_poses(absolute: np.ndarray) -> np.ndarray:
    """Consecutive relative transforms ``inv(T_i) @ T_{i+1}`` (N-1, 4, 4) of absolute poses (N, 4, 4)."""
    a = np.asarray(absolute, dtype=np.float64)
    return invert_se3(a[:-1]) @ a[1:]


def chain_poses(relative: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """Absolute poses (M+1, 4, 4) from relative 6-vectors (M, 6): ``T_{k+1} = T_k @ M(pose_k)`` (VIFT path_accu)."""
    steps = pose6_to_matrix(np.asarray(relative, dtype=np.float64).reshape(-1, 6))
    out = np.empty((len(steps) + 1, 4, 4))
    out[0] = np.eye(4) if start is None else start
    for k, step in enumerate(steps):
        out[k + 1] = out[k] @ step
    return out


def matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4) in ROS order ``(x, y, z, w)``, ``w >= 0``."""
    r = np.asarray(rot, dtype=np.float64)
    quat = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_quat()
    quat *= np.where(quat[:, 3:] < 0, -1.0, 1.0)
    return quat.reshape(r.shape[:-2] + (4,))


# T_BASE_CAMERA_KITTI as [x, y, z, qx, qy, qz, qw]: the node's default camera_extrinsic, vift_record's --extrinsic.
EXTRINSIC_BASE_CAMERA_KITTI = (0.0, 0.0, 0.0, *matrix_to_quaternion(R_BASE_CAMERA_KITTI).tolist())


def quaternion_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) ``(x, y, z, w)`` (normalised here) to rotation matrices (..., 3, 3)."""
    q = np.asarray(quat, dtype=np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def extrinsic_to_matrix(values) -> np.ndarray:
    """``[x, y, z, qx, qy, qz, qw]`` (pose of a child frame in its parent) to a 4x4 transform; ValueError unless 7
    finite numbers with a non-zero quaternion (normalised here)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.shape != (7,) or not np.all(np.isfinite(v)) or np.linalg.norm(v[3:]) < 1e-9:
        raise ValueError(f'extrinsic must be 7 finite numbers [x, y, z, qx, qy, qz, qw] with a non-zero '
                         f'quaternion, got {list(np.asarray(values).reshape(-1))}')
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(v[3:])
    out[:3, 3] = v[:3]
    return out


def matrix_to_extrinsic(transform: np.ndarray) -> tuple[float, ...]:
    """A 4x4 transform as ``(x, y, z, qx, qy, qz, qw)`` floats (``w >= 0``): what a Pose or Transform message
    carries, whichever message library builds it."""
    return (*(float(v) for v in transform[:3, 3]), *(float(v) for v in matrix_to_quaternion(transform[:3, :3])))


def camera_to_base(camera_poses: np.ndarray, t_base_camera: np.ndarray = T_BASE_CAMERA_KITTI) -> np.ndarray:
    """Re-express camera-frame poses (N, 4, 4) (KITTI ``T_cam0_camk``) as ``odom -> base_link`` poses.

    ``odom`` is ``base_link`` at the first frame: ``T_odom_base = T_base_cam @ T_cam @ inv(T_base_cam)``.
    """
    return t_base_camera @ np.asarray(camera_poses, dtype=np.float64) @ invert_se3(t_base_camera)


def base_to_camera(base_poses: np.ndarray, t_base_camera: np.ndarray = T_BASE_CAMERA_KITTI) -> np.ndarray:
    """Inverse of :func:`camera_to_base`: ``odom -> base_link`` poses back to the KITTI camera convention."""
    return invert_se3(t_base_camera) @ np.asarray(base_poses, dtype=np.float64) @ t_base_camera


def euler_to_matrix_torch(euler: torch.Tensor) -> torch.Tensor:
    """Differentiable ``[rx, ry, rz]`` (..., 3) to rotation matrices (..., 3, 3), ``R = Rz @ Ry @ Rx``."""
    import torch

    cx, cy, cz = torch.cos(euler[..., 0]), torch.cos(euler[..., 1]), torch.cos(euler[..., 2])
    sx, sy, sz = torch.sin(euler[..., 0]), torch.sin(euler[..., 1]), torch.sin(euler[..., 2])
    rows = [
        cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx,
        sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx,
        -sy, cy * sx, cy * cx,
    ]
    return torch.stack(rows, dim=-1).reshape(euler.shape[:-1] + (3, 3))


# ---------------------------------------------------------------- odometry in REP-103 base-frame axes
def body_twist(relative: np.ndarray, dt_s: float) -> np.ndarray:
    """Constant body-frame twist ``[vx, vy, vz, wx, wy, wz]`` that moves the frame by ``relative`` in ``dt_s``.

    The SE(3) logarithm divided by the interval: for constant body velocities the twist is the same in the frame at
    the start and at the end of the interval, so it is valid in the child frame at the newest stamp.
    """
    rotvec = so3_log(relative[:3, :3])
    theta = float(np.linalg.norm(rotvec))
    k = skew(rotvec)
    if theta < 1e-6:
        v_inv = np.eye(3) - 0.5 * k + k @ k / 12.0
    else:
        half = 0.5 * theta
        v_inv = (np.eye(3) - 0.5 * k + (1.0 - half * np.cos(half) / np.sin(half)) / theta ** 2 * (k @ k))
    return np.concatenate([v_inv @ relative[:3, 3], rotvec]) / dt_s


def pose_covariance_to_base(pose_cov: np.ndarray, t_base_camera: np.ndarray, t_odom_base: np.ndarray,
                            r_origin: np.ndarray | None = None) -> np.ndarray:
    """REP-103 pose covariance (x, y, z, roll, pitch, yaw; ``odom`` axes) of an engine's camera ``pose_cov``.

    ``pose_cov`` (6, 6): ``[rotation vector (left perturbation), position]`` of the camera pose in the axes of the
    camera frame the engine started at; that frame is rotated by ``r_origin`` in the first camera frame of the
    trajectory (identity unless the window restarted). ``t_odom_base`` is the published pose: an extrinsic with a
    translation turns rotation error into position error of ``base_frame``. First order.
    """
    r_bc = t_base_camera[:3, :3] @ (np.eye(3) if r_origin is None else r_origin)
    jac = np.zeros((6, 6))
    jac[:3, 3:] = r_bc
    jac[:3, :3] = skew(t_odom_base[:3, :3] @ t_base_camera[:3, 3]) @ r_bc
    jac[3:, :3] = r_bc
    return jac @ np.asarray(pose_cov, dtype=np.float64) @ jac.T


def twist_covariance_to_base(rel_cov: np.ndarray, t_base_camera: np.ndarray, dt_s: float) -> np.ndarray:
    """REP-103 twist covariance (vx, vy, vz, wx, wy, wz; ``base_frame`` axes) of an engine's ``rel_cov``.

    ``rel_cov`` (6, 6): ``[rotation vector, translation]`` of the relative camera pose over ``dt_s`` in camera axes;
    the twist is that motion over ``dt_s`` moved to the base frame by the adjoint of ``t_base_camera``. First order.
    """
    r_bc = t_base_camera[:3, :3]
    jac = np.zeros((6, 6))
    jac[:3, 3:] = r_bc
    jac[:3, :3] = skew(t_base_camera[:3, 3]) @ r_bc
    jac[3:, :3] = r_bc
    return jac @ np.asarray(rel_cov, dtype=np.float64) @ jac.T / dt_s ** 2
