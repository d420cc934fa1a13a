"""Metric speed from the road: the camera's known height over a plane fixes the scale a single camera lacks.

Between two frames the road is a plane seen from two poses, so its image moves by the homography
``K (R + t n^T / d) K^-1`` (``X_k = R X_{k-1} + t``, plane ``n . X = d`` in the earlier camera's axes, ``d`` the camera
height). :class:`GroundSpeed` keeps the last two frames, takes ``R`` from the gyro and aligns the road region of the
earlier half-size grey frame with the new one directly: Gauss-Newton on the photometric error with Huber weights,
the translation ``t`` and two tilts of ``n`` free (the tilts held near their running mean by a prior), with the
warp's exact derivatives, first on a quarter-size level from the best of a few candidate speeds, then on every
second road pixel of the half-size frame (every pixel and more iterations measured no better). It returns ``|t|``
over the interval with a standard deviation from the fit. The road region is the ground ahead (``near`` to ``far``
metres) within ``half_width`` of the arc the car turns along.

Tracked corners cannot do this: the road's texture is weak, and close to the car its image is stretched so much
from one frame to the next that a fixed window tracks it badly (a test on rendered frames missed the plane's motion
by 0.5-1.2 pixels of 5-13). Ground-plane scale is the usual cure for monocular car odometry drift.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vift_ros.data.kitti import KITTI_CAMERA_HEIGHT
from vift_ros.vision.camera import binned_intrinsics


CAMERA_HEIGHTS = (0.1, 10.0)  # m: the camera heights over the road the road plane accepts


def check_camera_height(height: float) -> float:
    """``height`` (m) as a float if it lies in :data:`CAMERA_HEIGHTS`, else ValueError naming the range."""
    low, high = CAMERA_HEIGHTS
    if not (isinstance(height, (int, float)) and math.isfinite(height) and low <= height <= high):
        raise ValueError(f'camera height over the road must be {low:g}-{high:g} m, got {height!r}')
    return float(height)


@dataclass(frozen=True)
class GroundConfig:
    """``height`` (m) of the camera over the road; the road region ``near``..``far`` m ahead and ``half_width`` m
    either side of the turning arc; ``tilt_prior``: weight of the prior that holds the normal's tilt at its running
    mean (``tilt_memory``: that mean's weight of the past, per frame, updated while faster than ``tilt_min_speed``
    m/s); ``search``: the candidate speeds, as factors of the predicted one, and ``search_speeds`` (m/s) whatever the
    prediction (a wrong one cannot trap the fit), tried on the coarse level; ``stride``:
    the spacing of the road pixels aligned on the fine level; ``iterations``: the most Gauss-Newton steps a level."""

    height: float = KITTI_CAMERA_HEIGHT
    near: float = 4.0
    far: float = 20.0
    half_width: float = 2.5
    tilt_prior: float = 1.0
    tilt_memory: float = 0.95
    tilt_min_speed: float = 3.0
    iterations: int = 6
    stride: int = 2
    search: tuple[float, ...] = tuple(np.round(np.linspace(0.4, 1.8, 15), 3))
    search_speeds: tuple[float, ...] = tuple(np.round(np.geomspace(1.0, 40.0, 24), 3))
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
    return binned_intrinsics(K, 2, 2)


def _plane(params: np.ndarray) -> tuple[np.ndarray, float]:
    """The road's unit normal from the two tilts (``n`` along ``(tilt_x, 1, tilt_z)``) and that vector's length."""
    normal = np.array([params[3], 1.0, params[4]])
    length = float(np.linalg.norm(normal))
    return normal / length, length


@dataclass
class _Warp:
    """Where road pixels land in the new frame under one plane motion: ``u``, ``v`` (N,), with what the derivatives
    need: the road points' inverse depths ``(n . r) / d`` in the earlier camera and ``1 / q_z``."""

    u: np.ndarray
    v: np.ndarray
    depth_inv: np.ndarray
    q_inv: np.ndarray


def _warp(params: np.ndarray, R: np.ndarray, K: np.ndarray, rays: np.ndarray, height: float) -> _Warp:
    """The warp ``q = K (R r + t (n . r) / d)`` of the viewing rays ``rays`` (2, N: x and y over z = 1)."""
    normal, _ = _plane(params)
    A, k = K @ R, K @ params[:3]
    depth_inv = (normal[0] * rays[0] + normal[1] * rays[1] + normal[2]) / height
    q = [A[i, 0] * rays[0] + A[i, 1] * rays[1] + A[i, 2] + depth_inv * k[i] for i in range(3)]
    q_inv = 1.0 / q[2]
    return _Warp(q[0] * q_inv, q[1] * q_inv, depth_inv, q_inv)


def _jacobian(warp: _Warp, params: np.ndarray, K: np.ndarray, rays: np.ndarray, height: float,
              grad_x: np.ndarray, grad_y: np.ndarray) -> np.ndarray:
    """Derivatives (5, N) of the warped intensities by the five parameters, exact through the image gradients
    ``grad_x``, ``grad_y`` sampled at the warped pixels."""
    normal, length = _plane(params)
    k = K @ params[:3]
    along = grad_x * warp.u + grad_y * warp.v  # d(u, v) / dq = (I - (u, v) e_z^T) / q_z, folded with the gradient
    J = np.empty((5, len(warp.u)))
    scale = warp.depth_inv * warp.q_inv
    for i in range(3):
        J[i] = (grad_x * K[0, i] + grad_y * K[1, i] - along * K[2, i]) * scale
    motion = (grad_x * k[0] + grad_y * k[1] - along * k[2]) * warp.q_inv
    for column, axis in ((3, 0), (4, 2)):
        tilt = (np.eye(3)[axis] - normal * normal[axis]) / length
        J[column] = (tilt[0] * rays[0] + tilt[1] * rays[1] + tilt[2]) / height * motion
    return J


def _sample(image: np.ndarray, u: np.ndarray, v: np.ndarray, width: int = 4096) -> np.ndarray:
    """Bilinear samples of ``image`` at ``u``, ``v`` (any shape; laid out in rows of ``width``, as OpenCV's
    remap takes maps under 32767 columns)."""
    n = u.size
    rows = -(-n // width)
    maps = [np.zeros(rows * width, np.float32) for _ in range(2)]
    maps[0][:n], maps[1][:n] = u.ravel(), v.ravel()
    sampled = cv2.remap(image, maps[0].reshape(rows, width), maps[1].reshape(rows, width), cv2.INTER_LINEAR)
    return sampled.ravel()[:n].reshape(u.shape)


class GroundSpeed:
    """Streaming road-plane speed over half-size grey frames (:func:`vift_ros.vision.standstill.grey_half`) of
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

    def _region(self, level: _Level, curvature: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The road region: pixel columns and rows (N,) and viewing rays (2, N) of the ground points ahead within
        ``half_width`` of the arc."""
        c = self.config
        key = (level.image.shape, level.K[0, 0], level.stride)
        if key not in self._grids:  # per level: ground depth and lateral position of each pixel below the horizon
            (h, w), step = level.image.shape, level.stride
            y, x = np.mgrid[0:h:step, 0:w:step]
            rays = np.stack([x, y, np.ones_like(x)], axis=-1).astype(np.float64) @ level.K_inv.T
            below = rays[..., 1] > c.height / c.far * rays[..., 2]
            rays = (rays[below][:, :2] / rays[below][:, 2:]).T
            depth = c.height / rays[1]
            self._grids[key] = (x[below], y[below], rays, depth, rays[0] * depth)
        x, y, rays, depth, lateral = self._grids[key]
        inside = (depth > c.near) & (np.abs(lateral - curvature * depth ** 2 / 2.0) < c.half_width)
        return x[inside], y[inside], np.ascontiguousarray(rays[:, inside])

    @staticmethod
    def _inside(u: np.ndarray, v: np.ndarray, level: _Level) -> np.ndarray:
        """Which warped pixels land where ``level``'s image and gradients can be interpolated."""
        h, w = level.image.shape
        return (u > 1) & (u < w - 2) & (v > 1) & (v < h - 2)

    def _search(self, prev: _Level, cur: _Level, R: np.ndarray, start: np.ndarray, region) -> np.ndarray:
        """The candidate start (``start`` with its forward motion scaled by each ``search`` factor) whose warp
        leaves the smallest median absolute photometric error."""
        x, y, rays = region
        factors = np.asarray(self.config.search)
        if self.config.search_speeds and start[2] != 0:
            factors = np.concatenate([factors, np.asarray(self.config.search_speeds) * self._dt / -start[2]])
        candidates = np.repeat(start[None], len(factors), axis=0)
        candidates[:, 2] *= factors
        warps = [_warp(p, R, prev.K, rays, self.config.height) for p in candidates]
        u, v = np.stack([w.u for w in warps]), np.stack([w.v for w in warps])
        inside = self._inside(u, v, cur)
        error = np.abs(_sample(cur.image, u, v) - prev.image[y, x])
        cost = [np.median(e[m]) if m.sum() >= self.config.min_pixels else np.inf for e, m in zip(error, inside)]
        return candidates[int(np.argmin(cost))]

    def _align(self, prev: _Level, cur: _Level, R: np.ndarray, params: np.ndarray, region):
        """Gauss-Newton from ``params`` (t (3), two tilts); returns the parameters, the translation covariance
        (3, 3) and the pixels used, or None where too few road pixels land in the new frame."""
        c = self.config
        x, y, rays = region
        template = prev.image[y, x].astype(np.float64)
        params = params.copy()
        for _ in range(c.iterations):
            warp = _warp(params, R, prev.K, rays, c.height)
            inside = self._inside(warp.u, warp.v, cur)
            if inside.sum() < c.min_pixels:
                return None
            r = _sample(cur.image, warp.u, warp.v) - template
            J = _jacobian(warp, params, prev.K, rays, c.height, _sample(cur.grad_x, warp.u, warp.v),
                          _sample(cur.grad_y, warp.u, warp.v))
            scale = 1.4826 * float(np.median(np.abs(r[inside]))) + 1e-6
            weight = inside * np.minimum(1.0, 2.0 * scale / (np.abs(r) + 1e-9))  # Huber
            weighted = J * weight
            A, b = weighted @ J.T, weighted @ r
            prior = c.tilt_prior * np.trace(A[:3, :3]) / 3.0 * 1e-2
            A[3:, 3:] += prior * np.eye(2)
            b[3:] += prior * (params[3:] - self.tilt)
            delta = -np.linalg.solve(A + 1e-9 * np.eye(5), b)
            params += delta
            if np.abs(delta[:3]).max() < 1e-4:  # 0.1 mm
                break
        cov = scale * scale * np.linalg.inv(A + 1e-9 * np.eye(5))
        return params, cov[:3, :3], int(inside.sum())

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
        self._dt = dt
        curvature = turn_rate / max(predicted_speed, 1.0)
        start = np.array([0.0, 0.0, -predicted_speed * dt, *self.tilt])
        coarse = self._region(previous[1], curvature)
        start = self._search(previous[1], current[1], R, start, coarse)
        coarse_fit = self._align(previous[1], current[1], R, start, coarse)
        if coarse_fit is None:
            return None
        fit = self._align(previous[0], current[0], R, coarse_fit[0], self._region(previous[0], curvature))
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


__all__ = ['CAMERA_HEIGHTS', 'GroundConfig', 'GroundSpeed', 'GroundStep', 'check_camera_height', 'half_intrinsics']
