"""The filter's state: the nominal navigation state, the error covariance with its stochastic clone, and what is
read from them (the relative pose covariance between two frames, the position covariance).

Frames: world ``w`` is local-level (z up, gravity ``(0, 0, -g)``), its yaw and origin fixed by the start; the IMU
axes are the vehicle's (x forward, y left, z up, as the KITTI ``.mat`` rows); the car frame ``c`` differs from the
IMU by a small unknown rotation ``C = R_car_imu`` (the IMU-car misalignment, estimated).

Nominal state: attitude ``R = R_w_imu``, velocity ``v`` (world), position ``p`` (world), gyro bias ``bg``,
accelerometer bias ``ba``, misalignment ``C``, lever arm ``l`` (IMU axes: from the IMU to the point of the car whose
velocity obeys the constraints, the rear axle), the scale ``s`` of an external speed sensor (a visual network's
metric scale: it measures ``s`` times the speed; 1 and fixed unless ``visual_scale_sigma`` > 0). Error state (22):
``[dtheta, dv, dp, dbg, dba, dphi, dl, ds]`` with ``R_true = Exp(dtheta) R`` (world-side attitude error),
``C_true = Exp(dphi) C``, the rest additive. Six more error components clone ``[dtheta, dp]`` at the last frame
(stochastic cloning) so the covariance of the relative pose between two frames comes out exactly
(:meth:`FilterState.relative_covariance`).
"""
from __future__ import annotations

import numpy as np

from vift_ros.filter.config import EKFConfig
from vift_ros.geometry import orthonormalise, skew, so3_exp

N_STATE = 22
N_CLONE = 6
N_AUG = N_STATE + N_CLONE
TH, VE, PO, BG, BA, MI, LA, SC, CT, CP = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15),
                                          slice(15, 18), slice(18, 21), slice(21, 22), slice(22, 25), slice(25, 28))


class FilterState:
    """Nominal state, covariance ``P`` (``N_AUG`` square) and the clone of the last frame's pose."""

    def __init__(self, config: EKFConfig | None = None, counts: dict[str, list[int]] | None = None) -> None:
        self.config = config or EKFConfig()
        self.counts = {} if counts is None else counts  # cue -> [accepted, rejected] updates (ekf_update)
        self.R = np.eye(3)
        self.v = np.zeros(3)
        self.p = np.zeros(3)
        self.bg = np.zeros(3)
        self.ba = np.zeros(3)
        self.C = np.eye(3)
        self.lever = np.zeros(3)
        self.scale = 1.0  # of the external speed sensor
        self.omega = np.zeros(3)  # latest bias-corrected angular rate (for the lever arm)
        self.P = np.zeros((N_AUG, N_AUG))
        self.g = np.array([0.0, 0.0, -self.config.gravity])
        self._clone_R = np.eye(3)
        self._clone_p = np.zeros(3)

    @staticmethod
    def level(specific_force: np.ndarray) -> np.ndarray:
        """``R_w_imu`` with zero yaw whose z axis is along the mean specific force (gravity reaction)."""
        f = np.asarray(specific_force, dtype=np.float64).reshape(-1, 3).mean(axis=0)
        roll = np.arctan2(f[1], f[2])
        pitch = np.arctan2(-f[0], np.hypot(f[1], f[2]))
        cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        return ry @ rx

    def initialise(self, rot: np.ndarray, speed: float = 0.0, speed_sigma: float | None = None,
                   roll_pitch_sigma: float | None = None) -> None:
        """Start at the origin with attitude ``rot``, velocity ``speed`` along the IMU x axis; yaw has no
        uncertainty (the start defines the world frame)."""
        c = self.config
        self.R = np.array(rot, dtype=np.float64)
        self.v = self.R @ np.array([speed, 0.0, 0.0])
        self.p = np.zeros(3)
        self.bg, self.ba, self.C, self.lever, self.scale = np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), 1.0
        sig = np.zeros(N_STATE)
        sig[0:2] = c.init_roll_pitch if roll_pitch_sigma is None else roll_pitch_sigma
        fwd = c.init_speed if speed_sigma is None else speed_sigma
        vel_cov = self.R @ np.diag([fwd ** 2, c.init_vel_other ** 2, c.init_vel_other ** 2]) @ self.R.T
        sig[BG], sig[BA], sig[MI] = c.init_gyro_bias, c.init_accel_bias, c.init_misalignment
        sig[LA] = c.init_lever_arm
        sig[SC] = c.visual_scale_sigma
        self.P = np.zeros((N_AUG, N_AUG))
        self.P[:N_STATE, :N_STATE] = np.diag(sig ** 2)
        self.P[VE, VE] = vel_cov
        self.clone()

    def inject(self, dx: np.ndarray) -> None:
        """Fold an error estimate (``N_AUG``,) into the nominal state (clone components: into the clone)."""
        self.R = orthonormalise(so3_exp(dx[TH]) @ self.R)
        self.v = self.v + dx[VE]
        self.p = self.p + dx[PO]
        self.bg = self.bg + dx[BG]
        self.ba = self.ba + dx[BA]
        self.C = orthonormalise(so3_exp(dx[MI]) @ self.C)
        self.lever = self.lever + dx[LA]
        self.scale = float(self.scale + dx[SC][0])
        self._clone_R = orthonormalise(so3_exp(dx[CT]) @ self._clone_R)
        self._clone_p = self._clone_p + dx[CP]

    def clone(self) -> None:
        """Mark the current pose as the start of a new relative pose (copy its error into the clone slots)."""
        self._clone_R, self._clone_p = self.R.copy(), self.p.copy()
        keep = np.r_[0:3, 6:9]
        P = self.P
        P[N_STATE:, :] = P[keep, :]
        P[:, N_STATE:] = P[:, keep]
        P[N_STATE:, N_STATE:] = P[np.ix_(keep, keep)]

    def relative_covariance(self) -> np.ndarray:
        """Covariance (6, 6) of the relative pose clone -> now in IMU axes: ``[rotation (end frame), translation
        (start frame)]``, the rotation error right-multiplied (``R_rel_true = R_rel Exp(e)``)."""
        R0, p0, R1, p1 = self._clone_R, self._clone_p, self.R, self.p
        J = np.zeros((6, N_AUG))
        J[0:3, TH] = R1.T
        J[0:3, CT] = -R1.T
        J[3:6, PO] = R0.T
        J[3:6, CP] = -R0.T
        J[3:6, CT] = R0.T @ skew(p1 - p0)
        cov = J @ self.P @ J.T
        return 0.5 * (cov + cov.T)

    @property
    def clone_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self._clone_R.copy(), self._clone_p.copy()

    @property
    def position_covariance(self) -> np.ndarray:
        cov = self.P[PO, PO]
        return 0.5 * (cov + cov.T)

    @property
    def forward_speed(self) -> float:
        """The car-frame forward speed ``(C R^T v)_x`` (m/s)."""
        return float((self.C @ self.R.T @ self.v)[0])

    def state_dict(self) -> dict:
        return {'R': self.R.copy(), 'v': self.v.copy(), 'p': self.p.copy(), 'bg': self.bg.copy(),
                'ba': self.ba.copy(), 'C': self.C.copy(), 'lever': self.lever.copy(), 'scale': self.scale,
                'P': self.P.copy()}


__all__ = ['BA', 'BG', 'CP', 'CT', 'LA', 'MI', 'N_AUG', 'N_CLONE', 'N_STATE', 'PO', 'SC', 'TH', 'VE', 'FilterState']
