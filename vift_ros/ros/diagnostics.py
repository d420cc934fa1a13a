"""vift_node's ``/diagnostics`` status: input and output rates, drops and restarts by reason, latency, level, message.

Level and message: WARN ``waiting for data: nothing on TOPIC`` while a needed input has been silent for the
node's ``stale_input_timeout`` (the IMU; an image topic only while no camera drop-out is bridged); WARN ``inertial
fallback: ...`` while a camera drop-out is bridged by the inertial engine; WARN ``IMU silent: ...`` while frames go on
from the images alone; WARN ``degraded: REASON xN, ...`` when
frames were dropped or the window restarted since the last message; else OK ``warming up`` (window filling) or
``tracking``.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from vift_ros.pipeline.scheduler import Counts, FrameScheduler

LATENCY_FRAMES = 100  # the latency figures of /diagnostics are over the last 100 published frames


@dataclass
class Period:
    """What the node received and published since the last diagnostics message."""

    inputs: dict[str, int] = field(default_factory=dict)  # 'image' / 'imu' -> messages
    odom: int = 0


def _since(now: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: v - before.get(k, 0) for k, v in now.items() if v > before.get(k, 0)}


class NodeDiagnostics:
    """Counters of the node, turned into one ``DiagnosticArray`` per period with the scheduler's counts.

    ``topics`` maps the inputs the node needs (``'image'``, ``'imu'``) to their topic names; times are seconds of one
    monotonic clock. Not thread-safe: the node calls it under its lock.
    """

    def __init__(self, name: str, topics: dict[str, str], model: str, modality: str, now: float,
                 stale_after: float) -> None:
        self._name = name
        self._stale_after = stale_after
        self._topics = topics
        self.info = {'model': model, 'modality': modality}  # fixed or node-set values, reported as they are
        self._last_input: dict[str, float] = {}
        self._period = Period()
        self._period_start = now
        self._reported = Counts()  # scheduler totals at the last message
        self.frames_published = 0
        # (inference, receipt to publish) of the last LATENCY_FRAMES frames, across periods: a period in which no frame
        # was published still reports the latency of the latest ones
        self._latency_s: deque[tuple[float, float]] = deque(maxlen=LATENCY_FRAMES)

    def received(self, kind: str, now: float) -> None:
        """One message on input ``kind`` ('image' or 'imu')."""
        self._last_input[kind] = now
        self._period.inputs[kind] = self._period.inputs.get(kind, 0) + 1

    def published(self, inference_s: float, receipt_to_publish_s: float) -> None:
        self.frames_published += 1
        self._period.odom += 1
        self._latency_s.append((inference_s, receipt_to_publish_s))

    def latency_ms(self) -> dict[str, float] | None:
        """Medians over the last LATENCY_FRAMES published frames (None before the first): ``inference`` (the
        engine's push) and ``receipt_to_publish`` (the image's callback to its odometry published)."""
        if not self._latency_s:
            return None
        median = np.median(np.asarray(self._latency_s), axis=0) * 1e3
        return {'inference': float(median[0]), 'receipt_to_publish': float(median[1])}

    def report(self, now: float, scheduler: FrameScheduler) -> DiagnosticArray:
        """The status of the period that ends now (the header stamp is left to the caller)."""
        period, self._period = self._period, Period()
        elapsed = max(now - self._period_start, 1e-9)
        self._period_start = now
        totals = scheduler.counts
        drops, resets = _since(totals.drops, self._reported.drops), _since(totals.resets, self._reported.resets)
        self._reported = totals.copy()
        level, message = self._classify(now, drops, resets, scheduler)
        values = {
            'image_rate_hz': f'{period.inputs.get("image", 0) / elapsed:.2f}',
            'imu_rate_hz': f'{period.inputs.get("imu", 0) / elapsed:.2f}',
            'odom_rate_hz': f'{period.odom / elapsed:.2f}',
            'queued_frames': str(scheduler.pending),
            'frames_published': str(self.frames_published),
            'dropped_frames': str(sum(totals.drops.values())),
            'skipped_frames': str(totals.skipped),
            'bridged_frames': str(totals.bridged),
            'visual_only_frames': str(totals.visual),
            'drops': ', '.join(f'{k}: {v}' for k, v in sorted(totals.drops.items())) or 'none',
            'resets': ', '.join(f'{k}: {v}' for k, v in sorted(totals.resets.items())) or 'none',
            'imu_rejected_non_finite': str(scheduler.imu.counters.rejected_non_finite),
            'imu_rejected_out_of_order': str(scheduler.imu.counters.rejected_out_of_order),
        }
        if self._latency_s:
            lat, medians = np.asarray(self._latency_s), self.latency_ms()
            values.update({'inference_latency_ms_mean': f'{1e3 * lat[:, 0].mean():.1f}',
                           'inference_latency_ms_median': f"{medians['inference']:.1f}",
                           'inference_latency_ms_max': f'{1e3 * lat[:, 0].max():.1f}',
                           'receipt_to_publish_ms_mean': f'{1e3 * lat[:, 1].mean():.1f}',
                           'receipt_to_publish_ms_median': f"{medians['receipt_to_publish']:.1f}"})
        values.update(self.info)
        status = DiagnosticStatus(level=level, name=f'{self._name}: odometry', message=message, hardware_id='vift',
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        return DiagnosticArray(status=[status])

    def _classify(self, now: float, drops: dict[str, int], resets: dict[str, int],
                  scheduler: FrameScheduler) -> tuple[bytes, str]:
        silent = {kind: topic for kind, topic in self._topics.items()
                  if kind not in self._last_input or now - self._last_input[kind] > self._stale_after}
        if scheduler.imu_silent:
            return DiagnosticStatus.WARN, (f'IMU silent: odometry from the images alone ({scheduler.counts.visual} '
                                           'frames so far)')
        if scheduler.bridging and 'imu' not in silent:
            return DiagnosticStatus.WARN, (f'inertial fallback: camera drop-out bridged on the IMU '
                                           f'({scheduler.counts.bridged} frames bridged so far)')
        if silent:
            return DiagnosticStatus.WARN, 'waiting for data: nothing on ' + ', '.join(silent.values())
        problems = {**drops, **{f'reset ({k})': v for k, v in resets.items()}}
        if problems:
            return DiagnosticStatus.WARN, 'degraded: ' + ', '.join(f'{k} x{v}' for k, v in sorted(problems.items()))
        if scheduler.warming_up:
            return DiagnosticStatus.OK, 'warming up'
        return DiagnosticStatus.OK, 'tracking'
