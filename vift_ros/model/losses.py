"""VIFT's pose losses (docs/conventions.md §6) and the data-balancing weights of the KITTI dataset (§7).

Every loss takes ``poses, gts`` (B, S, 6) [rx, ry, rz, tx, ty, tz] and optional per-sample ``weights`` (B,) or (B, 1);
``weights=None`` is the unweighted reduction VIFT uses for validation.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.ndimage import convolve1d, gaussian_filter1d
from torch import nn

from vift_ros.geometry import euler_to_matrix_torch
from vift_ros.model.rpmg import rpmg_rotation

_BASE = {'l1': F.l1_loss, 'l2': F.mse_loss}


def _base(name: str):
    if name not in _BASE:
        raise ValueError(f'base loss must be one of {sorted(_BASE)}, got {name!r}')
    return _BASE[name]


def _normalised(weights: torch.Tensor, batch: int) -> torch.Tensor:
    """w / sum(w) over the batch, shape (B,)."""
    weights = weights.reshape(-1)
    if weights.numel() != batch:
        raise ValueError(f'weights must hold one value per sample ({batch}), got {weights.numel()}')
    return weights / weights.sum()


def _rotation_residuals(poses: torch.Tensor, gts: torch.Tensor, tau: float, lam: float) -> torch.Tensor:
    """|RPMG(R(pred)) - R(gt)| per matrix entry, (B, S, 9)."""
    predicted = rpmg_rotation(euler_to_matrix_torch(poses[..., :3]).reshape(-1, 9), tau, lam)
    target = euler_to_matrix_torch(gts[..., :3])
    return (predicted.reshape(target.shape) - target).abs().reshape(poses.shape[:2] + (9,))


class AngleWeightedPoseLoss(nn.Module):
    """mean over (b, s, k) of angle_weight * base(dr_k) + base(dt_k). Paper: L1 with 10, L2 with 100."""

    def __init__(self, angle_weight: float = 10.0, base: str = 'l1') -> None:
        super().__init__()
        self.angle_weight, self.base = angle_weight, _base(base)

    def forward(self, poses: torch.Tensor, gts: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        per_entry = (self.angle_weight * self.base(poses[..., :3], gts[..., :3], reduction='none')
                     + self.base(poses[..., 3:], gts[..., 3:], reduction='none'))
        return per_entry.mean()


class DataWeightedPoseLoss(AngleWeightedPoseLoss):
    """With weights: (1/B) sum_b w_b/sum(w) * sum_{s,k}(angle_weight * base(dr) + base(dt)); without: the mean."""

    def forward(self, poses: torch.Tensor, gts: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        per_entry = (self.angle_weight * self.base(poses[..., :3], gts[..., :3], reduction='none')
                     + self.base(poses[..., 3:], gts[..., 3:], reduction='none'))
        if weights is None:
            return per_entry.mean()
        return (_normalised(weights, poses.shape[0]) * per_entry.sum(dim=(1, 2))).mean()


class RPMGPoseLoss(nn.Module):
    """angle_weight * mean_{b,s,ij}|RPMG(R(pred)) - R(gt)| + mean_{b,s,k}|dt| (no data weights). Paper: 40."""

    def __init__(self, angle_weight: float = 40.0, tau: float = 0.25, lam: float = 0.01) -> None:
        super().__init__()
        self.angle_weight, self.tau, self.lam = angle_weight, tau, lam

    def forward(self, poses: torch.Tensor, gts: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        rotation = _rotation_residuals(poses, gts, self.tau, self.lam)
        return self.angle_weight * rotation.mean() + F.l1_loss(poses[..., 3:], gts[..., 3:])


class DataWeightedRPMGPoseLoss(RPMGPoseLoss):
    """Per (b, s): angle_weight * sum_ij |dR_ij| + sum_k |dt_k|; with weights (1/B) sum_b w_b/sum(w) sum_s (...),
    without: the mean over (b, s). Paper: 40."""

    def forward(self, poses: torch.Tensor, gts: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        per_pose = (self.angle_weight * _rotation_residuals(poses, gts, self.tau, self.lam).sum(-1)
                    + (poses[..., 3:] - gts[..., 3:]).abs().sum(-1))
        if weights is None:
            return per_pose.mean()
        return (_normalised(weights, poses.shape[0]) * per_pose.sum(1)).mean()


class SpeedWeighted(nn.Module):
    """``loss`` with every frame's translation (prediction and ground truth alike) divided by
    ``max(|t_gt|, floor)`` (m per frame), so its translation error is relative to the distance the frame moves.

    That is a frame's weight in the KITTI segment metric: its segments are fixed lengths of road, so a frame at a
    tenth of the speed lies in ten times as many of them. Not in the paper; ``vift_train --speed-weight FLOOR``.
    With L1 the error of a frame is exactly scaled by that weight; the rotation terms are unchanged.
    """

    def __init__(self, loss: nn.Module, floor: float) -> None:
        super().__init__()
        if not floor > 0.0:
            raise ValueError(f'speed-weight floor must be > 0 m per frame, got {floor}')
        self.loss, self.floor = loss, float(floor)

    def forward(self, poses: torch.Tensor, gts: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        scale = 1.0 / gts[..., 3:].norm(dim=-1, keepdim=True).clamp_min(self.floor)
        return self.loss(torch.cat([poses[..., :3], poses[..., 3:] * scale], dim=-1),
                         torch.cat([gts[..., :3], gts[..., 3:] * scale], dim=-1), weights)


# The paper's loss configurations: name -> (class, keyword arguments).
LOSSES = {
    'l1': (AngleWeightedPoseLoss, {'angle_weight': 10.0, 'base': 'l1'}),
    'l2': (AngleWeightedPoseLoss, {'angle_weight': 100.0, 'base': 'l2'}),
    'data_l1': (DataWeightedPoseLoss, {'angle_weight': 10.0, 'base': 'l1'}),
    'rpmg': (RPMGPoseLoss, {'angle_weight': 40.0}),
    'data_rpmg': (DataWeightedRPMGPoseLoss, {'angle_weight': 40.0}),
}


def build_loss(name: str, angle_weight: float | None = None) -> nn.Module:
    """One of ``LOSSES`` with the paper's angle weight unless ``angle_weight`` is given."""
    if name not in LOSSES:
        raise ValueError(f'unknown loss {name!r}; choose one of {sorted(LOSSES)}')
    cls, kwargs = LOSSES[name]
    return cls(**{**kwargs, **({} if angle_weight is None else {'angle_weight': angle_weight})})


def lds_kernel(size: int = 7, sigma: float = 5.0) -> np.ndarray:
    """LDS gaussian window: gaussian_filter1d of a one-hot of length ``size``, divided by its maximum."""
    one_hot = np.zeros(size)
    one_hot[(size - 1) // 2] = 1.0
    smoothed = gaussian_filter1d(one_hot, sigma=sigma)
    return smoothed / smoothed.max()


def balancing_weights(window_rotations: np.ndarray, num_bins: int = 10, kernel_size: int = 7,
                      sigma: float = 5.0) -> np.ndarray:
    """VIFT / VSVIO data-balancing weight per window from its whole-window rotation (rad), float32 (N,).

    value = cbrt(degrees); edges = linspace(min, max, 10); bin = digitize(value, edges) in 1..10; counts per bin,
    smoothed by convolve1d(mode='constant') with ``lds_kernel``; weight = 1 / smoothed[bin - 1] (unnormalised).
    As upstream, the counts are an int array, so convolve1d truncates the smoothed counts to integers (the kernel
    taps are slightly below 1, so a bin usually gets its box sum minus one). Upstream divides by zero (inf weight)
    when that truncation leaves 0 (an isolated single-sample bin); here such a count is taken as 1.
    """
    rotations = np.asarray(window_rotations, dtype=np.float64).reshape(-1)
    if rotations.size == 0:
        raise ValueError('balancing_weights needs at least one window rotation')
    if not np.all(np.isfinite(rotations)):
        raise ValueError(f'window rotations must be finite; bad indices {np.flatnonzero(~np.isfinite(rotations))[:10]}')
    values = np.cbrt(rotations * 180.0 / np.pi)
    bins = np.digitize(values, np.linspace(values.min(), values.max(), num=num_bins), right=False)
    counts = np.bincount(bins, minlength=num_bins + 1)[1:num_bins + 1]
    smoothed = convolve1d(counts, weights=lds_kernel(kernel_size, sigma), mode='constant')
    return (1.0 / np.maximum(smoothed, 1)[bins - 1]).astype(np.float32)
