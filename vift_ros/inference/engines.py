"""make_engine: the streaming engine of a loaded model (``load_model``), VIFT's or the inertial filter's.

Both engines follow one protocol: ``push(stamp, imu=None, image=None, encoding=None) -> result | None`` (``None`` for
the first frame after construction / ``reset()``), ``reset()``, ``modality`` ('visual_inertial' | 'inertial'),
``imu_len`` (11 rows per interval) and ``window`` (latents; ``None`` for the filter). Results carry ``stamp``,
``rel_pose`` (6,), ``pose`` (4, 4) in the first camera frame's axes, ``warming_up``, ``latency_s``, ``rel_cov`` and
``pose_cov`` (6, 6) (``None`` for VIFT).
"""
from __future__ import annotations

import torch

from vift_ros.inference.streaming import StreamingVIO


def make_engine(model, window: int | None = None, device: str | torch.device = 'cpu'):
    """``StreamingVIO(model, window, device)`` for a VIFT model, ``InertialOdometry`` for an ``InertialFilter``
    (which runs on the CPU and has no window: ``window`` must then be ``None``)."""
    from vift_ros.inertial.package import InertialFilter  # the inertial engine imports this package

    if isinstance(model, InertialFilter):
        if window is not None:
            raise ValueError(f'window={window}: the inertial filter has no window of latents; leave it unset')
        return model.engine()
    return StreamingVIO(model, window, device)


__all__ = ['make_engine']
