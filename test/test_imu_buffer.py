"""ImuBuffer: resampling to VIFT's 11 samples per interval at any rate, gaps, ordering, bounds."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.io import loadmat

from vift_ros.pipeline.imu import (
    NS_PER_S,
    ImuBuffer,
    ImuBufferConfig,
    ImuCoverageError,
    ImuGapError,
)

T0 = 1_317_000_000 * NS_PER_S  # a realistic absolute stamp: float64 cannot hold it to the nanosecond


def _signal(t_s: np.ndarray) -> np.ndarray:
    """Smooth, channel-distinct test signal (N, 6)."""
    return np.stack([np.sin(2.0 * t_s + c) + 0.1 * c * t_s for c in range(6)], axis=1)


def _fill(buffer: ImuBuffer, stamps_ns: np.ndarray) -> np.ndarray:
    rows = _signal((stamps_ns - T0) / NS_PER_S)
    for stamp, row in zip(stamps_ns, rows):
        assert buffer.add(int(stamp), row[:3], row[3:])
    return rows


def _by_hand(stamps_ns: np.ndarray, rows: np.ndarray, t0: int, t1: int) -> np.ndarray:
    """Reference: np.interp per channel at 11 evenly spaced times (seconds relative to t0)."""
    x = (stamps_ns - t0) / NS_PER_S
    q = np.array([k * (t1 - t0) / 10 for k in range(11)]) / NS_PER_S
    return np.stack([np.interp(q, x, rows[:, c]) for c in range(6)], axis=1)


@pytest.mark.parametrize('rate_hz', [100, 200, 400])
def test_resamples_any_rate_to_eleven_samples(rate_hz: int) -> None:
    buffer = ImuBuffer()
    stamps = T0 + np.arange(0, 2 * rate_hz) * (NS_PER_S // rate_hz)
    rows = _fill(buffer, stamps)
    t0, t1 = T0 + 103_456_789, T0 + 207_012_345  # KITTI-like 0.1036 s interval, not on the IMU grid
    got = buffer.interval_samples(t0, t1)
    assert got.shape == (11, 6)
    np.testing.assert_allclose(got, _by_hand(stamps, rows, t0, t1), rtol=0, atol=1e-12)
    # Linear interpolation of a smooth signal is close to the signal itself at these rates.
    truth = _signal(np.linspace(t0 - T0, t1 - T0, 11) / NS_PER_S)
    np.testing.assert_allclose(got, truth, atol=2.0 * (1.0 / rate_hz) ** 2 * 4)


def test_200hz_interval_against_np_interp_by_hand() -> None:
    buffer = ImuBuffer()
    stamps = T0 + np.arange(0, 100) * 5_000_000  # 200 Hz
    rows = _fill(buffer, stamps)
    t0, t1 = T0 + 100_000_000, T0 + 200_000_000  # on the grid: every other sample, exactly
    got = buffer.interval_samples(t0, t1)
    np.testing.assert_array_equal(got, rows[20:41:2])
    t0, t1 = T0 + 102_500_000, T0 + 202_500_000  # half-way between samples: mean of neighbours
    got = buffer.interval_samples(t0, t1)
    expected = 0.5 * (rows[20:40:2] + rows[21:41:2])
    np.testing.assert_allclose(got[:10], expected, atol=1e-12)


def test_irregular_stamps_match_np_interp() -> None:
    rng = np.random.default_rng(7)
    stamps = T0 + np.cumsum(rng.integers(2_000_000, 15_000_000, size=300))
    buffer = ImuBuffer()
    rows = _fill(buffer, stamps)
    for _ in range(20):
        t0 = int(rng.integers(stamps[5], stamps[200]))
        t1 = t0 + int(rng.integers(50_000_000, 150_000_000))
        np.testing.assert_allclose(buffer.interval_samples(t0, t1), _by_hand(stamps, rows, t0, t1), atol=1e-12)


def test_kitti_mat_rows_are_reproduced(gray51_root) -> None:
    """Rows of the VIFT .mat spread evenly over each frame interval come back exactly for that interval."""
    imu = loadmat(gray51_root / 'imus' / '06.mat')['imu_data_interp']
    times = np.loadtxt(gray51_root / 'sequences' / '06' / 'times.txt')
    frame_ns = T0 + np.round(times * NS_PER_S).astype(np.int64)
    stamps = np.concatenate([frame_ns[i] + (frame_ns[i + 1] - frame_ns[i]) * np.arange(10) // 10
                             for i in range(len(times) - 1)] + [frame_ns[-1:]])
    buffer = ImuBuffer()
    for stamp, row in zip(stamps, imu):
        assert buffer.add(int(stamp), row[:3], row[3:])
    for i in (0, 17, 49):
        np.testing.assert_allclose(buffer.interval_samples(int(frame_ns[i]), int(frame_ns[i + 1])),
                                   imu[10 * i:10 * i + 11], rtol=0, atol=1e-6)


def test_gap_inside_interval_raises_but_outside_does_not() -> None:
    buffer = ImuBuffer(ImuBufferConfig(max_gap_ns=30_000_000))
    stamps = T0 + np.concatenate([np.arange(0, 50), np.arange(60, 120)]) * 10_000_000  # 110 ms hole, 0.49 to 0.60 s
    _fill(buffer, stamps)
    with pytest.raises(ImuGapError, match=r'gap of 110\.0 ms'):
        buffer.interval_samples(T0 + 450_000_000, T0 + 650_000_000)
    assert buffer.interval_samples(T0 + 100_000_000, T0 + 200_000_000).shape == (11, 6)
    assert buffer.interval_samples(T0 + 700_000_000, T0 + 800_000_000).shape == (11, 6)


def test_coverage_and_errors() -> None:
    buffer = ImuBuffer()
    assert not buffer.covers(T0)
    _fill(buffer, T0 + np.arange(0, 11) * 10_000_000)
    assert buffer.covers(T0) and buffer.covers(T0 + 100_000_000) and not buffer.covers(T0 + 100_000_001)
    with pytest.raises(ImuCoverageError, match='end'):
        buffer.interval_samples(T0, T0 + 150_000_000)
    with pytest.raises(ImuCoverageError, match='start'):
        buffer.interval_samples(T0 - 1, T0 + 50_000_000)
    with pytest.raises(ValueError, match='t1 > t0'):
        buffer.interval_samples(T0 + 50, T0 + 50)


def test_rejects_nan_and_non_increasing_stamps_with_counters() -> None:
    buffer = ImuBuffer()
    assert buffer.add(T0, [0, 0, 9.81], [0, 0, 0])
    assert not buffer.add(T0 + 10, [np.nan, 0, 9.81], [0, 0, 0])
    assert not buffer.add(T0 + 10, [0, 0, 9.81], [0, np.inf, 0])
    assert not buffer.add(T0, [0, 0, 9.81], [0, 0, 0])
    assert not buffer.add(T0 - 5, [0, 0, 9.81], [0, 0, 0])
    assert buffer.add(T0 + 10, [0, 0, 9.81], [0, 0, 0])
    counters = buffer.counters
    assert (counters.accepted, counters.rejected_non_finite, counters.rejected_out_of_order) == (2, 2, 2)
    assert len(buffer) == 2


def test_bounded_by_time_and_prune_keeps_interpolation_anchor() -> None:
    buffer = ImuBuffer(ImuBufferConfig(horizon_ns=NS_PER_S))
    stamps = T0 + np.arange(0, 5000) * 2_500_000  # 12.5 s at 400 Hz
    _fill(buffer, stamps)
    assert len(buffer) == 401  # 1 s of history plus the anchor at the horizon
    assert buffer.last_stamp - buffer.first_stamp == NS_PER_S
    t = int(stamps[-200]) + 1_000_000  # between two samples
    buffer.prune(t)
    assert buffer.first_stamp <= t < buffer.stamps[1]
    assert buffer.interval_samples(t, int(stamps[-1])).shape == (11, 6)
    buffer.discard_after(t)
    assert buffer.last_stamp <= t and len(buffer) == 1
    assert buffer.add(t + 1, [0, 0, 9.81], [0, 0, 0])  # the stream may go on from there
    buffer.clear()
    assert len(buffer) == 0 and buffer.first_stamp is None
