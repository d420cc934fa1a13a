"""The one interface of the streaming engines: everything above them (the pipeline, the node, the tools) calls
:class:`OdometryEngine` members only, never asks which engine it has.

``push(stamp, imu=None, image=None, encoding=None)`` adds one frame (``imu`` (``imu_len``, 6): the interval since
the previous frame, evenly spaced, both ends included; an engine whose ``imu_own_rate`` is True takes any number of
rows instead, as many as the IMU's own rate gives, and integrates every one; ``image`` a raw frame or what
:meth:`~OdometryEngine.prepare_image` made of it) and returns an :class:`EngineResult`, or ``None`` for the first
frame after construction / :meth:`~OdometryEngine.reset`; a ``ValueError`` changes nothing.

IMU time offset (s added to IMU stamps, negative when they are late): an engine whose ``applies_time_offset`` is
True applies it itself (the filters report poses at the frame stamps by extrapolating their state), so a frame never
waits for IMU stamped after it; for the others (VIFT) the caller shifts the IMU stamps before resampling.
"""
from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vift_ros.engines.precision import Precision


@runtime_checkable
class EngineResult(Protocol):
    """One frame's output: ``rel_pose`` (6,) ``[rx, ry, rz, tx, ty, tz]`` of the new camera frame in the previous
    one, ``pose`` (4, 4) in the first camera frame's axes, ``rel_cov`` / ``pose_cov`` (6, 6) or ``None`` (no
    uncertainty of its own), ``warming_up`` while a window fills, ``latency_s`` of the push."""

    stamp: float
    rel_pose: np.ndarray
    pose: np.ndarray
    rel_cov: np.ndarray | None
    pose_cov: np.ndarray | None
    warming_up: bool
    latency_s: float


@runtime_checkable
class OdometryEngine(Protocol):
    """A streaming odometry engine (module docstring). ``modality``: 'visual_inertial' | 'inertial' | 'visual';
    ``window``: latents (``None`` for the filter); ``precision``: what it runs in and why; ``default_threads``:
    torch threads when the user sets none (``None``: torch's default); ``bridges_dropouts``: :meth:`bridge` steps on
    the IMU alone through a camera drop-out; ``steps_on_images``: :meth:`visual_step` steps on the images alone
    while the IMU is silent; ``camera_note``: why the last frame had no image measurement (``None``: nothing to
    say); ``camera_height``: the road plane's camera height over the road (m; ``None``: the engine measures no road
    plane); ``network_engine``: the StreamingVIO that runs its network (``None``: none); ``update_counts``: per
    measurement cue ``[accepted, rejected]`` filter updates since construction (empty for an engine that is not a
    filter); ``start_up``: the up direction (unit, against gravity) in the first frame's camera axes as the engine
    estimates it (``None``: it does not know gravity, or no frame yet)."""

    modality: str
    imu_len: int
    imu_own_rate: bool
    steps_on_images: bool
    window: int | None
    precision: Precision
    applies_time_offset: bool
    bridges_dropouts: bool
    default_threads: int | None
    camera_note: str | None
    camera_height: float | None
    network_engine: Any
    update_counts: dict[str, list[int]]
    start_up: np.ndarray | None

    @property
    def last_stamp(self) -> float | None: ...

    def reset(self) -> None: ...

    def push(self, stamp: float, imu: Any = None, image: Any = None, encoding: str | None = None
             ) -> EngineResult | None: ...

    def prepare_image(self, image: np.ndarray, encoding: str | None = None) -> Any:
        """The frame as :meth:`push` takes it, made without touching the engine's state (the node prepares the next
        frame while a push runs); ValueError for a bad image or encoding."""

    def set_camera(self, camera_matrix: np.ndarray, image_size: tuple[int, int] | None = None,
                   height: float | None = None) -> bool:
        """The intrinsics of the input images and the camera's ``height`` over the road (m; None: the model's);
        False (nothing changes) where the engine has no use for them."""

    def bridge(self, stamp: float, imu: Any) -> EngineResult | None:
        """A frame without an image; only where ``bridges_dropouts``; None for the first frame (the filter starts)."""

    def visual_step(self, stamp: float, image: Any, encoding: str | None = None) -> EngineResult | None:
        """A frame while the IMU is silent, from the image alone; only where ``steps_on_images`` (a network that
        sees images without needing the IMU). The next push starts a new window (the caller resets first)."""

    def set_camera_offset(self, offset: np.ndarray) -> bool:
        """Where the camera's optical centre sits in the IMU frame (3,) [m, body axes]: a filter then reports that
        point's pose, not the IMU's; False (nothing changes) for an engine that reports the camera's motion itself
        (a network)."""

    def set_imu_noise(self, values: Mapping[str, float]) -> bool:
        """The IMU noise of the engine's filter from the next frame on (Kalibr names:
        :data:`vift_ros.filter.config.IMU_NOISE`); False (nothing changes) for an engine without a filter."""


class EngineDefaults:
    """The members an engine without the matching ability shares: no bridging, no camera, torch's threads."""

    bridges_dropouts = False
    steps_on_images = False  # no visual_step: the engine needs the IMU for every frame
    imu_own_rate = False  # takes exactly imu_len rows per interval (a network)
    default_threads: int | None = None
    camera_note: str | None = None
    camera_height: float | None = None  # the road plane's camera height over the road (m); None: no road plane
    network_engine = None
    update_counts: Mapping[str, list[int]] = MappingProxyType({})  # not a filter: no updates to count
    start_up: np.ndarray | None = None  # gravity unknown (a network)

    def prepare_image(self, image: np.ndarray, encoding: str | None = None) -> Any:
        return image

    def set_camera(self, camera_matrix: np.ndarray, image_size: tuple[int, int] | None = None,
                   height: float | None = None) -> bool:
        return False

    def set_imu_noise(self, values: Mapping[str, float]) -> bool:
        return False

    def visual_step(self, stamp: float, image: Any, encoding: str | None = None) -> EngineResult | None:
        raise NotImplementedError(f'{type(self).__name__} needs the IMU for every frame (steps_on_images False)')

    def set_camera_offset(self, offset: np.ndarray) -> bool:
        return False

    def bridge(self, stamp: float, imu: Any) -> EngineResult:
        raise NotImplementedError(f'{type(self).__name__} does not bridge camera drop-outs (bridges_dropouts False)')


__all__ = ['EngineDefaults', 'EngineResult', 'OdometryEngine']
