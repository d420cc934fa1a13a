"""Image preprocessing as VIFT at test time: PIL bilinear resize to 256x512, /255 - 0.5."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from vift_ros.data import KittiSequence
from vift_ros.vision.preprocess import image_pair, infer_encoding, preprocess_batch, preprocess_image


@pytest.fixture(scope='module')
def grey(gray51_root: Path) -> np.ndarray:
    return KittiSequence(gray51_root, '06', camera='image_0').load_image(0)


@pytest.fixture(scope='module')
def colour(grey: np.ndarray) -> np.ndarray:
    """A real-size RGB image with distinct channels built from the real grey frame."""
    return np.stack([grey, np.flipud(grey), 255 - grey], axis=2)


def test_grey_equals_replicated_rgb(grey: np.ndarray) -> None:
    tensor = preprocess_image(grey, 'mono8')
    assert tensor.shape == (3, 256, 512) and tensor.dtype == torch.float32
    assert torch.equal(tensor, preprocess_image(np.repeat(grey[:, :, None], 3, axis=2), 'rgb8'))
    assert torch.equal(tensor, preprocess_image(grey[:, :, None], 'mono8'))
    assert torch.equal(tensor[0], tensor[1]) and torch.equal(tensor[1], tensor[2])


def test_bgr_and_alpha(colour: np.ndarray) -> None:
    rgb = preprocess_image(colour, 'rgb8')
    assert torch.equal(preprocess_image(np.ascontiguousarray(colour[:, :, ::-1]), 'bgr8'), rgb)
    assert torch.equal(preprocess_image(colour[:, :, ::-1], 'bgr8'), rgb)  # a non-contiguous view works too
    swapped = preprocess_image(colour, 'bgr8')  # the same bytes read as BGR: red and blue exchange
    assert torch.equal(swapped, rgb[[2, 1, 0]]) and not torch.equal(swapped, rgb)
    alpha = np.random.default_rng(0).integers(0, 256, colour.shape[:2] + (1,), dtype=np.uint8)
    assert torch.equal(preprocess_image(np.concatenate([colour, alpha], axis=2), 'rgba8'), rgb)
    assert torch.equal(preprocess_image(np.concatenate([colour[:, :, ::-1], alpha], axis=2), 'BGRA8'), rgb)


def test_value_range_and_extremes(colour: np.ndarray) -> None:
    tensor = preprocess_image(colour)
    assert tensor.min() >= -0.5 and tensor.max() <= 0.5 and tensor.std() > 0.1
    assert torch.all(preprocess_image(np.full((370, 1226, 3), 255, np.uint8)) == 0.5)
    assert torch.all(preprocess_image(np.zeros((10, 20), np.uint8), 'mono8') == -0.5)


def test_matches_pil_directly(colour: np.ndarray) -> None:
    tensor = preprocess_image(colour, 'rgb8')
    resized = np.array(Image.fromarray(colour).resize((512, 256), Image.Resampling.BILINEAR))
    for row, col in [(0, 0), (17, 333), (128, 256), (255, 511), (200, 3)]:
        for channel in range(3):
            expected = np.float32(resized[row, col, channel]) / np.float32(255) - np.float32(0.5)
            assert tensor[channel, row, col].item() == expected
    assert torch.equal(tensor, torch.from_numpy(resized).permute(2, 0, 1).float() / 255 - 0.5)


def test_antialiased_bilinear_by_hand() -> None:
    # Shrinking 4 -> 2 pixels, PIL's bilinear filter is stretched by the scale (support 2 input pixels):
    # output 0 is centred at input x=1.0, weights 0.75, 0.75, 0.25 on pixels 0, 1, 2 (normalised by 1.75), so
    # [0, 0, 255, 255] -> 255 * 0.25 / 1.75 = 36.4 -> 36, and symmetrically 219. Plain (non-antialiased)
    # bilinear sampling would give 0 and 255.
    tensor = preprocess_image(np.array([[0, 0, 255, 255]], np.uint8), 'mono8', size=(1, 2))
    assert tensor.shape == (3, 1, 2)
    assert tensor[0, 0].tolist() == [np.float32(36) / 255 - 0.5, np.float32(219) / 255 - 0.5]
    # 6 -> 3: the middle output (centre 3.0) weights pixels 1..4 by 0.25, 0.75, 0.75, 0.25 -> 127.5 -> 128
    tensor = preprocess_image(np.array([[0, 255, 0, 255, 0, 255]], np.uint8), 'mono8', size=(1, 3))
    assert [round((v + 0.5) * 255) for v in tensor[0, 0].tolist()] == [109, 128, 146]


def test_target_size_batch_and_pair(grey: np.ndarray, colour: np.ndarray) -> None:
    assert preprocess_image(colour, size=(128, 256)).shape == (3, 128, 256)
    batch = preprocess_batch([colour, colour[::2, ::2].copy()])
    assert batch.shape == (2, 3, 256, 512) and torch.equal(batch[0], preprocess_image(colour))
    first, second = preprocess_image(grey, 'mono8'), preprocess_image(colour)
    pair = image_pair(first, second)
    assert pair.shape == (6, 256, 512) and torch.equal(pair[:3], first) and torch.equal(pair[3:], second)
    assert [infer_encoding(a) for a in (grey, grey[:, :, None], colour, np.zeros((2, 2, 4), np.uint8))] == \
        ['mono8', 'mono8', 'rgb8', 'rgba8']


def test_bad_inputs(colour: np.ndarray) -> None:
    with pytest.raises(ValueError, match='rgb8 image must be uint8, got float32'):
        preprocess_image(colour.astype(np.float32))
    with pytest.raises(ValueError, match=r'rgb8 image must have shape \(H, W, 3\), got \(370, 1226\)'):
        preprocess_image(colour[:, :, 0])
    with pytest.raises(ValueError, match=r'mono8 image must have shape \(H, W\) or \(H, W, 1\), got \(370, 1226, 3\)'):
        preprocess_image(colour, 'mono8')
    with pytest.raises(ValueError, match=r"unsupported image encoding 'yuv422'; supported: rgb8, bgr8, mono8"):
        preprocess_image(colour, 'yuv422')
    with pytest.raises(ValueError, match='must be a numpy array, got list'):
        preprocess_image([[1, 2], [3, 4]], 'mono8')
    with pytest.raises(ValueError, match='image is empty'):
        preprocess_image(np.zeros((0, 5, 3), np.uint8))
    with pytest.raises(ValueError, match='cannot tell the encoding'):
        infer_encoding(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(ValueError, match='no images'):
        preprocess_batch([])
