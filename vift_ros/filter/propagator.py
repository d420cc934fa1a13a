"""Strapdown propagation of the filter between two IMU rows (trapezoidal rule on the rate and specific force):
``R <- R Exp((w - bg) dt)``, ``a = R (f - ba) + g``, ``p <- p + v dt + a dt^2 / 2``, ``v <- v + a dt``, with the
covariance moved by the linearised error dynamics plus the process noise."""
from __future__ import annotations

import numpy as np

from vift_ros.filter.state import BA, BG, N_AUG, PO, TH, VE, FilterState
from vift_ros.geometry import skew, so3_exp

_NOISE_DIAGONAL = np.r_[0:6, 9:15, 21] * (N_AUG + 1)  # flat indices of P's attitude, velocity, bias, scale
_I3 = np.eye(3)


def propagate(state: FilterState, w0: np.ndarray, w1: np.ndarray, f0: np.ndarray, f1: np.ndarray, dt: float) -> None:
    """One step between two IMU rows (rates ``w0, w1``, specific forces ``f0, f1``) of length ``dt``."""
    s, c = state, state.config
    w = 0.5 * (w0 + w1) - s.bg
    s.omega = w1 - s.bg
    R0 = s.R
    R1 = R0 @ so3_exp(w * dt)
    a0 = R0 @ (f0 - s.ba)
    a1 = R1 @ (f1 - s.ba)
    acc = 0.5 * (a0 + a1) + s.g
    s.p = s.p + s.v * dt + 0.5 * acc * dt * dt
    s.v = s.v + acc * dt
    s.R = R1
    Rm = 0.5 * (R0 + R1)
    fw = 0.5 * (a0 + a1)
    # F = I + G, G = A dt: nonzero only in the rows of attitude, velocity, position and the columns of the 15
    # navigation states (misalignment and clone are constant); F P F^T = A + A G^T with A = P + G P.
    G = np.zeros((9, 15))
    G[TH, BG] = -Rm * dt
    G[VE, TH] = -skew(fw) * dt
    G[VE, BA] = -Rm * dt
    G[PO, VE] = _I3 * dt
    G[PO, TH] = -0.5 * dt * dt * skew(fw)
    P = s.P.copy()
    P[:9] += G @ s.P[:15]
    P[:, :9] += P[:, :15] @ G.T
    # process noise on the diagonal (world-side attitude noise: R n R^T with isotropic n = isotropic)
    gyro, accel, gyro_walk, accel_walk = c.gyro_noise ** 2, c.accel_noise ** 2, c.gyro_bias_walk ** 2, \
        c.accel_bias_walk ** 2
    P.flat[_NOISE_DIAGONAL] += dt * np.array([gyro, gyro, gyro, accel, accel, accel, gyro_walk, gyro_walk,
                                              gyro_walk, accel_walk, accel_walk, accel_walk,
                                              c.visual_scale_walk ** 2])
    s.P = P


__all__ = ['propagate']
