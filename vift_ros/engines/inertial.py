"""InertialOdometry: the streaming inertial engine, one frame interval at a time (beside StreamingVIO).

``push(stamp, imu)`` takes the frame stamp and the IMU rows of the interval since the previous frame (``n`` rows
``[ax, ay, az, wx, wy, wz]`` evenly spaced, both ends included, vehicle axes: 11 at KITTI's 100 Hz, or as many as
the IMU's own rate gives, 2 to ``MAX_ROWS_PER_INTERVAL``; the filter integrates every one, and its learned cues see
the 11 rows they were trained on, resampled by :func:`network_rows`) and returns an :class:`InertialStepResult`: the
relative pose ``[rx, ry, rz, tx, ty, tz]`` of the new camera frame in the previous one (KITTI camera axes, as
StreamingVIO), the absolute camera pose in the first frame's camera axes, and covariances.

No ground truth: the first interval levels the attitude from the mean specific force (gravity), yaw and position
start at zero; the initial speed comes from the learned cues when given (else 0 with a large uncertainty). The
time offset ``config.imu_time_offset`` is applied explicitly: poses are reported at the frame stamps on the motion's
timeline, i.e. at IMU time ``stamp - offset`` (extrapolated from the newest state with its rates when that lies in
the future, interpolated in the sample history when in the past). The packaged filter (``load_model('default')``,
:mod:`vift_ros.checkpoints.inertial`) keeps it at 0; on KITTI ``.mat`` data apply
:data:`vift_ros.data.kitti.KITTI_MAT_IMU_TIME_OFFSET_S`.

Optional ``cues``: an object with ``predict(rows (M, 6), dt) -> Cues`` that sees the causal IMU history (oldest
first, newest interval last) and returns learned constraint noise, a forward speed with its uncertainty and / or a
stop probability (:class:`Cues`); anything it leaves ``None`` falls back to the fixed configuration.
"""
from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from vift_ros.engines.base import EngineDefaults
from vift_ros.engines.precision import filter_precision
from vift_ros.engines.vift import check_stamp
from vift_ros.filter.config import EKFConfig
from vift_ros.filter.cues import Cues
from vift_ros.filter.propagator import propagate
from vift_ros.filter.state import PO, TH, FilterState
from vift_ros.filter.updaters.nonholonomic import update_nhc
from vift_ros.filter.updaters.road_plane import RoadPlaneSpeed, update_road_plane
from vift_ros.filter.updaters.speed import speed_variance, update_speed
from vift_ros.filter.updaters.zero_velocity import update_zero_velocity
from vift_ros.geometry import R_CAM_IMU, matrix_to_pose6, so3_exp, so3_log

ROWS_PER_INTERVAL = 11  # rows of a 0.1 s interval at KITTI's 100 Hz: what the learned cues and VIFT were trained on
MAX_ROWS_PER_INTERVAL = 201  # a 2 kHz IMU at 10 Hz frames
CUE_TICKS = ROWS_PER_INTERVAL - 1  # updates tied to IMU samples (zero velocity, non-holonomic) run at the 100 Hz pace
_CAM6 = np.zeros((6, 6))
_CAM6[:3, :3] = R_CAM_IMU
_CAM6[3:, 3:] = R_CAM_IMU


def network_rows(rows: np.ndarray, n: int = ROWS_PER_INTERVAL) -> np.ndarray:
    """``rows`` (m, 6), evenly spaced over an interval, as ``n`` evenly spaced rows for a network trained on them:
    ``rows`` itself when m == n; else row k is the mean of the piecewise-linear signal over the 1/(n - 1) of the
    interval centred on it (half of it at the ends), a box filter, so that a faster IMU does not alias."""
    rows = np.asarray(rows, dtype=np.float64)
    m = len(rows)
    if m == n:
        return rows
    dx = 1.0 / (m - 1)
    slope = np.diff(rows, axis=0) / dx
    area = np.concatenate([np.zeros((1, 6)), np.cumsum(0.5 * (rows[1:] + rows[:-1]) * dx, axis=0)])

    def integral(t: np.ndarray) -> np.ndarray:  # of the signal from 0 to t (each in [0, 1])
        idx = np.clip((t / dx).astype(np.int64), 0, m - 2)
        local = (t - idx * dx)[:, None]
        return area[idx] + rows[idx] * local + 0.5 * slope[idx] * local ** 2

    centres = np.linspace(0.0, 1.0, n)
    half = 0.5 / (n - 1)
    lo, hi = np.clip(centres - half, 0.0, 1.0), np.clip(centres + half, 0.0, 1.0)
    return (integral(hi) - integral(lo)) / (hi - lo)[:, None]


MetricSpeed = Callable[[np.ndarray, float, np.ndarray], RoadPlaneSpeed | None]


@dataclass(frozen=True)
class InertialStepResult:
    """One :meth:`InertialOdometry.push` after the first frame.

    ``rel_pose`` (6,) maps the new camera frame into the previous one; ``pose`` (4, 4) is the camera pose in the first
    frame's camera axes; ``rel_cov`` (6, 6) the covariance of the relative pose error ``[rotation vector (new camera
    frame, right perturbation), translation (previous camera frame)]``; ``pose_cov`` (6, 6) of the absolute pose
    error ``[rotation vector, position]``, both in the first camera frame's axes (left perturbation
    ``R_true = Exp(d) R``, the ROS PoseWithCovariance convention); ``position_cov`` (3, 3) its position block;
    ``speed`` (m/s) the filter's forward speed; ``stopped`` whether a
    zero-velocity update ran in this interval.
    """

    stamp: float
    rel_pose: np.ndarray
    pose: np.ndarray
    rel_cov: np.ndarray
    position_cov: np.ndarray
    pose_cov: np.ndarray
    speed: float
    stopped: bool
    latency_s: float
    warming_up: bool = False


class InertialOdometry(EngineDefaults):
    """Streaming error-state EKF odometry from the IMU alone (:class:`~vift_ros.engines.base.OdometryEngine`; no
    window). ``history`` intervals of rows are kept for ``cues``. :meth:`push` is the filter's one step per frame:
    propagation with the constraint updates between the IMU rows (:mod:`vift_ros.filter`), then the frame's speed
    measurements, then the clone of the new frame's pose."""

    modality = 'inertial'
    window = None
    applies_time_offset = True  # config.imu_time_offset: poses at the frame stamps, no later IMU needed
    precision = filter_precision('fp32')  # not a network: float64 whatever is asked (make_engine records the ask)

    def __init__(self, config: EKFConfig | None = None, cues=None, history: int = 10) -> None:
        self.config = config or EKFConfig()
        self.cues = cues
        self.history = int(history)
        self.imu_len = ROWS_PER_INTERVAL
        self.imu_own_rate = True  # any number of evenly spaced rows per interval: every IMU sample integrated
        self.camera_offset = np.zeros(3)  # the camera's optical centre in the IMU frame (body axes, m)
        self.update_counts: dict[str, list[int]] = {}  # cue -> [accepted, rejected], over resets
        self.reset()

    def reset(self) -> None:
        self.state = FilterState(self.config, self.update_counts)
        self._rows: deque[np.ndarray] = deque(maxlen=self.history)
        self._last_stamp: float | None = None
        self._initialised = False
        self._late_speed_done = False
        self._samples: deque[tuple] = deque(maxlen=2 * MAX_ROWS_PER_INTERVAL + 2)  # (tau, R, p, v, w, a)
        self._pending_stamps: list[float] = []  # frame stamps whose pose is not out yet (positive offsets)
        self._prev_T: np.ndarray | None = None
        self._ref_inv: np.ndarray | None = None
        self._ref_rot_cam: np.ndarray | None = None
        self.frames = 0
        self.last_cues: Cues | None = None

    @property
    def last_stamp(self) -> float | None:
        return self._last_stamp

    @property
    def start_up(self) -> np.ndarray | None:
        """Up (against gravity) in the first frame's camera axes: the filter's world is local-level."""
        return None if self._ref_rot_cam is None else self._ref_rot_cam[2].copy()

    def set_camera_offset(self, offset: np.ndarray) -> bool:
        """The camera's optical centre in the IMU frame (3,) [m, body axes]: the poses are that point's from the
        next frame on; ValueError unless 3 finite numbers."""
        offset = np.asarray(offset, dtype=np.float64)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise ValueError(f'camera offset must be 3 finite numbers [x, y, z] (m), got {offset.tolist()}')
        self.camera_offset = offset.copy()
        return True

    def set_imu_noise(self, values: Mapping[str, float]) -> bool:
        """The IMU noise (Kalibr names) from the next push on; ValueError (nothing changes) for a bad name or value."""
        self.config = self.config.with_imu_noise(values)
        self.state.config = self.config
        return True

    # ------------------------------------------------------------------------------------------------ helpers
    def _record(self, tau: float, w: np.ndarray, f: np.ndarray) -> None:
        e = self.state
        a = e.R @ (f - e.ba) + e.g
        self._samples.append((tau, e.R.copy(), e.p.copy(), e.v.copy(), w - e.bg, a))

    def _state_at(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """``(R_w_imu, p)`` at IMU time ``tau``: interpolated in the history or extrapolated past its ends."""
        samples = self._samples
        last = samples[-1]
        if tau >= last[0]:
            h = tau - last[0]
            return last[1] @ so3_exp(last[4] * h), last[2] + last[3] * h + 0.5 * last[5] * h * h
        if tau <= samples[0][0]:
            first = samples[0]
            h = tau - first[0]
            return first[1] @ so3_exp(first[4] * h), first[2] + first[3] * h
        for j in range(len(samples) - 1, 0, -1):
            a, b = samples[j - 1], samples[j]
            if a[0] <= tau <= b[0]:
                alpha = (tau - a[0]) / (b[0] - a[0])
                rot = a[1] @ so3_exp(alpha * so3_log(a[1].T @ b[1]))
                return rot, (1 - alpha) * a[2] + alpha * b[2]
        raise AssertionError('unreachable')

    def _camera_pose(self, tau: float) -> np.ndarray:
        rot, pos = self._state_at(tau)
        T = np.eye(4)
        T[:3, :3] = rot @ R_CAM_IMU.T
        T[:3, 3] = pos + rot @ self.camera_offset
        return T

    def check_rows(self, imu) -> np.ndarray:
        """``imu`` as a float64 (n, 6) array; ValueError for another shape or a non-finite value."""
        rows = np.asarray(imu, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != 6 or not 2 <= len(rows) <= MAX_ROWS_PER_INTERVAL:
            raise ValueError(f'imu must have shape (n, 6) [ax, ay, az, wx, wy, wz], n evenly spaced rows over the '
                             f'interval with 2 <= n <= {MAX_ROWS_PER_INTERVAL} ({ROWS_PER_INTERVAL} at 100 Hz), '
                             f'got {rows.shape}')
        if not np.all(np.isfinite(rows)):
            raise ValueError('imu has a non-finite value')
        return rows

    def _fixed_stop(self, rows: np.ndarray) -> bool:
        c = self.config
        if c.stop_gyro <= 0 or c.stop_accel_std <= 0:
            return False
        return bool(np.max(np.linalg.norm(rows[:, 3:], axis=1)) < c.stop_gyro
                    and np.std(np.linalg.norm(rows[:, :3], axis=1)) < c.stop_accel_std)

    def _initialise(self, rows: np.ndarray, cues: Cues) -> None:
        """Level from gravity: the mean specific force of the first interval minus the centripetal part
        ``w x (speed x)`` of the (learned or zero) initial speed; the roll / pitch uncertainty grows with what the
        levelling cannot know (the turn rate times the speed uncertainty, the deviation of |f| from g)."""
        c, e = self.config, self.state
        late = c.speed_init_late and cues.speed is not None and not cues.speed_update
        speed = cues.speed if cues.speed is not None and not late else 0.0
        speed_sigma = c.init_speed if cues.speed_sigma is None or late else cues.speed_sigma
        w = rows[:, 3:].mean(axis=0)
        f = rows[:, :3].mean(axis=0) - np.cross(w, [speed, 0.0, 0.0])
        tilt = math.hypot(float(np.linalg.norm(w[:2]) + abs(w[2])) * speed_sigma / c.gravity,
                          abs(float(np.linalg.norm(f)) - c.gravity) / c.gravity)
        e.initialise(FilterState.level(f), speed=speed, speed_sigma=speed_sigma,
                     roll_pitch_sigma=math.hypot(c.init_roll_pitch, min(tilt, 0.5)))

    # ------------------------------------------------------------------------------------------------ push
    def push(self, stamp: float, imu=None, image=None, encoding: str | None = None, cues: Cues | None = None,
             metric_speed: MetricSpeed | None = None) -> InertialStepResult | None:
        """Add one frame; ``None`` for the first frame after construction/reset (its ``imu`` is ignored).
        ``image`` / ``encoding`` are accepted for the engine protocol and ignored. ``cues``: measurements from
        outside (e.g. a visual speed) that replace what the learned cues give for this interval.
        ``metric_speed``: called once the interval's IMU is integrated, with the camera's rotation over the interval
        (3, 3; the new camera frame in the previous one's axes), the filter's forward speed (m/s, signed) and the
        car's forward axis halfway through the interval in the previous camera's axes (3,); it returns a
        forward speed measurement ``(speed m/s, std, NIS gate or None)`` or None (e.g. from the road plane, which
        needs the rotation)."""
        started = time.perf_counter()
        stamp = check_stamp(stamp, self._last_stamp)
        if self._last_stamp is None:
            self._last_stamp = stamp
            self.frames = 1
            return None
        if imu is None:
            raise ValueError('imu (n, 6) of the interval since the previous frame is required')
        rows = self.check_rows(imu)
        c, e = self.config, self.state
        t0 = self._last_stamp
        cue_rows = network_rows(rows)
        self._rows.append(cue_rows[:-1])
        steps = len(rows) - 1
        dt = (stamp - t0) / steps

        given, cues = cues, Cues()
        if self.cues is not None:
            cues = self.cues.predict(np.concatenate([*self._rows, cue_rows[-1:]]), (stamp - t0) / CUE_TICKS)
        if given is not None:
            cues = _merged(cues, given)
        self.last_cues = cues

        if not self._initialised:
            self._initialise(rows, cues)
            self._record(t0, rows[0, 3:], rows[0, :3])
            self._initialised = True

        stopped = (cues.p_stop > 0.5) if cues.p_stop is not None else self._fixed_stop(rows)
        stopped = stopped and float(np.linalg.norm(e.v)) < c.zupt_max_speed
        still_gyro = float(np.max(np.linalg.norm(rows[:, 3:], axis=1))) < c.zupt_gyro_max
        sig_lat = c.nhc_lat if cues.sigma_lat is None else cues.sigma_lat
        sig_up = c.nhc_up if cues.sigma_up is None else cues.sigma_up
        for j in range(steps):
            propagate(e, rows[j, 3:], rows[j + 1, 3:], rows[j, :3], rows[j + 1, :3], dt)
            tick = (j + 1) * CUE_TICKS // steps  # 100 Hz sample periods ended so far: the pace of these updates
            if tick > j * CUE_TICKS // steps:
                if stopped:
                    update_zero_velocity(e, rows[j + 1, 3:] if still_gyro else None)
                elif tick % c.nhc_every == 0:
                    update_nhc(e, sig_lat, sig_up)
            self._record(t0 + (j + 1) * dt, rows[j + 1, 3:], rows[j + 1, :3])
        if (c.speed_init_late and cues.speed is not None and cues.speed_sigma is not None and not cues.speed_update
                and len(self._rows) == self.history and not self._late_speed_done):
            # the learned initial speed, once the cue has a full window (its features are padded before)
            self._late_speed_done = True
            if not stopped:
                update_speed(e, cues.speed, cues.speed_sigma, cue=cues.source)
        if self._prev_T is None:  # the first frame's pose, now that its IMU time is covered
            first = self._camera_pose(t0 - c.imu_time_offset)
            self._ref_inv = np.linalg.inv(first)
            self._ref_rot_cam = first[:3, :3]
            self._prev_T = first
        updated = False
        if (cues.speed is not None and cues.speed_sigma is not None and cues.speed_update and not stopped
                and (not c.speed_gate or speed_variance(e) > cues.speed_sigma ** 2)):
            update_speed(e, cues.speed, cues.speed_sigma, cues.speed_scaled, cue=cues.source)
            updated = True
        measured = None
        if metric_speed is not None and not stopped:
            previous = self._prev_T[:3, :3].T
            rotation = previous @ self._camera_pose(stamp - c.imu_time_offset)[:3, :3]
            halfway = self._state_at(0.5 * (t0 + stamp) - c.imu_time_offset)[0]
            measured = metric_speed(rotation, e.forward_speed, previous @ halfway @ e.C[0])
        if measured is not None:
            update_road_plane(e, measured)
            updated = True
        if updated:  # the frame's state as the speed measurements corrected it
            self._record(stamp, rows[-1, 3:], rows[-1, :3])
        T = self._camera_pose(stamp - c.imu_time_offset)
        rel = np.linalg.inv(self._prev_T) @ T
        rel_cov = _CAM6 @ e.relative_covariance() @ _CAM6.T
        rel_cov[:3, :3] *= c.cov_scale_rot
        rel_cov[3:, 3:] *= c.cov_scale_trans
        off = math.sqrt(c.cov_scale_rot * c.cov_scale_trans)
        rel_cov[:3, 3:] *= off
        rel_cov[3:, :3] *= off
        A = self._ref_rot_cam.T
        pose_cov = _pose_covariance(A, e.P, c)
        e.clone()
        self._prev_T = T
        self._last_stamp = stamp
        self.frames += 1
        speed = e.forward_speed
        return InertialStepResult(stamp=stamp, rel_pose=matrix_to_pose6(rel), pose=self._ref_inv @ T,
                                  rel_cov=rel_cov, position_cov=pose_cov[3:, 3:].copy(), pose_cov=pose_cov,
                                  speed=speed, stopped=bool(stopped),
                                  latency_s=time.perf_counter() - started)


def _merged(learned: Cues, given: Cues) -> Cues:
    """``learned`` with every field ``given`` sets (not ``None``) replaced; a given speed brings its own
    ``speed_update``."""
    values = {f: getattr(given, f) for f in ('sigma_lat', 'sigma_up', 'speed', 'speed_sigma', 'p_stop')
              if getattr(given, f) is not None}
    if given.speed is not None:
        values['speed_update'], values['speed_scaled'] = given.speed_update, given.speed_scaled
        values['source'] = given.source
    return replace(learned, **values)


def _pose_covariance(A: np.ndarray, P: np.ndarray, c: EKFConfig) -> np.ndarray:
    """Covariance of ``[attitude (left, first camera axes), position]`` from the filter's ``P``: ``A`` maps world to
    first camera axes; the blocks are scaled by ``cov_scale_rot`` / ``cov_scale_pos`` (the calibrated scales; the
    attitude block reuses the relative rotation's)."""
    J = np.zeros((6, P.shape[0]))
    J[:3, TH], J[3:, PO] = A, A
    cov = J @ P @ J.T
    cov = 0.5 * (cov + cov.T)
    scale = np.sqrt(np.repeat([c.cov_scale_rot, c.cov_scale_pos], 3))
    return cov * np.outer(scale, scale)


@dataclass
class InertialFilter:
    """A loaded filter checkpoint; :meth:`engine` (or ``make_engine``) builds a fresh streaming engine from it."""

    config: EKFConfig
    variant: str = 'fixed'
    cues: dict | None = None
    cue_scales: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    modality = 'inertial'

    def engine(self, imu_time_offset: float | None = None,
               imu_noise: Mapping[str, float] | None = None) -> InertialOdometry:
        """An :class:`InertialOdometry`; ``imu_time_offset`` (s) replaces the config's (e.g. the KITTI ``.mat``
        offset, :data:`vift_ros.data.kitti.KITTI_MAT_IMU_TIME_OFFSET_S`), ``imu_noise`` (the names of
        :data:`vift_ros.filter.config.IMU_NOISE`) the checkpoint's IMU noise."""
        from vift_ros.filter.cues import make_cues

        config = self.config if imu_time_offset is None else replace(
            self.config, imu_time_offset=float(imu_time_offset))
        config = config.with_imu_noise(imu_noise or {})
        return InertialOdometry(config, make_cues(self.variant, self.cues, None, self.cue_scales or None))


def run_inertial(imu: np.ndarray, stamps: np.ndarray, config: EKFConfig | None = None, cues=None,
                 progress: bool = False) -> dict[str, np.ndarray]:
    """Run the engine over a whole sequence (``imu`` (10(N-1)+1, 6), ``stamps`` (N,)), one push per frame.

    Returns ``rel`` (N-1, 6), ``poses`` (N, 4, 4) (first = identity), ``rel_cov`` (N-1, 6, 6), ``pos_cov``
    (N-1, 3, 3), ``speed`` (N-1,), ``stopped`` (N-1,) bool.
    """
    engine = InertialOdometry(config, cues)
    n = len(stamps)
    rel, poses = np.zeros((n - 1, 6)), np.tile(np.eye(4), (n, 1, 1))
    rel_cov, pos_cov = np.zeros((n - 1, 6, 6)), np.zeros((n - 1, 3, 3))
    speed, stopped = np.zeros(n - 1), np.zeros(n - 1, dtype=bool)
    engine.push(stamps[0])
    for k in range(1, n):
        out = engine.push(stamps[k], imu[10 * (k - 1):10 * k + 1])
        rel[k - 1], poses[k], rel_cov[k - 1], pos_cov[k - 1] = out.rel_pose, out.pose, out.rel_cov, out.position_cov
        speed[k - 1], stopped[k - 1] = out.speed, out.stopped
    return {'rel': rel, 'poses': poses, 'rel_cov': rel_cov, 'pos_cov': pos_cov, 'speed': speed, 'stopped': stopped}


__all__ = ['InertialFilter', 'InertialOdometry', 'InertialStepResult', 'run_inertial']
