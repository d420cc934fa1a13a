"""Geometry helpers against scipy and against the real KITTI ground truth."""
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from vift_ros import geometry as g
from vift_ros.data.kitti import read_poses


def test_euler_matches_intrinsic_zyx():
    rng = np.random.default_rng(0)
    e = rng.uniform(-1.2, 1.2, size=(50, 3))
    expected = Rotation.from_euler('ZYX', e[:, ::-1]).as_matrix()  # Rz(rz) Ry(ry) Rx(rx)
    np.testing.assert_allclose(g.euler_to_matrix(e), expected, atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_euler(expected), e, atol=1e-10)


def test_gimbal_lock_round_trip():
    e = np.array([0.3, np.pi / 2, 0.0])
    np.testing.assert_allclose(g.euler_to_matrix(g.matrix_to_euler(g.euler_to_matrix(e))), g.euler_to_matrix(e),
                               atol=1e-9)


def test_level_pose_puts_the_bodys_up_on_z_at_the_asked_heading():
    rng = np.random.default_rng(3)
    for _ in range(20):
        up = rng.normal(size=3) * [0.2, 0.2, 1.0] + [0.0, 0.0, 2.0]  # any length, tilted up to ~25 deg
        yaw = rng.uniform(-np.pi, np.pi)
        pose = g.level_pose([1.0, 2.0, 3.0], yaw, up)
        np.testing.assert_allclose(pose[:3, :3] @ (up / np.linalg.norm(up)), [0.0, 0.0, 1.0], atol=1e-12)
        assert abs(g.matrix_to_euler(pose[:3, :3])[2] - yaw) < 1e-12
        np.testing.assert_array_equal(pose[:3, 3], [1.0, 2.0, 3.0])


def test_torch_matches_numpy_and_has_gradients():
    e = torch.tensor([[0.1, -0.4, 0.7], [1.0, 0.2, -0.3]], dtype=torch.float64, requires_grad=True)
    rot = g.euler_to_matrix_torch(e)
    np.testing.assert_allclose(rot.detach().numpy(), g.euler_to_matrix(e.detach().numpy()), atol=1e-12)
    rot.sum().backward()
    assert e.grad is not None and torch.isfinite(e.grad).all()


def test_chain_inverts_relative_on_real_ground_truth(gray51_root):
    poses = read_poses(gray51_root / 'poses' / '06.txt')
    rel6 = g.matrix_to_pose6(g.relative_poses(poses))
    rebuilt = g.chain_poses(rel6)
    # KITTI rotations are stored to ~7 digits and not exactly orthonormal: Euler round trips agree to ~2e-6.
    np.testing.assert_allclose(rebuilt, g.invert_se3(poses[0]) @ poses, atol=1e-5)
    assert not np.allclose(rebuilt[-1], np.eye(4), atol=1.0)  # the 51 frames really move


def test_quaternion_round_trip_and_sign():
    rot = g.euler_to_matrix(np.array([[0.2, 3.0, -0.5], [0.0, 0.0, 0.0]]))
    q = g.matrix_to_quaternion(rot)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(g.quaternion_to_matrix(q), rot, atol=1e-12)


def test_camera_base_mapping():
    forward = np.eye(4)
    forward[2, 3] = 5.0  # 5 m along the camera's optical axis
    base = g.camera_to_base(forward[None])[0]
    np.testing.assert_allclose(base[:3, 3], [5.0, 0.0, 0.0], atol=1e-12)
    yaw_left = np.eye(4)
    yaw_left[:3, :3] = g.euler_to_matrix(np.array([0.0, -0.1, 0.0]))  # camera turns left: negative ry
    base_rot = g.camera_to_base(yaw_left[None])[0][:3, :3]
    np.testing.assert_allclose(Rotation.from_matrix(base_rot).as_euler('xyz'), [0.0, 0.0, 0.1], atol=1e-12)
    np.testing.assert_allclose(g.base_to_camera(g.camera_to_base(yaw_left[None])), yaw_left[None], atol=1e-12)
