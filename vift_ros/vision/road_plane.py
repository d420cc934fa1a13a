"""Metric speed from the road: the camera's known height over a plane fixes the scale a single camera lacks.

Between two frames the road is a plane seen from two poses, so its image moves by the homography
``K (R + t n^T / d) K^-1`` (``X_k = R X_{k-1} + t``, plane ``n . X = d`` in the earlier camera's axes, ``d`` the camera
height). :class:`GroundSpeed` keeps the last two frames, takes ``R`` from the gyro and the direction of travel from
the filter (the car moves along its forward axis: a car cannot slide sideways), and aligns the road region of the
earlier half-size grey frame with the new one directly: Gauss-Newton on the photometric error with Huber weights, the
signed distance travelled along that direction and two tilts of ``n`` free (the tilts held near their running mean
by a prior), with the warp's exact derivatives, first on a quarter-size level from the best of a few candidate
speeds, then on every second road pixel of the half-size frame (every pixel and more iterations measured no better).
It returns the signed speed (negative: reversing) with a standard deviation from the fit. The road region is the
ground ahead (``near`` to ``far`` metres) within ``half_width`` of the arc the car turns along. (With the
translation's direction free too, weak road texture lets the fit slide sideways or backwards.) Its
:attr:`GroundStep.contrast` tells whether the road's image changes with the speed at all.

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
    ``speed`` the signed speed along the direction of travel (m/s; negative: backwards) and ``sigma`` its standard
    deviation from the fit (m/s); ``pixels`` the road pixels used; ``contrast`` how well the road's texture fixes
    the distance: the mean absolute photometric error 25 % short of and beyond the fitted distance, relative to the
    error at it, minus 1 (near 0: a road whose image hardly changes with the speed, such as lane lines along the
    direction of travel on smooth asphalt)."""

    translation: np.ndarray
    speed: float
    sigma: float
    pixels: int
    contrast: float = float('nan')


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

    def _search(self, prev: _Level, cur: _Level, R: np.ndarray, start: np.ndarray, basis: np.ndarray,
                region) -> np.ndarray:
        """The candidate start (``start``'s distance scaled by each ``search`` factor, and each of the
        ``search_speeds`` forwards and backwards, so that a prediction of the wrong sign cannot trap the fit either)
        whose warp leaves the smallest median absolute photometric error."""
        x, y, rays = region
        distances = start[0] * np.asarray(self.config.search)
        if self.config.search_speeds:
            speeds = np.asarray(self.config.search_speeds) * self._dt
            distances = np.concatenate([distances, speeds, -speeds])
        candidates = np.repeat(start[None], len(distances), axis=0)
        candidates[:, 0] = distances
        warps = [_warp(_expanded(p, basis), R, prev.K, rays, self.config.height) for p in candidates]
        u, v = np.stack([w.u for w in warps]), np.stack([w.v for w in warps])
        inside = self._inside(u, v, cur)
        error = np.abs(_sample(cur.image, u, v) - prev.image[y, x])
        cost = [np.median(e[m]) if m.sum() >= self.config.min_pixels else np.inf for e, m in zip(error, inside)]
        return candidates[int(np.argmin(cost))]

    def _align(self, prev: _Level, cur: _Level, R: np.ndarray, params: np.ndarray, basis: np.ndarray, region):
        """Gauss-Newton from ``params`` (the distance along ``basis``, two tilts); returns the parameters, the
        distance's variance and the pixels used, or None where too few road pixels land in the new frame."""
        c = self.config
        x, y, rays = region
        template = prev.image[y, x].astype(np.float64)
        params = params.copy()
        for _ in range(c.iterations):
            full = _expanded(params, basis)
            warp = _warp(full, R, prev.K, rays, c.height)
            inside = self._inside(warp.u, warp.v, cur)
            if inside.sum() < c.min_pixels:
                return None
            r = _sample(cur.image, warp.u, warp.v) - template
            J5 = _jacobian(warp, full, prev.K, rays, c.height, _sample(cur.grad_x, warp.u, warp.v),
                           _sample(cur.grad_y, warp.u, warp.v))
            J = np.stack([basis @ J5[:3], J5[3], J5[4]])
            scale = 1.4826 * float(np.median(np.abs(r[inside]))) + 1e-6
            weight = inside * np.minimum(1.0, 2.0 * scale / (np.abs(r) + 1e-9))  # Huber
            weighted = J * weight
            A, b = weighted @ J.T, weighted @ r
            prior = c.tilt_prior * float(weight @ (J5[:3] ** 2).sum(axis=0)) / 3.0 * 1e-2
            A[1:, 1:] += prior * np.eye(2)
            b[1:] += prior * (params[1:] - self.tilt)
            delta = -np.linalg.solve(A + 1e-9 * np.eye(3), b)
            params += delta
            if abs(delta[0]) < 1e-4:  # 0.1 mm
                break
        cov = scale * scale * np.linalg.inv(A + 1e-9 * np.eye(3))
        return params, float(cov[0, 0]), int(inside.sum())

    def _contrast(self, prev: _Level, cur: _Level, R: np.ndarray, params: np.ndarray, basis: np.ndarray,
                  region) -> float:
        """:attr:`GroundStep.contrast` of the fit ``params``."""
        x, y, rays = region
        template = prev.image[y, x]
        errors = []
        for factor in (0.75, 1.0, 1.25):
            trial = np.array([params[0] * factor, *params[1:]])
            warp = _warp(_expanded(trial, basis), R, prev.K, rays, self.config.height)
            inside = self._inside(warp.u, warp.v, cur)
            if inside.sum() < self.config.min_pixels:
                return float('nan')
            errors.append(float(np.mean(np.abs(_sample(cur.image, warp.u[inside], warp.v[inside])
                                               - template[inside]))))
        return 0.5 * (errors[0] + errors[2]) / max(errors[1], 1e-6) - 1.0

    def push(self, grey: np.ndarray | None) -> None:
        """A new frame (half-size grey; ``None``: missing, so that no step spans the gap)."""
        self._previous = self._current
        self._current = None if grey is None else (_level(grey, *self._intrinsics[0], self.config.stride),
                                                   _level(cv2.pyrDown(grey), *self._intrinsics[1]))

    def step(self, rotation: np.ndarray, dt: float, predicted_speed: float, turn_rate: float = 0.0,
             forward: np.ndarray | None = None) -> GroundStep | None:
        """The step between the last two frames pushed: ``rotation`` (3, 3) the camera's over the interval (the new
        camera frame in the previous one's axes, from the gyro), ``dt`` (s), ``predicted_speed`` (m/s, signed along
        ``forward``) where the search starts, ``turn_rate`` (rad/s, about the camera's y axis) bends the road region,
        ``forward`` (3,) the direction of travel in the previous camera's axes (None: its optical axis). ``None``
        without two frames of one size, below a predicted 0.5 m/s (the plane's motion too small to tell its scale)
        or where the road region leaves the image."""
        c, previous, current = self.config, self._previous, self._current
        if previous is None or current is None or previous[0].image.shape != current[0].image.shape:
            return None
        if not (dt > 0 and abs(predicted_speed) >= 0.5):
            return None
        direction = np.array([0.0, 0.0, 1.0]) if forward is None else np.asarray(forward, dtype=np.float64)
        norm = float(np.linalg.norm(direction))
        if not (np.all(np.isfinite(direction)) and direction.shape == (3,) and norm > 0):
            raise ValueError(f'forward must be a finite non-zero (3,) direction, got {forward!r}')
        direction = direction / norm
        R = np.asarray(rotation, dtype=np.float64).T
        basis = -R @ direction  # t = -R X_k of the new camera's position X_k = distance * direction
        self._dt = dt
        curvature = turn_rate / max(abs(predicted_speed), 1.0)
        start = np.array([predicted_speed * dt, *self.tilt])
        coarse = self._region(previous[1], curvature)
        start = self._search(previous[1], current[1], R, start, basis, coarse)
        coarse_fit = self._align(previous[1], current[1], R, start, basis, coarse)
        if coarse_fit is None:
            return None
        fine = self._region(previous[0], curvature)
        fit = self._align(previous[0], current[0], R, coarse_fit[0], basis, fine)
        if fit is None:
            return None
        params, variance, pixels = fit
        contrast = self._contrast(previous[0], current[0], R, params, basis, fine)
        speed = float(params[0]) / dt
        if abs(speed) > c.tilt_min_speed:
            self.tilt = c.tilt_memory * self.tilt + (1.0 - c.tilt_memory) * params[1:]
        return GroundStep(params[0] * direction, speed, math.sqrt(variance) / dt, pixels, contrast)


def _expanded(params: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """The warp's five parameters (``t`` (3), two tilts) of a distance along ``basis`` and two tilts."""
    return np.concatenate([params[0] * basis, params[1:]])


__all__ = ['CAMERA_HEIGHTS', 'GroundConfig', 'GroundSpeed', 'GroundStep', 'check_camera_height', 'half_intrinsics']
