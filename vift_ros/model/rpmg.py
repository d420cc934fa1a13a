"""Regularized Projective Manifold Gradient (RPMG, Chen et al. CVPR 2022) for the 9-D rotation representation.

Forward: symmetric orthogonalisation (SVD projection onto SO(3)). Backward (docs/conventions.md §5): one Riemannian
gradient step of size ``tau`` gives a goal rotation, the raw 9-D output is pulled towards its closest pre-image of the
goal, regularised by ``lam``. Runs on the input's device (CPU or CUDA) and dtype; upstream is CUDA-only.
"""
from __future__ import annotations

import torch


def _generators(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The skew-symmetric generators J_x, J_y, J_z of so(3), stacked (3, 3, 3)."""
    generators = torch.zeros(3, 3, 3, dtype=dtype, device=device)
    generators[0, 2, 1], generators[0, 1, 2] = 1, -1
    generators[1, 0, 2], generators[1, 2, 0] = 1, -1
    generators[2, 1, 0], generators[2, 0, 1] = 1, -1
    return generators


def symmetric_orthogonalization(x9: torch.Tensor) -> torch.Tensor:
    """(N, 9) -> (N, 3, 3): U diag(1, 1, det(U V^T)) V^T, the rotation closest to each 3x3 matrix."""
    u, _, vh = torch.linalg.svd(x9.reshape(-1, 3, 3))
    det = torch.det(u @ vh)
    vh = torch.cat([vh[:, :2], vh[:, 2:] * det[:, None, None]], dim=1)
    return u @ vh


def rodrigues(w: torch.Tensor) -> torch.Tensor:
    """(N, 3) axis-angle -> (N, 3, 3) as upstream RPMG: the axis is w / (|w| + 0.001), not a unit vector, so small
    steps are shrunk (this is what VIFT trained with)."""
    theta = w.norm(dim=1)[:, None, None]
    skew = torch.einsum('nk,kij->nij', w / (w.norm(dim=1, keepdim=True) + 0.001), _generators(w.dtype, w.device))
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(skew)
    return eye + torch.sin(theta) * skew + (1 - torch.cos(theta)) * (skew @ skew)


class RPMG(torch.autograd.Function):
    """``RPMG.apply(x9 (N, 9), tau, lam, weight=1.0) -> (N, 3, 3)`` rotations with the RPMG gradient for ``x9``."""

    @staticmethod
    def forward(ctx, x9: torch.Tensor, tau: float, lam: float, weight: float = 1.0) -> torch.Tensor:
        rotation = symmetric_orthogonalization(x9)
        ctx.save_for_backward(x9, rotation)
        ctx.tau, ctx.lam, ctx.weight = tau, lam, weight
        return rotation

    @staticmethod
    def backward(ctx, grad_rotation: torch.Tensor) -> tuple[torch.Tensor | None, None, None, None]:
        x9, rotation = ctx.saved_tensors
        # Euclidean -> Riemannian gradient: g_k = <G, R J_k>
        riemannian = torch.einsum('nij,nkij->nk', grad_rotation,
                                  rotation.unsqueeze(1) @ _generators(rotation.dtype, rotation.device))
        goal = rotation @ rodrigues(-ctx.tau * riemannian)
        raw = x9.reshape(-1, 3, 3)
        symmetric = (raw @ goal.transpose(1, 2) + goal @ raw.transpose(1, 2)) / 2
        nearest = symmetric @ goal  # closest matrix to raw whose projection is the goal
        grad = raw - nearest + ctx.lam * (nearest - goal)
        return grad.reshape(-1, 9) * ctx.weight, None, None, None


def rpmg_rotation(x9: torch.Tensor, tau: float = 0.25, lam: float = 0.01, weight: float = 1.0) -> torch.Tensor:
    """Project (..., 9) raw matrices to rotations (..., 3, 3) with RPMG gradients (VIFT: tau 1/4, lam 0.01)."""
    if x9.shape[-1] != 9:
        raise ValueError(f'rpmg_rotation expects (..., 9), got {tuple(x9.shape)}')
    return RPMG.apply(x9.reshape(-1, 9), tau, lam, weight).reshape(x9.shape[:-1] + (3, 3))
