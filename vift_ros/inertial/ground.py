"""Metric speed from the road: the camera's known height over a plane fixes the scale a single camera lacks.

Between two frames the road is a plane seen from two poses, so its image moves by the homography
``K (R + t n^T / d) K^-1`` (``X_k = R X_{k-1} + t``, plane ``n . X = d`` in the earlier camera's axes, ``d`` the camera
height). :class:`GroundSpeed` keeps the last two frames, takes ``R`` from the gyro and aligns the road region of the
earlier half-size grey frame with the new one directly: Gauss-Newton on the photometric error with Huber weights,
the translation ``t`` and two tilts of ``n`` free (the tilts held near their running mean by a prior), first on a
quarter-size level from the best of a few candidate speeds. It returns ``|t|`` over the interval with a standard
deviation from the fit. The road region is the ground ahead (``near`` to ``far`` metres) within ``half_width`` of
the arc the car turns along.

Tracked corners cannot do this: the road's texture is weak, and close to the car its image is stretched so much
from one frame to the next that a fixed window tracks it badly (a test on rendered frames missed the plane's motion
by 0.5-1.2 pixels of 5-13). Ground-plane scale is the usual cure for monocular car odometry drift.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

@dataclass(frozen=True)
class GroundConfig:
    """``height`` (m) of the camera over the road; the road region ``near``..``far`` m ahead and ``half_width`` m
    either side of the turning arc; ``tilt_prior``: weight of the prior that holds the normal's tilt at its running
    mean (``tilt_memory``: that mean's weight of the past, per frame, updated while faster than ``tilt_min_speed``
    m/s); ``search``: the candidate speeds, as factors of the predicted one, tried on the coarse level; ``stride``:
    the spacing of the road pixels aligned on the fine level."""

    height: float = 1.65
    near: float = 4.0
    far: float = 20.0
    half_width: float = 2.5
    tilt_prior: float = 1.0
    tilt_memory: float = 0.95
    tilt_min_speed: float = 3.0
    iterations: int = 15
    stride: int = 1
    search: tuple[float, ...] = tuple(np.round(np.linspace(0.4, 1.8, 15), 3))
    min_pixels: int = 500

    def __post_init__(self) -> None:
        if not (self.height > 0 and 0 < self.near < self.far and self.half_width > 0 and self.tilt_prior >= 0
                and 0 <= self.tilt_memory < 1 and self.iterations > 0 and self.stride >= 1 and self.search
                and min(self.search) > 0):
            raise ValueError(f'invalid ground configuration: {self}')


@dataclass(frozen=True)
class GroundStep:
    """One frame interval: ``translation`` (3,) the new camera's position in the previous camera's axes (m),
    ``speed`` its length over the interval (m/s) and ``sigma`` that speed's standard deviation from the fit (m/s);
    ``pixels`` the road pixels used."""

    translation: np.ndarray
    speed: float
    sigma: float
    pixels: int


@dataclass
class _Level:
    """One pyramid level of a frame: the blurred image, its gradients, the level's intrinsics (and their inverse)
    and the spacing of the road pixels aligned on it."""

    image: np.ndarray
    grad_x: np.ndarray
    grad_y: np.ndarray
    K: np.ndarray
    K_inv: np.ndarray
    stride: int


def _level(image: np.ndarray, K: np.ndarray, K_inv: np.ndarray, stride: int = 1) -> _Level:
    blurred = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0)
    return _Level(blurred, cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=3) / 8.0,
                  cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=3) / 8.0, K, K_inv, stride)


def half_intrinsics(K: np.ndarray) -> np.ndarray:
    """Intrinsics of an image downsampled by 2 (pixel centres: ``x' = (x + 0.5) / 2 - 0.5``)."""
    out = np.array(K, dtype=np.float64)
    out[:2, :2] /= 2.0
    out[:2, 2] = (out[:2, 2] + 0.5) / 2.0 - 0.5
    return out


def _homography(params: np.ndarray, R: np.ndarray, level: _Level, height: float) -> np.ndarray:
    normal = np.array([params[3], 1.0, params[4]])
    return level.K @ (R + np.outer(params[:3], normal / np.linalg.norm(normal)) / height) @ level.K_inv


def _project(H: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    return (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w, (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w


class GroundSpeed:
    """Streaming road-plane speed over half-size grey frames (:func:`vift_ros.inertial.standstill.grey_half`) of
    a camera with intrinsics ``K`` (3, 3) at that size."""

    def __init__(self, K: np.ndarray, config: GroundConfig | None = None) -> None:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f'camera matrix must be a finite (3, 3) with positive focal lengths, got {K}')
        self.K, self.config = K, config or GroundConfig()
        self._intrinsics = [(k, np.linalg.inv(k)) for k in (K, half_intrinsics(K))]  # fine, coarse level
        self.reset()

    def reset(self) -> None:
        self._previous: tuple[_Level, _Level] | None = None
        self._current: tuple[_Level, _Level] | None = None
        self.tilt = np.zeros(2)
        self._grids: dict[tuple, tuple[np.ndarray, ...]] = {}

    def _region(self, level: _Level, curvature: float) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (x, y) of the road region: ground points ahead within ``half_width`` of the arc."""
        c = self.config
        key = (level.image.shape, level.K[0, 0], level.stride)
        if key not in self._grids:  # per level: ground depth and lateral position of each pixel below the horizon
            K, (h, w), step = level.K, level.image.shape, level.stride
            y, x = np.mgrid[0:h:step, 0:w:step].astype(np.float64)
            ray_y = (y - K[1, 2]) / K[1, 1]
            below = ray_y > c.height / c.far
            depth = c.height / ray_y[below]
            self._grids[key] = (x[below], y[below], depth, (x[below] - K[0, 2]) / K[0, 0] * depth)
        x, y, depth, lateral = self._grids[key]
        inside = (depth > c.near) & (np.abs(lateral - curvature * depth ** 2 / 2.0) < c.half_width)
        return x[inside], y[inside]

    def _residual(self, prev: _Level, cur: _Level, x, y, params, R):
        H = _homography(params, R, prev, self.config.height)
        u, v = _project(H, x, y)
        h, w = cur.image.shape
        inside = (u > 1) & (u < w - 2) & (v > 1) & (v < h - 2)
        maps = u.astype(np.float32)[None], v.astype(np.float32)[None]
        warped = cv2.remap(cur.image, *maps, cv2.INTER_LINEAR)[0].astype(np.float64)
        return warped - prev.image[y.astype(np.intp), x.astype(np.intp)], inside, u, v, maps

    def _align(self, prev: _Level, cur: _Level, R: np.ndarray, params: np.ndarray, curvature: float):
        """Gauss-Newton from ``params`` (t (3), two tilts); returns the parameters, the translation covariance
        (3, 3) and the pixels used, or None where too few road pixels land in the new frame."""
        c = self.config
        x, y = self._region(prev, curvature)
        params = params.copy()
        for _ in range(c.iterations):
            r, inside, u, v, maps = self._residual(prev, cur, x, y, params, R)
            if inside.sum() < c.min_pixels:
                return None
            gx = cv2.remap(cur.grad_x, *maps, cv2.INTER_LINEAR)[0]
            gy = cv2.remap(cur.grad_y, *maps, cv2.INTER_LINEAR)[0]
            J = np.empty((len(x), 5))
            for i in range(5):
                step = np.zeros(5)
                step[i] = 1e-4
                u2, v2 = _project(_homography(params + step, R, prev, c.height), x, y)
                J[:, i] = (gx * (u2 - u) + gy * (v2 - v)) / 1e-4
            scale = 1.4826 * float(np.median(np.abs(r[inside]))) + 1e-6
            weight = inside * np.minimum(1.0, 2.0 * scale / (np.abs(r) + 1e-9))  # Huber
            A = (J * weight[:, None]).T @ J
            b = (J * weight[:, None]).T @ r
            prior = c.tilt_prior * np.trace(A[:3, :3]) / 3.0 * 1e-2
            A[3:, 3:] += prior * np.eye(2)
            b[3:] += prior * (params[3:] - self.tilt)
            delta = -np.linalg.solve(A + 1e-9 * np.eye(5), b)
            params += delta
            if np.abs(delta[:3]).max() < 1e-4:  # 0.1 mm
                break
        cov = scale * scale * np.linalg.inv(A + 1e-9 * np.eye(5))
        return params, cov[:3, :3], int(inside.sum())

    def _cost(self, prev: _Level, cur: _Level, x, y, params, R) -> float:
        r, inside, *_ = self._residual(prev, cur, x, y, params, R)
        return float(np.median(np.abs(r[inside]))) if inside.sum() >= self.config.min_pixels else np.inf

    def push(self, grey: np.ndarray | None) -> None:
        """A new frame (half-size grey; ``None``: missing, so that no step spans the gap)."""
        self._previous = self._current
        self._current = None if grey is None else (_level(grey, *self._intrinsics[0], self.config.stride),
                                                    _level(cv2.pyrDown(grey), *self._intrinsics[1]))

    def step(self, rotation: np.ndarray, dt: float, predicted_speed: float, turn_rate: float = 0.0
             ) -> GroundStep | None:
        """The step between the last two frames pushed: ``rotation`` (3, 3) the camera's over the interval (the new
        camera frame in the previous one's axes, from the gyro), ``dt`` (s), ``predicted_speed`` (m/s) where the
        search starts, ``turn_rate`` (rad/s, about the camera's y axis) bends the road region. ``None`` without two
        frames of one size, below a predicted 0.5 m/s (the plane's motion too small to tell its scale) or where the
        road region leaves the image."""
        c, previous, current = self.config, self._previous, self._current
        if previous is None or current is None or previous[0].image.shape != current[0].image.shape:
            return None
        if not (dt > 0 and predicted_speed >= 0.5):
            return None
        R = np.asarray(rotation, dtype=np.float64).T
        curvature = turn_rate / max(predicted_speed, 1.0)
        start = np.array([0.0, 0.0, -predicted_speed * dt, *self.tilt])
        x, y = self._region(previous[1], curvature)
        candidates = [np.r_[start[:2], start[2] * f, start[3:]] for f in c.search]
        start = min(candidates, key=lambda p: self._cost(previous[1], current[1], x, y, p, R))
        coarse_fit = self._align(previous[1], current[1], R, start, curvature)
        if coarse_fit is None:
            return None
        fit = self._align(previous[0], current[0], R, coarse_fit[0], curvature)
        if fit is None:
            return None
        params, cov, pixels = fit
        t = params[:3]
        length = float(np.linalg.norm(t))
        direction = t / max(length, 1e-9)
        speed = length / dt
        if speed > c.tilt_min_speed:
            self.tilt = c.tilt_memory * self.tilt + (1.0 - c.tilt_memory) * params[3:]
        return GroundStep(-R.T @ t, speed, float(np.sqrt(direction @ cov @ direction)) / dt, pixels)


__all__ = ['GroundConfig', 'GroundSpeed', 'GroundStep', 'half_intrinsics']
