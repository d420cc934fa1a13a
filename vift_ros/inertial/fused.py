"""VIO that keeps the physics: the inertial filter, with the speed read from the images by a visual-only network.

The error-state EKF (:mod:`vift_ros.inertial.ekf`) integrates the gyro and the accelerometer with their biases and
the car's constraints; what an IMU cannot observe is how fast the car goes. A visual-only VIFT network
(:class:`vift_ros.inference.StreamingVIO` on the images alone) gives each frame interval's relative pose; its
translation over the interval's duration is one more measurement of the forward speed, with the standard deviation
``base + per_speed * speed`` (:class:`SpeedNoise`), and a visual speed below ``stop_below`` marks a stop (a
zero-velocity update while the filter's own speed is low). Rotation comes from the gyro only: the network's
rotation is not used.

:class:`VisualInertialFilter` is the loaded checkpoint (``engine`` ``'visual_ekf'``: the filter's payload, the
network's payload and the speed noise in one file, :func:`save_fused`); :class:`FusedOdometry` is its streaming
engine, with the protocol of the other engines (``vift_ros.inference.engines``).
"""
from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vift_ros.inertial.engine import Cues, InertialOdometry, InertialStepResult
from vift_ros.inertial.package import InertialFilter, filter_from_payload, filter_payload
from vift_ros.inference.streaming import StreamingVIO, check_stamp
from vift_ros.io import atomic_write
from vift_ros.model.checkpoint import FORMAT, CheckpointError, _plain, vift_from_payload, vift_payload

ENGINE = 'visual_ekf'


@dataclasses.dataclass(frozen=True)
class SpeedNoise:
    """The visual speed measurement: standard deviation ``base`` (m/s) ``+ per_speed`` times the speed; a visual
    speed below ``stop_below`` (m/s; 0 disables) is a stop. ``scale_sigma`` > 0: the network's metric scale is a
    filter state (initial std ``scale_sigma``, random walk ``scale_walk`` per sqrt(s)) that the accelerometer
    corrects; 0: the network's speed is taken as metric."""

    base: float = 1.0
    per_speed: float = 0.1
    stop_below: float = 0.0
    scale_sigma: float = 0.0
    scale_walk: float = 0.0

    def __post_init__(self) -> None:
        if not (self.base > 0 and min(self.per_speed, self.stop_below, self.scale_sigma, self.scale_walk) >= 0):
            raise ValueError(f'speed noise needs base > 0 and the rest >= 0; got {self}')


def visual_cues(speed: float, noise: SpeedNoise) -> Cues:
    """What the filter gets from a visual speed (m/s): the measurement with its standard deviation, and a stop
    flag where ``noise.stop_below`` is set."""
    return Cues(speed=speed, speed_sigma=noise.base + noise.per_speed * speed, speed_update=True,
                p_stop=float(speed < noise.stop_below) if noise.stop_below > 0 else None,
                speed_scaled=noise.scale_sigma > 0)


class FusedOdometry:
    """Streaming engine: :class:`InertialOdometry` (gated speed updates off: the images measure every frame) with
    the speed of :class:`StreamingVIO` on a visual-only network. Results are the filter's
    :class:`InertialStepResult` (covariances included)."""

    modality = 'visual_inertial'
    applies_time_offset = True  # the filter applies it; the visual network does not use the IMU

    def __init__(self, inertial: InertialOdometry, visual: StreamingVIO, noise: SpeedNoise) -> None:
        if visual.modality != 'visual':
            raise ValueError(f'the speed network must be visual-only, got modality {visual.modality!r}')
        inertial.config = dataclasses.replace(inertial.config, speed_gate=False, visual_scale_sigma=noise.scale_sigma,
                                              visual_scale_walk=noise.scale_walk)
        inertial.reset()
        self.inertial, self.visual, self.noise = inertial, visual, noise
        self.imu_len, self.window = inertial.imu_len, visual.window
        self.precision = visual.precision
        self.prepare_image = visual.prepare_image
        self.last_speed: float | None = None

    def reset(self) -> None:
        self.inertial.reset()
        self.visual.reset()
        self.last_speed = None

    @property
    def last_stamp(self) -> float | None:
        return self.inertial.last_stamp

    def push(self, stamp: float, imu=None, image=None, encoding: str | None = None) -> InertialStepResult | None:
        """Add one frame (its image, and the IMU of the interval since the previous frame); ``None`` for the
        first frame after construction / reset. Nothing changes when a ``ValueError`` is raised."""
        started = time.perf_counter()
        previous = self.inertial.last_stamp
        stamp = check_stamp(stamp, previous)
        if previous is not None:  # checked before the network moves on, so that a refused frame changes nothing
            if imu is None:
                raise ValueError('imu (11, 6) of the interval since the previous frame is required')
            imu = self.inertial.check_rows(imu)
        seen = self.visual.push(stamp, imu=imu, image=image, encoding=encoding)
        if seen is None:
            self.inertial.push(stamp)
            return None
        speed = float(np.linalg.norm(seen.rel_pose[3:])) / (stamp - previous)
        self.last_speed = speed
        result = self.inertial.push(stamp, imu, cues=visual_cues(speed, self.noise))
        return dataclasses.replace(result, latency_s=time.perf_counter() - started)


@dataclasses.dataclass
class VisualInertialFilter:
    """A loaded ``'visual_ekf'`` checkpoint: the inertial filter, the visual-only network and the speed noise."""

    filter: InertialFilter
    visual: torch.nn.Module
    noise: SpeedNoise
    metadata: dict = dataclasses.field(default_factory=dict)
    modality = 'visual_inertial'

    def engine(self, imu_time_offset: float | None = None, device: str | torch.device = 'cpu',
               precision: str = 'fp32') -> FusedOdometry:
        """A fresh :class:`FusedOdometry`; ``imu_time_offset`` (s) as :meth:`InertialFilter.engine`."""
        return FusedOdometry(self.filter.engine(imu_time_offset), StreamingVIO(self.visual, None, device, precision),
                             self.noise)


def run_fused(engine: FusedOdometry, images: Callable[[int], np.ndarray], imu: np.ndarray, stamps: np.ndarray,
              progress: bool = False) -> dict[str, np.ndarray]:
    """The engine over a whole sequence, one push per frame: ``images(k)`` the raw frame ``k``, ``imu``
    (10(N-1)+1, 6), ``stamps`` (N,). Returns ``rel`` (N-1, 6), ``rel_cov`` (N-1, 6, 6), ``pos_cov`` (N-1, 3, 3),
    ``speed`` (N-1,) the filter's and ``visual_speed`` (N-1,) the network's (m/s)."""
    n = len(stamps)
    rel, rel_cov, pos_cov = np.zeros((n - 1, 6)), np.zeros((n - 1, 6, 6)), np.zeros((n - 1, 3, 3))
    speed, visual_speed = np.zeros(n - 1), np.zeros(n - 1)
    engine.reset()
    engine.push(stamps[0], image=images(0))
    for k in tqdm(range(1, n), desc='frames', unit='frame', leave=False, disable=not progress):
        out = engine.push(stamps[k], imu[10 * (k - 1):10 * k + 1], image=images(k))
        rel[k - 1], rel_cov[k - 1], pos_cov[k - 1] = out.rel_pose, out.rel_cov, out.position_cov
        speed[k - 1], visual_speed[k - 1] = out.speed, engine.last_speed
    return {'rel': rel, 'rel_cov': rel_cov, 'pos_cov': pos_cov, 'speed': speed, 'visual_speed': visual_speed}


def save_fused(path: str | os.PathLike, inertial: InertialFilter, visual: torch.nn.Module, noise: SpeedNoise,
               metadata: Mapping[str, Any], storage: str = 'fp32') -> Path:
    """Write a ``'visual_ekf'`` checkpoint atomically (the network's weights in ``storage``, as save_checkpoint)."""
    if visual.config.modality != 'visual':
        raise ValueError(f'the speed network must be visual-only, got modality {visual.config.modality!r}')
    payload = {'format': FORMAT, 'version': 1, 'engine': ENGINE,
               'filter': filter_payload(inertial.config, inertial.variant, inertial.cues, inertial.metadata,
                                        inertial.cue_scales),
               'visual': vift_payload(visual, None, storage),
               'speed_noise': dataclasses.asdict(noise), 'metadata': _plain(dict(metadata), 'metadata')}
    path = Path(path)
    with atomic_write(path) as stream:
        torch.save(payload, stream)
    return path


def fused_from_payload(raw: Mapping, path: str | os.PathLike, device: str | torch.device = 'cpu'
                       ) -> VisualInertialFilter:
    """The :class:`VisualInertialFilter` of a loaded checkpoint dict whose ``engine`` is ``'visual_ekf'``."""
    for key in ('filter', 'visual', 'speed_noise', 'metadata'):
        if not isinstance(raw.get(key), Mapping):
            raise CheckpointError(f"{path}: '{key}' is missing or not a dict (got {type(raw.get(key)).__name__})")
    inertial = filter_from_payload(raw['filter'], path)
    visual = vift_from_payload(raw['visual'], path, device)
    if visual.config.modality != 'visual':
        raise CheckpointError(f'{path}: the speed network must be visual-only, got {visual.config.modality!r}')
    try:
        noise = SpeedNoise(**raw['speed_noise'])
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: invalid 'speed_noise': {error}") from error
    metadata = {**raw['metadata'], 'checkpoint': str(path)}
    metadata.setdefault('train_config', visual.metadata.get('train_config', {}))
    return VisualInertialFilter(inertial, visual, noise, metadata)


__all__ = ['ENGINE', 'FusedOdometry', 'SpeedNoise', 'VisualInertialFilter', 'fused_from_payload', 'run_fused',
           'save_fused', 'visual_cues']
