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
from dataclasses import dataclass

import numpy as np
import torch

from vift_ros.engines.base import EngineDefaults
from vift_ros.engines.int8 import Int8Recipe, Int8Unavailable
from vift_ros.engines.onednn import prepacked_pose_net
from vift_ros.engines.precision import Precision, engine_image_encoder, resolve_precision
from vift_ros.geometry import pose6_to_matrix
from vift_ros.vision.preprocess import infer_encoding, resize_image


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


def model_precision(config, precision: str | Precision, device: str | torch.device = 'cpu') -> Precision:
    """The precision a VIFT model of ``config`` runs in for ``precision`` (``resolve_precision``): bf16 applies to
    the image encoder only, so a model without one (the inertial modality) runs in fp32, and the reason says so."""
    resolved = resolve_precision(precision, device)
    if resolved.name in ('bf16', 'int8') and not config.uses_images:
        return Precision('fp32', resolved.requested, f'{resolved.requested} -> fp32: the {config.modality} model has '
                                                     f'no image encoder, the only part that runs in {resolved.name}')
    return resolved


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


@dataclass(frozen=True)
class PreparedImage:
    """A frame resized to the model's input size (uint8 (3, H, W), :func:`resize_image`), made by
    :meth:`StreamingVIO.prepare_image`; :meth:`StreamingVIO.push` takes it in place of the raw image. The node
    prepares each image in its subscription callback, while the worker is still inferring the previous frame."""

    pixels: torch.Tensor


class StreamingVIO(EngineDefaults):
    """Frame-by-frame VIFT with a rolling window of latents and the chained absolute pose
    (:class:`~vift_ros.engines.base.OdometryEngine`; no covariance of its own, no camera matrix, no bridging).

    ``window`` is the number of latents (default ``model.config.window``: 11 for our checkpoints, 10 for official
    VIFT ones). The model is moved to ``device`` (``'cpu'``, ``'cuda'``, ``'auto'``) and put in eval mode.
    ``precision`` ``'fp32'`` (the model in float32; its image encoder BatchNorm-folded on prepacked oneDNN
    primitives where they run), ``'bf16'`` (that image encoder in bfloat16; both in
    ``vift_ros.engines.precision``), ``'int8'`` (that image encoder quantized by ``int8_recipe`` where given, else
    by the default :class:`~vift_ros.engines.int8.Int8Recipe`) or ``'auto'`` (bf16 where the hardware has
    it); :attr:`precision` holds the resolved one and why. The pose transformer runs in float32 on prepacked oneDNN
    linear layers where they run (``vift_ros.engines.onednn.PrepackedPoseTransformer``: its newest output only,
    equal to the model's to rounding), so the engine holds its own copy of those weights: changes to the model's
    after construction are not seen. Poses are float64 either way.

    Per frame nothing large is allocated: the frame pair is written into one preallocated encoder input (the new
    frame into channels 3-5, then moved to 0-2 for the next pair), and latents into a mirrored ring buffer of
    ``2 x window`` rows whose last ``window`` rows are always one contiguous slice.
    """

    def __init__(self, model: torch.nn.Module, window: int | None = None, device: str | torch.device = 'cpu',
                 precision: str | Precision = 'fp32', int8_recipe: Int8Recipe | None = None) -> None:
        self.window = int(model.config.window if window is None else window)
        if self.window < 1:
            raise ValueError(f'window must be at least 1 latent, got {window}')
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        config = model.config
        self.modality = config.modality
        self.applies_time_offset = False  # the caller shifts the IMU stamps (vift_ros.engines.base)
        self.visual = config.uses_images
        self.steps_on_images = self.modality == 'visual'  # a visual-only network checks the IMU rows, never uses them
        self.image_size = (config.img_h, config.img_w)
        self.imu_len = config.imu_len
        self.precision = model_precision(config, precision, self.device)
        self._image_encoder = None
        if self.visual:
            height, width = self.image_size
            try:
                self._image_encoder = engine_image_encoder(model, self.precision, self.device, int8_recipe)
            except Int8Unavailable as err:  # the runtime cannot run it on this CPU: fp32, and why
                self.precision = Precision('fp32', self.precision.requested, f'int8 -> fp32: {err}')
                self._image_encoder = engine_image_encoder(model, self.precision, self.device)
            if self._image_encoder is not None:  # the encoder's dtype and memory format (channels_last for oneDNN)
                dtype = self._image_encoder.dtype
                self._pair = torch.empty(1, 6, height, width, dtype=dtype, device=self.device,
                                         memory_format=self._image_encoder.memory_format).zero_()
                self._scratch = (None if dtype == torch.float32
                                 else torch.zeros(3, height, width, dtype=torch.float32, device=self.device))
            else:  # the model's own modules, on exactly the input encode_sequence builds
                self._pair = torch.zeros(1, 6, height, width, dtype=torch.float32, device=self.device)
                self._scratch = None
        # torch's threads for the caller to set (None: its own). An inertial-only network is about 20 MFLOP a frame:
        # split over threads it only adds OpenMP barriers, which a loaded machine turns into 100x (measured 1.5 ms a
        # frame on 1 thread, 200 ms on 2). With int8 the image encoder runs on OpenVINO's threads (compiled for
        # torch's count at construction) and torch keeps the small rest; on one thread it wakes no OpenMP team after
        # each encoder pass (push 20 vs 24 ms at paper size, 12 vs 13 ms for vio-ekf-rendered, on 2 cores).
        self.default_threads = 1 if not self.visual or self.precision.name == 'int8' else None
        self._ring = torch.zeros(2 * self.window, self.latent_dim, device=self.device)
        self._pose_net = prepacked_pose_net(model, self.window, self.device)  # None: the model's own modules
        self.reset()

    @property
    def latent_dim(self) -> int:
        return int(self.model.latent_dim)

    @property
    def network_engine(self) -> StreamingVIO:
        return self

    def reset(self, start_pose: np.ndarray | None = None) -> None:
        """Forget the window and the previous frame; the trajectory restarts at ``start_pose`` (default identity)."""
        if start_pose is not None and np.asarray(start_pose).shape != (4, 4):
            raise ValueError(f'start_pose must be a (4, 4) transform, got shape {np.asarray(start_pose).shape}')
        self._pushed = 0  # latents written into the ring since the reset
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
        return min(self._pushed, self.window)

    @property
    def last_stamp(self) -> float | None:
        """Stamp of the last accepted frame, ``None`` after construction or :meth:`reset`."""
        return self._last_stamp

    def prepare_image(self, image: np.ndarray, encoding: str | None = None) -> PreparedImage:
        """Resize a raw uint8 image (as :meth:`push` takes it) to the model's input; touches no engine state, so
        another thread may call it while :meth:`push` runs. ValueError for a bad image or encoding."""
        if not isinstance(image, np.ndarray):
            raise ValueError(f'image must be a uint8 numpy array, got {type(image).__name__}')
        return PreparedImage(resize_image(image, encoding or infer_encoding(image), self.image_size))

    def _image_tensor(self, image: np.ndarray | torch.Tensor | PreparedImage | None,
                      encoding: str | None) -> torch.Tensor:
        """The checked frame: uint8 (3, H, W) resized, or a float (3, H, W) already preprocessed."""
        if image is None:
            raise ValueError('the visual-inertial model needs an image with every frame, got None')
        if isinstance(image, PreparedImage):
            tensor = image.pixels
            if tuple(tensor.shape) != (3, *self.image_size) or tensor.dtype != torch.uint8:
                raise ValueError(f'a prepared image must be uint8 {(3, *self.image_size)}, got {tensor.dtype} '
                                 f'{tuple(tensor.shape)}: prepare it with this engine')
        elif isinstance(image, torch.Tensor):
            expected = (3, *self.image_size)
            if tuple(image.shape) != expected or not image.is_floating_point():
                raise ValueError(f'a preprocessed image must be a float tensor of shape {expected}, got '
                                 f'{image.dtype} {tuple(image.shape)}')
            tensor = image
        elif isinstance(image, np.ndarray):
            tensor = resize_image(image, encoding or infer_encoding(image), self.image_size)
        else:
            raise ValueError(f'image must be a uint8 numpy array or a preprocessed tensor, got {type(image).__name__}')
        return tensor.to(self.device)

    def _write_frame(self, frame: torch.Tensor, channels: slice) -> None:
        """Write a checked frame into channels 0-2 or 3-5 of the encoder input, as :func:`preprocess_image` scales
        it (uint8 / 255 - 0.5, in float32; rounded once to bf16 for the bf16 encoder)."""
        target = self._pair[0, channels]
        work = target if self._scratch is None else self._scratch
        if frame.dtype == torch.uint8:
            torch.div(frame, 255, out=work)
            work.sub_(0.5)
        else:
            work.copy_(frame)
        if work is not target:
            target.copy_(work)

    def _encode(self, imu: torch.Tensor) -> torch.Tensor:
        """Latent (latent_dim,) of the pair in the encoder input and the interval's IMU (1, imu_len, 6)."""
        if self._image_encoder is None:
            return self.model.encode(self._pair if self.visual else None, imu)[0]
        visual = self._image_encoder(self._pair)
        features = self.model.feature_net
        if hasattr(features, 'inertial_encoder'):  # as FeatureNet.forward: [visual | inertial]
            return torch.cat([visual, features.inertial_encoder(imu)], dim=1)[0]
        return visual[0]

    @torch.inference_mode()
    def encoder_pass(self, imu: torch.Tensor) -> torch.Tensor:
        """One encoder pass on the frame pair now in the encoder input and ``imu`` (1, imu_len, 6) float32 on the
        engine's device: the latent (latent_dim,), nothing else changes (what ``vift_bench`` times as the encoder)."""
        return self._encode(imu)

    def visual_step(self, stamp: float, image, encoding: str | None = None) -> StepResult | None:
        """A frame without IMU (a visual-only network never uses it): :meth:`push` with zero rows."""
        if not self.steps_on_images:
            raise NotImplementedError(f'a {self.modality} network needs the IMU for every frame')
        return self.push(stamp, imu=None if self._last_stamp is None else np.zeros((self.imu_len, 6)), image=image,
                         encoding=encoding)

    @torch.inference_mode()
    def push(self, stamp: float, imu: np.ndarray | torch.Tensor | None = None,
             image: np.ndarray | torch.Tensor | PreparedImage | None = None,
             encoding: str | None = None) -> StepResult | None:
        """Add one frame; returns its :class:`StepResult`, or ``None`` for the first frame after construction/reset.

        ``imu`` (11, 6) holds the samples of the interval since the previous frame, both ends included (ignored on
        the first frame). ``image`` (visual-inertial models only; ignored by inertial ones) is a raw uint8 array,
        whose ``encoding`` (``rgb8``, ``bgr8``, ``mono8``, ``rgba8``, ``bgra8``) defaults to mono8 / rgb8 / rgba8 by
        shape, a :class:`PreparedImage` (:meth:`prepare_image`), or a tensor (3, H, W) from
        :func:`preprocess_image`. Stamps (seconds) must increase strictly. Nothing changes when a ``ValueError`` is
        raised.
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
            if self.visual:
                self._write_frame(current, slice(0, 3))
            self._last_stamp = stamp
            self.frames = 1
            return None

        if self.visual:
            self._write_frame(current, slice(3, 6))
        latent = self._encode(imu_rows[None])
        count, size = self._pushed, self.window
        slot = count % size
        self._ring[slot] = latent
        self._ring[slot + size] = latent
        fill = min(count + 1, size)
        latents = self._ring[:fill] if count < size else self._ring[slot + 1:slot + 1 + size]
        # rolling_poses' newest output of this window: one pass over the window, its last position
        newest = self._pose_net(latents) if self._pose_net is not None else self.model.poses(latents[None])[0, -1]
        rel_pose = newest.double().cpu().numpy()
        pose = self._pose @ pose6_to_matrix(rel_pose)

        if self.visual:  # the new frame is the next pair's first
            self._pair[:, 0:3] = self._pair[:, 3:6]
        self._pushed = count + 1
        self._last_stamp, self._pose = stamp, pose
        self.frames += 1
        return StepResult(stamp=stamp, rel_pose=rel_pose, pose=pose.copy(), window_fill=fill,
                          warming_up=fill < self.window, latency_s=time.perf_counter() - started)
