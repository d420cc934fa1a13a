"""The input camera against the one a VIFT checkpoint was trained on (VIFT is camera-specific), without ROS.

A checkpoint records its training camera as ``metadata['camera'] = {'width', 'height', 'fx'}`` (pixels); models
without it (``random``, the official files) have an unknown camera and are not checked.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

CAMERA_TOLERANCE = 0.1  # relative difference of width, height or fx above which the cameras differ strongly


@dataclass(frozen=True)
class Camera:
    """Image size and focal length, pixels."""

    width: int
    height: int
    fx: float

    def describe(self) -> str:
        return f'{self.width}x{self.height}, fx {self.fx:.1f} px'


def model_camera(metadata: Mapping[str, Any] | None) -> Camera | None:
    """The training camera of a checkpoint's metadata, None when it records none (or not all three values)."""
    camera = (metadata or {}).get('camera')
    if not isinstance(camera, Mapping) or not {'width', 'height', 'fx'} <= camera.keys():
        return None
    return Camera(int(camera['width']), int(camera['height']), float(camera['fx']))


def camera_mismatch(actual: Camera, trained: Camera | None, tolerance: float = CAMERA_TOLERANCE) -> str | None:
    """Why ``actual`` differs strongly from the ``trained`` camera (more than ``tolerance`` relative in width, height
    or fx), or None (close enough, or the training camera is unknown)."""
    if trained is None:
        return None
    differ = [name for name in ('width', 'height', 'fx')
              if abs(getattr(actual, name) - getattr(trained, name)) > tolerance * abs(getattr(trained, name))]
    if not differ:
        return None
    return (f'camera {actual.describe()} differs by more than {tolerance:.0%} in {", ".join(differ)} from the camera '
            f'the model was trained on ({trained.describe()}): VIFT is camera-specific, expect degraded odometry '
            f'(retrain or fine-tune on this camera)')
