"""``vift_train --mode pairs``: the encoders pretrained on single frame pairs, before the paper's latent stage.

The paper trains its pose transformer on the frozen, pretrained encoders of Visual-Selective-VIO; none exist for the
lite encoder, and training it end to end through the windowed transformer gives it one optimiser step per window
batch. Here every frame pair is one sample: its latent goes through a linear head to the relative pose, and the
loss is the smooth L1 of the pose error in units of each component's spread over the training data (so that the
forward motion, about 0.8 m a frame, and the rotation, about 0.01 rad, weigh alike). The head is training scaffolding:
it is kept in the run state for ``--resume`` but not in the checkpoint, whose encoders the latent stage
(``--mode latent --encoder RUN/best.pt``) then takes.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vift_ros.data.windows import SequenceArrays
from vift_ros.model import VIFT
from vift_ros.train.data import pose_statistics, sequence_latents


class PairHead(nn.Module):
    """Latent (..., D) -> relative pose (..., 6) = ``Linear(latent) * std + mean`` (the training data's spread)."""

    def __init__(self, latent_dim: int, mean: np.ndarray, std: np.ndarray) -> None:
        super().__init__()
        self.linear = nn.Linear(latent_dim, 6)
        self.register_buffer('mean', torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer('std', torch.as_tensor(std, dtype=torch.float32))

    @classmethod
    def for_sequences(cls, latent_dim: int, sequences: list[SequenceArrays]) -> 'PairHead':
        """A head whose output starts at the mean relative pose of ``sequences``, scaled by its spread."""
        mean, std = pose_statistics(sequences)
        return cls(latent_dim, mean, np.maximum(std, 1e-6))

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        return self.linear(latents) * self.std + self.mean


class PairLoss(nn.Module):
    """Smooth L1 of ``(pose - gt) / std`` over all components; the loss signature of :mod:`vift_ros.model.losses`
    (per-sample weights are not used: pairs are drawn uniformly)."""

    def __init__(self, head: PairHead) -> None:
        super().__init__()
        self.head = head

    def forward(self, poses: torch.Tensor, gts: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        return F.smooth_l1_loss(poses / self.head.std, gts / self.head.std)


@torch.no_grad()
def pair_poses(model: VIFT, head: PairHead, imu: np.ndarray, images: torch.Tensor | None = None,
               pairs: int = 64) -> np.ndarray:
    """Relative poses (N-1, 6) of every frame pair of a sequence through the head (``images`` (N, 3, H, W)
    preprocessed, ``imu`` with ``imu_len - 1`` rows per interval), ``pairs`` at a time, in eval mode."""
    was_training = model.training
    model.eval()
    poses = head(sequence_latents(model, imu, images, pairs))
    model.train(was_training)
    return poses.double().cpu().numpy()
