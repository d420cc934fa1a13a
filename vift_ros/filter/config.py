"""EKFConfig: the noise, start-up uncertainty, update schedule and output calibration of the inertial filter."""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np


# The IMU's noise by its Kalibr / OpenVINS imu.yaml names (continuous time, SI units) -> the EKFConfig fields
IMU_NOISE = {'accelerometer_noise_density': 'accel_noise',   # m/s^2/sqrt(Hz)
             'accelerometer_random_walk': 'accel_bias_walk',  # m/s^3/sqrt(Hz)
             'gyroscope_noise_density': 'gyro_noise',         # rad/s/sqrt(Hz)
             'gyroscope_random_walk': 'gyro_bias_walk'}       # rad/s^2/sqrt(Hz)


@dataclass
class EKFConfig:
    """Noise parameters (SI units), start-up uncertainty and timing of the filter and its engine.

    Continuous-time densities: ``gyro_noise`` rad/s/sqrt(Hz), ``accel_noise`` m/s^2/sqrt(Hz), bias random walks
    ``gyro_bias_walk`` rad/s^2/sqrt(Hz), ``accel_bias_walk`` m/s^3/sqrt(Hz); measurement standard deviations in m/s
    (``nhc_*``, ``zupt_vel``) and rad/s (``zupt_gyro``). ``imu_time_offset`` (s): an IMU row stamped ``tau``
    measures the motion at ``tau + imu_time_offset`` (negative = the IMU is late); the engine outputs poses at the
    frame stamps on the motion's timeline. ``nhc_every``: apply the NHC every that many IMU samples.
    """

    gravity: float = 9.81
    gyro_noise: float = 5e-3  # values tuned on 00 01 02 08 09 (tools/inertial_study.py)
    accel_noise: float = 0.15
    gyro_bias_walk: float = 1e-5
    accel_bias_walk: float = 1e-3
    init_roll_pitch: float = np.radians(1.0)
    init_speed: float = 10.0
    init_vel_other: float = 0.5
    init_gyro_bias: float = np.radians(0.02)
    init_accel_bias: float = 0.05
    init_misalignment: float = np.radians(1.0)
    init_lever_arm: float = 1.0
    nhc_lat: float = 0.6
    nhc_up: float = 2.0
    nhc_every: int = 2
    zupt_vel: float = 0.02
    zupt_gyro: float = 1e-3
    correct_position: bool = False  # False: updates leave position (and the clone) alone, p integrates v only
    speed_init_late: bool = False  # initial speed cue applied once the cue's window is full (not at frame 1)
    speed_gate: bool = True  # a learned speed is used only while the filter's own speed is less certain than it
    zupt_max_speed: float = 0.5  # a detected stop is applied only while the filter's speed is below this (m/s)
    zupt_gyro_max: float = 0.01  # the rate measures the gyro bias only while |w| stays below this (rad/s)
    stop_gyro: float = 0.0  # fixed stop detector: |w| below this (rad/s)... (0 disables)
    stop_accel_std: float = 0.0  # ... and per-interval specific-force std below this (m/s^2)
    imu_time_offset: float = 0.0  # a property of the data (KITTI .mat: vift_ros.data.kitti), not of the filter
    cov_scale_rot: float = 1.0  # output calibration: relative rotation covariance x this
    cov_scale_trans: float = 1.0  # relative translation covariance x this
    cov_scale_pos: float = 1.0  # absolute position covariance x this
    visual_scale_sigma: float = 0.0  # initial std of the speed sensor's scale (0: the scale stays 1)
    visual_scale_walk: float = 0.0  # its random walk (1/sqrt(s))
    gate_probability: float = 0.99  # every update's innovation test: rejected above this chi-square quantile (0: off)
    extras: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    def with_imu_noise(self, values: Mapping[str, float]) -> EKFConfig:
        """This configuration with the IMU noise of ``values`` (names of :data:`IMU_NOISE`) in place of its own;
        ValueError for an unknown name or a value that is not a positive finite number."""
        updates = {}
        for name, value in values.items():
            if name not in IMU_NOISE:
                raise ValueError(f'unknown IMU noise {name!r}; one of {", ".join(IMU_NOISE)}')
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f'{name} must be a positive number, got {value!r}')
            updates[IMU_NOISE[name]] = float(value)
        return replace(self, **updates)

    @classmethod
    def from_dict(cls, values: dict) -> EKFConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f'unknown EKFConfig keys: {sorted(unknown)}')
        return cls(**values)


__all__ = ['IMU_NOISE', 'EKFConfig']
