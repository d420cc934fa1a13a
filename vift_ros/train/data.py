"""Training data of ``vift_train``: sequences, the validation split, latent caching and image loading."""
from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from vift_ros.data import KittiSequence
from vift_ros.data.windows import SAMPLES_PER_FRAME, SequenceArrays, WindowDataset, split_tail
from vift_ros.geometry import matrix_to_pose6, relative_poses
from vift_ros.model import VIFT
from vift_ros.model.losses import balancing_weights
from vift_ros.train.config import TrainConfig
from vift_ros.vision.preprocess import resize_image, to_model_input


@dataclass
class TrainData:
    """Training and validation windows, and the validation sequences (tails) for trajectory metrics."""

    train: WindowDataset
    val: WindowDataset
    val_sequences: list[SequenceArrays]
    described: dict
    images: 'ImageCache | None' = None


def open_sequences(config: TrainConfig) -> tuple[list[SequenceArrays], dict[str, KittiSequence]]:
    """The training sequences as arrays, plus their readers (for images), keyed by :func:`sequence_name`."""
    camera = None if config.mode == 'inertial' else config.camera
    roots = (config.kitti_root, *config.more_roots)
    readers = {sequence_name(name, k): KittiSequence(root, name, camera=camera)
               for k, root in enumerate(roots) for name in config.train_sequences}
    for name, reader in readers.items():
        if camera is not None and not reader.image_paths:
            raise ValueError(f'mode {config.mode!r} needs images, but sequence {reader.sequence} in {reader.root} '
                             f'has no {camera} folder')
    return [dataclasses.replace(SequenceArrays.from_kitti(r), name=name) for name, r in readers.items()], readers


def sequence_name(sequence: str, root_index: int) -> str:
    """The training name of ``sequence`` of root ``root_index`` (0: ``--kitti-root``, k: the k-th of
    ``--more-roots``): ``'00'``, ``'00-w1'``."""
    return sequence if root_index == 0 else f'{sequence}-w{root_index}'


class ImageCache:
    """Every frame of the training sequences decoded once and resized to the model input, kept as uint8.

    ``cache(sequence, frame)`` is the (3, H, W) float tensor :func:`vift_ros.vision.preprocess.preprocess_image` gives
    (upstream's test-time preprocessing), bit for bit; 17,000 frames at 64 x 208 take 0.7 GB.
    """

    def __init__(self, readers: dict[str, KittiSequence], size: tuple[int, int], workers: int = 2) -> None:
        self.frames: dict[str, torch.Tensor] = {}
        self.first = {name: reader.first_frame for name, reader in readers.items()}
        for name, reader in readers.items():
            def resized(index: int, reader: KittiSequence = reader) -> torch.Tensor:
                image = reader.load_image(index)
                return resize_image(image, 'mono8' if image.ndim == 2 else 'rgb8', size)
            with ThreadPoolExecutor(workers) as pool:  # PNG decoding and PIL resizing release the GIL
                frames = list(tqdm(pool.map(resized, range(reader.num_frames)), total=reader.num_frames,
                                   desc=f'images {name}', unit='frame', leave=False))
            self.frames[name] = torch.stack(frames)

    def __call__(self, name: str, frame: int) -> torch.Tensor:
        return to_model_input(self.frames[name][frame - self.first[name]])

    def clip(self, name: str, start: int, stop: int) -> torch.Tensor:
        """Frames ``start .. stop-1`` (T, 3, H, W) as floats."""
        first = self.first[name]
        return to_model_input(self.frames[name][start - first:stop - first])


def image_loader(readers: dict[str, KittiSequence], size: tuple[int, int]) -> ImageCache:
    """``(sequence, frame) -> (3, H, W)`` float tensor preprocessed as upstream at test time (cached)."""
    return ImageCache(readers, size)


def jitter(images: torch.Tensor, generator: torch.Generator, gain: float = 0.25, bias: float = 0.08) -> torch.Tensor:
    """Photometric augmentation of windows (B, T, 3, H, W) in [-0.5, 0.5]: one random gain and bias per channel
    and window (the same for all its frames), clipped back into range."""
    shape = (images.shape[0], 1, images.shape[2], 1, 1)
    scale = 1.0 + gain * (2 * torch.rand(shape, generator=generator) - 1)
    shift = bias * (2 * torch.rand(shape, generator=generator) - 1)
    return ((images + 0.5) * scale - 0.5 + shift).clamp_(-0.5, 0.5)


def imu_keep(shape: tuple[int, int], drop: float, generator: torch.Generator) -> torch.Tensor:
    """Modality dropout mask (B, S, 1) for windows of ``shape`` (B, S): 0 with probability ``drop``, else 1."""
    return (torch.rand(*shape, 1, generator=generator) >= drop).float()


MAX_STOP = 20  # frames of one synthetic standstill


def with_standstills(seq: SequenceArrays, fraction: float, rng: np.random.Generator,
                     max_stop: int = MAX_STOP) -> tuple[SequenceArrays, np.ndarray]:
    """``seq`` with synthetic stops: frames repeated 1..``max_stop`` times at random places, so that inserted
    frames make up about ``fraction`` of the result; a repeat has its frame's pose (the relative pose is the
    identity) and IMU rows that repeat the frame's row (finite, for the visual-only model, which ignores them).
    Returns the sequence (same name and ``first_frame``) and, per frame, the original frame index it shows."""
    n = seq.num_frames
    inserted = int(round(fraction * n / (1.0 - fraction)))
    repeats = np.zeros(n, dtype=np.int64)
    while inserted > 0:
        length = min(int(rng.integers(1, max_stop + 1)), inserted)
        repeats[int(rng.integers(0, n))] += length
        inserted -= length
    index = np.repeat(np.arange(n), repeats + 1)
    rows = np.concatenate([seq.imu[SAMPLES_PER_FRAME * a:SAMPLES_PER_FRAME * a + SAMPLES_PER_FRAME]
                           if b > a else np.repeat(seq.imu[SAMPLES_PER_FRAME * a][None], SAMPLES_PER_FRAME, axis=0)
                           for a, b in zip(index[:-1], index[1:])] + [seq.imu[-1:]])
    step = float(np.median(np.diff(seq.times)))
    times = seq.times[0] + step * np.arange(len(index))
    return SequenceArrays(seq.name, rows, seq.poses[index], times, seq.first_frame), seq.first_frame + index


def pose_statistics(sequences: list[SequenceArrays]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (6,) of the relative poses [rx, ry, rz, tx, ty, tz] of every frame pair of ``sequences``."""
    gt = np.concatenate([matrix_to_pose6(relative_poses(s.poses)) for s in sequences])
    return gt.mean(axis=0), gt.std(axis=0)


@torch.no_grad()
def sequence_latents(model: VIFT, imu: np.ndarray, images: torch.Tensor | None = None,
                     pairs: int = 64) -> torch.Tensor:
    """Latents (N-1, latent_dim) of every frame pair of a sequence, encoded ``pairs`` at a time on the model's device
    in its current train/eval mode; ``imu`` has ``imu_len - 1`` rows per frame interval, ``images`` (N, 3, H, W)
    preprocessed (for models that use them)."""
    device = next(model.parameters()).device
    rows = torch.as_tensor(np.asarray(imu, dtype=np.float32), device=device)
    per_interval = model.config.imu_len - 1
    steps = (rows.shape[0] - 1) // per_interval
    return torch.cat([
        model.encode_sequence(None if images is None else images[None, start:stop + 1].to(device),
                              rows[None, per_interval * start:per_interval * stop + 1])[0]
        for start, stop in ((s, min(s + pairs, steps)) for s in range(0, steps, pairs))])


@torch.inference_mode()
def cache_latents(model: VIFT, sequences: list[SequenceArrays], load: Callable[[str, int], torch.Tensor],
                  device: torch.device, batch: int = 16) -> dict[str, torch.Tensor]:
    """One latent per frame pair of every sequence with the frozen encoders: ``{name: (N-1, latent_dim)}``.

    Upstream caches a (10, 768) file per window; the encoder is frozen and in eval mode, so a latent depends only on
    its frame pair and IMU slice, and caching each pair once gives the same windows. ``seq.imu`` has
    ``model.config.imu_len - 1`` rows per frame interval.
    """
    model.eval()
    per_interval = model.config.imu_len - 1
    cache = {}
    for seq in sequences:
        imu = torch.from_numpy(seq.imu.astype(np.float32))
        out, previous = [], None
        for start in tqdm(range(0, seq.num_frames - 1, batch), desc=f'latents {seq.name}', unit='batch',
                          leave=False):
            stop = min(start + batch, seq.num_frames - 1)
            frames = [previous] if previous is not None else [load(seq.name, seq.first_frame + start)]
            frames += [load(seq.name, seq.first_frame + f) for f in range(start + 1, stop + 1)]
            previous = frames[-1]
            clip = torch.stack(frames).to(device)[None]
            rows = imu[None, per_interval * start:per_interval * stop + 1].to(device)
            out.append(model.encode_sequence(clip, rows)[0].float().cpu())
        cache[seq.name] = torch.cat(out)
    return cache


def build_data(config: TrainConfig, latent_model: VIFT | None = None,
               device: torch.device = torch.device('cpu')) -> TrainData:
    """Windows of the training sequences, each split into a head (train) and its last ``val_fraction`` (val).

    Data-balancing weights are computed over the training windows as upstream (one set per dataset); validation
    windows carry weights too but the validation loss never uses them.
    """
    sequences, readers = open_sequences(config)
    heads, tails = zip(*(split_tail(seq, config.val_fraction, config.window) for seq in sequences))
    described = {
        'kitti_root': str(config.kitti_root),
        **({'more_roots': [str(r) for r in config.more_roots]} if config.more_roots else {}),
        'train': {s.name: [s.first_frame, s.first_frame + s.num_frames] for s in heads},
        'val': {s.name: [s.first_frame, s.first_frame + s.num_frames] for s in tails},
    }
    shown: dict[str, np.ndarray] = {}  # part key -> the original frame each of its frames shows (standstills)
    if config.standstills:
        rng = np.random.default_rng(config.seed)
        stopped = [with_standstills(h, config.standstills, rng) for h in heads]
        heads = tuple(h for h, _ in stopped)
        shown = {part_key(h): frames for h, frames in stopped}
        described['standstill_frames'] = int(sum(h.num_frames for h in heads)
                                             - sum(e - b for b, e in described['train'].values()))
    latent_cache = loader = None
    if config.mode == 'latent':
        load = image_loader(readers, (config.img_h, config.img_w))
        latent_cache = cache_latents(latent_model, _keyed(list(heads) + list(tails)), _by_key(load, shown), device)
    elif config.mode in ('end2end', 'pairs'):
        loader = image_loader(readers, (config.img_h, config.img_w))
    train = WindowDataset(_keyed(heads), config.window, balance_weights=balancing_weights,
                          image_loader=_by_key(loader, shown), latent_cache=latent_cache)
    val = WindowDataset(_keyed(tails), config.window, balance_weights=balancing_weights,
                        image_loader=_by_key(loader), latent_cache=latent_cache)
    described.update(train_windows=len(train), val_windows=len(val))
    return TrainData(train, val, list(tails), described, images=loader)


def part_key(seq: SequenceArrays) -> str:
    """Name of a split part: ``'00@0'`` for the head of 00, ``'00@4087'`` for its tail."""
    return f'{seq.name}@{seq.first_frame}'


def _keyed(parts) -> list[SequenceArrays]:
    return [SequenceArrays(part_key(p), p.imu, p.poses, p.times, p.first_frame) for p in parts]


def _by_key(loader: Callable[[str, int], torch.Tensor] | None, shown: dict[str, np.ndarray] | None = None
            ) -> Callable[[str, int], torch.Tensor] | None:
    """``(part key, frame) -> image`` of the part's sequence; a part in ``shown`` maps its frames (counted from
    its ``first_frame``) to the original frames they repeat."""
    if loader is None:
        return None
    shown = shown or {}
    starts = {key: int(frames[0]) for key, frames in shown.items()}

    def load(key: str, frame: int) -> torch.Tensor:
        if key in shown:
            frame = int(shown[key][frame - starts[key]])
        return loader(key.split('@')[0], frame)
    return load
