"""The engine covariances (camera axes, [rotation, translation]) -> REP-103 Odometry covariances (base axes, x y z
then roll pitch yaw), checked against finite differences of the very transforms the node publishes."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vift_ros.geometry import (
    T_BASE_CAMERA_KITTI,
    body_twist,
    invert_se3,
    pose_covariance_to_base,
    twist_covariance_to_base,
)

EPS = 1e-6


def transform(rotvec, translation) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    out[:3, 3] = translation
    return out


def random_cov(rng) -> np.ndarray:
    a = rng.normal(size=(6, 6))
    return a @ a.T


EXTRINSICS = {'kitti': T_BASE_CAMERA_KITTI,
              'offset camera': transform([0.1, -0.2, 0.3], [1.5, -0.3, 0.8]) @ T_BASE_CAMERA_KITTI}


@pytest.mark.parametrize('name', EXTRINSICS)
def test_pose_covariance_is_the_published_pose_linearised(name) -> None:
    rng = np.random.default_rng(0)
    t_bc = EXTRINSICS[name]
    origin = transform([0.2, 0.5, -0.1], [3.0, 1.0, 20.0])  # where the engine's window started (camera frame 0 axes)
    engine_pose = transform([0.05, -0.3, 0.02], [-2.0, 0.4, 15.0])

    def published(x: np.ndarray) -> np.ndarray:
        """The odometry pose for an engine pose error x = [d (left perturbation), dp]."""
        perturbed = engine_pose.copy()
        perturbed[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix() @ engine_pose[:3, :3]
        perturbed[:3, 3] += x[3:]
        return t_bc @ origin @ perturbed @ invert_se3(t_bc)

    t_odom_base = published(np.zeros(6))

    def error(x: np.ndarray) -> np.ndarray:  # [position, left-perturbation rotation] of the published pose
        t = published(x)
        rot = Rotation.from_matrix(t[:3, :3] @ t_odom_base[:3, :3].T).as_rotvec()
        return np.concatenate([t[:3, 3] - t_odom_base[:3, 3], rot])

    jac = np.stack([error(EPS * e) for e in np.eye(6)], axis=1) / EPS
    cov = random_cov(rng)
    np.testing.assert_allclose(pose_covariance_to_base(cov, t_bc, t_odom_base, origin[:3, :3]), jac @ cov @ jac.T,
                               rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize('name', EXTRINSICS)
def test_twist_covariance_is_the_published_twist_linearised(name) -> None:
    rng = np.random.default_rng(1)
    t_bc, dt = EXTRINSICS[name], 0.1

    def twist(x: np.ndarray) -> np.ndarray:  # relative camera motion x = [rotation vector, translation]
        return body_twist(t_bc @ transform(x[:3], x[3:]) @ invert_se3(t_bc), dt)

    jac = np.stack([twist(EPS * e) for e in np.eye(6)], axis=1) / EPS
    cov = random_cov(rng)
    np.testing.assert_allclose(twist_covariance_to_base(cov, t_bc, dt), jac @ cov @ jac.T, rtol=1e-4, atol=1e-4)


def test_kitti_extrinsic_reorders_and_relabels_the_axes() -> None:
    """Camera z (forward) variance is base x; camera rotation about y (down) is base yaw about -z."""
    cov = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # [rx ry rz tx ty tz] in camera axes
    out = pose_covariance_to_base(cov, T_BASE_CAMERA_KITTI, np.eye(4))
    np.testing.assert_allclose(np.diag(out), [6.0, 4.0, 5.0, 3.0, 1.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(np.diag(twist_covariance_to_base(cov, T_BASE_CAMERA_KITTI, 0.5)),
                               np.array([6.0, 4.0, 5.0, 3.0, 1.0, 2.0]) / 0.25, atol=1e-12)
