"""Training windows on real KITTI data: slicing, rotations, LDS weights, splits and runs of windows."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter1d

from vift_ros.data import KittiSequence
from vift_ros.data.windows import SequenceArrays, WindowDataset, split_tail, unfold_windows, window_starts
from vift_ros.geometry import matrix_to_euler
from vift_ros.model.losses import balancing_weights


@pytest.fixture(scope='module')
def seq07(kitti_root) -> SequenceArrays:
    return SequenceArrays.from_kitti(KittiSequence(kitti_root, '07', camera=None))


def imu_per_latent(imu: torch.Tensor) -> torch.Tensor:
    """Window IMU (B, 10S+1, 6) -> the 11-sample slice of every frame pair (B, S, 11, 6), endpoints shared."""
    return imu.unfold(1, 11, 10).transpose(-1, -2)


def _hand_rel6(poses: np.ndarray, k: int) -> np.ndarray:
    rel = np.linalg.inv(poses[k]) @ poses[k + 1]
    return np.concatenate([matrix_to_euler(rel[:3, :3]), rel[:3, 3]])


def test_windows_match_hand_sliced_arrays(seq07):
    latents = 10
    ds = WindowDataset([seq07], latents=latents)
    assert len(ds) == seq07.num_frames - (latents + 1) == 1090  # upstream skips the last possible start
    for index in (0, 1, 537, len(ds) - 1):
        item = ds[index]
        i = index
        np.testing.assert_array_equal(item['imu'].numpy(), seq07.imu[10 * i:10 * (i + latents) + 1].astype(np.float32))
        assert item['imu'].shape == (10 * latents + 1, 6)
        hand = np.stack([_hand_rel6(seq07.poses, k) for k in range(i, i + latents)])
        np.testing.assert_allclose(item['gt'].numpy(), hand, atol=1e-6)
        rel = np.linalg.inv(seq07.poses[i]) @ seq07.poses[i + latents]
        angle = np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1))
        assert item['rot'].item() == pytest.approx(angle, abs=1e-6)
    per_latent = imu_per_latent(ds.batch([5])['imu'])[0]
    assert per_latent.shape == (latents, 11, 6)
    np.testing.assert_array_equal(per_latent[3].numpy(), seq07.imu[10 * 8:10 * 9 + 1].astype(np.float32))
    with pytest.raises(IndexError, match='out of range'):
        ds[len(ds)]


def test_batch_gathers_across_sequences_in_order(seq07, kitti_root):
    other = SequenceArrays.from_kitti(KittiSequence(kitti_root, '04', camera=None))
    ds = WindowDataset([seq07, other], latents=4)
    order = np.array([len(ds) - 1, 0, 1200, 3])
    batch = ds.batch(order)
    for row, index in enumerate(order):
        single = ds[int(index)]
        for key in ('imu', 'gt', 'rot', 'weight'):
            assert torch.equal(batch[key][row], single[key])


def test_balancing_weights_match_hand_computation(seq07):
    ds = WindowDataset([seq07], latents=10, balance_weights=balancing_weights)
    values = np.cbrt(ds.rotations.astype(np.float64) * 180 / np.pi)
    edges = np.linspace(values.min(), values.max(), 10)
    bins = np.array([1 + sum(v >= e for e in edges[1:]) for v in values])  # digitize by hand, 1..10
    counts = [int(np.sum(bins == b)) for b in range(1, 11)]
    one_hot = np.zeros(7)
    one_hot[3] = 1
    kernel = gaussian_filter1d(one_hot, 5)
    kernel /= kernel.max()
    smoothed = []
    for b in range(10):  # zero-padded correlation, truncated to int as upstream's int array
        total = sum(counts[b + j - 3] * kernel[j] for j in range(7) if 0 <= b + j - 3 < 10)
        smoothed.append(max(int(total), 1))
    expected = np.array([1.0 / smoothed[b - 1] for b in bins], dtype=np.float32)
    np.testing.assert_allclose(ds.weights, expected, rtol=1e-6)
    assert len(set(np.round(ds.weights, 8))) > 2  # turns and straights get different weights


def test_split_tail_and_windows_do_not_overlap(seq07):
    head, tail = split_tail(seq07, 0.1, 10)
    assert head.num_frames + tail.num_frames == seq07.num_frames
    assert tail.first_frame == head.num_frames == 991
    np.testing.assert_array_equal(tail.imu[0], seq07.imu[10 * 991])
    short = seq07.frames(0, 40)
    head, tail = split_tail(short, 0.1, 10)  # at least one window in the tail
    assert tail.num_frames == 12
    with pytest.raises(ValueError, match='too few'):
        split_tail(seq07.frames(0, 20), 0.1, 10)
    assert list(window_starts(15, 10, 2)) == [0, 2]


def test_runs_of_windows_equal_single_windows(seq07):
    ds = WindowDataset([seq07.frames(0, 200), seq07.frames(300, 400)], latents=6)
    starts = ds.chunk_starts(5)
    assert len(starts) == len(ds) - 2 * 4  # a run never crosses into the next sequence
    pick = starts[[0, 7, -1]]
    runs = ds.chunk_batch(pick, 5)
    single = ds.batch(np.concatenate([np.arange(p, p + 5) for p in pick]))
    assert torch.equal(unfold_windows(runs['gt'], 6), single['gt'])
    latents = imu_per_latent(runs['imu'])                      # (C, S+4, 11, 6)
    assert torch.equal(unfold_windows(latents, 6), imu_per_latent(single['imu']))
    assert torch.equal(runs['weight'].reshape(-1), single['weight'])
    with pytest.raises(ValueError, match='leaves its sequence'):
        ds.chunk_batch([starts[-1] + 1], 5)


def test_bad_arrays_are_named(seq07):
    with pytest.raises(ValueError, match='imu shape'):
        SequenceArrays('x', seq07.imu[:-1], seq07.poses, seq07.times)
    with pytest.raises(ValueError, match='no window'):
        WindowDataset([seq07.frames(0, 5)], latents=10)
