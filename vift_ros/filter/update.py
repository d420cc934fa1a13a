"""The EKF update every measurement goes through: Joseph form on the augmented covariance, an innovation test
(chi-square, the NIS against ``config.gate_probability``'s quantile, or a measurement's own gate) that rejects an
outlier (nothing changes then), the accepted / rejected count of each cue, and the state rows a measurement may
correct (what it observes), as OpenVINS and robot_localization gate theirs."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from vift_ros.filter.state import N_AUG, N_STATE, PO, FilterState

_I_AUG = np.eye(N_AUG)


@lru_cache(maxsize=64)
def chi2_gate(probability: float, dof: int) -> float:
    """The NIS above which a ``dof``-dimensional innovation is rejected at ``probability`` (0: never, inf)."""
    return float(chi2.ppf(probability, dof)) if probability > 0 else float('inf')


def ekf_update(state: FilterState, residual: np.ndarray, H: np.ndarray, noise_var: np.ndarray, cue: str,
               gate: float | None = None, corrects: np.ndarray | None = None) -> float:
    """Update ``state`` with ``residual`` (m,), Jacobian ``H`` (m, N_AUG) and noise variances (m,); returns the
    NIS ``residual^T S^-1 residual``. ``cue`` names the measurement in ``state.counts``. A measurement whose NIS
    exceeds ``gate`` (default: the chi-square quantile of ``config.gate_probability`` for m dimensions) is an
    outlier and is not applied. ``corrects``: the error-state rows the gain may change (None: all); position and
    the clone change only with ``config.correct_position``. Suboptimal gains keep the covariance exact with the
    Joseph form."""
    P = state.P
    PHt = P @ H.T
    S = H @ PHt + np.diag(noise_var)
    S_inv = np.linalg.inv(S)
    nis = float(residual @ S_inv @ residual)
    limit = chi2_gate(state.config.gate_probability, len(residual)) if gate is None else gate
    counts = state.counts.setdefault(cue, [0, 0])  # [accepted, rejected]
    rejected = nis > limit
    counts[1 if rejected else 0] += 1
    if rejected:
        return nis
    K = PHt @ S_inv
    if corrects is not None:
        keep = np.zeros(N_AUG, dtype=bool)
        keep[corrects] = True
        K[~keep] = 0.0
    if not state.config.correct_position:
        K[PO] = 0.0
        K[N_STATE:] = 0.0
    dx = K @ residual
    IKH = _I_AUG - K @ H
    state.P = IKH @ P @ IKH.T + (K * noise_var) @ K.T
    state.P = 0.5 * (state.P + state.P.T)
    state.inject(dx)
    return nis


__all__ = ['chi2_gate', 'ekf_update']
