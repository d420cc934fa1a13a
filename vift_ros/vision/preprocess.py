"""Image preprocessing exactly as VIFT / Visual-Selective-VIO at test time.

Upstream (``kitti_eval.py: data_partition.__getitem__``) opens the PNG with PIL, resizes it to (H=256, W=512) with
``TF.resize`` (PIL bilinear for PIL images, which filters with an antialiasing support when shrinking), then
``TF.to_tensor(img) - 0.5``. The aspect ratio is not preserved.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from PIL import Image

IMAGE_SIZE = (256, 512)  # (height, width), docs/conventions.md §1
ENCODINGS = {'rgb8': 3, 'bgr8': 3, 'mono8': 1, 'rgba8': 4, 'bgra8': 4}


def _to_rgb_or_mono(img: np.ndarray, encoding: str) -> np.ndarray:
    """Check ``img`` against ``encoding``; return (H, W) grey or (H, W, 3) RGB uint8, C-contiguous."""
    if not isinstance(img, np.ndarray):
        raise ValueError(f'image must be a numpy array, got {type(img).__name__}')
    key = encoding.lower() if isinstance(encoding, str) else encoding
    if key not in ENCODINGS:
        raise ValueError(f'unsupported image encoding {encoding!r}; supported: {", ".join(ENCODINGS)}')
    if img.dtype != np.uint8:
        raise ValueError(f'{key} image must be uint8, got {img.dtype}')
    channels = ENCODINGS[key]
    shape_ok = (img.ndim == 3 and img.shape[2] == channels) or (channels == 1 and img.ndim == 2)
    if not shape_ok:
        expected = '(H, W) or (H, W, 1)' if channels == 1 else f'(H, W, {channels})'
        raise ValueError(f'{key} image must have shape {expected}, got {img.shape}')
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise ValueError(f'image is empty: shape {img.shape}')
    if channels == 1:
        out = img.reshape(img.shape[0], img.shape[1])
    elif key.startswith('bgr'):
        out = img[:, :, 2::-1]
    else:
        out = img[:, :, :3]
    return np.ascontiguousarray(out)


def infer_encoding(img: np.ndarray) -> str:
    """Encoding of a raw array by its shape: (H, W) or (H, W, 1) mono8, (H, W, 3) rgb8, (H, W, 4) rgba8."""
    channels = 1 if img.ndim == 2 else (img.shape[2] if img.ndim == 3 else 0)
    by_channels = {1: 'mono8', 3: 'rgb8', 4: 'rgba8'}
    if channels not in by_channels:
        raise ValueError(f'cannot tell the encoding of an image of shape {img.shape}: expected (H, W), (H, W, 1), '
                         f'(H, W, 3) or (H, W, 4)')
    return by_channels[channels]


def preprocess_image(img: np.ndarray, encoding: str = 'rgb8', size: tuple[int, int] = IMAGE_SIZE) -> torch.Tensor:
    """uint8 image in a ROS encoding (``rgb8``, ``bgr8``, ``mono8``, ``rgba8``, ``bgra8``), any size, to the model's
    float32 tensor (3, H, W) in [-0.5, 0.5]; ``size`` is ``(H, W)`` (the model config's ``img_h, img_w``).

    Mono is resized, then replicated to 3 channels (identical to resizing the replicated RGB image); alpha is dropped
    before resizing.
    """
    return to_model_input(resize_image(img, encoding, size))


def resize_image(img: np.ndarray, encoding: str = 'rgb8', size: tuple[int, int] = IMAGE_SIZE) -> torch.Tensor:
    """The uint8 tensor (3, H, W) that :func:`preprocess_image` scales: RGB (mono replicated) resized as upstream."""
    height, width = size
    pixels = _to_rgb_or_mono(img, encoding)
    resized = np.array(Image.fromarray(pixels).resize((width, height), Image.Resampling.BILINEAR))
    tensor = torch.from_numpy(resized)
    return (tensor.unsqueeze(0).expand(3, -1, -1) if tensor.ndim == 2 else tensor.permute(2, 0, 1)).contiguous()


def to_model_input(resized: torch.Tensor) -> torch.Tensor:
    """uint8 (..., 3, H, W) from :func:`resize_image` -> float32 in [-0.5, 0.5] (``TF.to_tensor`` - 0.5)."""
    return resized.to(torch.float32).div(255) - 0.5


def preprocess_batch(images: Sequence[np.ndarray], encoding: str = 'rgb8',
                     size: tuple[int, int] = IMAGE_SIZE) -> torch.Tensor:
    """Stack of :func:`preprocess_image` outputs (T, 3, H, W)."""
    if len(images) == 0:
        raise ValueError('no images to preprocess')
    return torch.stack([preprocess_image(img, encoding, size) for img in images])


def image_pair(previous: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """The encoder input (6, H, W) of two preprocessed frames: frame t RGB then frame t+1 RGB."""
    return torch.cat((previous, current), dim=0)
