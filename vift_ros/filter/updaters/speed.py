"""Forward speed, from a learned inertial cue or a visual network: ``(C R^T v)_x = speed`` with standard deviation
``sigma``; from a sensor with its own scale (``scaled``): ``s (C (R^T v + w x l))_x``, where the accelerometer makes
that scale ``s`` observable. A speed does not observe the attitude, the gyro bias or the misalignment: its gain
corrects only the velocity, the accelerometer bias, the lever arm and the scale (``SPEED_CORRECTS``), so a speed
measurement never rotates the car."""
from __future__ import annotations

import numpy as np

from vift_ros.filter.state import BA, LA, SC, VE, FilterState
from vift_ros.filter.update import ekf_update
from vift_ros.filter.updaters.nonholonomic import car_velocity


SPEED_CORRECTS = np.r_[VE, BA, LA, SC]  # error-state rows a speed update may change


def speed_variance(state: FilterState) -> float:
    """Variance of the forward car-frame speed."""
    _, H = car_velocity(state)
    return float(H[0] @ state.P @ H[0])


def update_speed(state: FilterState, speed: float, sigma: float, scaled: bool = False,
                 gate: float | None = None, cue: str = 'speed') -> float:
    """The forward car speed measured as ``speed`` (m/s, std ``sigma``); ``scaled``: by a sensor whose scale is the
    state ``s``; ``gate``: the NIS above which it is rejected (default: the chi-square test of
    :func:`~vift_ros.filter.update.ekf_update`); ``cue`` names it in the counts.
    Returns the NIS."""
    vc, H = car_velocity(state)
    if not scaled:
        return ekf_update(state, np.array([speed - vc[0]]), H[:1], np.array([sigma ** 2]), cue, gate, SPEED_CORRECTS)
    h = state.scale * H[:1]
    h[0, SC] = vc[0]
    return ekf_update(state, np.array([speed - state.scale * vc[0]]), h, np.array([sigma ** 2]), cue, gate,
                      SPEED_CORRECTS)


__all__ = ['speed_variance', 'update_speed']
