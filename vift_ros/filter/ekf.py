"""Error-state EKF for a car-mounted IMU: strapdown propagation with biases, vehicle constraints as measurements.

Frames: world ``w`` is local-level (z up, gravity ``(0, 0, -g)``), its yaw and origin fixed by the start; the IMU
axes are the vehicle's (x forward, y left, z up, as the KITTI ``.mat`` rows); the car frame ``c`` differs from the
IMU by a small unknown rotation ``C = R_car_imu`` (the IMU-car misalignment, estimated).

Nominal state: attitude ``R = R_w_imu``, velocity ``v`` (world), position ``p`` (world), gyro bias ``bg``,
accelerometer bias ``ba``, misalignment ``C``, lever arm ``l`` (IMU axes: from the IMU to the point of the car whose
velocity obeys the constraints, the rear axle), the scale ``s`` of an external speed sensor (a visual network's
metric scale: it measures ``s`` times the speed; 1 and fixed unless ``visual_scale_sigma`` > 0). Error state (22):
``[dtheta, dv, dp, dbg, dba, dphi, dl, ds]`` with
``R_true = Exp(dtheta) R`` (world-side attitude error), ``C_true = Exp(dphi) C``, the rest additive. Six more
error components clone ``[dtheta, dp]`` at the last frame (stochastic cloning) so the covariance of the relative
pose between two frames comes out exactly (:meth:`InertialEKF.relative_covariance`).

Propagation per IMU sample (trapezoidal rule on the rate and specific force between two rows):
``R <- R Exp((w - bg) dt)``, ``a = R (f - ba) + g``, ``p <- p + v dt + a dt^2 / 2``, ``v <- v + a dt``.

Measurements:
- non-holonomic constraint (NHC): the car-frame velocity ``C (R^T v + w x l)`` has zero lateral (y) and vertical (z)
  components, with standard deviations ``nhc_lat`` / ``nhc_up`` (fixed, or per frame from a learned model);
- zero-velocity update (ZUPT) while stopped: ``v = 0`` and ``w - bg = 0`` (the gyro then measures its bias);
- forward speed (optional, learned): ``(C R^T v)_x = s`` with standard deviation ``sigma_s``; from a sensor with
  its own scale (``scaled``): ``s (C R^T v + w x l)_x``, where the accelerometer makes that scale observable.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

N_STATE = 22
N_CLONE = 6
N_AUG = N_STATE + N_CLONE
TH, VE, PO, BG, BA, MI, LA, SC, CT, CP = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15),
                                          slice(15, 18), slice(18, 21), slice(21, 22), slice(22, 25), slice(25, 28))
_NOISE_DIAGONAL = np.r_[0:6, 9:15, 21] * (N_AUG + 1)  # flat indices of P's attitude, velocity, bias, scale
_I3, _I_AUG = np.eye(3), np.eye(N_AUG)


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (3,) -> matrix (3, 3)."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    angle = math.sqrt(x * x + y * y + z * z)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    if angle < 1e-8:
        return _I3 + k + 0.5 * (k @ k)
    return _I3 + (math.sin(angle) / angle) * k + ((1.0 - math.cos(angle)) / (angle * angle)) * (k @ k)


def so3_log(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,)."""
    cos = np.clip((np.trace(rot) - 1.0) * 0.5, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if angle < 1e-6:
        return 0.5 * w
    if np.pi - angle < 1e-4:  # near pi: from the diagonal
        axis = np.sqrt(np.maximum((np.diag(rot) + 1.0) * 0.5, 0.0))
        axis *= np.sign(w + (w == 0))
        return angle * axis / np.linalg.norm(axis)
    return angle / (2.0 * np.sin(angle)) * w


def orthonormalise(rot: np.ndarray) -> np.ndarray:
    """The nearest rotation (polar factor) of ``rot``: one Newton step where it is orthonormal to 1e-6 (as after a
    product of rotations; exact to rounding there), else the SVD."""
    gram = rot.T @ rot
    if np.abs(gram - _I3).max() < 1e-6:
        return rot @ (1.5 * _I3 - 0.5 * gram)
    u, _, vt = np.linalg.svd(rot)
    return u @ vt


@dataclass
class EKFConfig:
    """Noise parameters (SI units), start-up uncertainty and timing of :class:`InertialEKF` and the engine.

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
    zupt_max_speed: float = 0.5
    zupt_gyro_max: float = 0.01  # the rate measures the gyro bias only while |w| stays below this (rad/s)  # a detected stop is applied only while the filter's speed is below (m/s)
    stop_gyro: float = 0.0  # fixed stop detector: |w| below this (rad/s)... (0 disables; see engine)
    stop_accel_std: float = 0.0  # ... and per-interval specific-force std below this (m/s^2)
    imu_time_offset: float = 0.0  # a property of the data (KITTI .mat: vift_ros.data.kitti), not of the filter
    cov_scale_rot: float = 1.0  # output calibration: relative rotation covariance x this
    cov_scale_trans: float = 1.0  # relative translation covariance x this
    cov_scale_pos: float = 1.0  # absolute position covariance x this
    visual_scale_sigma: float = 0.0  # initial std of the speed sensor's scale (0: the scale stays 1)
    visual_scale_walk: float = 0.0  # its random walk (1/sqrt(s))
    extras: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> 'EKFConfig':
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f'unknown EKFConfig keys: {sorted(unknown)}')
        return cls(**values)


class InertialEKF:
    """The filter. Call :meth:`initialise`, then :meth:`propagate` per IMU sample and the update methods."""

    def __init__(self, config: EKFConfig | None = None) -> None:
        self.config = config or EKFConfig()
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

    # ----------------------------------------------------------------------------------------------- start-up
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
        """Start at the origin with attitude ``rot``, velocity ``speed`` along the IMU x axis."""
        c = self.config
        self.R = np.array(rot, dtype=np.float64)
        self.v = self.R @ np.array([speed, 0.0, 0.0])
        self.p = np.zeros(3)
        self.bg, self.ba, self.C, self.lever, self.scale = np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), 1.0
        sig = np.zeros(N_STATE)
        sig[0:2] = c.init_roll_pitch if roll_pitch_sigma is None else roll_pitch_sigma  # yaw: the world frame is defined by the start, no uncertainty
        fwd = c.init_speed if speed_sigma is None else speed_sigma
        vel_cov = self.R @ np.diag([fwd ** 2, c.init_vel_other ** 2, c.init_vel_other ** 2]) @ self.R.T
        sig[BG], sig[BA], sig[MI] = c.init_gyro_bias, c.init_accel_bias, c.init_misalignment
        sig[LA] = c.init_lever_arm
        sig[SC] = c.visual_scale_sigma
        self.P = np.zeros((N_AUG, N_AUG))
        self.P[:N_STATE, :N_STATE] = np.diag(sig ** 2)
        self.P[VE, VE] = vel_cov
        self.clone()

    # ----------------------------------------------------------------------------------------------- propagation
    def propagate(self, w0: np.ndarray, w1: np.ndarray, f0: np.ndarray, f1: np.ndarray, dt: float) -> None:
        """One step between two IMU rows (rates ``w0, w1``, specific forces ``f0, f1``) of length ``dt``."""
        c = self.config
        w = 0.5 * (w0 + w1) - self.bg
        self.omega = w1 - self.bg
        R0 = self.R
        R1 = R0 @ so3_exp(w * dt)
        a0 = R0 @ (f0 - self.ba)
        a1 = R1 @ (f1 - self.ba)
        acc = 0.5 * (a0 + a1) + self.g
        self.p = self.p + self.v * dt + 0.5 * acc * dt * dt
        self.v = self.v + acc * dt
        self.R = R1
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
        P = self.P.copy()
        P[:9] += G @ self.P[:15]
        P[:, :9] += P[:, :15] @ G.T
        # process noise on the diagonal (world-side attitude noise: R n R^T with isotropic n = isotropic)
        gyro, accel, gyro_walk, accel_walk = c.gyro_noise ** 2, c.accel_noise ** 2, c.gyro_bias_walk ** 2, \
            c.accel_bias_walk ** 2
        P.flat[_NOISE_DIAGONAL] += dt * np.array([gyro, gyro, gyro, accel, accel, accel, gyro_walk, gyro_walk,
                                                  gyro_walk, accel_walk, accel_walk, accel_walk,
                                                  c.visual_scale_walk ** 2])
        self.P = P

    # ----------------------------------------------------------------------------------------------- updates
    def _update(self, residual: np.ndarray, H: np.ndarray, noise_var: np.ndarray, gate: float | None = None
                ) -> float:
        """Joseph-form EKF update on the augmented covariance; returns the NIS (residual^T S^-1 residual). With a
        ``gate``, a measurement whose NIS exceeds it is an outlier: nothing changes."""
        P = self.P
        PHt = P @ H.T
        S = H @ PHt + np.diag(noise_var)
        S_inv = np.linalg.inv(S)
        nis = float(residual @ S_inv @ residual)
        if gate is not None and nis > gate:
            return nis
        K = PHt @ S_inv
        if not self.config.correct_position:  # a suboptimal gain, still exact covariance with the Joseph form
            K[PO] = 0.0
            K[N_STATE:] = 0.0
        dx = K @ residual
        IKH = _I_AUG - K @ H
        self.P = IKH @ P @ IKH.T + (K * noise_var) @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        self._inject(dx)
        return nis

    def _inject(self, dx: np.ndarray) -> None:
        """Fold the error estimate into the nominal state (clone components: into the clone)."""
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

    def car_velocity_jacobian(self) -> tuple[np.ndarray, np.ndarray]:
        """``(C (R^T v + w x l), its Jacobian)`` (3,), (3, N_AUG) (the gyro-bias path through ``w`` is ignored)."""
        u = self.R.T @ self.v + skew(self.omega) @ self.lever  # (np.cross costs 20x more on 3-vectors)
        vc = self.C @ u
        CRt = self.C @ self.R.T
        H = np.zeros((3, N_AUG))
        H[:, TH] = CRt @ skew(self.v)
        H[:, VE] = CRt
        H[:, MI] = -skew(vc)
        H[:, LA] = self.C @ skew(self.omega)
        return vc, H

    def update_nhc(self, sigma_lat: float, sigma_up: float) -> float:
        vc, H = self.car_velocity_jacobian()
        return self._update(-vc[1:], H[1:], np.array([sigma_lat ** 2, sigma_up ** 2]))

    def speed_variance(self) -> float:
        """Variance of the forward car-frame speed."""
        _, H = self.car_velocity_jacobian()
        return float(H[0] @ self.P @ H[0])

    def update_speed(self, speed: float, sigma: float, scaled: bool = False, gate: float | None = None) -> float:
        """The forward car speed measured as ``speed`` (m/s, std ``sigma``); ``scaled``: by a sensor whose scale
        is the state ``s`` (it measures ``s`` times the speed); ``gate``: the NIS above which it is rejected
        (:meth:`_update`). Returns the NIS."""
        vc, H = self.car_velocity_jacobian()
        if not scaled:
            return self._update(np.array([speed - vc[0]]), H[:1], np.array([sigma ** 2]), gate)
        h = self.scale * H[:1]
        h[0, SC] = vc[0]
        return self._update(np.array([speed - self.scale * vc[0]]), h, np.array([sigma ** 2]), gate)

    def update_zero_velocity(self, gyro: np.ndarray | None = None) -> float:
        """``v = 0`` (world); with ``gyro`` (3,) the rate also measures the gyro bias (``w - bg = 0``)."""
        c = self.config
        if gyro is None:
            H = np.zeros((3, N_AUG))
            H[:, VE] = np.eye(3)
            return self._update(-self.v, H, np.full(3, c.zupt_vel ** 2))
        H = np.zeros((6, N_AUG))
        H[0:3, VE] = np.eye(3)
        H[3:6, BG] = np.eye(3)
        residual = np.concatenate([-self.v, np.asarray(gyro) - self.bg])
        return self._update(residual, H, np.concatenate([np.full(3, c.zupt_vel ** 2), np.full(3, c.zupt_gyro ** 2)]))

    # ----------------------------------------------------------------------------------------------- frames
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

    def state_dict(self) -> dict:
        return {'R': self.R.copy(), 'v': self.v.copy(), 'p': self.p.copy(), 'bg': self.bg.copy(),
                'ba': self.ba.copy(), 'C': self.C.copy(), 'lever': self.lever.copy(), 'scale': self.scale,
                'P': self.P.copy()}


__all__ = ['EKFConfig', 'InertialEKF', 'N_AUG', 'N_STATE', 'orthonormalise', 'skew', 'so3_exp', 'so3_log']
