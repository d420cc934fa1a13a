"""FrameScheduler: the node's frame and IMU gating, restarts and pose chaining, fed stamps and samples directly.

No DDS and no sleeping: the scheduler's clock is a hand-driven fake.
"""
from __future__ import annotations

import numpy as np
import pytest

from vift_ros.pipeline.imu import ImuBufferConfig
from vift_ros.pipeline.scheduler import Event, FrameScheduler, SchedulerConfig, Step, Wait

MS = 1_000_000
T0 = 1_317_384_000 * 1_000_000_000  # absolute ns stamps, as from a real sensor
PIXELS = np.zeros((4, 4), dtype=np.uint8)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def signal(stamp_ns) -> np.ndarray:
    """A linear IMU signal (linear interpolation reproduces it exactly), rows [ax, ay, az, wx, wy, wz]."""
    t = (np.asarray(stamp_ns, dtype=np.int64) - T0) / 1e9
    return np.stack([t, 2 * t, 3 * t + 1, -t, 0.5 * t, 9.81 + 0 * t], axis=-1)


def feed_imu(s: FrameScheduler, stamps) -> list[Event]:
    events = []
    for stamp in stamps:
        row = signal(stamp)
        events += s.add_imu(int(stamp), row[:3], row[3:])
    return events


def imu_grid(start_ms: float, stop_ms: float, step_ms: float = 10) -> np.ndarray:
    return T0 + (np.arange(start_ms, stop_ms + step_ms / 2, step_ms) * MS).astype(np.int64)


def make(clock: FakeClock | None = None, **overrides) -> FrameScheduler:
    overrides.setdefault('max_queue', 100)  # the tests queue all their input before taking frames
    return FrameScheduler(SchedulerConfig(**overrides), clock or FakeClock())


def frame_at(s: FrameScheduler, ms: float) -> list[Event]:
    return s.add_image(T0 + int(ms * MS), PIXELS, 'mono8')


def steps(s: FrameScheduler) -> list[Step]:
    """Every frame the scheduler hands out now."""
    out = []
    while isinstance(decision := s.next(), Step):
        out.append(decision)
    return out


def run(s: FrameScheduler, frame_ms: list[float], imu_stop_ms: float | None = None) -> list[Step]:
    """Images at ``frame_ms`` with a 100 Hz IMU covering them; returns the steps handed out."""
    feed_imu(s, imu_grid(frame_ms[0], imu_stop_ms if imu_stop_ms is not None else frame_ms[-1]))
    for ms in frame_ms:
        frame_at(s, ms)
    return steps(s)


def stamps_ms(out: list[Step]) -> list[float]:
    return [(st.frame.stamp_ns - T0) / MS for st in out]


# ------------------------------------------------------------------------------------------------ images
def test_first_frame_starts_a_window_and_later_frames_get_resampled_imu() -> None:
    s = make()
    out = run(s, [0, 100, 200])
    assert stamps_ms(out) == [0, 100, 200]
    assert out[0].imu is None and out[0].interval_ns is None and out[0].new_trajectory and out[0].restart is None
    for prev, step in zip(out, out[1:]):
        t = prev.frame.stamp_ns + np.linspace(0, step.frame.stamp_ns - prev.frame.stamp_ns, 11).astype(np.int64)
        np.testing.assert_allclose(step.imu, signal(t), atol=1e-12)
        assert step.interval_ns == 100 * MS and not step.new_trajectory
    assert s.counts.drops == {} and s.counts.resets == {} and s.pending == 0
    assert s.next() == Wait(None)


def test_imu_time_offset_shifts_every_imu_stamp_before_use() -> None:
    late = 37 * MS  # the IMU stamps its samples 37 ms late
    s = make(imu_time_offset_ns=-late)
    for stamp in imu_grid(0, 200):
        row = signal(stamp)  # the motion at the true time, stamped late
        s.add_imu(int(stamp) + late, row[:3], row[3:])
    frame_at(s, 0), frame_at(s, 100), frame_at(s, 200)
    out = steps(s)
    assert stamps_ms(out) == [0, 100, 200] and s.counts.resets == {}
    for prev, step in zip(out, out[1:]):  # exactly the rows of the unshifted signal
        t = prev.frame.stamp_ns + np.linspace(0, 100 * MS, 11).astype(np.int64)
        np.testing.assert_allclose(step.imu, signal(t), atol=1e-12)
    unshifted = make()  # without the offset the same samples cover a later stretch: not the motion of the frames
    for stamp in imu_grid(0, 200):
        row = signal(stamp)
        unshifted.add_imu(int(stamp) + late, row[:3], row[3:])
    frame_at(unshifted, 0), frame_at(unshifted, 100), frame_at(unshifted, 200)
    assert [st.imu is None for st in steps(unshifted)] == [True, True, False]  # frame 100 starts before the IMU
    assert unshifted.counts.resets == {'IMU missing': 1}


def test_frame_waits_for_its_imu_until_max_imu_wait_then_is_dropped() -> None:
    clock = FakeClock()
    s = make(clock, max_imu_wait_s=0.5)
    feed_imu(s, imu_grid(0, 120))
    frame_at(s, 0)
    frame_at(s, 100)
    frame_at(s, 200)  # its IMU comes in time
    frame_at(s, 300)  # its IMU never comes
    assert stamps_ms(steps(s)) == [0, 100]
    clock.t += 0.2
    assert s.next() == Wait(pytest.approx(0.3))
    feed_imu(s, imu_grid(130, 200))
    [step] = steps(s)
    assert stamps_ms([step]) == [200] and step.imu is not None
    assert s.next() == Wait(pytest.approx(0.3))  # frame 300 was queued at the same clock time
    clock.t += 0.3
    dropped = s.next()
    assert isinstance(dropped, Event) and dropped.reason == 'IMU timeout'
    assert 'max_imu_wait=0.5 s' in dropped.message and f'latest IMU {T0 + 200 * MS} ns' in dropped.message
    assert s.counts.drops == {'IMU timeout': 1} and s.counts.resets == {'IMU timeout': 1} and s.pending == 0
    frame_at(s, 400)  # after the drop the window restarts: the next frame needs no IMU
    [step] = steps(s)
    assert step.imu is None and not step.new_trajectory


def test_duplicate_and_out_of_order_images_are_dropped_and_counted() -> None:
    s = make()
    assert frame_at(s, 100) == []
    [dup] = frame_at(s, 100)
    [late] = frame_at(s, 50)
    assert (dup.reason, late.reason) == ('duplicate stamp', 'out-of-order stamp')
    assert s.counts.drops == {'duplicate stamp': 1, 'out-of-order stamp': 1} and s.pending == 1
    assert s.counts.resets == {}


def test_min_frame_interval_skips_images_without_an_event() -> None:
    s = make(min_frame_interval_ns=90 * MS)
    feed_imu(s, imu_grid(0, 200))
    assert [frame_at(s, ms) for ms in (0, 50, 100, 150, 200)] == [[]] * 5
    assert stamps_ms(steps(s)) == [0, 100, 200]
    assert s.counts.skipped == 2 and s.counts.drops == {}


def thinned(**overrides) -> FrameScheduler:
    return make(frame_interval_ns=100 * MS, **overrides)


def test_a_faster_camera_is_thinned_to_the_trained_frame_interval() -> None:
    """30 Hz images: once three intervals are known, one image in 3 (0.1 s apart), told once; no restart."""
    s = thinned()
    feed_imu(s, imu_grid(0, 1000))
    events = [e for k in range(31) for e in frame_at(s, k * 100 / 3)]
    assert [e.reason for e in events] == ['frame rate']
    assert 'images every 0.033 s (30.0 Hz): using one image in 3' in events[0].message
    out = steps(s)
    gaps = np.diff(stamps_ms(out))
    np.testing.assert_allclose(gaps[:2], 100 / 3, atol=0.01)  # before the rate is known, every image
    np.testing.assert_allclose(gaps[2:], 100, atol=0.01)
    assert s.counts.skipped == 31 - len(out) and s.counts.resets == {} and s.counts.drops == {}


def test_thinning_keeps_ten_hz_as_it_is_and_survives_lost_images_and_a_looping_bag() -> None:
    ten = [0, 103.6, 207.2, 310.8, 414.4, 518, 621.6]
    s, plain = thinned(), make()
    assert stamps_ms(run(s, ten)) == stamps_ms(run(plain, ten)) and s.counts.skipped == 0
    s = thinned()  # 20 Hz, one image lost that would have been skipped, one that would have been used
    feed_imu(s, imu_grid(0, 1000))
    for ms in [k * 50 for k in range(21) if k not in (9, 14)]:
        frame_at(s, ms)
    assert np.diff(stamps_ms(steps(s)))[2:].tolist() == [100] * 5 + [150, 100, 100] and s.counts.resets == {}
    s = thinned()  # 30 Hz, played twice: the ratio carries over the jump back, no lost-frame restart after it
    loops = []
    for _ in range(2):
        feed_imu(s, imu_grid(0, 1000))
        for k in range(31):
            frame_at(s, k * 100 / 3)
        loops.append(steps(s))
    assert loops[1][0].new_trajectory
    np.testing.assert_allclose(np.diff(stamps_ms(loops[1])), 100, atol=0.01)
    assert s.counts.resets == {'image time jumped back': 1}
    assert make(frame_interval_ns=None).config.frame_interval_ns is None


def test_backwards_image_jump_restarts_the_trajectory_at_identity() -> None:
    s = make(max_frame_gap_ns=300 * MS)
    assert len(run(s, [0, 100, 200, 300])) == 4
    pose = np.eye(4)
    pose[0, 3] = 3.0
    s.chain(pose, warming_up=False)
    feed_imu(s, imu_grid(310, 400))
    frame_at(s, 400)
    [jump] = frame_at(s, 0)  # a looping bag: the same stamps again, the image before the IMU
    assert jump.reason == 'image time jumped back' and 'trajectory restarts' in jump.message
    assert s.pending == 1  # the frame of the old timeline was forgotten
    assert len(s.imu) == 0  # IMU stamped after the new image belongs to the old timeline
    feed_imu(s, imu_grid(0, 100))
    frame_at(s, 100)
    again = steps(s)
    assert stamps_ms(again) == [0, 100] and again[0].imu is None and again[0].new_trajectory
    assert s.counts.resets == {'image time jumped back': 1} and s.frames_in_trajectory == 0
    np.testing.assert_allclose(s.chain(pose, warming_up=True), pose)  # from identity, not from the old pose


def test_backwards_jump_keeps_the_new_timelines_imu_that_came_first() -> None:
    """A looping bag whose IMU of the new timeline is in before its first image (callbacks take a burst of IMU at
    once): that IMU is kept, so the new trajectory loses no frame."""
    s = make(max_frame_gap_ns=300 * MS)
    assert len(run(s, [0, 100, 200, 300, 400])) == 5
    [event] = feed_imu(s, imu_grid(0, 100))  # the new timeline's IMU, then its images
    assert event.reason == 'IMU time jumped back'
    [jump] = frame_at(s, 0)
    assert jump.reason == 'image time jumped back' and len(s.imu) == 11
    frame_at(s, 100)
    again = steps(s)
    assert stamps_ms(again) == [0, 100] and again[1].imu is not None and again[1].imu.shape[0] == 11


def test_small_backwards_step_is_an_out_of_order_drop_not_a_jump() -> None:
    s = make(max_frame_gap_ns=300 * MS)
    frame_at(s, 500)
    [event] = frame_at(s, 250)
    assert event.reason == 'out-of-order stamp' and s.counts.resets == {}


def test_backwards_imu_jump_clears_the_imu_buffer_of_a_visual_model() -> None:
    s = make(max_frame_gap_ns=300 * MS)
    feed_imu(s, imu_grid(0, 500))
    [event] = feed_imu(s, [T0 + 100 * MS])
    assert event.reason == 'IMU time jumped back' and 'IMU buffer cleared' in event.message
    assert len(s.imu) == 1 and s.counts.resets == {}
    assert feed_imu(s, [T0 + 50 * MS]) == []  # small steps back are the buffer's out-of-order rejections
    assert s.imu.counters.rejected_out_of_order == 1


def test_queue_overflow_drops_the_oldest_frames_and_restarts_the_window() -> None:
    s = make(max_queue=2)
    feed_imu(s, imu_grid(0, 700))
    frame_at(s, 0)
    frame_at(s, 100)
    assert stamps_ms(steps(s)) == [0, 100]
    events = [e for ms in (200, 300, 400, 500, 600) for e in frame_at(s, ms)]  # [2] [2 3] [4] [4 5] [6]
    assert [e.reason for e in events] == ['queue overflow'] * 2 and 'dropped the 2 oldest' in events[0].message
    assert s.counts.drops == {'queue overflow': 4} and s.pending == 1
    [step] = steps(s)
    assert stamps_ms([step]) == [600] and step.imu is None  # a new window
    assert s.counts.resets == {'queue overflow': 1}  # one restart, applied before the next frame


def test_interval_above_max_frame_gap_restarts_the_window() -> None:
    s = make(max_frame_gap_ns=500 * MS)
    out = run(s, [0, 100, 700, 800])
    assert [st.imu is None for st in out] == [True, False, True, False]
    assert out[2].restart.reason == 'frame gap' and '0.600 s after the previous one' in out[2].restart.message
    assert s.counts.resets == {'frame gap': 1}


def test_frame_lost_upstream_is_detected_from_the_usual_interval() -> None:
    s = make()
    # 500 lost: 0.2 s < max_frame_gap, but twice the usual 0.1 s
    out = live(s, [0, 100, 200, 300, 400, 600, 700], imu_stop_ms=700)
    assert [st.imu is None for st in out] == [True, False, False, False, False, True, False]
    assert out[5].restart.reason == 'frame skipped' and 'usual interval 0.100 s' in out[5].restart.message
    assert s.counts.resets == {'frame skipped': 1} and s.counts.drops == {}


def test_usual_interval_needs_three_intervals_first() -> None:
    s = make()
    out = run(s, [0, 100, 300])  # one interval known: 0.2 s is not yet "twice the usual"
    assert [st.imu is None for st in out] == [True, False, False] and s.counts.resets == {}


def test_imu_gap_inside_an_interval_restarts_the_window() -> None:
    s = make(imu=ImuBufferConfig(max_gap_ns=50 * MS))
    feed_imu(s, np.concatenate([imu_grid(0, 120), imu_grid(190, 300)]))  # 70 ms without IMU
    for ms in (0, 100, 200, 300):
        frame_at(s, ms)
    out = steps(s)
    assert [st.imu is None for st in out] == [True, False, True, False]
    assert out[2].restart.reason == 'IMU gap' and 'exceeds max_gap 50.0 ms' in out[2].restart.message
    assert s.counts.resets == {'IMU gap': 1}


def test_imu_missing_at_the_interval_start_restarts_the_window() -> None:
    s = make()
    frame_at(s, 0)
    assert stamps_ms(steps(s)) == [0]
    feed_imu(s, imu_grid(50, 100))  # the IMU starts after the previous frame
    frame_at(s, 100)
    [step] = steps(s)
    assert step.imu is None and step.restart.reason == 'IMU missing'
    assert s.counts.resets == {'IMU missing': 1}


def test_window_restart_continues_the_pose_and_reset_returns_to_identity() -> None:
    s = make()
    run(s, [0, 100, 200])
    move = np.eye(4)
    move[2, 3] = 1.0  # 1 m forward per frame in the window
    s.chain(move, True)
    np.testing.assert_allclose(s.chain(move @ move, False)[2, 3], 2.0)
    assert not s.warming_up and s.frames_in_trajectory == 2
    s.restart_window('inference error')  # the model failed: new window, same trajectory
    assert s.warming_up and s.counts.resets == {'inference error': 1}
    feed_imu(s, imu_grid(210, 400))
    frame_at(s, 300)
    frame_at(s, 400)
    out = steps(s)
    assert [st.imu is None for st in out] == [True, False] and not out[0].new_trajectory
    np.testing.assert_allclose(s.chain(move, False)[2, 3], 3.0)  # window identity = the last published pose
    s.reset()
    frame_at(s, 500)
    assert s.pending == 1  # reset keeps queued frames
    [step] = steps(s)
    assert step.imu is None and step.new_trajectory and s.frames_in_trajectory == 0
    assert s.counts.resets == {'inference error': 1, 'reset service': 1}
    np.testing.assert_allclose(s.chain(move, True), move)


def test_first_pose_after_a_window_or_trajectory_restart_is_flagged() -> None:
    s = make()
    feed_imu(s, imu_grid(0, 1200))
    flags = []
    for ms in (0, 100, 200, 900, 1000, 1100, 1200):  # 700 ms frame gap: the window restarts at 900
        if ms == 1100:
            s.reset()  # the trajectory restarts at 1100
        frame_at(s, ms)
        for step in steps(s):
            if step.imu is not None:  # the engine gives a result from the second frame of a window on: chain it
                s.chain(np.eye(4), warming_up=False)
                flags.append((ms, s.after_restart))
    assert flags == [(100, False), (200, False), (1000, True), (1200, True)]  # the very first window is not flagged
    assert s.counts.resets == {'frame gap': 1, 'reset service': 1}


def test_trajectory_reset_supersedes_a_pending_window_restart() -> None:
    s = make(max_queue=1)
    feed_imu(s, imu_grid(0, 200))
    frame_at(s, 0)
    frame_at(s, 100)  # overflow: window restart pending
    s.reset()
    [step] = steps(s)
    assert step.new_trajectory and s.counts.resets == {'reset service': 1} and s.counts.drops == {'queue overflow': 1}


# -------------------------------------------------------------------------------------------- drop-outs
def bridged(**overrides) -> FrameScheduler:
    return make(bridge=True, **overrides)


def live(s: FrameScheduler, frame_ms: list[float], imu_stop_ms: float, lead_ms: float = 0) -> list[Step]:
    """Images at ``frame_ms``, each arriving once the 100 Hz IMU is ``lead_ms`` past it; then the IMU alone up to
    ``imu_stop_ms``; returns the steps handed out."""
    fed = frame_ms[0] - 10
    for ms in frame_ms:
        feed_imu(s, imu_grid(fed + 10, ms + lead_ms))
        fed = ms + lead_ms
        frame_at(s, ms)
    feed_imu(s, imu_grid(fed + 10, imu_stop_ms))
    return steps(s)


def test_camera_drop_out_is_bridged_at_the_usual_rate_on_the_imu_clock() -> None:
    s = bridged()
    out = live(s, [0, 100, 200, 300], imu_stop_ms=1000)  # images stop after 300 ms, the 100 Hz IMU goes on to 1 s
    assert [st.bridged for st in out] == [False] * 4 + [True] * 6
    # last frame + k * usual interval, each once the IMU is 1.5 intervals past the last frame or bridge step
    assert stamps_ms(out[4:]) == [400, 500, 600, 700, 800, 900] and isinstance(s.next(), Wait)
    assert all(st.frame.pixels is None and st.imu is None and st.interval_ns == 100 * MS for st in out[4:])
    np.testing.assert_allclose(out[5].fallback_imu, signal(T0 + np.linspace(400, 500, 11).astype(np.int64) * MS))
    assert all(st.fallback_imu is st.imu for st in out[1:4])  # the inertial engine runs on the same intervals
    assert out[4].restart.reason == 'camera drop-out' and all(st.restart is None for st in out[5:])
    assert s.bridging and s.counts.resets == {'camera drop-out': 1} and s.counts.drops == {}
    frame_at(s, 1000)  # images return: a new window, the inertial engine carries on from the last bridge step
    feed_imu(s, imu_grid(1010, 1100))
    frame_at(s, 1100)
    resumed, after = steps(s)
    assert not s.bridging and resumed.imu is None and not resumed.bridged and not resumed.new_trajectory
    np.testing.assert_allclose(resumed.fallback_imu, signal(T0 + np.linspace(900, 1000, 11).astype(np.int64) * MS))
    assert after.imu is not None and after.fallback_imu is after.imu and s.counts.resets == {'camera drop-out': 1}


def test_bridging_waits_for_the_usual_interval_and_the_imu() -> None:
    s = bridged()
    assert not [st for st in live(s, [0, 100], imu_stop_ms=1000) if st.bridged]  # one interval: no usual rate yet
    s = bridged()
    live(s, [0, 100, 200, 300], imu_stop_ms=440)
    assert isinstance(s.next(), Wait) and not s.bridging  # the image of 400 may still come
    feed_imu(s, imu_grid(450, 450))
    [step] = steps(s)
    assert step.bridged and stamps_ms([step]) == [400]
    s = make()  # bridge off (fallback:=none): nothing until images return, then the frame-gap rules
    assert len(live(s, [0, 100, 200, 300], imu_stop_ms=1000)) == 4 and isinstance(s.next(), Wait)


def test_images_late_against_the_imu_are_not_taken_for_lost() -> None:
    s = bridged()
    out = live(s, [0, 100, 200, 300, 400, 500, 600], imu_stop_ms=800, lead_ms=200)  # each image 200 ms after its IMU
    assert len(out) == 7 and not any(st.bridged for st in out) and s.counts.drops == {}
    feed_imu(s, imu_grid(810, 940))
    assert isinstance(s.next(), Wait)  # 1.5 usual intervals after 600, but the images come 200 ms after their IMU
    feed_imu(s, imu_grid(950, 950))
    [step] = steps(s)
    assert step.bridged and stamps_ms([step]) == [700]


def test_lost_frame_is_bridged_and_the_next_image_resumes() -> None:
    s = bridged()
    out = live(s, [0, 100, 200, 300, 400, 600, 700], imu_stop_ms=700)  # 500 lost
    assert stamps_ms(out) == [0, 100, 200, 300, 400, 500, 600, 700]
    assert [st.bridged for st in out] == [False] * 5 + [True, False, False]
    assert out[6].imu is None and out[6].fallback_imu is not None and out[7].imu is not None
    assert s.counts.resets == {'camera drop-out': 1}  # not 'frame skipped'


def test_late_image_within_half_an_interval_of_a_bridge_step_is_dropped() -> None:
    s = bridged()
    live(s, [0, 100, 200, 300], imu_stop_ms=460)  # bridge step at 400
    frame_at(s, 440)
    event = s.next()
    assert isinstance(event, Event) and event.reason == 'bridged over' and s.counts.drops == {'bridged over': 1}
    feed_imu(s, imu_grid(470, 500))
    frame_at(s, 500)
    [step] = steps(s)
    assert step.imu is None and step.interval_ns == 100 * MS and step.fallback_imu is not None


def test_bridged_poses_chain_and_the_next_window_starts_at_the_bridged_pose() -> None:
    s = bridged()
    out = live(s, [0, 100, 200, 300], imu_stop_ms=560)
    move = np.eye(4)
    move[2, 3] = 1.0
    s.chain(move, False)  # the last VIO pose: 1 m forward
    assert [st.bridged for st in out] == [False] * 4 + [True, True]
    np.testing.assert_allclose(s.bridge(move)[2, 3], 2.0)
    np.testing.assert_allclose(s.bridge(move)[2, 3], 3.0)
    assert s.counts.bridged == 2 and s.frames_in_trajectory == 3
    frame_at(s, 600)
    feed_imu(s, imu_grid(570, 700))
    frame_at(s, 700)
    steps(s)
    np.testing.assert_allclose(s.chain(move, False)[2, 3], 4.0)  # the new window starts at the last bridged pose


def test_imu_gap_while_bridging_stops_bridging_and_restarts_the_window() -> None:
    s = bridged(imu=ImuBufferConfig(max_gap_ns=50 * MS))
    live(s, [0, 100, 200, 300], imu_stop_ms=460)
    feed_imu(s, [T0 + 600 * MS])  # 140 ms IMU gap inside the next bridge interval
    event = s.next()
    assert isinstance(event, Event) and event.reason == 'IMU gap' and not s.bridging
    assert isinstance(s.next(), Wait) and s.counts.resets == {'camera drop-out': 1, 'IMU gap': 1}
    frame_at(s, 700)
    feed_imu(s, imu_grid(610, 700))
    [step] = steps(s)
    assert step.imu is None and step.fallback_imu is None  # the inertial engine restarts too


# -------------------------------------------------------------------------------------------- inertial
def inertial(**overrides) -> FrameScheduler:
    return make(inertial_step_ns=100 * MS, **overrides)


def test_inertial_model_steps_every_ten_imu_periods() -> None:
    s = inertial()
    feed_imu(s, imu_grid(0, 300))
    out = steps(s)
    assert stamps_ms(out) == [0, 100, 200, 300] and out[0].imu is None
    for step in out[1:]:
        t = step.frame.stamp_ns - 100 * MS + np.arange(11) * 10 * MS
        np.testing.assert_allclose(step.imu, signal(t), atol=1e-12)
        assert step.frame.pixels is None
    with pytest.raises(ValueError, match='takes no images'):
        frame_at(s, 400)


def test_one_lost_imu_sample_leaves_later_steps_unchanged() -> None:
    full = imu_grid(0, 600)
    reference = inertial()
    feed_imu(reference, full)
    expected = steps(reference)
    for lost_ms in (130, 200):  # inside an interval, and exactly at a step
        s = inertial()
        feed_imu(s, full[full != T0 + lost_ms * MS])
        out = steps(s)
        assert [st.frame.stamp_ns for st in out] == [st.frame.stamp_ns for st in expected], lost_ms
        for got, want in zip(out[1:], expected[1:]):  # the lost sample is interpolated across
            np.testing.assert_allclose(got.imu, want.imu, atol=1e-12)
        assert s.counts.resets == {} and s.counts.drops == {}


def test_inertial_steps_follow_irregular_sample_stamps() -> None:
    """KITTI bags: 10 IMU samples per (not exactly 0.1 s) frame interval; steps stay on the frame stamps."""
    frames = T0 + np.array([0, 103_600_000, 207_300_000, 310_900_000], dtype=np.int64)
    imu = np.concatenate([frames[:-1, None] + (np.diff(frames)[:, None] * np.arange(10)) // 10,
                          frames[-1:, None]], axis=None)
    s = inertial()
    feed_imu(s, np.delete(imu, 25))  # one lost sample too
    assert [st.frame.stamp_ns for st in steps(s)] == frames.tolist()


def test_inertial_steps_keep_ten_periods_through_kittis_jitter_and_follow_a_faster_imu() -> None:
    """KITTI's .mat rows: frame intervals of 0.101 to 0.1065 s (9.4 to 9.9 IMU periods in 0.1 s), the longest first:
    every step still spans 10 periods. A 200 Hz IMU steps every 20 periods at the same 10 Hz."""
    intervals = np.array([106_500_000, 106_400_000, 101_100_000, 104_000_000, 106_500_000, 101_000_000])
    frames = T0 + np.concatenate([[0], np.cumsum(intervals)])
    imu = np.concatenate([frames[:-1, None] + (intervals[:, None] * np.arange(10)) // 10, frames[-1:, None]],
                         axis=None)
    s = inertial()
    feed_imu(s, imu)
    assert [st.frame.stamp_ns for st in steps(s)] == frames.tolist()
    fast = inertial()
    feed_imu(fast, T0 + np.arange(0, 301 * MS, 5 * MS))
    assert stamps_ms(steps(fast)) == [0, 100, 200, 300]


def test_inertial_imu_gap_restarts_the_step_count_and_the_window() -> None:
    s = inertial(imu=ImuBufferConfig(max_gap_ns=50 * MS))
    feed_imu(s, np.concatenate([imu_grid(0, 150), imu_grid(400, 600)]))  # 250 ms without IMU
    out = steps(s)
    assert stamps_ms(out) == [0, 100, 400, 500, 600]  # counted again from the first sample after the gap
    assert [st.imu is None for st in out] == [True, False, True, False, False]
    assert out[2].restart.reason == 'IMU gap' and s.counts.resets == {'IMU gap': 1}


def test_inertial_backwards_imu_jump_restarts_the_trajectory() -> None:
    s = inertial(max_frame_gap_ns=300 * MS)
    feed_imu(s, imu_grid(0, 500))
    assert len(steps(s)) == 6
    [event] = feed_imu(s, [T0 + 5 * MS])
    assert event.reason == 'IMU time jumped back' and 'trajectory restarts' in event.message
    feed_imu(s, imu_grid(15, 205))
    out = steps(s)
    assert stamps_ms(out) == [5, 105, 205] and out[0].new_trajectory and out[0].imu is None
    assert s.counts.resets == {'IMU time jumped back': 1}


def test_inertial_reset_keeps_the_step_phase() -> None:
    s = inertial()
    feed_imu(s, imu_grid(0, 300))
    steps(s)
    s.reset()
    feed_imu(s, imu_grid(310, 500))
    out = steps(s)
    assert stamps_ms(out) == [400, 500] and out[0].imu is None and out[0].new_trajectory


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match='max_queue must be >= 1, got 0'):
        SchedulerConfig(max_queue=0)
    with pytest.raises(ValueError, match='inertial_step_ns must be >= 1 or None, got 0'):
        SchedulerConfig(inertial_step_ns=0)
    with pytest.raises(ValueError, match='bridge is for image frames'):
        SchedulerConfig(bridge=True, inertial_step_ns=100 * MS)
    with pytest.raises(ValueError, match='frame_interval_ns must be positive and for image frames'):
        SchedulerConfig(frame_interval_ns=100 * MS, inertial_step_ns=100 * MS)


def test_before_the_camera_starts_the_imu_steps_alone_then_the_first_image_takes_over() -> None:
    """bridge: 1 s of IMU and no image: the first step at the first sample (it starts the inertial engine), one
    every trained frame interval after it; then the first image resumes from the last of them, with the rows since,
    and starts the model's window. Nothing of this before max_imu_wait_s has passed on the clock."""
    clock = FakeClock()
    s = make(clock, bridge=True)
    feed_imu(s, imu_grid(0, 1000))
    wait = s.next()  # a burst of IMU taken at once: an image may still come; ask again when max_imu_wait_s is over
    assert isinstance(wait, Wait) and wait.timeout_s == pytest.approx(0.5)
    clock.t += 0.5  # max_imu_wait_s later on the clock
    before = steps(s)
    assert [st.frame.stamp_ns - T0 for st in before] == [k * 100 * MS for k in range(10)]
    assert all(st.bridged and st.frame.pixels is None for st in before)
    assert before[0].new_trajectory and before[0].fallback_imu is None and before[0].restart.reason == \
        'camera not started'
    assert all(st.fallback_imu.shape == (11, 6) and st.interval_ns == 100 * MS for st in before[1:])
    np.testing.assert_allclose(before[3].fallback_imu, signal(imu_grid(200, 300)), atol=1e-9)
    for k in range(3):
        frame_at(s, 1005 + 100 * k)
    feed_imu(s, imu_grid(1010, 1300))
    after = steps(s)
    first = after[0]
    assert not first.bridged and first.imu is None and first.frame.stamp_ns == T0 + 1005 * MS
    since = np.array([T0 + 900 * MS + 105 * MS * k // 10 for k in range(11)])  # the rows since the last IMU step
    np.testing.assert_allclose(first.fallback_imu, signal(since), atol=1e-6)
    assert [st.imu is not None for st in after] == [False, True, True]
    assert s.counts.resets == {'camera not started': 1}


def test_the_imu_alone_before_the_camera_is_only_for_bridging_schedulers() -> None:
    s = make()  # bridge False (a model without a fallback): no odometry before images, as before
    feed_imu(s, imu_grid(0, 1000))
    assert isinstance(s.next(), Wait) and s.counts.resets == {}
