"""VIFT losses against hand computations, and the data-balancing weights on real KITTI windows."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from test_rpmg import rpmg_gradient_numpy

from vift_ros.geometry import euler_to_matrix, euler_to_matrix_torch, rotation_angle
from vift_ros.model.losses import (
    LOSSES,
    AngleWeightedPoseLoss,
    DataWeightedPoseLoss,
    DataWeightedRPMGPoseLoss,
    RPMGPoseLoss,
    SpeedWeighted,
    balancing_weights,
    build_loss,
    lds_kernel,
)


@pytest.fixture
def batch() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)
    poses = torch.randn(4, 10, 6, dtype=torch.float64, generator=generator) * 0.1
    gts = torch.randn(4, 10, 6, dtype=torch.float64, generator=generator) * 0.1
    weights = torch.rand(4, 1, dtype=torch.float64, generator=generator) + 0.1
    return poses, gts, weights


def test_angle_weighted_l1_and_l2(batch):
    poses, gts, weights = batch
    d = (poses - gts).numpy()
    l1 = np.mean([10 * abs(d[b, s, k]) + abs(d[b, s, 3 + k]) for b in range(4) for s in range(10) for k in range(3)])
    l2 = np.mean([100 * d[b, s, k] ** 2 + d[b, s, 3 + k] ** 2 for b in range(4) for s in range(10) for k in range(3)])
    assert AngleWeightedPoseLoss(10, 'l1')(poses, gts, weights).item() == pytest.approx(l1, rel=1e-12)
    assert AngleWeightedPoseLoss(100, 'l2')(poses, gts).item() == pytest.approx(l2, rel=1e-12)


def test_data_weighted_l1_sums_over_the_window_and_renormalises_weights(batch):
    poses, gts, weights = batch
    d = (poses - gts).numpy()
    w = weights.numpy().reshape(-1)
    per_sample = [sum(10 * abs(d[b, s, k]) + abs(d[b, s, 3 + k]) for s in range(10) for k in range(3))
                  for b in range(4)]
    weighted = sum(w[b] / w.sum() * per_sample[b] for b in range(4)) / 4
    loss = DataWeightedPoseLoss(10, 'l1')
    assert loss(poses, gts, weights).item() == pytest.approx(weighted, rel=1e-12)
    assert loss(poses, gts, weights * 7).item() == pytest.approx(weighted, rel=1e-12)
    assert loss(poses, gts).item() == pytest.approx(sum(per_sample) / 120, rel=1e-12)
    with pytest.raises(ValueError, match=r'one value per sample \(4\), got 3'):
        loss(poses, gts, weights[:3])


def matrices(euler: np.ndarray) -> np.ndarray:
    return np.stack([euler_to_matrix(e) for e in euler.reshape(-1, 3)]).reshape(euler.shape[:-1] + (9,))


def test_rpmg_losses_values(batch):
    poses, gts, weights = batch
    p, g = poses.numpy(), gts.numpy()
    dr = np.abs(matrices(p[..., :3]) - matrices(g[..., :3]))  # the forward of RPMG is the identity on rotations
    dt = np.abs(p[..., 3:] - g[..., 3:])
    assert RPMGPoseLoss(40)(poses, gts, weights).item() == pytest.approx(40 * dr.mean() + dt.mean(), rel=1e-10)
    per_pose = 40 * dr.sum(-1) + dt.sum(-1)
    w = weights.numpy().reshape(-1)
    loss = DataWeightedRPMGPoseLoss(40)
    assert loss(poses, gts).item() == pytest.approx(per_pose.mean(), rel=1e-10)
    assert loss(poses, gts, weights).item() == pytest.approx(np.mean(w / w.sum() * per_pose.sum(1)), rel=1e-10)


def test_rpmg_loss_gradient_goes_through_rpmg(batch):
    poses, gts, _ = batch
    poses = poses.clone().requires_grad_(True)
    RPMGPoseLoss(40, tau=0.25, lam=0.01)(poses, gts).backward()
    # expected: dL/dR = 40 sign(R - Rg) / (B S 9) -> RPMG formula on the 9-D matrix -> Euler Jacobian; translation L1
    euler = poses.detach()[..., :3].clone().requires_grad_(True)
    x9 = euler_to_matrix_torch(euler).reshape(-1, 9)
    target = matrices(gts.numpy()[..., :3]).reshape(-1, 9)
    upstream = 40 * np.sign(x9.detach().numpy() - target) / x9.numel()
    grad_x9 = rpmg_gradient_numpy(x9.detach().numpy(), upstream.reshape(-1, 3, 3), 0.25, 0.01)
    x9.backward(torch.from_numpy(grad_x9))
    torch.testing.assert_close(poses.grad[..., :3], euler.grad, atol=1e-10, rtol=1e-8)
    translation = torch.sign(poses.detach()[..., 3:] - gts[..., 3:]) / (4 * 10 * 3)
    torch.testing.assert_close(poses.grad[..., 3:], translation)


def test_build_loss_uses_the_paper_angle_weights():
    assert {name: build_loss(name).angle_weight for name in LOSSES} == {
        'l1': 10.0, 'l2': 100.0, 'data_l1': 10.0, 'rpmg': 40.0, 'data_rpmg': 40.0}
    assert isinstance(build_loss('data_rpmg'), DataWeightedRPMGPoseLoss)
    assert build_loss('l1', angle_weight=1.0).angle_weight == 1.0
    with pytest.raises(ValueError, match="unknown loss 'mse'"):
        build_loss('mse')
    with pytest.raises(ValueError, match="base loss must be one of"):
        AngleWeightedPoseLoss(10, 'huber')


def test_speed_weighted_divides_each_frames_translation_error_by_its_speed(batch):
    poses, gts, _ = batch
    gts = gts.clone()
    gts[0, 0, 3:] = torch.tensor([0.0, 0.0, 0.01])  # a stop: the floor applies
    gts[0, 1, 3:] = torch.tensor([0.0, 0.6, 0.8])   # 1 m
    gts[0, 2, 3:] = torch.tensor([0.0, 0.0, 2.0])   # 2 m: half the weight
    d = (poses - gts).numpy()
    speed = np.maximum(np.linalg.norm(gts[..., 3:].numpy(), axis=-1), 0.1)
    expected = np.mean([10 * abs(d[b, s, k]) + abs(d[b, s, 3 + k]) / speed[b, s]
                        for b in range(4) for s in range(10) for k in range(3)])
    loss = SpeedWeighted(AngleWeightedPoseLoss(10, 'l1'), floor=0.1)
    assert loss(poses, gts).item() == pytest.approx(expected, rel=1e-12)
    assert SpeedWeighted(RPMGPoseLoss(), floor=0.1)(gts, gts).item() == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match='floor must be > 0'):
        SpeedWeighted(RPMGPoseLoss(), floor=0.0)


def read_kitti_poses(path) -> np.ndarray:
    rows = np.loadtxt(path).reshape(-1, 3, 4)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3] = rows
    return poses


def test_rotation_angle_is_the_geodesic_angle(kitti_root):
    first = np.tile(np.eye(4), (50, 1, 1))
    first[:, :3, :3] = Rotation.random(50, random_state=0).as_matrix()
    first[:, :3, 3] = np.random.default_rng(1).normal(size=(50, 3)) * 100
    angles = np.linspace(0.01, 3.1, 50)
    step = np.tile(np.eye(4), (50, 1, 1))
    step[:, :3, :3] = Rotation.from_rotvec(Rotation.random(50, random_state=2).as_rotvec()
                                           / Rotation.random(50, random_state=2).magnitude()[:, None]
                                           * angles[:, None]).as_matrix()
    step[:, :3, 3] = 5.0
    np.testing.assert_allclose(rotation_angle(first, first @ step), angles, atol=1e-9)
    # real ground truth: KITTI rotations have 6-7 significant digits, arccos near 0 amplifies that to ~1e-4 rad
    poses = read_kitti_poses(kitti_root / 'poses' / '07.txt')
    reference = Rotation.from_matrix(np.transpose(poses[:-10, :3, :3], (0, 2, 1)) @ poses[10:, :3, :3]).magnitude()
    np.testing.assert_allclose(rotation_angle(poses[:-10], poses[10:]), reference, atol=5e-4)
    assert rotation_angle(poses[0], poses[0]) == 0.0


def gaussian_filter_by_hand(signal: list[float], sigma: float) -> list[float]:
    """scipy's gaussian_filter1d (truncate 4, mode 'reflect' = half-sample symmetric) written out."""
    radius = int(4 * sigma + 0.5)
    taps = [math.exp(-0.5 * (j / sigma) ** 2) for j in range(-radius, radius + 1)]
    taps = [t / sum(taps) for t in taps]
    n = len(signal)

    def at(index: int) -> float:
        index %= 2 * n
        return signal[index if index < n else 2 * n - 1 - index]
    return [sum(t * at(i + j) for t, j in zip(taps, range(-radius, radius + 1))) for i in range(n)]


def test_balancing_weights_on_real_kitti_windows(kitti_root):
    poses = read_kitti_poses(kitti_root / 'poses' / '05.txt')
    starts = range(len(poses) - 11)  # upstream's windows of 11 images (the last possible one is skipped)
    rotations = np.array([rotation_angle(poses[i], poses[i + 10]) for i in starts])
    weights = balancing_weights(rotations)

    values = [(r * 180 / math.pi) ** (1 / 3) for r in rotations]
    low, high = min(values), max(values)
    edges = [low + (high - low) * i / 9 for i in range(10)]
    bins = [sum(v >= e for e in edges) for v in values]  # np.digitize(right=False): edges[i-1] <= v < edges[i]
    counts = [bins.count(b) for b in range(1, 11)]
    one_hot_smoothed = gaussian_filter_by_hand([0, 0, 0, 1, 0, 0, 0], sigma=5)
    kernel = [k / max(one_hot_smoothed) for k in one_hot_smoothed]
    np.testing.assert_allclose(lds_kernel(7, 5), kernel, atol=1e-12)
    smoothed = [int(sum(kernel[j + 3] * counts[i + j] for j in range(-3, 4) if 0 <= i + j < 10))  # int array
                for i in range(10)]
    expected = np.array([1.0 / smoothed[b - 1] for b in bins], dtype=np.float32)

    assert weights.dtype == np.float32 and weights.shape == (len(poses) - 11,)
    np.testing.assert_array_equal(weights, expected)
    assert len(set(expected.tolist())) > 3 and counts[-1] >= 1 and sum(counts) == len(rotations)


def test_balancing_weights_errors_and_isolated_bins():
    with pytest.raises(ValueError, match='at least one'):
        balancing_weights(np.array([]))
    with pytest.raises(ValueError, match=r'finite; bad indices \[1\]'):
        balancing_weights(np.array([0.1, np.nan, 0.2]))
    # the maximum alone in bin 10 with empty neighbours: upstream's truncated count is 0 (inf weight); here 1
    weights = balancing_weights(np.radians([1.0] * 50 + [1000.0]))
    assert np.isfinite(weights).all() and weights[-1] == 1.0
