"""VIFT's offline test protocol on a whole sequence, and the same sequence fed through :class:`StreamingVIO`.

``run_vift_protocol`` follows VIFT's ``KITTI_tester_latent.test_one_path`` with ``use_history_in_eval`` (the paper
setting) over ``data_partition``'s windows (docs/conventions.md §4, "Inference"):

- the sequence is cut into windows of ``window + 1`` images with stride ``window`` (consecutive windows share one
  image); the last window holds whatever is left (2 to ``window + 1`` images), as ``data_partition`` does;
- the first window's latents are the history; all its outputs are kept;
- for every latent of a later window the history is rolled left by one, the latent written at its end, the
  transformer run on the full history, and only its last output kept.

Those are the windows of the streaming protocol (:func:`vift_ros.engines.vift.rolling_poses`), which computes
them here, many at a time, once every window's pairs are encoded (``VIFT.encode_sequence``, one batch per window).
Each frame pair is encoded exactly once. N images give N-1 relative poses.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vift_ros.engines.vift import StreamingVIO, imu_tensor, resolve_device, rolling_poses
from vift_ros.vision.preprocess import infer_encoding, preprocess_image

ImageGetter = Callable[[int], torch.Tensor]


def vift_partitions(num_frames: int, window: int) -> list[tuple[int, int]]:
    """``(start, stop)`` image ranges of VIFT's ``data_partition``: windows of ``window + 1`` images, stride
    ``window``, and a last window with the rest (``while start + window + 1 < N``)."""
    if num_frames < 2:
        raise ValueError(f'a sequence needs at least 2 frames, got {num_frames}')
    parts, start = [], 0
    while start + window + 1 < num_frames:
        parts.append((start, start + window + 1))
        start += window
    parts.append((start, num_frames))
    return parts


def _frame_tensor(frame: np.ndarray | torch.Tensor, size: tuple[int, int], index: int) -> torch.Tensor:
    """One frame of a sequence: a raw uint8 array (encoding by shape) or a preprocessed (3, H, W) tensor."""
    if isinstance(frame, torch.Tensor):
        if tuple(frame.shape) != (3, *size):
            raise ValueError(f'preprocessed frame {index} must be (3, {size[0]}, {size[1]}), got {tuple(frame.shape)}')
        return frame.to(torch.float32)
    if not isinstance(frame, np.ndarray):
        raise ValueError(f'frame {index} must be a uint8 numpy array or a tensor, got {type(frame).__name__}')
    return preprocess_image(frame, infer_encoding(frame), size)


def _image_getter(images: Any, size: tuple[int, int]) -> tuple[int, ImageGetter]:
    """Frame count and a loader of preprocessed frames for a KittiSequence-like object (``load_image`` and
    ``num_frames``; its ``encoding`` is used when present), a (N, 3, H, W) tensor of preprocessed frames, or a
    sequence of raw uint8 arrays (encoding by shape) or preprocessed (3, H, W) tensors."""
    if hasattr(images, 'load_image'):
        encoding = getattr(images, 'encoding', None)

        def load(i: int) -> torch.Tensor:
            raw = images.load_image(i)
            return preprocess_image(raw, encoding or infer_encoding(raw), size)

        return int(images.num_frames), load
    if isinstance(images, torch.Tensor):
        if images.ndim != 4 or tuple(images.shape[1:]) != (3, *size):
            raise ValueError(f'preprocessed images must be (N, 3, {size[0]}, {size[1]}), got {tuple(images.shape)}')
        return len(images), lambda i: images[i].to(torch.float32)
    if isinstance(images, (Sequence, np.ndarray)):
        return len(images), lambda i: _frame_tensor(images[i], size, i)
    raise ValueError(f'images must be a KittiSequence-like loader, a tensor or a sequence of arrays, got '
                     f'{type(images).__name__}')


def _sequence_inputs(model: torch.nn.Module, images: Any,
                     imu: np.ndarray) -> tuple[int, ImageGetter | None, torch.Tensor]:
    """Check images against the IMU rows: returns (N, image loader or None for inertial models, imu tensor)."""
    config = model.config
    per_interval = config.imu_len - 1
    rows = np.asarray(imu).shape[0] if np.asarray(imu).ndim == 2 else 0
    if config.uses_images:
        if images is None:
            raise ValueError(f"the {config.modality.replace('_', '-')} model needs images, got None")
        num_frames, getter = _image_getter(images, (config.img_h, config.img_w))
    else:
        if rows < 1 or (rows - 1) % per_interval:
            raise ValueError(f'IMU must have {per_interval}*(N-1)+1 rows, got shape {np.asarray(imu).shape}')
        num_frames, getter = (rows - 1) // per_interval + 1, None
    if num_frames < 2:
        raise ValueError(f'a sequence needs at least 2 frames, got {num_frames}')
    expected = per_interval * (num_frames - 1) + 1
    return num_frames, getter, imu_tensor(imu, expected, f'imu of {num_frames} frames ({per_interval}*(N-1)+1 rows)')


@torch.inference_mode()
def run_vift_protocol(model: torch.nn.Module, images: Any, imu: np.ndarray, window: int | None = None,
                      device: str | torch.device = 'cpu', progress: bool = False) -> np.ndarray:
    """Relative poses (N-1, 6) float64 ``[rx, ry, rz, tx, ty, tz]`` of a sequence by VIFT's test protocol.

    ``images``: a KittiSequence-like loader (frames loaded one at a time), raw uint8 arrays, preprocessed frames
    (N, 3, H, W), or ``None`` for inertial models (N from the IMU). ``imu`` (10*(N-1)+1, 6), row 10*i at frame i.
    ``window`` is in latents (default ``model.config.window``).
    """
    window = int(model.config.window if window is None else window)
    if window < 1:
        raise ValueError(f'window must be at least 1 latent, got {window}')
    dev = resolve_device(device)
    model = model.to(dev).eval()
    num_frames, load, imu_rows = _sequence_inputs(model, images, imu)
    imu_rows = imu_rows.to(dev)
    per_interval = model.config.imu_len - 1

    latents: list[torch.Tensor] = []
    cached: tuple[int, torch.Tensor] | None = None  # the window boundary image, shared by consecutive windows
    bar = tqdm(total=num_frames - 1, unit='pair', disable=not progress, desc='VIFT protocol')
    for start, stop in vift_partitions(num_frames, window):
        clip = None
        if load is not None:
            frames = [cached[1] if cached and cached[0] == i else load(i).to(dev) for i in range(start, stop)]
            cached = (stop - 1, frames[-1])
            clip = torch.stack(frames)[None]
        rows = imu_rows[None, per_interval * start:per_interval * (stop - 1) + 1]
        latents.append(model.encode_sequence(clip, rows)[0])
        bar.update(stop - 1 - start)
    bar.close()
    return rolling_poses(model, torch.cat(latents), window).double().cpu().numpy()


def run_streaming(model: torch.nn.Module, images: Any, imu: np.ndarray, stamps: np.ndarray | None = None,
                  window: int | None = None, device: str | torch.device = 'cpu', progress: bool = False,
                  precision: str = 'fp32') -> np.ndarray:
    """Relative poses (N-1, 6) of a sequence fed frame by frame through :class:`StreamingVIO`.

    Same inputs as :func:`run_vift_protocol`; ``stamps`` (N,) default to 0, 1, 2, ... seconds; ``precision`` as
    the engine's ('fp32', 'bf16', 'auto').
    """
    engine = StreamingVIO(model, window=window, device=device, precision=precision)
    num_frames, load, imu_rows = _sequence_inputs(engine.model, images, imu)
    if stamps is None:
        stamps = np.arange(num_frames, dtype=np.float64)
    if len(stamps) != num_frames:
        raise ValueError(f'{len(stamps)} stamps for {num_frames} frames')
    per_interval = engine.imu_len - 1
    rel_poses = []
    for i in tqdm(range(num_frames), unit='frame', disable=not progress, desc='StreamingVIO'):
        interval = imu_rows[per_interval * (i - 1):per_interval * i + 1] if i else None
        result = engine.push(stamps[i], imu=interval, image=load(i) if load is not None else None)
        if result is not None:
            rel_poses.append(result.rel_pose)
    return np.stack(rel_poses)


def run_engine(engine: Any, stamps: np.ndarray, imu: np.ndarray, load_image: Callable[[int], np.ndarray] | None = None,
               progress: bool = False) -> dict[str, np.ndarray | None]:
    """Any engine (:class:`~vift_ros.engines.base.OdometryEngine`) over a whole sequence, one push per frame from
    a reset: ``stamps`` (N,), ``imu`` (10(N-1)+1, 6), ``load_image(k)`` the raw frame ``k`` (None: an inertial
    engine). Returns ``rel`` (N-1, 6) and, where the engine has its own uncertainty, ``rel_cov`` (N-1, 6, 6) and
    ``pos_cov`` (N-1, 3, 3) (else None)."""
    engine.reset()
    per_interval = engine.imu_len - 1
    rel, rel_cov, pos_cov = [], [], []
    for k in tqdm(range(len(stamps)), desc='frames', unit='frame', leave=False, disable=not progress):
        interval = imu[per_interval * (k - 1):per_interval * k + 1] if k else None
        out = engine.push(stamps[k], interval, image=None if load_image is None else load_image(k))
        if out is None:
            continue
        rel.append(out.rel_pose)
        if out.rel_cov is not None:
            rel_cov.append(out.rel_cov)
            pos_cov.append(out.pose_cov[3:, 3:])
    own = len(rel_cov) == len(rel)
    return {'rel': np.stack(rel), 'rel_cov': np.stack(rel_cov) if own else None,
            'pos_cov': np.stack(pos_cov) if own else None}
