"""StreamingVIO: VIFT one frame at a time, the engine behind ``vift_node``, and the streaming protocol it follows.

Each new frame is paired with the previous one and encoded once (``VIFT.encode_sequence``); its latent joins a
rolling window of ``window`` latents; the pose transformer runs on the window and the output at the newest position
is the relative pose of the new interval (:func:`rolling_poses`). The model is causal, so while the window fills
this equals VIFT's first-window outputs, and once it is full it is VIFT's stride-1 history protocol (docs/conventions.md
§4, "Inference").
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from vift_ros.geometry import pose6_to_matrix
from vift_ros.inference.preprocess import infer_encoding, preprocess_image


@dataclass(frozen=True)
class StepResult:
    """Output of one :meth:`StreamingVIO.push` after the first frame.

    ``rel_pose`` (6,) ``[rx, ry, rz, tx, ty, tz]`` maps the new camera frame into the previous one; ``pose`` (4, 4)
    is the new camera pose in the first frame's camera axes; ``window_fill`` latents are in the window,
    ``warming_up`` while it holds fewer than ``window``; ``latency_s`` is the wall time of the push; ``rel_cov`` and
    ``pose_cov`` are ``None`` (VIFT has no uncertainty; see ``InertialStepResult``).
    """

    stamp: float
    rel_pose: np.ndarray
    pose: np.ndarray
    window_fill: int
    warming_up: bool
    latency_s: float
    rel_cov: None = None  # the inertial engine's covariances; VIFT gives none
    pose_cov: None = None


def resolve_device(device: str | torch.device) -> torch.device:
    """``'auto'`` -> CUDA when available, else CPU; anything else as ``torch.device``.

    Raises ValueError for a CUDA device when torch sees none.
    """
    if device == 'auto':
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    resolved = torch.device(device)
    if resolved.type == 'cuda' and not torch.cuda.is_available():
        raise ValueError(f"device={str(device)!r} but torch sees no CUDA device; use device 'cpu' or 'auto'")
    return resolved


def imu_tensor(imu: np.ndarray | torch.Tensor, rows: int, what: str = 'imu') -> torch.Tensor:
    """Check that ``imu`` is a finite (rows, 6) array and return it as float32 tensor."""
    if isinstance(imu, torch.Tensor):
        imu = imu.detach().cpu().numpy()
    array = np.asarray(imu)
    if array.shape != (rows, 6):
        raise ValueError(f'{what} must have shape ({rows}, 6) [ax, ay, az, wx, wy, wz], got {array.shape}')
    if not np.issubdtype(array.dtype, np.number):
        raise ValueError(f'{what} must be numeric, got {array.dtype}')
    bad = np.flatnonzero(~np.all(np.isfinite(array), axis=1))
    if bad.size:
        raise ValueError(f'{what} has a non-finite value in row {bad[0]}: {array[bad[0]].tolist()}')
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))


def check_stamp(stamp: float, last: float | None) -> float:
    """``stamp`` as a float; ValueError unless it is finite and later than ``last`` (the previous accepted stamp)."""
    stamp = float(stamp)
    if not math.isfinite(stamp):
        raise ValueError(f'stamp must be finite, got {stamp}')
    if last is not None and stamp <= last:
        raise ValueError(f'stamps must increase: got {stamp} after {last}')
    return stamp


def rolling_poses(model: torch.nn.Module, latents: torch.Tensor, window: int, start: int = 0,
                  chunk: int = 512) -> torch.Tensor:
    """Relative poses (L - start, 6) of latents (L, D) from output ``start`` on, by the streaming protocol.

    Output k is the newest pose of the window of latents ``max(0, k-window+1) .. k``. The outputs of the first window
    (k < window) come from one pass over latents ``0 .. min(window, L) - 1`` (the causal mask makes them equal), as in
    VIFT's test protocol; every later output from a pass over its own window, ``chunk`` windows at a time.
    """
    count, first = len(latents), min(window, len(latents))
    out = [model.poses(latents[None, :first])[0, start:]] if start < first else []
    offsets = torch.arange(1 - window, 1, device=latents.device)
    for begin in range(max(first, start), count, chunk):
        ends = torch.arange(begin, min(begin + chunk, count), device=latents.device)
        out.append(model.poses(latents[ends[:, None] + offsets])[:, -1])
    return torch.cat(out)


class StreamingVIO:
    """Frame-by-frame VIFT with a rolling window of latents and the chained absolute pose.

    ``window`` is the number of latents (default ``model.config.window``: 11 for our checkpoints, 10 for official
    VIFT ones). The model is moved to ``device`` (``'cpu'``, ``'cuda'``, ``'auto'``) and put in eval mode.
    """

    def __init__(self, model: torch.nn.Module, window: int | None = None, device: str | torch.device = 'cpu') -> None:
        self.window = int(model.config.window if window is None else window)
        if self.window < 1:
            raise ValueError(f'window must be at least 1 latent, got {window}')
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        config = model.config
        self.modality = config.modality
        self.applies_time_offset = False  # the caller shifts IMU stamps (see inference.engines)
        self.visual = config.uses_images
        self.image_size = (config.img_h, config.img_w)
        self.imu_len = config.imu_len
        self._latents: deque[torch.Tensor] = deque(maxlen=self.window)
        self.reset()

    def reset(self, start_pose: np.ndarray | None = None) -> None:
        """Forget the window and the previous frame; the trajectory restarts at ``start_pose`` (default identity)."""
        if start_pose is not None and np.asarray(start_pose).shape != (4, 4):
            raise ValueError(f'start_pose must be a (4, 4) transform, got shape {np.asarray(start_pose).shape}')
        self._latents.clear()
        self._previous_image: torch.Tensor | None = None
        self._last_stamp: float | None = None
        self._pose = np.eye(4) if start_pose is None else np.array(start_pose, dtype=np.float64)
        self.frames = 0

    @property
    def pose(self) -> np.ndarray:
        """Current absolute camera pose (4, 4) (a copy)."""
        return self._pose.copy()

    @property
    def window_fill(self) -> int:
        """Latents currently in the window."""
        return len(self._latents)

    @property
    def last_stamp(self) -> float | None:
        """Stamp of the last accepted frame, ``None`` after construction or :meth:`reset`."""
        return self._last_stamp

    def _image_tensor(self, image: np.ndarray | torch.Tensor | None, encoding: str | None) -> torch.Tensor:
        if image is None:
            raise ValueError('the visual-inertial model needs an image with every frame, got None')
        if isinstance(image, torch.Tensor):
            expected = (3, *self.image_size)
            if tuple(image.shape) != expected or not image.is_floating_point():
                raise ValueError(f'a preprocessed image must be a float tensor of shape {expected}, got '
                                 f'{image.dtype} {tuple(image.shape)}')
            tensor = image.to(torch.float32)
        elif isinstance(image, np.ndarray):
            tensor = preprocess_image(image, encoding or infer_encoding(image), self.image_size)
        else:
            raise ValueError(f'image must be a uint8 numpy array or a preprocessed tensor, got {type(image).__name__}')
        return tensor.to(self.device)

    @torch.inference_mode()
    def push(self, stamp: float, imu: np.ndarray | torch.Tensor | None = None,
             image: np.ndarray | torch.Tensor | None = None, encoding: str | None = None) -> StepResult | None:
        """Add one frame; returns its :class:`StepResult`, or ``None`` for the first frame after construction/reset.

        ``imu`` (11, 6) holds the samples of the interval since the previous frame, both ends included (ignored on
        the first frame). ``image`` (visual-inertial models only; ignored by inertial ones) is a raw uint8 array,
        whose ``encoding`` (``rgb8``, ``bgr8``, ``mono8``, ``rgba8``, ``bgra8``) defaults to mono8 / rgb8 / rgba8 by
        shape, or a tensor (3, H, W) from :func:`preprocess_image`. Stamps (seconds) must increase strictly.
        Nothing changes when a ``ValueError`` is raised.
        """
        started = time.perf_counter()
        stamp = check_stamp(stamp, self._last_stamp)
        first = self._last_stamp is None
        imu_rows = None
        if not first:
            if imu is None:
                raise ValueError(f'imu ({self.imu_len}, 6) of the interval since the previous frame is required')
            imu_rows = imu_tensor(imu, self.imu_len).to(self.device)
        current = self._image_tensor(image, encoding) if self.visual else None
        if first:
            self._previous_image, self._last_stamp = current, stamp
            self.frames = 1
            return None

        frames = torch.stack((self._previous_image, current))[None] if self.visual else None
        latent = self.model.encode_sequence(frames, imu_rows[None])[0, 0]
        window = torch.stack([*self._latents, latent][-self.window:])
        rel_pose = rolling_poses(self.model, window, self.window, start=len(window) - 1)[0].double().cpu().numpy()
        pose = self._pose @ pose6_to_matrix(rel_pose)

        self._latents.append(latent)
        self._previous_image, self._last_stamp, self._pose = current, stamp, pose
        self.frames += 1
        fill = len(self._latents)
        return StepResult(stamp=stamp, rel_pose=rel_pose, pose=pose.copy(), window_fill=fill,
                          warming_up=fill < self.window, latency_s=time.perf_counter() - started)
