"""Non-holonomic constraint (NHC): the car-frame velocity ``C (R^T v + w x l)`` has zero lateral (y) and vertical
(z) components, with standard deviations ``sigma_lat`` / ``sigma_up`` (fixed, or per frame from a learned model)."""
from __future__ import annotations

import numpy as np

from vift_ros.filter.state import LA, MI, N_AUG, TH, VE, FilterState
from vift_ros.filter.update import ekf_update
from vift_ros.geometry import skew


def car_velocity(state: FilterState) -> tuple[np.ndarray, np.ndarray]:
    """``(C (R^T v + w x l), its Jacobian)`` (3,), (3, N_AUG) (the gyro-bias path through ``w`` is ignored)."""
    s = state
    u = s.R.T @ s.v + skew(s.omega) @ s.lever  # (np.cross costs 20x more on 3-vectors)
    vc = s.C @ u
    CRt = s.C @ s.R.T
    H = np.zeros((3, N_AUG))
    H[:, TH] = CRt @ skew(s.v)
    H[:, VE] = CRt
    H[:, MI] = -skew(vc)
    H[:, LA] = s.C @ skew(s.omega)
    return vc, H


def update_nhc(state: FilterState, sigma_lat: float, sigma_up: float) -> float:
    """Zero lateral and vertical car velocity; returns the NIS."""
    vc, H = car_velocity(state)
    return ekf_update(state, -vc[1:], H[1:], np.array([sigma_lat ** 2, sigma_up ** 2]), 'nonholonomic')


__all__ = ['car_velocity', 'update_nhc']
