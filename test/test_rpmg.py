"""RPMG: forward = SVD projection, backward = the formulas of docs/conventions.md §5 written out in numpy."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vift_ros.geometry import euler_to_matrix_torch
from vift_ros.model.rpmg import RPMG, rodrigues, rpmg_rotation


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rpmg_gradient_numpy(x9: np.ndarray, grad_r: np.ndarray, tau: float, lam: float) -> np.ndarray:
    """Per sample: R0 = SVD projection of X; g_k = <G, R0 J_k>; w = -tau g;
    Rg = R0 (I + sin|w| K + (1 - cos|w|) K^2), K = skew(w / (|w| + 0.001));
    Xp = ((X Rg^T + Rg X^T) / 2) Rg; dL/dX = X - Xp + lam (Xp - Rg)."""
    out = np.empty_like(x9)
    for n in range(x9.shape[0]):
        x = x9[n].reshape(3, 3)
        u, _, vt = np.linalg.svd(x)
        r0 = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
        g = np.array([np.sum(grad_r[n] * (r0 @ skew(axis))) for axis in np.eye(3)])
        w = -tau * g
        k = skew(w / (np.linalg.norm(w) + 0.001))
        theta = np.linalg.norm(w)
        goal = r0 @ (np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k)
        nearest = ((x @ goal.T + goal @ x.T) / 2) @ goal
        out[n] = (x - nearest + lam * (nearest - goal)).reshape(9)
    return out


def test_forward_is_identity_on_rotations_and_projects_other_matrices():
    rotations = Rotation.random(16, random_state=0).as_matrix()
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 2e-6)):
        x = torch.tensor(rotations, dtype=dtype).reshape(16, 9)
        torch.testing.assert_close(RPMG.apply(x, 0.25, 0.01), x.reshape(16, 3, 3), atol=tol, rtol=0)
    raw = torch.randn(32, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    projected = rpmg_rotation(raw).numpy()
    assert np.allclose(projected @ projected.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(projected), 1.0, atol=1e-12)
    for matrix, rotation in zip(raw.numpy().reshape(-1, 3, 3), projected):  # closest rotation in Frobenius norm
        candidates = Rotation.random(200, random_state=2).as_matrix()
        assert np.linalg.norm(matrix - rotation) <= np.linalg.norm(matrix - candidates, axis=(1, 2)).min()


@pytest.mark.parametrize('tau,lam', [(0.25, 0.01), (0.05, 0.0), (2.0, 0.1)])
def test_backward_matches_the_formulas(tau, lam):
    generator = torch.Generator().manual_seed(3)
    rotations = torch.tensor(Rotation.random(24, random_state=4).as_matrix())
    x = (rotations.reshape(24, 9) + 0.2 * torch.randn(24, 9, dtype=torch.float64, generator=generator))
    x.requires_grad_(True)
    upstream = torch.randn(24, 3, 3, dtype=torch.float64, generator=generator) * 3
    RPMG.apply(x, tau, lam).backward(upstream)
    expected = rpmg_gradient_numpy(x.detach().numpy(), upstream.numpy(), tau, lam)
    np.testing.assert_allclose(x.grad.numpy(), expected, atol=1e-10, rtol=1e-8)


def test_rodrigues_uses_the_upstream_normalisation():
    w = torch.tensor([[1e-3, -2e-3, 5e-4], [0.3, 0.1, -0.2]], dtype=torch.float64)
    for vector, rotation in zip(w.numpy(), rodrigues(w).numpy()):
        k = skew(vector / (np.linalg.norm(vector) + 0.001))
        theta = np.linalg.norm(vector)
        np.testing.assert_allclose(rotation, np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k, atol=1e-15)
    exact = Rotation.from_rotvec(w[0].numpy()).as_matrix()
    assert np.abs(rodrigues(w)[0].numpy() - exact).max() > 1e-4  # the small step is shrunk, as upstream


def test_zero_gradient_for_an_exact_rotation_at_its_goal():
    x = torch.tensor(Rotation.random(4, random_state=5).as_matrix()).reshape(4, 9).requires_grad_(True)
    RPMG.apply(x, 0.25, 0.01).backward(torch.zeros(4, 3, 3, dtype=torch.float64))
    assert x.grad.abs().max() < 1e-12


def test_gradient_steps_reduce_the_loss_through_euler_angles():
    generator = torch.Generator().manual_seed(6)
    target = euler_to_matrix_torch(torch.randn(8, 3, generator=generator) * 0.2)
    euler = (torch.randn(8, 3, generator=generator) * 0.2).requires_grad_(True)
    optimizer = torch.optim.SGD([euler], lr=0.05)
    losses = []
    for _ in range(30):
        optimizer.zero_grad()
        predicted = rpmg_rotation(euler_to_matrix_torch(euler).reshape(-1, 9))
        loss = (predicted - target).abs().sum()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.15 * losses[0]


def test_wrapper_shapes_and_errors():
    x = torch.randn(2, 5, 9)
    assert rpmg_rotation(x).shape == (2, 5, 3, 3)
    with pytest.raises(ValueError, match=r'expects \(\.\.\., 9\), got \(4, 6\)'):
        rpmg_rotation(torch.randn(4, 6))


@pytest.mark.skipif(not torch.cuda.is_available(), reason='no CUDA device')
def test_cuda_matches_cpu():
    x = torch.randn(64, 9, dtype=torch.float64)
    upstream = torch.randn(64, 3, 3, dtype=torch.float64)
    grads = []
    for device in ('cpu', 'cuda'):
        xd = x.to(device).requires_grad_(True)
        out = rpmg_rotation(xd)
        out.backward(upstream.to(device))
        assert out.device.type == device and xd.grad.device.type == device
        grads.append(xd.grad.cpu())
    torch.testing.assert_close(grads[0], grads[1], atol=1e-9, rtol=1e-7)
