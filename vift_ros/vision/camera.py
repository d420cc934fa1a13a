"""The input camera, without ROS: the intrinsics of the images a ``sensor_msgs/CameraInfo`` describes, and that
camera against the one a VIFT checkpoint was trained on (VIFT is camera-specific).

A checkpoint records its training camera as ``metadata['camera'] = {'width', 'height', 'fx'}`` (pixels); models
without it (``random``, the official files) have an unknown camera and are not checked.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CAMERA_TOLERANCE = 0.1  # relative difference of width, height or fx above which the cameras differ strongly


@dataclass(frozen=True)
class Camera:
    """Image size and focal length, pixels."""

    width: int
    height: int
    fx: float

    def describe(self) -> str:
        return f'{self.width}x{self.height}, fx {self.fx:.1f} px'


def image_intrinsics(k: Sequence[float] | np.ndarray, width: int, height: int, binning_x: int = 0, binning_y: int = 0,
                     roi: tuple[int, int, int, int] = (0, 0, 0, 0)) -> tuple[np.ndarray, tuple[int, int]]:
    """The camera matrix (3, 3) and size ``(width, height)`` of the images a ``sensor_msgs/CameraInfo`` describes.
    ``k`` (9 values, row-major, or (3, 3)) is for the full ``width`` x ``height`` sensor; the images are its region
    of interest ``roi`` = ``(x_offset, y_offset, roi_width, roi_height)`` (a zero width or height: the full sensor)
    binned by ``binning_x`` x ``binning_y`` (0 or 1: not binned), as REP 104 and image_geometry read them, with pixel
    centres kept (``x' = (x - x_offset + 0.5) / binning_x - 0.5``). ValueError for a matrix that is not 3x3 and
    finite, a negative binning or a region outside the sensor."""
    K = np.asarray(k, dtype=np.float64)
    if K.size != 9 or not np.all(np.isfinite(K)):
        raise ValueError(f'camera matrix k must hold 9 finite values, got {np.asarray(k).tolist()}')
    K = K.reshape(3, 3).copy()
    x_offset, y_offset, roi_width, roi_height = (int(v) for v in roi)
    if roi_width == 0 or roi_height == 0:
        x_offset, y_offset, roi_width, roi_height = 0, 0, int(width), int(height)
    if width <= 0 or height <= 0 or x_offset < 0 or y_offset < 0 or x_offset + roi_width > width \
            or y_offset + roi_height > height:
        raise ValueError(f'region of interest {roi} lies outside the {width}x{height} image')
    if binning_x < 0 or binning_y < 0:
        raise ValueError(f'binning must be 0 (none) or positive, got {binning_x} x {binning_y}')
    bin_x, bin_y = max(int(binning_x), 1), max(int(binning_y), 1)
    return binned_intrinsics(K, bin_x, bin_y, (x_offset, y_offset)), (roi_width // bin_x, roi_height // bin_y)


def binned_intrinsics(K: np.ndarray, binning_x: int, binning_y: int,
                      offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The camera matrix (3, 3) of the image cropped at ``offset`` (x, y pixels) and binned (or downsampled by an
    area average) by ``binning_x`` x ``binning_y``, pixel centres kept: ``x' = (x - x_offset + 0.5) / binning_x -
    0.5``."""
    out = np.array(K, dtype=np.float64)
    for row, shift, binning in ((0, offset[0], binning_x), (1, offset[1], binning_y)):
        out[row, :2] /= binning
        out[row, 2] = (out[row, 2] - shift + 0.5) / binning - 0.5
    return out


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
