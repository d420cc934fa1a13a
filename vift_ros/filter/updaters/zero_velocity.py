"""Zero-velocity update (ZUPT) while the car is stopped: ``v = 0`` and, while the rate stays small, ``w - bg = 0``
(the gyro then measures its bias); standard deviations ``zupt_vel`` (m/s) and ``zupt_gyro`` (rad/s)."""
from __future__ import annotations

import numpy as np

from vift_ros.filter.state import BG, N_AUG, VE, FilterState
from vift_ros.filter.update import ekf_update


def update_zero_velocity(state: FilterState, gyro: np.ndarray | None = None) -> float:
    """``v = 0`` (world); with ``gyro`` (3,) the rate also measures the gyro bias. Returns the NIS."""
    c = state.config
    if gyro is None:
        H = np.zeros((3, N_AUG))
        H[:, VE] = np.eye(3)
        return ekf_update(state, -state.v, H, np.full(3, c.zupt_vel ** 2), 'zero_velocity')
    H = np.zeros((6, N_AUG))
    H[0:3, VE] = np.eye(3)
    H[3:6, BG] = np.eye(3)
    residual = np.concatenate([-state.v, np.asarray(gyro) - state.bg])
    return ekf_update(state, residual, H, np.concatenate([np.full(3, c.zupt_vel ** 2), np.full(3, c.zupt_gyro ** 2)]),
                      'zero_velocity')


__all__ = ['update_zero_velocity']
