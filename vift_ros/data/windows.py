"""Training windows over KITTI sequences, exactly as upstream slices them (docs/conventions.md §7, §8).

A window of ``S`` latents starts at frame ``i`` for ``i in range(N_frames - (S + 1))`` (upstream skips the last
possible start) and holds images ``i .. i+S``, IMU rows ``10 i .. 10 (i+S)`` (``10 S + 1`` rows) and the ground-truth
relative poses ``poses_rel[i .. i+S-1]`` ``(S, 6)``, each ``inv(T_k) @ T_{k+1}`` in camera frame ``k``. Each window
also carries its rotation (geodesic angle between the first and last absolute poses, radians) and its LDS
data-balancing weight (``vift_ros.model.losses.balancing_weights`` over all windows of the dataset).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from vift_ros.geometry import matrix_to_pose6, relative_poses, rotation_angle

SAMPLES_PER_FRAME = 10


@dataclass(frozen=True)
class SequenceArrays:
    """The arrays of one sequence (or a contiguous frame range of one) that windows are cut from.

    ``imu`` (10(N-1)+1, 6), ``poses`` (N, 4, 4) absolute camera poses, ``times`` (N,); ``first_frame`` is the index of
    frame 0 of these arrays in the original sequence (for splits), ``name`` the sequence name.
    """

    name: str
    imu: np.ndarray
    poses: np.ndarray
    times: np.ndarray
    first_frame: int = 0

    def __post_init__(self) -> None:
        n = len(self.times)
        if self.poses.shape != (n, 4, 4):
            raise ValueError(f'sequence {self.name}: poses shape {self.poses.shape}, expected ({n}, 4, 4)')
        if self.imu.shape != (SAMPLES_PER_FRAME * (n - 1) + 1, 6):
            raise ValueError(f'sequence {self.name}: imu shape {self.imu.shape}, '
                             f'expected ({SAMPLES_PER_FRAME * (n - 1) + 1}, 6) for {n} frames')

    @property
    def num_frames(self) -> int:
        return len(self.times)

    @classmethod
    def from_kitti(cls, sequence) -> 'SequenceArrays':
        """From a :class:`vift_ros.data.KittiSequence` (needs its IMU and poses)."""
        if sequence.imu is None or sequence.poses is None:
            raise ValueError(f'sequence {sequence.sequence}: training windows need both its IMU (.mat) and poses')
        return cls(str(sequence.sequence), np.asarray(sequence.imu, dtype=np.float64),
                   np.asarray(sequence.poses, dtype=np.float64), np.asarray(sequence.times, dtype=np.float64))

    def frames(self, start: int, stop: int) -> 'SequenceArrays':
        """The sub-sequence of frames ``start .. stop-1`` (IMU rows ``10 start .. 10 (stop-1)``)."""
        if not 0 <= start < stop <= self.num_frames or stop - start < 2:
            raise ValueError(f'sequence {self.name}: bad frame range [{start}, {stop}) of {self.num_frames} frames')
        return SequenceArrays(self.name, self.imu[SAMPLES_PER_FRAME * start:SAMPLES_PER_FRAME * (stop - 1) + 1],
                              self.poses[start:stop], self.times[start:stop], self.first_frame + start)


def split_tail(sequence: SequenceArrays, fraction: float, latents: int) -> tuple[SequenceArrays, SequenceArrays]:
    """Split into a head (training) and the last ``fraction`` of the frames (validation), sharing no window.

    The tail holds at least ``latents + 2`` frames (one window) even where ``fraction`` of the sequence is fewer."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f'validation fraction must be in (0, 1), got {fraction}')
    n = sequence.num_frames
    cut = min(int(round(n * (1.0 - fraction))), n - (latents + 2))
    if cut < latents + 2:
        raise ValueError(f'sequence {sequence.name}: {n} frames are too few to split {fraction:.0%} off for '
                         f'windows of {latents} latents')
    return sequence.frames(0, cut), sequence.frames(cut, n)


def window_starts(num_frames: int, latents: int, stride: int = 1) -> np.ndarray:
    """Start frames of the windows: ``range(0, num_frames - (latents + 1), stride)`` as upstream."""
    return np.arange(0, max(num_frames - (latents + 1), 0), stride, dtype=np.int64)


def window_rotation(poses: np.ndarray, start: int | np.ndarray, latents: int) -> np.ndarray:
    """Geodesic angle (radians) between absolute poses ``start`` and ``start + latents``, as upstream computes it
    (``arccos`` of ``inv(T_first) @ T_last``, with the general inverse: KITTI's rotations are not exactly
    orthonormal)."""
    return rotation_angle(poses[start], poses[np.asarray(start) + latents])


class WindowDataset(Dataset):
    """All training windows of ``latents`` latents over a list of sequences.

    ``dataset[k]`` is a dict of tensors: ``imu`` (10S+1, 6), ``gt`` (S, 6), ``rot`` (), ``weight`` () (float32),
    plus ``images`` (S+1, 3, H, W) when ``image_loader(name, frame)`` is given, and ``latents`` (S, D) when
    ``latent_cache`` (``{name: (N-1, D) tensor}``, one latent per frame pair) is given. :meth:`batch` gathers many
    windows at once without per-item Python overhead (used by the training loop).
    """

    def __init__(self, sequences: Sequence[SequenceArrays], latents: int = 10, stride: int = 1,
                 balance_weights: Callable[[np.ndarray], np.ndarray] | None = None,
                 image_loader: Callable[[str, int], torch.Tensor] | None = None,
                 latent_cache: dict[str, torch.Tensor] | None = None) -> None:
        if latents < 1:
            raise ValueError(f'latents must be >= 1, got {latents}')
        self.latents, self.stride = latents, stride
        self.sequences = list(sequences)
        self.image_loader, self.latent_cache = image_loader, latent_cache
        self._imu = [torch.from_numpy(s.imu.astype(np.float32)) for s in self.sequences]
        self._gt = [torch.from_numpy(matrix_to_pose6(relative_poses(s.poses)).astype(np.float32))
                    for s in self.sequences]
        seq_index, starts, rots = [], [], []
        for k, seq in enumerate(self.sequences):
            st = window_starts(seq.num_frames, latents, stride)
            seq_index.append(np.full(len(st), k, dtype=np.int64))
            starts.append(st)
            rots.append(window_rotation(seq.poses, st, latents))
        self.seq_index = np.concatenate(seq_index) if seq_index else np.zeros(0, np.int64)
        self.starts = np.concatenate(starts) if starts else np.zeros(0, np.int64)
        if len(self.starts) == 0:
            raise ValueError(f'no window of {latents} latents fits in sequences '
                             f'{[(s.name, s.num_frames) for s in self.sequences]}')
        self.rotations = np.concatenate(rots).astype(np.float32)
        if balance_weights is None:
            self.weights = np.ones(len(self.starts), dtype=np.float32)
        else:
            self.weights = np.asarray(balance_weights(self.rotations), dtype=np.float32)
            if self.weights.shape != self.rotations.shape:
                raise ValueError(f'balance_weights returned shape {self.weights.shape}, '
                                 f'expected {self.rotations.shape}')
        if latent_cache is not None:
            for seq in self.sequences:
                if seq.name not in latent_cache:
                    raise KeyError(f'latent cache has no sequence {seq.name!r} (has {sorted(latent_cache)})')
        self._rows = torch.arange(SAMPLES_PER_FRAME * latents + 1)
        self._steps = torch.arange(latents)

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f'window {index} out of range for {len(self)} windows')
        item = {key: value[0] for key, value in self.batch(np.array([index % len(self)])).items()}
        if self.image_loader is not None:
            seq, start = self.sequences[self.seq_index[index]], int(self.starts[index])
            item['images'] = torch.stack([self.image_loader(seq.name, seq.first_frame + f)
                                          for f in range(start, start + self.latents + 1)])
        return item

    def batch(self, indices: np.ndarray | Sequence[int]) -> dict[str, torch.Tensor]:
        """The windows ``indices`` stacked: ``imu`` (B, 10S+1, 6), ``gt`` (B, S, 6), ``rot`` (B,), ``weight`` (B,)."""
        indices = np.asarray(indices, dtype=np.int64)
        imu, gt, lat = [], [], []
        order = []
        for k in np.unique(self.seq_index[indices]):
            sel = np.nonzero(self.seq_index[indices] == k)[0]
            starts = torch.from_numpy(self.starts[indices[sel]])
            imu.append(self._imu[k][SAMPLES_PER_FRAME * starts[:, None] + self._rows[None, :]])
            gt.append(self._gt[k][starts[:, None] + self._steps[None, :]])
            if self.latent_cache is not None:
                lat.append(self.latent_cache[self.sequences[k].name][starts[:, None] + self._steps[None, :]])
            order.append(sel)
        inverse = torch.from_numpy(np.argsort(np.concatenate(order), kind='stable'))
        out = {'imu': torch.cat(imu)[inverse], 'gt': torch.cat(gt)[inverse],
               'rot': torch.from_numpy(self.rotations[indices]), 'weight': torch.from_numpy(self.weights[indices])}
        if self.latent_cache is not None:
            out['latents'] = torch.cat(lat)[inverse]
        return out

    def chunk_starts(self, chunk: int) -> np.ndarray:
        """Indices of the windows that begin a run of ``chunk`` consecutive windows of one sequence."""
        if chunk < 1:
            raise ValueError(f'chunk must be >= 1, got {chunk}')
        last = np.arange(len(self)) + chunk - 1
        ok = last < len(self)
        ok[ok] = (self.seq_index[last[ok]] == self.seq_index[ok.nonzero()[0]]) & \
                 (self.starts[last[ok]] == self.starts[ok.nonzero()[0]] + (chunk - 1) * self.stride)
        return np.nonzero(ok)[0]

    def chunk_batch(self, first: np.ndarray | Sequence[int], chunk: int) -> dict[str, torch.Tensor]:
        """Runs of ``chunk`` consecutive windows (stride 1) starting at windows ``first``, stored once per run:
        ``imu`` (C, 10(S+chunk-1)+1, 6), ``gt`` (C, S+chunk-1, 6), ``rot`` and ``weight`` (C, chunk), and with an
        image loader ``images`` (C, S+chunk, 3, H, W).
        :func:`unfold_windows` turns per-run latents / poses back into the ``C * chunk`` windows."""
        if self.stride != 1:
            raise ValueError('chunk_batch needs a dataset with stride 1')
        first = np.asarray(first, dtype=np.int64)
        if np.any(self.seq_index[np.minimum(first + chunk - 1, len(self) - 1)] != self.seq_index[first]) or \
                np.any(first + chunk > len(self)):
            raise ValueError(f'a run of {chunk} windows from {first} leaves its sequence; use chunk_starts()')
        span = self.latents + chunk - 1
        rows = torch.arange(SAMPLES_PER_FRAME * span + 1)
        steps = torch.arange(span)
        imu, gt, images = [], [], []
        for k, start in zip(self.seq_index[first], self.starts[first]):
            imu.append(self._imu[k][SAMPLES_PER_FRAME * int(start) + rows])
            gt.append(self._gt[k][int(start) + steps])
            if self.image_loader is not None:
                seq = self.sequences[k]
                images.append(torch.stack([self.image_loader(seq.name, seq.first_frame + int(start) + f)
                                           for f in range(span + 1)]))
        runs = first[:, None] + np.arange(chunk)[None, :]
        out = {'imu': torch.stack(imu), 'gt': torch.stack(gt), 'rot': torch.from_numpy(self.rotations[runs]),
               'weight': torch.from_numpy(self.weights[runs])}
        if images:
            out['images'] = torch.stack(images)
        return out


def unfold_windows(values: torch.Tensor, latents: int) -> torch.Tensor:
    """Per-run values (C, S+chunk-1, ...) -> the windows (C * chunk, S, ...) they hold, in order."""
    windows = values.unfold(1, latents, 1)                    # (C, chunk, ..., S)
    windows = windows.movedim(-1, 2)                          # (C, chunk, S, ...)
    return windows.flatten(0, 1)
