"""Standstill from the images: the disparity of tracked corners between consecutive frames (as OpenVINS's
zero-velocity detector does), with OpenCV.

A network regressing the speed reads a stop as slow driving (it sees few stops in training); two frames of a
standing car show the same scene, so the features tracked from one to the next barely move. :class:`Disparity`
keeps the previous frame (grey, half size) and returns, for each new frame, the median displacement in pixels of
the corners of the previous frame tracked into it (pyramidal Lucas-Kanade), or ``None`` where too few corners were
tracked to tell.
"""
from __future__ import annotations

import cv2
import numpy as np

MAX_CORNERS = 300
MIN_TRACKED = 30  # fewer tracked corners: no verdict
LK = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))


def grey_half(image: np.ndarray, encoding: str = 'rgb8') -> np.ndarray:
    """uint8 grey image at half the size (area averaged) of a raw ``mono8``/``rgb8``/``bgr8``/``rgba8``/``bgra8``
    frame: what :class:`Disparity` tracks on."""
    if image.ndim == 3:
        code = {'rgb8': cv2.COLOR_RGB2GRAY, 'bgr8': cv2.COLOR_BGR2GRAY, 'rgba8': cv2.COLOR_RGBA2GRAY,
                'bgra8': cv2.COLOR_BGRA2GRAY}.get(encoding)
        if code is None:
            raise ValueError(f'a {image.shape[2]}-channel image needs an rgb8/bgr8/rgba8/bgra8 encoding, '
                             f'got {encoding!r}')
        image = cv2.cvtColor(np.ascontiguousarray(image), code)
    elif image.ndim != 2:
        raise ValueError(f'image must be (H, W) or (H, W, C), got shape {image.shape}')
    height, width = image.shape
    return cv2.resize(np.ascontiguousarray(image, dtype=np.uint8), (max(width // 2, 1), max(height // 2, 1)),
                      interpolation=cv2.INTER_AREA)


class Disparity:
    """Median corner displacement (pixels of the half-size grey frame) between consecutive frames."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._previous: np.ndarray | None = None

    def push(self, grey: np.ndarray | None) -> float | None:
        """The disparity from the previous frame to ``grey`` (from :func:`grey_half`); ``None`` for the first frame,
        after a missing frame (``grey`` None) or a size change, or where fewer than ``MIN_TRACKED`` corners were
        tracked."""
        previous, self._previous = self._previous, grey
        if previous is None or grey is None or previous.shape != grey.shape:
            return None
        corners = cv2.goodFeaturesToTrack(previous, MAX_CORNERS, 0.01, 8)
        if corners is None or len(corners) < MIN_TRACKED:
            return None
        tracked, status, _ = cv2.calcOpticalFlowPyrLK(previous, grey, corners, None, **LK)
        good = status.ravel() == 1
        if good.sum() < MIN_TRACKED:
            return None
        return float(np.median(np.linalg.norm((tracked - corners).reshape(-1, 2)[good], axis=1)))


__all__ = ['Disparity', 'grey_half']
