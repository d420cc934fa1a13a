"""Time-indexed IMU buffer that resamples any IMU stream to evenly spaced rows per frame interval.

VIFT was trained on 10 IMU samples per 0.1 s frame interval plus the shared endpoint (11 rows, both ends included),
rows ``[ax, ay, az, wx, wy, wz]``. :class:`ImuBuffer` stores samples under integer-nanosecond stamps, bounded by age,
and interpolates linearly at evenly spaced times over ``[t0, t1]``, whatever the input rate (100, 200, 400 Hz or
irregular stamps): ``n`` rows, or (``n`` None, for the filters that integrate every sample) as many as the IMU's own
rate gives over the interval. A hole in the data wider than ``max_gap_ns`` inside an interval raises
:class:`ImuGapError` instead of being interpolated across.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NS_PER_S = 1_000_000_000
SAMPLES_PER_INTERVAL = 11


MESSAGE_NOISE_SAMPLES = 50  # Imu messages with covariances read before their noise is taken


class MessageNoise:
    """White-noise densities from the per-sample variances a driver puts in ``sensor_msgs/Imu``: once
    ``MESSAGE_NOISE_SAMPLES`` messages carried them, ``density = sqrt(variance / rate)`` (the discrete-to-continuous
    rule of Kalibr's ``imu.yaml``), the variance the median over the messages of the mean of the three axes, the rate
    one over the median interval of their stamps."""

    def __init__(self) -> None:
        self._stamps: list[int] = []
        self._variances: dict[str, list[float]] = {'accelerometer_noise_density': [], 'gyroscope_noise_density': []}

    def add(self, stamp_ns: int, acc_variance: float | None, gyro_variance: float | None) -> dict[str, float] | None:
        """Count one message (a variance None: the message does not know it); the densities known, by Kalibr name,
        once enough messages carried one (else None)."""
        if acc_variance is None and gyro_variance is None:
            return None
        self._stamps.append(int(stamp_ns))
        for name, value in (('accelerometer_noise_density', acc_variance), ('gyroscope_noise_density', gyro_variance)):
            if value is not None:
                self._variances[name].append(float(value))
        if len(self._stamps) < MESSAGE_NOISE_SAMPLES:
            return None
        intervals = np.diff(np.sort(np.asarray(self._stamps, dtype=np.int64)))
        intervals = intervals[intervals > 0]
        if not len(intervals):
            return None
        rate = NS_PER_S / float(np.median(intervals))
        return {name: float(np.sqrt(np.median(values) / rate)) for name, values in self._variances.items() if values}


class ImuError(ValueError):
    """Base class of the errors raised by :class:`ImuBuffer`."""


class ImuCoverageError(ImuError):
    """The buffer holds no samples on one side of a requested time (not received yet, or already pruned)."""


class ImuGapError(ImuError):
    """Consecutive samples inside a requested interval are further apart than the allowed gap."""


@dataclass(frozen=True)
class ImuBufferConfig:
    """Limits of an :class:`ImuBuffer`: ``horizon_ns`` of history kept, largest gap interpolated across."""

    horizon_ns: int = 10 * NS_PER_S
    max_gap_ns: int = 50_000_000


@dataclass
class ImuCounters:
    """Samples accepted and rejected by :meth:`ImuBuffer.add`."""

    accepted: int = 0
    rejected_non_finite: int = 0
    rejected_out_of_order: int = 0


class ImuBuffer:
    """Samples ``(stamp_ns, [ax, ay, az, wx, wy, wz])`` with strictly increasing stamps, bounded by age."""

    def __init__(self, config: ImuBufferConfig | None = None) -> None:
        self.config = config or ImuBufferConfig()
        if self.config.horizon_ns <= 0 or self.config.max_gap_ns <= 0:
            raise ValueError(f'ImuBufferConfig needs positive horizon_ns and max_gap_ns, got {self.config}')
        self.counters = ImuCounters()
        self._stamps = np.empty(1024, dtype=np.int64)
        self._rows = np.empty((1024, 6), dtype=np.float64)
        self._start = 0
        self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    @property
    def stamps(self) -> np.ndarray:
        """Stamps (int ns) of the buffered samples, oldest first (a read-only view)."""
        view = self._stamps[self._start:self._end]
        view.flags.writeable = False
        return view

    @property
    def first_stamp(self) -> int | None:
        return int(self._stamps[self._start]) if len(self) else None

    @property
    def last_stamp(self) -> int | None:
        return int(self._stamps[self._end - 1]) if len(self) else None

    def add(self, stamp_ns: int, acc, gyro) -> bool:
        """Append one sample; returns False (and counts it) for a non-finite value or a non-increasing stamp."""
        row = np.concatenate([np.asarray(acc, dtype=np.float64).reshape(3),
                              np.asarray(gyro, dtype=np.float64).reshape(3)])
        if not np.all(np.isfinite(row)):
            self.counters.rejected_non_finite += 1
            return False
        last = self.last_stamp
        if last is not None and stamp_ns <= last:
            self.counters.rejected_out_of_order += 1
            return False
        if self._end == len(self._stamps):
            self._make_room()
        self._stamps[self._end] = stamp_ns
        self._rows[self._end] = row
        self._end += 1
        self.counters.accepted += 1
        self.prune(int(stamp_ns) - self.config.horizon_ns)
        return True

    def covers(self, t_ns: int) -> bool:
        """True when samples exist at or before and at or after ``t_ns``, so it can be interpolated."""
        return len(self) > 0 and self._stamps[self._start] <= t_ns <= self._stamps[self._end - 1]

    def interval_samples(self, t0_ns: int, t1_ns: int, n: int | None = SAMPLES_PER_INTERVAL,
                         max_rows: int = 1001) -> np.ndarray:
        """Rows (n, 6) linearly interpolated at ``n`` evenly spaced times from ``t0_ns`` to ``t1_ns`` inclusive;
        ``n`` None: the IMU's own rate, one row per median sample period of the samples used (at least 2, at most
        ``max_rows``).

        Raises :class:`ImuCoverageError` when the buffer does not reach both ends, :class:`ImuGapError` when two
        consecutive samples used for the interval are more than ``max_gap_ns`` apart.
        """
        if t1_ns <= t0_ns:
            raise ValueError(f'IMU interval must have t1 > t0, got t0={t0_ns} ns, t1={t1_ns} ns')
        if n is not None and n < 2:
            raise ValueError(f'need at least 2 samples per interval, got n={n}')
        for name, t in (('start', t0_ns), ('end', t1_ns)):
            if not self.covers(t):
                raise ImuCoverageError(
                    f'IMU does not cover the interval {name} {t} ns: buffer holds '
                    f'[{self.first_stamp}, {self.last_stamp}] ns ({len(self)} samples)')
        stamps = self._stamps[self._start:self._end]
        lo = int(np.searchsorted(stamps, t0_ns, side='right')) - 1  # last sample at or before t0
        hi = int(np.searchsorted(stamps, t1_ns, side='left'))       # first sample at or after t1
        used = stamps[lo:hi + 1]
        if len(used) > 1:
            gaps = np.diff(used)
            worst = int(np.argmax(gaps))
            if gaps[worst] > self.config.max_gap_ns:
                raise ImuGapError(
                    f'IMU gap of {gaps[worst] / 1e6:.1f} ms between {int(used[worst])} and {int(used[worst + 1])} ns '
                    f'inside [{t0_ns}, {t1_ns}] ns exceeds max_gap {self.config.max_gap_ns / 1e6:.1f} ms')
        if n is None:
            period = float(np.median(np.diff(used))) if len(used) > 1 else float(t1_ns - t0_ns)
            n = int(min(max(2, round((t1_ns - t0_ns) / period) + 1), max_rows))
        # Offsets from t0 in int64 first: absolute ns stamps (~1.7e18) exceed float64's 2^53 exact range.
        x = (used - t0_ns).astype(np.float64)
        query = np.linspace(0.0, float(t1_ns - t0_ns), n)
        rows = self._rows[self._start + lo:self._start + hi + 1]
        return np.stack([np.interp(query, x, rows[:, c]) for c in range(6)], axis=1)

    def prune(self, before_ns: int) -> None:
        """Drop samples older than ``before_ns``, keeping the last one at or before it for interpolation there."""
        stamps = self._stamps[self._start:self._end]
        keep_from = int(np.searchsorted(stamps, before_ns, side='right')) - 1
        if keep_from > 0:
            self._start += keep_from

    def discard_after(self, t_ns: int) -> None:
        """Drop samples stamped after ``t_ns`` (the stream's clock jumped back to before them)."""
        stamps = self._stamps[self._start:self._end]
        self._end = self._start + int(np.searchsorted(stamps, t_ns, side='right'))

    def clear(self) -> None:
        """Forget every sample (counters are kept)."""
        self._start = self._end = 0

    def _make_room(self) -> None:
        size = len(self)
        if size * 2 > len(self._stamps):  # more than half full: grow
            stamps = np.empty(len(self._stamps) * 2, dtype=np.int64)
            rows = np.empty((len(self._stamps) * 2, 6), dtype=np.float64)
        else:  # mostly pruned space at the front: compact in place
            stamps, rows = self._stamps, self._rows
        stamps[:size] = self._stamps[self._start:self._end]
        rows[:size] = self._rows[self._start:self._end]
        self._stamps, self._rows = stamps, rows
        self._start, self._end = 0, size
