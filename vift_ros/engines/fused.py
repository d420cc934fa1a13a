"""VIO that keeps the physics: the inertial filter, with the speed read from the images by a visual-only network.

The error-state EKF (:mod:`vift_ros.filter`) integrates the gyro and the accelerometer with their biases and
the car's constraints; what an IMU cannot observe is how fast the car goes. A visual-only VIFT network
(:class:`vift_ros.engines.vift.StreamingVIO` on the images alone) gives each frame interval's relative pose; its
translation over the interval's duration is one more measurement of the forward speed, with the standard deviation
``base + per_speed * speed`` (:class:`SpeedNoise`), and a visual speed below ``stop_below`` marks a stop (a
zero-velocity update while the filter's own speed is low); where the corners tracked between two frames barely
move (:mod:`vift_ros.vision.standstill`, ``still_below``) the car stands, whatever the network reads. Given the
camera matrix (:meth:`FusedOdometry.set_camera`), the road plane seen from the camera's known height gives a second,
metric speed (:mod:`vift_ros.vision.road_plane`, ``ground_scale`` > 0), gated against the filter's prediction. Rotation
comes from the gyro, corrected only by the non-holonomic update (the speed updates do not touch the attitude); the
network's rotation is not used.

:class:`VisualInertialFilter` is the loaded checkpoint (``engine`` ``'visual_ekf'``: the filter's payload, the
network's payload and the speed noise in one file, :func:`save_fused`); :class:`FusedOdometry` is its streaming
engine, with the interface of the other engines (:mod:`vift_ros.engines.base`).
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vift_ros.data.kitti import KITTI_CAMERA_HEIGHT
from vift_ros.engines.base import EngineDefaults
from vift_ros.engines.inertial import InertialFilter, InertialOdometry, InertialStepResult, network_rows
from vift_ros.engines.vift import StreamingVIO, check_stamp
from vift_ros.filter.cues import Cues
from vift_ros.geometry import so3_log
from vift_ros.vision.preprocess import infer_encoding
from vift_ros.vision.road_plane import GroundConfig, GroundSpeed, GroundStep, check_camera_height, half_intrinsics
from vift_ros.vision.standstill import Disparity, grey_half


@dataclasses.dataclass(frozen=True)
class SpeedNoise:
    """The visual speed measurement: standard deviation ``base`` (m/s) ``+ per_speed`` times the speed; a visual
    speed below ``stop_below`` (m/s; 0 disables) is a stop. ``scale_sigma`` > 0: the network's metric scale is a
    filter state (initial std ``scale_sigma``, random walk ``scale_walk`` per sqrt(s)) that the accelerometer
    corrects; 0: the network's speed is taken as metric. ``still_below`` > 0: where the corners tracked from the
    previous frame moved less than this (median, pixels of the half-size grey frame; :mod:`standstill`) the car
    stands: the speed measured is 0 (std ``STILL_SIGMA``), whatever the network reads. (A zero-velocity update,
    which also zeroes the turn rate, cost rotation accuracy on the validation world.) ``ground_scale`` > 0: the
    road-plane speed (:mod:`ground`) is measured too, std ``ground_floor + ground_scale`` times its fit's ``+
    ground_contrast`` times the speed over the fit's :attr:`~vift_ros.vision.road_plane.GroundStep.contrast` (a road
    whose image hardly changes with the speed tells it badly; a contrast not above 0 tells nothing: no measurement),
    and rejected where its NIS exceeds ``ground_gate`` (0: never)."""

    base: float = 1.0
    per_speed: float = 0.1
    stop_below: float = 0.0
    scale_sigma: float = 0.0
    scale_walk: float = 0.0
    still_below: float = 0.0
    ground_scale: float = 0.0
    ground_floor: float = 0.0
    ground_gate: float = 0.0
    ground_contrast: float = 0.0

    def __post_init__(self) -> None:
        if not (self.base > 0 and min(self.per_speed, self.stop_below, self.scale_sigma, self.scale_walk,
                                      self.still_below, self.ground_scale, self.ground_floor, self.ground_gate,
                                      self.ground_contrast) >= 0
                and (self.ground_scale == 0 or self.ground_floor > 0)):
            raise ValueError(f'speed noise needs base > 0, the rest >= 0 and ground_floor > 0 with a ground_scale; '
                             f'got {self}')


STILL_SIGMA = 0.1  # m/s: the speed measured where the images stand still


def visual_cues(speed: float, noise: SpeedNoise, disparity: float | None = None) -> Cues:
    """What the filter gets from a visual speed (m/s) and the frame's disparity (pixels, ``None``: unknown): the
    measurement with its standard deviation and a stop flag where ``noise.stop_below`` is set; a standstill (the
    speed measured 0) where ``noise.still_below`` is set and the disparity is below it."""
    if noise.still_below > 0 and disparity is not None and disparity < noise.still_below:
        return Cues(speed=0.0, speed_sigma=STILL_SIGMA, speed_update=True, source='standstill')
    return Cues(speed=speed, speed_sigma=noise.base + noise.per_speed * abs(speed), speed_update=True,
                p_stop=float(abs(speed) < noise.stop_below) if noise.stop_below > 0 else None,
                speed_scaled=noise.scale_sigma > 0, source='visual_speed')


def ground_measurement(step: GroundStep, noise: SpeedNoise) -> tuple[float, float, float | None] | None:
    """The filter's metric speed measurement from a road-plane step: ``(speed, std, NIS gate or None)``; None
    where ``noise.ground_contrast`` is set and the step's contrast is not above 0 (or unknown)."""
    sigma = noise.ground_floor + noise.ground_scale * step.sigma
    if noise.ground_contrast > 0:
        if not step.contrast > 0:
            return None
        sigma += noise.ground_contrast * abs(step.speed) / step.contrast
    return step.speed, sigma, noise.ground_gate or None


def _size(image) -> tuple[int, int] | None:
    """``(width, height)`` of a raw frame (an array), None for anything else."""
    return (int(image.shape[1]), int(image.shape[0])) if isinstance(image, np.ndarray) and image.ndim >= 2 else None


@dataclasses.dataclass(frozen=True)
class FusedImage:
    """A frame prepared by :meth:`FusedOdometry.prepare_image`: the network's input, the half-size grey frame of
    the standstill detector and the road plane (``None`` when both are off) and the raw frame's ``(width,
    height)``."""

    visual: Any
    grey: np.ndarray | None
    size: tuple[int, int] | None = None


class FusedOdometry(EngineDefaults):
    """Streaming engine (:class:`~vift_ros.engines.base.OdometryEngine`, bridging drop-outs itself):
    :class:`InertialOdometry` (gated speed updates off: the images measure every frame) with
    the speed of :class:`StreamingVIO` on a visual-only network and, once :meth:`set_camera` gave the camera matrix
    (or ``ground`` is given), the road-plane speed of :class:`GroundSpeed`. Results are the filter's
    :class:`InertialStepResult` (covariances included)."""

    modality = 'visual_inertial'
    applies_time_offset = True  # the filter applies it; the visual network does not use the IMU
    bridges_dropouts = True  # bridge(): the filter steps on the IMU alone, its state carries over

    def __init__(self, inertial: InertialOdometry, visual: StreamingVIO, noise: SpeedNoise,
                 disparity: Disparity | None = None, ground: GroundSpeed | None = None,
                 camera_height: float = KITTI_CAMERA_HEIGHT) -> None:
        if visual.modality != 'visual':
            raise ValueError(f'the speed network must be visual-only, got modality {visual.modality!r}')
        inertial.config = dataclasses.replace(inertial.config, speed_gate=False, visual_scale_sigma=noise.scale_sigma,
                                              visual_scale_walk=noise.scale_walk)
        inertial.reset()
        self.inertial, self.visual, self.noise = inertial, visual, noise
        self.disparity = disparity if disparity is not None else (Disparity() if noise.still_below > 0 else None)
        self.ground = ground if noise.ground_scale > 0 else None
        self.imu_len, self.window = inertial.imu_len, visual.window
        self.imu_own_rate = inertial.imu_own_rate  # the filter integrates every row; the network gets network_rows
        self.camera_height = check_camera_height(camera_height) if noise.ground_scale > 0 else None  # no road plane
        self.precision = visual.precision
        self.default_threads = visual.default_threads  # torch's: the network's choice (StreamingVIO)
        self.last_speed: float | None = None
        self.last_disparity: float | None = None
        self.last_ground: GroundStep | None = None
        self.camera_note: str | None = None  # why the last frame had no road plane, where its camera matrix is wrong
        self._camera: tuple[np.ndarray, tuple[int, int] | None, float] | None = None  # set_camera's, taken by push
        self._image_size: tuple[int, int] | None = None  # (width, height) the road plane's camera matrix is for
        self._last_grey: np.ndarray | None = None

    def reset(self) -> None:
        self.inertial.reset()
        self.visual.reset()
        for part in (self.disparity, self.ground):
            if part is not None:
                part.reset()
        self.last_speed = self.last_disparity = self.last_ground = self._last_grey = self.camera_note = None

    def set_camera(self, camera_matrix: np.ndarray, image_size: tuple[int, int] | None = None,
                   height: float | None = None) -> bool:
        """The intrinsics (3, 3) of the full-size input images (``P2[:, :3]`` of KITTI's ``calib.txt``; of a
        ``sensor_msgs/CameraInfo``: :func:`vift_ros.vision.camera.image_intrinsics`), the ``(width, height)``
        they are for (None: any) and the camera's ``height`` over the road (m; None: :attr:`camera_height`, the
        checkpoint's): the road-plane speed starts with the next push (from the last frame on; a new matrix or
        height restarts it) and skips frames of another size (:attr:`camera_note` says so). Safe to call while
        another thread pushes. False (nothing changes) where the checkpoint does not use the road plane; ValueError
        for a bad matrix, size or height."""
        if self.noise.ground_scale <= 0:
            return False
        if image_size is not None and not (len(image_size) == 2 and min(image_size) > 0):
            raise ValueError(f'image size must be (width, height) > 0, got {image_size}')
        height = self.camera_height if height is None else check_camera_height(height)
        K = GroundSpeed(half_intrinsics(camera_matrix)).K  # validates
        self._camera = K, None if image_size is None else (int(image_size[0]), int(image_size[1])), height
        return True

    def _take_camera(self) -> None:
        camera, self._camera = self._camera, None
        if camera is None:
            return
        K, self._image_size, height = camera
        if self.ground is None or not np.array_equal(K, self.ground.K) or self.ground.config.height != height:
            self.ground = GroundSpeed(K, GroundConfig(height=height))
            self.ground.push(self._last_grey)

    def _road_grey(self, grey: np.ndarray | None, size: tuple[int, int] | None) -> np.ndarray | None:
        """``grey`` where the road plane's camera matrix is for frames of its ``size``; else None, and
        :attr:`camera_note` says why."""
        expected = self._image_size
        if grey is None or expected is None or size is None or size == expected:
            self.camera_note = None
            return grey
        self.camera_note = (f'images are {size[0]}x{size[1]} px but the camera matrix is for {expected[0]}x'
                            f'{expected[1]} (camera_info after its binning and region of interest): no road-plane '
                            'speed for them')
        return None

    def prepare_image(self, image: np.ndarray, encoding: str | None = None) -> FusedImage:
        """The network's prepared frame and, with the standstill detector or the road plane, the grey frame; touches
        no engine state (the node calls it while :meth:`push` runs). ValueError for a bad image or encoding."""
        prepared = self.visual.prepare_image(image, encoding)
        return FusedImage(prepared, self._grey(image, encoding), _size(image))

    def _grey(self, image, encoding: str | None) -> np.ndarray | None:
        if (self.disparity is None and self.noise.ground_scale <= 0) or not isinstance(image, np.ndarray):
            return None
        return grey_half(image, encoding or infer_encoding(image))

    @property
    def last_stamp(self) -> float | None:
        return self.inertial.last_stamp

    @property
    def network_engine(self) -> StreamingVIO:
        return self.visual

    def set_imu_noise(self, values) -> bool:
        return self.inertial.set_imu_noise(values)

    def set_camera_offset(self, offset) -> bool:
        return self.inertial.set_camera_offset(offset)

    @property
    def start_up(self) -> np.ndarray | None:
        return self.inertial.start_up

    @property
    def update_counts(self) -> dict[str, list[int]]:
        return self.inertial.update_counts

    def push(self, stamp: float, imu=None, image=None, encoding: str | None = None) -> InertialStepResult | None:
        """Add one frame (its image, and the IMU of the interval since the previous frame); ``None`` for the
        first frame after construction / reset; after :meth:`bridge` the filter takes the frame alone (the network
        starts its window again). Nothing changes when a ``ValueError`` is raised."""
        started = time.perf_counter()
        previous = self.inertial.last_stamp
        stamp, imu = self._checked(stamp, imu)  # before the network moves on: a refused frame changes nothing
        if isinstance(image, FusedImage):
            image, grey, size = image.visual, image.grey, image.size
        else:
            grey, size = self._grey(image, encoding), _size(image)
        seen = self.visual.push(stamp, imu=None if imu is None else network_rows(imu), image=image, encoding=encoding)
        disparity = self.disparity.push(grey) if self.disparity is not None else None
        self._take_camera()
        ground = self.ground
        if ground is not None:
            grey = self._road_grey(grey, size)
            ground.push(grey)
        self._last_grey = grey
        if seen is None:  # the network's first frame: of the engine (no result), or after a drop-out
            result = self.inertial.push(stamp, imu)
            return None if result is None else dataclasses.replace(result, latency_s=time.perf_counter() - started)
        dt = stamp - previous
        # signed: a camera that moves backwards (z, the optical axis, decreasing) reads a negative speed
        speed = float(np.copysign(np.linalg.norm(seen.rel_pose[3:]), seen.rel_pose[5])) / dt
        self.last_speed, self.last_disparity, self.last_ground = speed, disparity, None
        cues = visual_cues(speed, self.noise, disparity)

        def road_speed(rotation: np.ndarray, filter_speed: float, forward: np.ndarray
                       ) -> tuple[float, float, float | None] | None:
            step = ground.step(rotation, dt, filter_speed, float(so3_log(rotation)[1]) / dt, forward)
            self.last_ground = step
            return None if step is None else ground_measurement(step, self.noise)

        still = cues.speed == 0.0  # a standstill: the road plane cannot tell a scale
        result = self.inertial.push(stamp, imu, cues=cues, metric_speed=None if ground is None or still else road_speed)
        return dataclasses.replace(result, latency_s=time.perf_counter() - started)

    def _checked(self, stamp: float, imu) -> tuple[float, np.ndarray | None]:
        """The stamp and, after a first frame, the interval's IMU rows, checked (ValueError)."""
        previous = self.inertial.last_stamp
        stamp = check_stamp(stamp, previous)
        if previous is None:
            return stamp, imu
        if imu is None:
            raise ValueError('imu (n, 6) of the interval since the previous frame is required')
        return stamp, self.inertial.check_rows(imu)

    steps_on_images = True  # its network is visual-only

    def visual_step(self, stamp: float, image, encoding: str | None = None):
        """A frame while the IMU is silent: the network's relative pose alone (no filter step; the standstill
        detector and the road plane start again). The filter waits: the next frame with IMU follows a reset."""
        started = time.perf_counter()
        if isinstance(image, FusedImage):
            image = image.visual
        seen = self.visual.visual_step(stamp, image, encoding)
        for part in (self.disparity, self.ground):  # no step may span the IMU's silence
            if part is not None:
                part.push(None)
        self._last_grey = None
        return None if seen is None else dataclasses.replace(seen, latency_s=time.perf_counter() - started)

    def bridge(self, stamp: float, imu) -> InertialStepResult | None:
        """A frame without an image (a camera drop-out, or a camera that has not started; ``imu`` (n, 6) of the
        interval since the previous frame): the filter steps on the IMU alone, and the network, the standstill
        detector and the road plane start again at the next image. The first frame (no ``imu``) starts the filter:
        None. ValueError (nothing changes) for a bad stamp or bad rows."""
        started = time.perf_counter()
        stamp, imu = self._checked(stamp, imu)
        self.visual.reset()
        for part in (self.disparity, self.ground):  # no step may span the drop-out
            if part is not None:
                part.push(None)
        self._last_grey = self.last_speed = self.last_disparity = self.last_ground = None
        result = self.inertial.push(stamp, imu)
        return None if result is None else dataclasses.replace(result, latency_s=time.perf_counter() - started)


@dataclasses.dataclass
class VisualInertialFilter:
    """A loaded ``'visual_ekf'`` checkpoint: the inertial filter, the visual-only network and the speed noise."""

    filter: InertialFilter
    visual: torch.nn.Module
    noise: SpeedNoise
    metadata: dict = dataclasses.field(default_factory=dict)
    modality = 'visual_inertial'

    @property
    def camera_height(self) -> float:
        """The camera's height over the road (m) the road plane assumes: the checkpoint's ``camera_height``
        (metadata), else KITTI's (where every packaged VIO was trained)."""
        return float(self.metadata.get('camera_height', KITTI_CAMERA_HEIGHT))

    def engine(self, imu_time_offset: float | None = None, device: str | torch.device = 'cpu',
               precision: str = 'fp32', imu_noise: Mapping[str, float] | None = None) -> FusedOdometry:
        """A fresh :class:`FusedOdometry`; ``imu_time_offset`` (s) and ``imu_noise`` as
        :meth:`InertialFilter.engine`."""
        return FusedOdometry(self.filter.engine(imu_time_offset, imu_noise),
                             StreamingVIO(self.visual, None, device, precision), self.noise,
                             camera_height=self.camera_height)


def run_fused(engine: FusedOdometry, images: Callable[[int], np.ndarray], imu: np.ndarray, stamps: np.ndarray,
              progress: bool = False) -> dict[str, np.ndarray]:
    """The engine over a whole sequence, one push per frame: ``images(k)`` the raw frame ``k``, ``imu``
    (10(N-1)+1, 6), ``stamps`` (N,). Returns ``rel`` (N-1, 6), ``rel_cov`` (N-1, 6, 6), ``pos_cov`` (N-1, 3, 3),
    ``speed`` (N-1,) the filter's, ``visual_speed`` (N-1,) the network's (m/s), ``disparity`` (N-1,) the
    standstill detector's (pixels) and ``ground_speed`` / ``ground_sigma`` (N-1,) the road plane's (m/s) with its
    ``ground_contrast``; NaN where off or unknown."""
    n = len(stamps)
    rel, rel_cov, pos_cov = np.zeros((n - 1, 6)), np.zeros((n - 1, 6, 6)), np.zeros((n - 1, 3, 3))
    speed, visual_speed, disparity = np.zeros(n - 1), np.zeros(n - 1), np.full(n - 1, np.nan)
    ground_speed, ground_sigma, ground_contrast = (np.full(n - 1, np.nan) for _ in range(3))
    engine.reset()
    engine.push(stamps[0], image=images(0))
    for k in tqdm(range(1, n), desc='frames', unit='frame', leave=False, disable=not progress):
        out = engine.push(stamps[k], imu[10 * (k - 1):10 * k + 1], image=images(k))
        rel[k - 1], rel_cov[k - 1], pos_cov[k - 1] = out.rel_pose, out.rel_cov, out.position_cov
        speed[k - 1], visual_speed[k - 1] = out.speed, engine.last_speed
        if engine.last_disparity is not None:
            disparity[k - 1] = engine.last_disparity
        if engine.last_ground is not None:
            step = engine.last_ground
            ground_speed[k - 1], ground_sigma[k - 1], ground_contrast[k - 1] = step.speed, step.sigma, step.contrast
    return {'rel': rel, 'rel_cov': rel_cov, 'pos_cov': pos_cov, 'speed': speed, 'visual_speed': visual_speed,
            'disparity': disparity, 'ground_speed': ground_speed, 'ground_sigma': ground_sigma,
            'ground_contrast': ground_contrast}


__all__ = ['STILL_SIGMA', 'FusedImage', 'FusedOdometry', 'SpeedNoise', 'VisualInertialFilter',
           'ground_measurement', 'run_fused', 'visual_cues']
