"""The node's per-frame policy, without ROS: which engine answers a scheduler :class:`Step`, and where its pose goes.

:class:`OdometryPipeline` runs the model's engine on each step and, beside it, the inertial engine that bridges
camera drop-outs (``fallback``, optional). It chains each result onto the trajectory through the
:class:`FrameScheduler`, under the caller's lock (the scheduler is shared with the input callbacks). A step yields at
most one :class:`FrameOdometry`: the model's result or, on a bridge step and on the first image after one (a new
window, no pose yet), the fallback's motion chained onto the last pose. The fallback is stepped after the model's
odometry is handed out (:meth:`OdometryPipeline.finish`), so it stays off the latency path. An engine whose
``bridges_dropouts`` is True (the fused VIO: an inertial filter) needs no fallback: it takes the bridge steps
there and the first image after them without a restart, so its filter state carries over the drop-out, and its
later poses are chained from where the bridge left it.

:func:`in_base_frame` turns a :class:`FrameOdometry` into what ``nav_msgs/Odometry`` carries (REP-103, ``base_frame``):
the pose, the body twist and both covariances (row-major 6x6, x y z roll pitch yaw). Engines with their own
uncertainty (the inertial filter): its pose covariance in ``odom`` axes and its relative-pose covariance over dt^2.
VIFT gives none, so the documented priors (:class:`CovariancePriors`). The first output after a window or trajectory
restart carries ``RESTART_VARIANCE`` on both diagonals: it rests on one frame interval of a fresh window (not so
after an engine bridged itself: its filter carried on, and its own covariance stands).

A :class:`PoseRequest` moves the trajectory (``~/set_pose``: the next output is at the requested position and yaw;
``initial_pose``: the first frame of every trajectory is): the base frame's roll and pitch are levelled on the
engine's gravity where it knows it (the filters: :attr:`~vift_ros.engines.base.OdometryEngine.start_up`), else kept
as estimated in ``odom``; the motion between frames and the covariances are unchanged.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from vift_ros.geometry import (
    base_to_camera,
    body_twist,
    camera_to_base,
    invert_se3,
    level_pose,
    matrix_to_euler,
    pose6_to_matrix,
    pose_covariance_to_base,
    twist_covariance_to_base,
)
from vift_ros.pipeline.imu import NS_PER_S
from vift_ros.pipeline.scheduler import FrameScheduler, Step

RESTART_VARIANCE = 1e6  # diagonal of both covariances of the first odometry after a window or trajectory restart
ROLL_PITCH_TOLERANCE = math.radians(2.0)  # a requested roll or pitch further than this from gravity's is named


@dataclass(frozen=True, eq=False)
class CovariancePriors:
    """VIFT's published uncertainty: pose ``pose_diagonal * frames`` since the trajectory started (a random walk),
    twist ``twist_diagonal``; both times ``warmup_scale`` while the window is still filling."""

    pose_diagonal: np.ndarray
    twist_diagonal: np.ndarray
    warmup_scale: float


@dataclass(frozen=True, eq=False)
class PoseRequest:
    """A pose for ``base_frame`` in ``odom``: ``position`` (3,) [m] and ``yaw`` [rad]; ``roll_pitch`` [rad] what
    the request said of them (None: nothing), only compared with gravity's; ``source`` names it in the log."""

    position: np.ndarray
    yaw: float
    source: str
    roll_pitch: tuple[float, float] | None = None


@dataclass(frozen=True, eq=False)
class FrameOdometry:
    """One output: ``camera_pose`` (4, 4) in the trajectory's first camera frame at ``stamp_ns``; ``result`` the
    engine's step result (``rel_pose``, ``pose_cov``, ``rel_cov``, ``warming_up``, ``latency_s``); ``r_origin``
    (3, 3) the engine's start axes in the trajectory's; ``frames`` in the trajectory so far; ``restarted``: the first
    output after a window or trajectory restart; ``bridged``: the fallback's motion; ``up`` (3,) the up direction in
    the trajectory's axes as the engine estimates it (None: unknown); ``anchored``: the log line of a
    :class:`PoseRequest` applied at this output, and whether the request's roll or pitch disagreed with gravity."""

    stamp_ns: int
    camera_pose: np.ndarray
    result: Any
    r_origin: np.ndarray
    dt_s: float
    frames: int
    restarted: bool
    bridged: bool
    up: np.ndarray | None = None
    anchored: tuple[str, bool] | None = None


class OdometryPipeline:
    """``infer(step)`` -> :class:`FrameOdometry` or None, then ``finish(step)``, for each step the scheduler hands
    out. ``t_base_camera`` (4, 4): the camera's extrinsic, for :class:`PoseRequest` (given in the base frame);
    ``initial_pose``: the pose of the first frame of every trajectory (None: identity)."""

    def __init__(self, engine, scheduler: FrameScheduler, lock: threading.Condition | threading.Lock,
                 fallback=None, t_base_camera: np.ndarray | None = None,
                 initial_pose: PoseRequest | None = None) -> None:
        self.engine, self.fallback = engine, fallback
        self._scheduler, self._lock = scheduler, lock
        self._fallback_stepped = False
        self._bridges_itself = engine.bridges_dropouts
        self._engine_origin: np.ndarray | None = None  # such an engine's pose where its poses are chained from
        self._t_base_camera = np.eye(4) if t_base_camera is None else np.asarray(t_base_camera, dtype=np.float64)
        self._initial_pose = initial_pose
        self._requested: PoseRequest | None = None  # ~/set_pose, applied at the next output
        self._imu_noise: dict[str, float] | None = None  # applied to the filters before the next step

    def request_pose(self, request: PoseRequest) -> None:
        """Put the next output at ``request`` (a later request replaces one not yet applied); call under the lock."""
        self._requested = request

    def set_imu_noise(self, values: dict[str, float]) -> None:
        """The IMU noise (Kalibr names) of every filter run here (the model's, the fallback's) from the next step
        on; call under the lock."""
        self._imu_noise = dict(values)

    def infer(self, step: Step) -> FrameOdometry | None:
        """The model's odometry of ``step``; on a bridge step, or where the model gives none after bridging, the
        fallback's; moved where a :class:`PoseRequest` says."""
        with self._lock:
            noise, self._imu_noise = self._imu_noise, None
        if noise is not None:  # here, between two steps of the worker: never in the middle of a push
            for engine in (self.engine, self.fallback):
                if engine is not None:
                    engine.set_imu_noise(noise)
        odometry = self._infer(step)
        if odometry is None:
            return None
        with self._lock:
            requested, self._requested = self._requested, None
            if requested is not None:
                return self._re_anchor(odometry, requested, at_start=False)
            if self._initial_pose is not None and odometry.frames == 1:
                return self._re_anchor(odometry, self._initial_pose, at_start=True)
        return odometry

    def _re_anchor(self, odometry: FrameOdometry, request: PoseRequest, at_start: bool) -> FrameOdometry:
        """Move the trajectory so that the output (``at_start``: the trajectory's first frame, at identity) has the
        requested position and yaw, levelled on gravity (module docstring). Under the lock."""
        camera = np.eye(4) if at_start else odometry.camera_pose
        r_base_camera = self._t_base_camera[:3, :3]
        if odometry.up is not None:
            up_base, levelled = r_base_camera @ camera[:3, :3].T @ odometry.up, 'gravity'
        else:  # as estimated in odom (at the start: odom is level by definition)
            base = camera_to_base(camera[None], self._t_base_camera)[0]
            up_base, levelled = base[2, :3].copy(), 'the estimate in odom'
        target = level_pose(request.position, request.yaw, up_base)
        transform = base_to_camera(target[None], self._t_base_camera)[0] @ invert_se3(camera)
        self._scheduler.re_anchor(transform)
        roll, pitch, _ = matrix_to_euler(target[:3, :3])
        disagrees = request.roll_pitch is not None and max(
            abs(math.remainder(asked - got, math.tau)) for asked, got in zip(request.roll_pitch, (roll, pitch))
        ) > ROLL_PITCH_TOLERANCE
        where = "the trajectory's first frame" if at_start else f'frame {odometry.stamp_ns} ns'
        line = (f'{request.source}: {where} set to x {request.position[0]:.3f}, y {request.position[1]:.3f}, '
                f'z {request.position[2]:.3f} m, yaw {math.degrees(request.yaw):.2f} deg; roll '
                f'{math.degrees(roll):.2f}, pitch {math.degrees(pitch):.2f} deg from {levelled}')
        if disagrees:
            line += (f' (the request said roll {math.degrees(request.roll_pitch[0]):.2f}, pitch '
                     f'{math.degrees(request.roll_pitch[1]):.2f} deg: not used)')
        return replace(odometry, camera_pose=transform @ odometry.camera_pose,
                       r_origin=transform[:3, :3] @ odometry.r_origin,
                       up=None if odometry.up is None else transform[:3, :3] @ odometry.up,
                       anchored=(line, disagrees))

    def _infer(self, step: Step) -> FrameOdometry | None:
        if step.visual:
            return self._visual_step(step)
        frame, result = step.frame, None
        self._fallback_stepped = False
        if self._bridges_itself and (step.bridged or (step.imu is None and step.fallback_imu is not None)):
            return self._bridge_by_engine(step)
        if not step.bridged:
            if step.imu is None:  # a new window
                self.engine.reset()
                self._engine_origin = None
            result = self.engine.push(frame.stamp_ns / NS_PER_S, imu=step.imu, image=frame.pixels,
                                      encoding=frame.encoding or None)
        if result is not None:
            pose, start = np.asarray(result.pose, dtype=np.float64), np.eye(3)
            carried = self._engine_origin is not None  # an engine that bridged itself: its state carried over
            if carried:  # its poses are chained from the bridge on
                pose, start = invert_se3(self._engine_origin) @ pose, self._engine_origin[:3, :3].T
            with self._lock:
                r_origin = self._scheduler.origin[:3, :3] @ start
                camera_pose = self._scheduler.chain(pose, result.warming_up)
                frames, restarted = self._scheduler.frames_in_trajectory, self._scheduler.after_restart
            return self._odometry(step, camera_pose, result, r_origin, frames, restarted and not carried,
                                  bridged=False, start_up=self.engine.start_up)
        fallback = self._step_fallback(step)
        return None if fallback is None else self._chained(step, fallback, self.fallback.start_up)

    def _bridge_by_engine(self, step: Step) -> FrameOdometry | None:
        """A bridge step, or the first image after bridge steps, through an engine that bridges itself: its motion
        chained onto the last pose, as a fallback's."""
        frame, stamp = step.frame, step.frame.stamp_ns / NS_PER_S
        result = (self.engine.bridge(stamp, step.fallback_imu) if step.bridged else
                  self.engine.push(stamp, imu=step.fallback_imu, image=frame.pixels, encoding=frame.encoding or None))
        if result is None:
            return None
        self._engine_origin = np.asarray(result.pose, dtype=np.float64)
        return self._chained(step, result, self.engine.start_up)

    def _visual_step(self, step: Step) -> FrameOdometry | None:
        """A visual step (the IMU is silent): the engine's motion from the image alone, chained onto the last pose;
        its first frame, after a drop-out of the images too, only starts the network's window."""
        frame = step.frame
        result = self.engine.visual_step(frame.stamp_ns / NS_PER_S, frame.pixels, frame.encoding or None)
        return None if result is None else self._chained(step, result, None, visual=True)

    def _chained(self, step: Step, result, start_up: np.ndarray | None, visual: bool = False) -> FrameOdometry:
        """``result``'s relative pose chained onto the last pose (a bridge step, or ``visual``: a visual step); its
        engine's start axes in the trajectory's from its own pose."""
        with self._lock:
            camera_pose = self._scheduler.bridge(pose6_to_matrix(np.asarray(result.rel_pose, dtype=np.float64)),
                                                 visual=visual)
            frames = self._scheduler.frames_in_trajectory
        r_origin = camera_pose[:3, :3] @ np.asarray(result.pose, dtype=np.float64)[:3, :3].T
        return self._odometry(step, camera_pose, result, r_origin, frames, restarted=False, bridged=not visual,
                              start_up=start_up)

    def finish(self, step: Step) -> None:
        """Step the fallback on ``step`` where :meth:`infer` has not (after the model's odometry is out)."""
        if not self._fallback_stepped:
            self._step_fallback(step)

    def _step_fallback(self, step: Step):
        """The inertial engine beside the model (restarted where the scheduler has no rows for it)."""
        self._fallback_stepped = True
        if self.fallback is None:
            return None
        if step.fallback_imu is None:
            self.fallback.reset()
        return self.fallback.push(step.frame.stamp_ns / NS_PER_S, imu=step.fallback_imu)

    @staticmethod
    def _odometry(step: Step, camera_pose: np.ndarray, result, r_origin: np.ndarray, frames: int, restarted: bool,
                  bridged: bool, start_up: np.ndarray | None) -> FrameOdometry:
        """``start_up``: the up direction in the answering engine's start axes (None: unknown)."""
        return FrameOdometry(step.frame.stamp_ns, camera_pose, result, r_origin, step.interval_ns / NS_PER_S,
                             frames, restarted, bridged, None if start_up is None else r_origin @ start_up)


def in_base_frame(odometry: FrameOdometry, t_base_camera: np.ndarray,
                  priors: CovariancePriors) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(t_odom_base (4, 4), twist (6,), pose_cov (6, 6), twist_cov (6, 6))`` of ``odometry`` in REP-103 axes of the
    base frame, ``t_base_camera`` its camera's extrinsic."""
    result, dt_s, t_bc = odometry.result, odometry.dt_s, t_base_camera
    base_pose = camera_to_base(odometry.camera_pose[None], t_bc)[0]
    twist = body_twist(t_bc @ pose6_to_matrix(np.asarray(result.rel_pose, dtype=np.float64)) @ invert_se3(t_bc), dt_s)
    if odometry.restarted:  # no fusion filter may take it for confident
        pose_cov = twist_cov = np.eye(6) * RESTART_VARIANCE
    elif result.pose_cov is not None:  # the engine's own uncertainty
        pose_cov = pose_covariance_to_base(result.pose_cov, t_bc, base_pose, odometry.r_origin)
        twist_cov = twist_covariance_to_base(result.rel_cov, t_bc, dt_s)
    else:
        scale = priors.warmup_scale if result.warming_up else 1.0
        pose_cov = np.diag(np.asarray(priors.pose_diagonal, dtype=np.float64) * odometry.frames * scale)
        twist_cov = np.diag(np.asarray(priors.twist_diagonal, dtype=np.float64) * scale)
    return base_pose, twist, pose_cov, twist_cov


__all__ = ['RESTART_VARIANCE', 'CovariancePriors', 'FrameOdometry', 'OdometryPipeline', 'PoseRequest',
           'in_base_frame']
