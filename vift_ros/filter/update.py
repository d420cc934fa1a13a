"""The EKF update every measurement goes through: Joseph form on the augmented covariance, the NIS returned, and a
chi-square gate that rejects a measurement whose NIS exceeds it (nothing changes then)."""
from __future__ import annotations

import numpy as np

from vift_ros.filter.state import N_AUG, N_STATE, PO, FilterState

_I_AUG = np.eye(N_AUG)


def ekf_update(state: FilterState, residual: np.ndarray, H: np.ndarray, noise_var: np.ndarray,
               gate: float | None = None) -> float:
    """Update ``state`` with ``residual`` (m,), Jacobian ``H`` (m, N_AUG) and noise variances (m,); returns the
    NIS ``residual^T S^-1 residual``. With a ``gate``, a measurement whose NIS exceeds it is an outlier and is not
    applied. ``config.correct_position`` False: the gain leaves position and the clone alone (suboptimal, the
    covariance still exact with the Joseph form)."""
    P = state.P
    PHt = P @ H.T
    S = H @ PHt + np.diag(noise_var)
    S_inv = np.linalg.inv(S)
    nis = float(residual @ S_inv @ residual)
    if gate is not None and nis > gate:
        return nis
    K = PHt @ S_inv
    if not state.config.correct_position:
        K[PO] = 0.0
        K[N_STATE:] = 0.0
    dx = K @ residual
    IKH = _I_AUG - K @ H
    state.P = IKH @ P @ IKH.T + (K * noise_var) @ K.T
    state.P = 0.5 * (state.P + state.P.T)
    state.inject(dx)
    return nis


__all__ = ['ekf_update']
