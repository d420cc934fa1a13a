"""Frame scheduling for the odometry node, without ROS: which frames the model sees, with which IMU rows.

Stamps are int nanoseconds. Images (or, for inertial-only models, steps on the IMU's own clock) become frames in a
bounded queue; :meth:`FrameScheduler.next` hands them out in order, each with the IMU rows of the interval since the
previous frame, resampled by an :class:`ImuBuffer`. The rules:

- IMU stamps are shifted by ``imu_time_offset_ns`` (the IMU's latency against the camera) before anything else.
- Duplicate and out-of-order image stamps are dropped; images closer than ``min_frame_interval_ns`` to the last queued
  one are skipped. A backwards jump larger than ``max_frame_gap_ns`` (a looping bag) restarts the trajectory.
- Frame interval matching (``frame_interval_ns``, the interval the model was trained on): once the usual interval
  between arriving images is known (``MIN_HISTORY`` of them), images coming faster are thinned to every n-th, n the
  ratio rounded (30 Hz: every 3rd for 0.1 s), by skipping those closer than n - 1/2 usual intervals to the last
  queued one; a new ratio returns a 'frame rate' event. The images before it is known are used as they come.
- A queue longer than ``max_queue`` drops its oldest frames and restarts the window.
- An image interval above ``max_frame_gap_ns`` or 1.6 times the usual one (a frame lost upstream), an IMU gap above
  ``imu.max_gap_ns`` or missing IMU inside an interval, and a frame whose IMU does not arrive within
  ``max_imu_wait_s`` (on the injected clock; the frame is dropped) restart the window.
- Inertial-only models step every ``inertial_step_ns`` on the IMU stamps, as a whole number of IMU sample periods
  (the usual period measured on the stamps; 100 ms at 100 Hz: every 10th), counted on the stamps: a lost sample
  still counts, so it shifts no later step. After an IMU gap the count starts again at the next sample.
- Camera drop-out bridging (``bridge``, visual-inertial models): once the usual frame interval is known, when no
  image has come for ``BRIDGE_RATIO`` (1.5) times it while the IMU has advanced that far (plus the most the IMU was
  ahead of an arriving image among the recent ones: late images are not taken for lost), :meth:`FrameScheduler.next`
  hands out bridge steps (``Step.bridged``, no pixels) at the usual rate, stamps ``last frame + k * interval``, with
  the IMU rows of each step, for an inertial engine; the caller chains their motion with :meth:`FrameScheduler.bridge`.
  The drop-out counts one window restart ('camera drop-out'). An image within half an interval of the last bridge
  step is dropped ('bridged over'); the next one restarts the window from the bridged pose, with the rows since the
  last bridge step in ``Step.fallback_imu`` (the inertial engine runs on: ``fallback_imu`` is ``imu`` for every other
  frame, and None when the inertial engine must restart too). Before the first image (the camera has not started:
  the IMU has run ``BRIDGE_RATIO`` trained frame intervals and ``max_imu_wait_s`` has passed on the clock since the
  first sample) the same bridge steps run from the first IMU sample, every trained frame interval ('camera not
  started'); the first image resumes from them.
- A silent IMU (``visual_steps``, an engine that steps on images alone): a frame the IMU has not covered within
  ``max_imu_wait_s`` is handed out as a visual step (``Step.visual``, no rows; counted as one 'IMU silent' restart),
  and so is every later one after ``SILENT_IMU_GRACE_S``, until the IMU covers a frame again: that frame starts a
  new window ('IMU returned'). No camera drop-out is bridged meanwhile. The caller chains the visual steps' motion
  with :meth:`FrameScheduler.bridge`.
- A window restart continues the pose from the last one (``odom`` stays continuous); a trajectory restart
  (:meth:`FrameScheduler.reset` or a backwards time jump) starts again at identity. :meth:`FrameScheduler.re_anchor`
  moves the trajectory (a requested pose). The first pose chained after either (not after the very first window)
  is flagged: :attr:`FrameScheduler.after_restart`.

Drops and restarts are counted in :attr:`FrameScheduler.counts` under stable reason keys and returned as
:class:`Event` for the log. Not thread-safe: the caller serialises all calls.
"""
from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from vift_ros.engines.inertial import MAX_ROWS_PER_INTERVAL, network_rows
from vift_ros.pipeline.imu import NS_PER_S, SAMPLES_PER_INTERVAL, ImuBuffer, ImuBufferConfig, ImuCoverageError, ImuError

SKIPPED_FRAME_RATIO = 1.6  # an interval this much above the usual one means a frame was lost upstream
HISTORY = 20  # recent intervals kept to estimate the usual frame interval and IMU sample period
MIN_HISTORY = 3  # intervals needed before the estimate is used
STEP_HYSTERESIS = 0.75  # IMU periods: how far the step ratio must move before the periods per step change
SILENT_IMU_GRACE_S = 0.05  # while the IMU is silent, how long a frame waits for it (its callback may come second)
BRIDGE_RATIO = 1.5  # no image for this many usual intervals (on the IMU clock): bridge the camera drop-out
TRAINED_FRAME_INTERVAL_NS = NS_PER_S // 10  # VIFT and every packaged model were trained on KITTI's 10 Hz frames


@dataclass(frozen=True)
class SchedulerConfig:
    """Limits of a :class:`FrameScheduler`; ``inertial_step_ns`` None: frames are images."""

    max_queue: int = 5
    max_frame_gap_ns: int = NS_PER_S // 2
    min_frame_interval_ns: int = 0
    max_imu_wait_s: float = 0.5
    imu: ImuBufferConfig = field(default_factory=ImuBufferConfig)
    imu_len: int = SAMPLES_PER_INTERVAL
    imu_own_rate: bool = False  # rows at the IMU's own rate instead of imu_len (an engine that integrates them all)
    inertial_step_ns: int | None = None  # inertial-only models: one step per this interval of IMU stamps
    imu_time_offset_ns: int = 0  # added to every IMU stamp (negative: the IMU stamps are late)
    bridge: bool = False  # bridge camera drop-outs with inertial steps (visual-inertial models)
    frame_interval_ns: int | None = None  # thin faster images to this interval (the model's); None: every image
    visual_steps: bool = False  # a silent IMU: frames go on as visual steps (an engine that steps on images alone)

    def __post_init__(self) -> None:
        if self.max_queue < 1:
            raise ValueError(f'SchedulerConfig.max_queue must be >= 1, got {self.max_queue}')
        if self.bridge and self.inertial_step_ns is not None:
            raise ValueError('SchedulerConfig.bridge is for image frames; an inertial-only scheduler has no drop-outs')
        if self.frame_interval_ns is not None and (self.frame_interval_ns <= 0 or self.inertial_step_ns):
            raise ValueError(f'SchedulerConfig.frame_interval_ns must be positive and for image frames, got '
                             f'{self.frame_interval_ns}')
        if self.inertial_step_ns is not None and self.inertial_step_ns < 1:
            raise ValueError(f'SchedulerConfig.inertial_step_ns must be >= 1 or None, got {self.inertial_step_ns}')


@dataclass(frozen=True, eq=False)
class Frame:
    """An image (``pixels`` None for an inertial-only step) and the scheduler-clock time it was queued."""

    stamp_ns: int
    pixels: np.ndarray | None
    encoding: str
    received: float


@dataclass(frozen=True)
class Event:
    """A drop or restart for the log; ``reason`` is the key it is counted under."""

    reason: str
    message: str


@dataclass(frozen=True, eq=False)
class Step:
    """Process ``frame``: ``imu`` (imu_len, 6) (``imu_own_rate``: one row per IMU sample period) covers the
    ``interval_ns`` since the previous frame; ``imu`` None: the
    frame starts a new window (reset the model first). ``new_trajectory``: the first frame since a trajectory
    (re)start; ``restart``: the rule (frame gap, IMU gap or missing) that restarts the window at this frame, if any.
    ``fallback_imu``: the rows for an inertial engine run alongside (None: restart it); ``bridged``: a bridge step of
    a camera drop-out (``frame.pixels`` None; only the inertial engine runs); ``visual``: a visual step (the IMU is
    silent: the image alone)."""

    frame: Frame
    imu: np.ndarray | None
    interval_ns: int | None
    new_trajectory: bool
    restart: Event | None = None
    fallback_imu: np.ndarray | None = None
    bridged: bool = False
    visual: bool = False


@dataclass(frozen=True)
class Wait:
    """Nothing to process: ask again after new input, or after ``timeout_s`` (None: only after new input)."""

    timeout_s: float | None


@dataclass
class Counts:
    """Totals since construction: images skipped on request, frames dropped and restarts, by reason."""

    skipped: int = 0
    bridged: int = 0  # poses chained from an inertial engine (FrameScheduler.bridge)
    visual: int = 0  # poses chained from the images alone while the IMU was silent (FrameScheduler.bridge)
    drops: dict[str, int] = field(default_factory=dict)
    resets: dict[str, int] = field(default_factory=dict)

    def drop(self, reason: str, frames: int = 1) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + frames

    def restart(self, reason: str) -> None:
        self.resets[reason] = self.resets.get(reason, 0) + 1

    def copy(self) -> Counts:
        return Counts(self.skipped, self.bridged, self.visual, dict(self.drops), dict(self.resets))


class FrameScheduler:
    """Frame queue, IMU buffer, and the window and trajectory rules of the module docstring.

    ``clock`` (seconds, monotonic) stamps queued frames and measures ``max_imu_wait_s``.
    """

    def __init__(self, config: SchedulerConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.imu = ImuBuffer(config.imu)
        self.counts = Counts()
        self._clock = clock
        self._pending: deque[Frame] = deque()
        self._last_image_ns: int | None = None
        self._imu_jumped = False  # the IMU jumped back since the last image: its buffer is the new timeline's
        self._window_reset: str | None = None  # reason, applied before the next frame
        self._trajectory_reset: str | None = None
        self._sample_index = 0  # IMU sample periods counted since the step count started (inertial only)
        self._sample_periods: deque[float] = deque(maxlen=HISTORY)
        self._step_periods: int | None = None  # IMU sample periods per inertial step, once chosen
        self._prev_ns: int | None = None  # last frame handed out in the current window
        self._intervals: deque[int] = deque(maxlen=HISTORY)
        self._bridge_ns: int | None = None  # stamp of the last bridge step while the camera is out
        self._imu_silent = False  # visual steps are handed out (visual_steps: the IMU stopped covering the frames)
        self._camera_started = False  # an image was queued (bridge: IMU-only steps until then)
        self._imu_start_ns: int | None = None  # the first IMU sample's stamp (the steps before the camera start there)
        self._imu_start_wall: float | None = None  # when it was taken (scheduler clock)
        self._wake_after: float | None = None  # s: ask again then, though no input comes (the camera's start wait)
        self._leads: deque[int] = deque(maxlen=HISTORY)  # how far the IMU was ahead of each arriving image
        self._last_arrival_ns: int | None = None  # frame interval matching: the last image that was not dropped
        self._arrivals: deque[int] = deque(maxlen=HISTORY)  # intervals between arriving images
        self._every = 1  # frame interval matching: every n-th image is used
        self._rate_change_ns: int | None = None  # the ratio changed at this image: frames from it on forget intervals
        self._new_trajectory = True
        self._origin = np.eye(4)  # camera pose at which the current window started
        self._last_pose = np.eye(4)
        self.frames_in_trajectory = 0
        self.warming_up = True
        self._started = False  # a frame was handed out
        self._restarted = False  # the current window follows an earlier one; no pose chained in it yet
        self.after_restart = False  # the last chained pose is the first after a window or trajectory restart

    @property
    def inertial(self) -> bool:
        return self.config.inertial_step_ns is not None

    @property
    def bridging(self) -> bool:
        """A camera drop-out is being bridged (bridge steps were handed out since the last image)."""
        return self._bridge_ns is not None

    @property
    def imu_silent(self) -> bool:
        """Frames go on as visual steps: the IMU stopped covering them (``visual_steps``)."""
        return self._imu_silent

    @property
    def pending(self) -> int:
        """Frames queued."""
        return len(self._pending)

    @property
    def imu_lead_ns(self) -> int:
        """The most the IMU was ahead of an arriving image among the recent ones (0 before any): a camera drop-out
        is declared this much later."""
        return max(self._leads, default=0)

    # ------------------------------------------------------------------------------------------------ inputs
    def add_imu(self, stamp_ns: int, acc: np.ndarray, gyro: np.ndarray) -> list[Event]:
        """Buffer one IMU sample (vehicle frame, sensor stamp); for inertial-only models queue the steps it
        completes."""
        stamp_ns += self.config.imu_time_offset_ns
        events = []
        last = self.imu.last_stamp
        if last is not None and last - stamp_ns > self.config.max_frame_gap_ns:
            self.imu.clear()
            self._imu_jumped = True
            detail = f'IMU time jumped back {(last - stamp_ns) / NS_PER_S:.3f} s'
            if self.inertial:  # the IMU is the frame clock
                events.append(self._restart_inputs('IMU time jumped back', detail))
            else:
                events.append(Event('IMU time jumped back', f'{detail}: IMU buffer cleared'))
            last = None
        if not self.imu.add(stamp_ns, acc, gyro):
            return events
        if self._imu_start_ns is None:
            self._imu_start_ns, self._imu_start_wall = stamp_ns, self._clock()
        if self.inertial:
            for step_ns in self._inertial_steps(stamp_ns, last):
                events += self._enqueue(Frame(step_ns, None, '', self._clock()))
        return events

    def add_image(self, stamp_ns: int, pixels: np.ndarray, encoding: str) -> list[Event]:
        """Queue an image, or drop (duplicate, out-of-order) or skip it (``min_frame_interval_ns``,
        ``frame_interval_ns``)."""
        if self.inertial:
            raise ValueError('an inertial-only scheduler steps on the IMU and takes no images')
        events = []
        last = self._last_image_ns
        if last is not None and stamp_ns <= last:
            if last - stamp_ns <= self.config.max_frame_gap_ns:
                reason = 'duplicate stamp' if stamp_ns == last else 'out-of-order stamp'
                self.counts.drop(reason)
                return [Event(reason, f'image {stamp_ns} ns dropped: {reason} (last image {last} ns)')]
            events.append(self._restart_inputs('image time jumped back',
                                               f'image time jumped back {(last - stamp_ns) / NS_PER_S:.3f} s'))
            if not self._imu_jumped:  # IMU after the new stamp is the old timeline's (the new one is not in yet)
                self.imu.discard_after(stamp_ns)
        limit, notes = self._skip_limit(stamp_ns)
        events += notes
        last = self._last_image_ns  # None after a jump back
        if last is not None and stamp_ns - last < limit:
            self.counts.skipped += 1  # rate limiting (min_frame_interval or frame interval matching), not a problem
            return events
        self._last_image_ns, self._imu_jumped, self._camera_started = stamp_ns, False, True
        if self.imu.last_stamp is not None:
            self._leads.append(max(0, self.imu.last_stamp - stamp_ns))
        return events + self._enqueue(Frame(stamp_ns, pixels, encoding, self._clock()))

    def reset(self, reason: str = 'reset service') -> None:
        """Restart the trajectory at identity before the next frame; queued frames are kept."""
        self._trajectory_reset = reason

    def restart_window(self, reason: str) -> None:
        """Restart the window now (e.g. the model failed on the last frame); the pose carries on."""
        self._restart_window(reason)

    # ------------------------------------------------------------------------------------------------ output
    def next(self) -> Step | Wait | Event:
        """The next decision: a frame to process, a wait, or a dropped frame (IMU timeout; ask again at once)."""
        self._apply_resets()
        self._wake_after = None
        bridge = self._bridge_step()
        if bridge is not None:
            return bridge
        if not self._pending:
            return Wait(self._wake_after)
        frame = self._pending[0]
        if self._bridge_ns is not None:
            return self._resume(frame)
        if self._prev_ns is None:
            return self._hand_out(None)
        interval = frame.stamp_ns - self._prev_ns
        if self._rate_change_ns is not None and frame.stamp_ns >= self._rate_change_ns:
            self._intervals.clear()  # thinned from here on: the usual interval is measured again
            self._rate_change_ns = None
        if not self.inertial:  # inertial steps are regular by construction; an IMU gap is reported below
            gap = self._frame_gap(frame.stamp_ns, interval)
            if gap is not None:
                self._restart_window(gap.reason)
                return self._hand_out(None, restart=gap)
        last_imu = self.imu.last_stamp
        if last_imu is not None and last_imu >= frame.stamp_ns:
            if self._imu_silent:  # the IMU is back: the engine starts a new window on it
                self._imu_silent = False
                self._restart_window('IMU returned')
                return self._hand_out(None, restart=Event('IMU returned', f'frame {frame.stamp_ns} ns: the IMU '
                                                                          'covers the frames again; the window '
                                                                          'restarts on it'))
            try:
                rows = self._interval_rows(self._prev_ns, frame.stamp_ns)
            except ImuError as err:
                reason = 'IMU missing' if isinstance(err, ImuCoverageError) else 'IMU gap'
                self._restart_window(reason)
                return self._hand_out(None, restart=Event(reason, f'frame {frame.stamp_ns} ns: {err}; '
                                                                  'the window restarts'))
            self.imu.prune(frame.stamp_ns)
            self._intervals.append(interval)
            return self._hand_out(rows, interval, fallback_imu=rows)
        waited = self._clock() - frame.received
        if self.config.visual_steps:
            limit = min(SILENT_IMU_GRACE_S, self.config.max_imu_wait_s) if self._imu_silent else \
                self.config.max_imu_wait_s
            return self._visual_step(interval, last_imu) if waited >= limit else Wait(limit - waited)
        if waited < self.config.max_imu_wait_s:
            return Wait(self.config.max_imu_wait_s - waited)
        self._pending.popleft()
        self.counts.drop('IMU timeout')
        self._restart_window('IMU timeout')
        latest = f'latest IMU {last_imu} ns' if last_imu is not None else 'no IMU received'
        return Event('IMU timeout', f'frame {frame.stamp_ns} ns dropped: IMU did not cover it within max_imu_wait='
                                    f'{self.config.max_imu_wait_s} s ({latest}); the window restarts')

    @property
    def origin(self) -> np.ndarray:
        """Camera pose (4, 4) at which the current window started, in the trajectory's first camera frame."""
        return self._origin

    def chain(self, window_pose: np.ndarray, warming_up: bool) -> np.ndarray:
        """Camera pose of a processed frame from its pose in the current window (which starts at identity)."""
        self._last_pose = self._origin @ np.asarray(window_pose, dtype=np.float64)
        self.frames_in_trajectory += 1
        self.warming_up = bool(warming_up)
        self.after_restart, self._restarted = self._restarted, False
        return self._last_pose

    @property
    def last_pose(self) -> np.ndarray:
        """Camera pose (4, 4) of the last chained or bridged frame, in the trajectory's first camera frame."""
        return self._last_pose

    def re_anchor(self, transform: np.ndarray) -> None:
        """Move the whole trajectory by ``transform`` (4, 4), left-multiplied: the last pose and the window origin
        (so the poses to come) with it; the motion between frames is unchanged."""
        transform = np.asarray(transform, dtype=np.float64)
        self._origin, self._last_pose = transform @ self._origin, transform @ self._last_pose

    def bridge(self, rel_pose: np.ndarray, visual: bool = False) -> np.ndarray:
        """Camera pose of a bridged frame: the inertial engine's relative pose (4, 4) (``visual``: the images' alone,
        a visual step) chained onto the last pose; the next window starts there."""
        self._last_pose = self._origin = self._last_pose @ np.asarray(rel_pose, dtype=np.float64)
        self.frames_in_trajectory += 1
        if visual:
            self.counts.visual += 1
        else:
            self.counts.bridged += 1
        self.after_restart = False
        return self._last_pose

    # ------------------------------------------------------------------------------------------------ rules
    def _interval_rows(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        """The IMU rows of an interval: at the IMU's own rate (``imu_own_rate``), else ``imu_len`` of them, box
        filtered from the own-rate rows where the IMU is faster (:func:`network_rows`: no aliasing)."""
        own = self.imu.interval_samples(t0_ns, t1_ns, None, MAX_ROWS_PER_INTERVAL)
        if self.config.imu_own_rate or len(own) == self.config.imu_len:
            return own
        if len(own) > self.config.imu_len:
            return network_rows(own, self.config.imu_len)
        return self.imu.interval_samples(t0_ns, t1_ns, self.config.imu_len)

    def _nominal_ns(self) -> int | None:
        return round(float(np.median(self._intervals))) if len(self._intervals) >= MIN_HISTORY else None

    def _bridge_step(self) -> Step | Event | None:
        """The next bridge step once the camera is out (module docstring), an IMU-gap restart, or None."""
        if self.config.bridge and not self._camera_started:
            return self._step_before_camera()
        anchor = self._prev_ns if self._bridge_ns is None else self._bridge_ns
        nominal = self._nominal_ns()
        last_imu = self.imu.last_stamp
        if (not self.config.bridge or self._imu_silent or anchor is None or nominal is None or last_imu is None
                or len(self._leads) < MIN_HISTORY):
            return None
        stamp_ns = anchor + nominal
        due = stamp_ns + round((BRIDGE_RATIO - 1) * nominal) + self.imu_lead_ns
        if last_imu < due or (self._pending and self._pending[0].stamp_ns <= due):
            return None
        try:
            rows = self._interval_rows(anchor, stamp_ns)
        except ImuError as err:
            self._restart_window('IMU gap')
            return Event('IMU gap', f'camera drop-out at {stamp_ns} ns: {err}; bridging stops, the window restarts')
        restart = None
        if self._bridge_ns is None:
            self._restart_window('camera drop-out')
            restart = Event('camera drop-out', f'no image {(last_imu - anchor) / NS_PER_S:.3f} s after the last '
                                               f'frame: bridging on the IMU every {nominal / NS_PER_S:.3f} s')
        return self._bridge_step_at(stamp_ns, nominal, rows, restart)

    def _bridge_step_at(self, stamp_ns: int, interval: int, rows: np.ndarray, restart: Event | None = None) -> Step:
        """The bridge step at ``stamp_ns`` with ``rows`` since the last one; the IMU before it is let go."""
        self._bridge_ns = stamp_ns
        self.imu.prune(stamp_ns)
        return Step(Frame(stamp_ns, None, '', self._clock()), None, interval, False, restart, rows, bridged=True)

    def _visual_step(self, interval: int, last_imu: int | None) -> Step:
        """The next frame as a visual step (the IMU is silent; ``visual_steps``); the first one counts a restart."""
        restart = None
        if not self._imu_silent:
            self._imu_silent = True
            self.counts.restart('IMU silent')
            latest = f'latest IMU {last_imu} ns' if last_imu is not None else 'no IMU received'
            restart = Event('IMU silent', f'frame {self._pending[0].stamp_ns} ns: the IMU did not cover it within '
                                          f'max_imu_wait={self.config.max_imu_wait_s} s ({latest}): odometry from '
                                          'the images alone until it returns')
        self._intervals.append(interval)
        frame = self._pending.popleft()
        self._prev_ns = frame.stamp_ns
        return Step(frame, None, interval, self._take_new_trajectory(), restart, visual=True)

    def _step_before_camera(self) -> Step | Event | None:
        """A bridge step while no image has come yet (module docstring): the first at the first IMU sample, once the
        IMU has run ``BRIDGE_RATIO`` frame intervals and ``max_imu_wait_s`` has passed on the clock without an image
        (a burst of IMU taken before the first image is no camera that has not started), then one every trained
        frame interval."""
        interval = self.config.frame_interval_ns or TRAINED_FRAME_INTERVAL_NS
        last_imu, start = self.imu.last_stamp, self._imu_start_ns
        if last_imu is None or start is None or self._pending:
            return None
        if self._bridge_ns is None:
            if last_imu < start + round(BRIDGE_RATIO * interval):
                return None
            waited = self._clock() - self._imu_start_wall
            if waited < self.config.max_imu_wait_s:
                self._wake_after = self.config.max_imu_wait_s - waited
                return None
            self.counts.restart('camera not started')
            self._bridge_ns = start
            event = Event('camera not started', f'no image {(last_imu - start) / NS_PER_S:.3f} s after the first IMU '
                                                f'sample: odometry on the IMU every {interval / NS_PER_S:.3f} s '
                                                'until the camera starts')
            return Step(Frame(start, None, '', self._clock()), None, None, self._take_new_trajectory(), event, None,
                        bridged=True)
        stamp_ns = self._bridge_ns + interval
        if last_imu < stamp_ns + round((BRIDGE_RATIO - 1) * interval):
            return None
        try:
            rows = self._interval_rows(self._bridge_ns, stamp_ns)
        except ImuError as err:  # a gap: the steps start again at the next sample
            self._bridge_ns, self._imu_start_ns, self._imu_start_wall = None, last_imu, self._clock()
            self.counts.restart('IMU gap')
            return Event('IMU gap', f'before the camera started, at {stamp_ns} ns: {err}; the IMU-only steps start '
                                    'again')
        return self._bridge_step_at(stamp_ns, interval, rows)

    def _take_new_trajectory(self) -> bool:
        """Whether the step being handed out is the trajectory's first (then no later one is)."""
        new, self._new_trajectory = self._new_trajectory, False
        return new

    def _resume(self, frame: Frame) -> Step | Wait | Event:
        """The first image after bridge steps: dropped within half an interval of the last one, else a new window
        (the inertial engine carries on over the rows since the last bridge step)."""
        half = (self._nominal_ns() or 0) // 2
        if frame.stamp_ns <= self._bridge_ns + half:
            self._pending.popleft()
            self.counts.drop('bridged over')
            return Event('bridged over', f'image {frame.stamp_ns} ns dropped: within half a frame interval of the '
                                         f'bridge step at {self._bridge_ns} ns')
        last_imu = self.imu.last_stamp
        if last_imu is None or last_imu < frame.stamp_ns:
            waited = self._clock() - frame.received
            if waited < self.config.max_imu_wait_s:
                return Wait(self.config.max_imu_wait_s - waited)
            rows = None
        else:
            try:
                rows = self._interval_rows(self._bridge_ns, frame.stamp_ns)
            except ImuError:
                rows = None
        interval, self._bridge_ns = frame.stamp_ns - self._bridge_ns, None
        return self._hand_out(None, interval, fallback_imu=rows)

    def _inertial_steps(self, stamp_ns: int, previous_ns: int | None) -> list[int]:
        """Stamps of the steps up to the new sample: every n-th IMU sample period, n the whole number of periods
        in ``inertial_step_ns`` rounded up from a quarter period (9.3 -> 10, 10.2 -> 10), changed only when the
        ratio moves STEP_HYSTERESIS beyond it. KITTI's .mat rows (96 Hz, 9.4 to 9.9 periods in 0.1 s with the
        jitter of its frame intervals) keep 10 periods per step, as the models were trained."""
        dt = None if previous_ns is None else stamp_ns - previous_ns
        if dt is None or dt > self.config.imu.max_gap_ns:  # first sample, or after a gap: count from here
            self._sample_index = 0
            return [stamp_ns]
        period = float(np.median(self._sample_periods)) if len(self._sample_periods) >= MIN_HISTORY else dt
        periods = max(1, round(dt / period))  # > 1: samples were lost, they still count
        self._sample_periods.append(dt / periods)
        ratio = self.config.inertial_step_ns / period
        if self._step_periods is None or abs(ratio - self._step_periods) > STEP_HYSTERESIS:
            self._step_periods = max(1, math.ceil(ratio - 0.25))
        every = self._step_periods
        start, self._sample_index = self._sample_index, self._sample_index + periods
        return [previous_ns + (i - start) * dt // periods for i in range(start + 1, self._sample_index + 1)
                if i % every == 0]

    def _skip_limit(self, stamp_ns: int) -> tuple[float, list[Event]]:
        """How close (ns) to the last queued image the image at ``stamp_ns`` is skipped: ``min_frame_interval_ns``,
        or with frame interval matching n - 1/2 usual intervals (0 while n is 1); and the event of a new ratio."""
        target, arrival = self.config.frame_interval_ns, self._last_arrival_ns
        if target is None:
            return self.config.min_frame_interval_ns, []
        self._last_arrival_ns = stamp_ns
        if arrival is not None and stamp_ns > arrival:  # not across a backwards jump
            self._arrivals.append(stamp_ns - arrival)
        if len(self._arrivals) < MIN_HISTORY:
            return 0, []
        usual = float(np.median(self._arrivals))
        every, events = max(1, math.floor(target / usual + 0.5)), []
        if every != self._every:
            self._every, self._rate_change_ns = every, stamp_ns  # the frames' interval changes: not a lost frame
            use = 'every image' if every == 1 else f'one image in {every}'
            events.append(Event('frame rate', f'images every {usual / NS_PER_S:.3f} s ({NS_PER_S / usual:.1f} Hz): '
                                              f'using {use}, for the {target / NS_PER_S:.3f} s frame interval the '
                                              'model was trained on (min_frame_interval 0)'))
        return (every - 0.5) * usual if every > 1 else 0, events

    def _frame_gap(self, stamp_ns: int, interval: int) -> Event | None:
        nominal = float(np.median(self._intervals)) if len(self._intervals) >= MIN_HISTORY else None
        too_long = interval > self.config.max_frame_gap_ns
        if not too_long and (nominal is None or interval <= SKIPPED_FRAME_RATIO * nominal):
            return None
        reason = 'frame gap' if too_long else 'frame skipped'
        return Event(reason, f'frame {stamp_ns} ns: {interval / NS_PER_S:.3f} s after the previous one ({reason}; '
                             f'usual interval {(nominal or 0) / NS_PER_S:.3f} s); the window restarts')

    def _enqueue(self, frame: Frame) -> list[Event]:
        self._pending.append(frame)
        if len(self._pending) <= self.config.max_queue:
            return []
        dropped = len(self._pending) - 1
        self._pending = deque([frame])
        self.counts.drop('queue overflow', dropped)
        self._window_reset = 'queue overflow'
        return [Event('queue overflow', f'inference is behind: dropped the {dropped} oldest queued frames '
                                        f'(max_queue={self.config.max_queue}); the window restarts')]

    def _restart_inputs(self, reason: str, detail: str) -> Event:
        """A backwards time jump: forget queued frames and restart the trajectory."""
        self._pending.clear()
        self._last_image_ns = self._rate_change_ns = None
        self._trajectory_reset = reason
        return Event(reason, f'{detail}: trajectory restarts')

    def _apply_resets(self) -> None:
        if self._trajectory_reset is not None:
            reason, self._trajectory_reset, self._window_reset = self._trajectory_reset, None, None
            self._restart_window(reason)
            self._origin = self._last_pose = np.eye(4)
            self.frames_in_trajectory = 0
            self._intervals.clear()
            self._new_trajectory = True
        elif self._window_reset is not None:
            reason, self._window_reset = self._window_reset, None
            self._restart_window(reason)

    def _restart_window(self, reason: str) -> None:
        self._prev_ns = self._bridge_ns = None
        self._origin = self._last_pose
        self.warming_up = True
        self.counts.restart(reason)

    def _hand_out(self, imu: np.ndarray | None, interval_ns: int | None = None, restart: Event | None = None,
                  fallback_imu: np.ndarray | None = None) -> Step:
        frame = self._pending.popleft()
        if imu is None:
            self._restarted, self._started = self._started, True
        self._prev_ns = frame.stamp_ns
        return Step(frame, imu, interval_ns, self._take_new_trajectory(), restart, fallback_imu)
