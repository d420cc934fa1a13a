"""make_engine: the streaming engine of a loaded model (``load_model``), VIFT's or the inertial filter's.

Both engines follow one protocol: ``push(stamp, imu=None, image=None, encoding=None) -> result | None`` (``None`` for
the first frame after construction / ``reset()``), ``reset()``, ``modality`` ('visual_inertial' | 'inertial' | 'visual'),
``imu_len`` (11 rows per interval) and ``window`` (latents; ``None`` for the filter). Results carry ``stamp``,
``rel_pose`` (6,), ``pose`` (4, 4) in the first camera frame's axes, ``warming_up``, ``latency_s``, ``rel_cov`` and
``pose_cov`` (6, 6) (``None`` for VIFT).

IMU time offset (s added to IMU stamps, negative when they are late): the filter applies it itself, reporting poses
at the frame stamps by extrapolating its state (``applies_time_offset`` True), so a frame never waits for IMU stamped
after it; StreamingVIO cannot (False): its caller shifts the IMU stamps before resampling the intervals.
"""
from __future__ import annotations

import torch

from vift_ros.inference.streaming import StreamingVIO


def make_engine(model, window: int | None = None, device: str | torch.device = 'cpu', imu_time_offset: float = 0.0):
    """``StreamingVIO(model, window, device)`` for a VIFT model, ``InertialOdometry`` for an ``InertialFilter``
    (which runs on the CPU and has no window: ``window`` must then be ``None``). ``imu_time_offset`` reaches only the
    filter (see the module docstring); for a VIFT model it must be applied to the IMU stamps by the caller."""
    from vift_ros.inertial.package import InertialFilter  # the inertial engine imports this package

    if isinstance(model, InertialFilter):
        if window is not None:
            raise ValueError(f'window={window}: the inertial filter has no window of latents; leave it unset')
        return model.engine(imu_time_offset)
    return StreamingVIO(model, window, device)


__all__ = ['make_engine']
