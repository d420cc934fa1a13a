"""``vift_node`` end to end over real DDS, as child processes in a DDS domain of their own (``claim_domain``).

- :func:`lockstep_run`: one node (a model, a precision), ``vift_replay --lockstep`` of a warm-up bag, then rounds of
  the measured bag (each earlier than the last: the node restarts its trajectory at each replay's first frame), the
  caller's engine timing before each. Throughput = frames / play time of a measured replay, the median of the
  rounds; latency = image publish -> its ``/odom`` receipt (replay's clock), pooled; inside the node (its final
  counts: medians of its last 100 frames) the engine's push and the image's callback -> its odometry published; the
  node's RSS (``/proc/<pid>/status`` VmRSS) after the warm-up and after the last round.
- :func:`long_run`: the same on a long continuous bag cut in two (frames 0..100, then 100..N): RSS at frame 100 and
  at frame N (memory must stay flat).
- :func:`soak_run`: one lockstep replay of one long bag, the node's RSS sampled every second while it plays; frames
  answered, window restarts and drops (the node's final counts), RSS growth after the warm-up.
- :func:`realtime_run`: a bag replayed at its own rate (10 Hz camera + 100 Hz IMU, ``vift_replay --rate 1``) into
  the node, ``vift_record`` counting the odometry: the fraction of frames that got one.
"""
from __future__ import annotations

import json
import re
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vift_ros.processes import console_script, start_logged, stop, wait_for_log
from vift_ros.ros.log_lines import FINAL_COUNTS, NODE_READY

BASE_FRAME = 100  # long runs: RSS growth from the first mark at or after this frame
NODE_START_TIMEOUT_S = 300.0  # loading torch and a paper-size model on a loaded 2-core machine
LOCKSTEP_IMU_WAIT_S = 10.0  # the node's max_imu_wait in lockstep runs (see Node)
LOCKSTEP_TIMEOUT_S = 20.0  # one frame's odometry; only reached when it never comes (a frame lost to discovery)
# A new replay process can lose its first messages to the node while its reader has not matched the new writers yet
# (a loaded machine delays discovery; reliable KEEP_LAST writers then overwrite what was never acknowledged): the
# measured replay is repeated, at most this many times, until no frame goes unanswered; the repeats are reported.
RUN_RETRIES = 2
RETRY_SHIFT_NS = -1000 * 10**9  # each repeat plays this much earlier than the one before


def rss_mb(pid: int) -> float | None:
    """Resident set size of process ``pid`` in MiB (``None`` where /proc is not readable)."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


WARMUP_SHIFT_NS = 1000 * 10**9  # warm-up bags play 1000 s later: the measured bag is then a clear backwards jump


def make_bag(kitti_root: Path, sequence: str, out: Path, frames: tuple[int, int], camera: str | None,
             shift_ns: int = 0) -> Path:
    """A bag of ``frames`` (start, stop) of ``sequence`` (``camera`` None: IMU only, paced on the ground truth),
    its stamps ``shift_ns`` after the converter's default start time. A warm-up bag is shifted by
    ``WARMUP_SHIFT_NS``: the measured bag that follows jumps back by more than ``max_frame_gap``, which restarts the
    node's trajectory (a smaller jump back would be dropped as out-of-order stamps)."""
    from vift_ros.bag import ConversionOptions, convert_kitti
    from vift_ros.bag.convert import DEFAULT_START_TIME_NS

    options = ConversionOptions(camera=camera, frames=frames, force=True,
                                start_time_ns=DEFAULT_START_TIME_NS + shift_ns)
    convert_kitti(kitti_root, sequence, out, options)
    return out


class Node:
    """``vift_node`` as a child process (``with Node(...) as node``), started and ready, stopped on exit."""

    def __init__(self, model_path: str, precision: str, env: dict, log: Path, device: str = 'cpu',
                 threads: int = 0, extra: dict | None = None) -> None:
        params = {'model_path': model_path, 'precision': precision, 'device': device, 'num_threads': threads,
                  'image_qos': 'reliable',  # lockstep must not lose a frame to discovery
                  # In lockstep each frame's IMU is published before it, so a wait for the IMU only happens when a
                  # loaded machine delivers it late: then the frame must wait (as in the ROS tests), not be dropped.
                  'max_imu_wait': LOCKSTEP_IMU_WAIT_S,
                  **(extra or {})}
        args = [console_script('vift_node'), '--ros-args']
        for name, value in params.items():
            args += ['-p', f'{name}:={value}']
        self.args, self.env, self.log = args, env, log
        self.proc: subprocess.Popen | None = None
        self.precision_line = ''

    def __enter__(self) -> 'Node':
        self.proc = start_logged(self.args, self.log, self.env)
        text = wait_for_log(self.log, NODE_READY, self.proc, timeout=NODE_START_TIMEOUT_S)
        found = re.search(r'precision (\w+): (.*)', text)
        self.precision_line = f'{found.group(1)}: {found.group(2).strip()}' if found else ''
        return self

    def __exit__(self, *exc) -> None:
        if self.proc is not None:
            stop(self.proc, 30)

    @property
    def rss_mb(self) -> float | None:
        return rss_mb(self.proc.pid) if self.proc is not None else None


def replay(bag: Path, env: dict, summary: Path, lockstep: bool = True, timeout: float = 1800.0,
           lockstep_timeout: float = LOCKSTEP_TIMEOUT_S, depth: int = 1) -> dict:
    """``vift_replay`` of ``bag`` (lockstep with ``depth`` frames in flight, or at rate 1); its summary JSON (also
    when frames went unanswered, which the caller reads from ``lockstep_timeouts``). RuntimeError with its output
    when it wrote none."""
    pace = (['--lockstep', '--lockstep-timeout', str(lockstep_timeout), '--lockstep-depth', str(depth)] if lockstep
            else ['--rate', '1'])
    summary.unlink(missing_ok=True)
    done = subprocess.run([console_script('vift_replay'), str(bag), *pace, '--quiet', '--wait-for-subscribers', '120',
                           '--summary-json', str(summary)], env=env, capture_output=True, text=True, timeout=timeout)
    if not summary.exists():
        raise RuntimeError(f'vift_replay {bag} failed ({done.returncode}):\n{done.stdout[-2000:]}\n'
                           f'{done.stderr[-2000:]}')
    return json.loads(summary.read_text())


def latency_summary(latencies_s: list[float]) -> dict:
    if not latencies_s:
        return {'p50': None, 'p95': None, 'max': None}
    ms = np.asarray(latencies_s) * 1e3
    return {'p50': float(np.percentile(ms, 50)), 'p95': float(np.percentile(ms, 95)), 'max': float(ms.max())}


def lockstep_run(model_path: str, precision: str, run_bag: Callable[[int], Path], warmup_bag: Path, env: dict,
                 tmp: Path, device: str = 'cpu', threads: int = 0,
                 lockstep_timeout: float = LOCKSTEP_TIMEOUT_S, depth: int = 1, rounds: int = 1,
                 before_round: Callable[[int], None] | None = None) -> dict:
    """Node throughput, latency and RSS for one model and precision (module docstring): one node, a warm-up replay,
    then ``rounds`` measured replays, ``before_round(k)`` called before each (the caller times its engine there, so
    that node and engine are measured interleaved). ``run_bag(k)`` is the bag of attempt k (each a new trajectory,
    ``RETRY_SHIFT_NS`` earlier again; a replay with unanswered frames is repeated at most ``RUN_RETRIES`` times).
    ``node_fps`` is the median of the rounds, ``node_fps_rounds`` each; latencies are pooled."""
    name = re.sub(r'\W+', '_', f'{Path(model_path).stem}_{precision}')
    with Node(model_path, precision, env, tmp / f'node_{name}.log', device, threads) as node:
        replay(warmup_bag, env, tmp / f'warmup_{name}.json', lockstep_timeout=lockstep_timeout, depth=depth)
        rss_warm = node.rss_mb
        lost, runs, attempt = [], [], 0
        for k in range(rounds):
            if before_round is not None:
                before_round(k)
            for _ in range(1 + RUN_RETRIES):
                run = replay(run_bag(attempt), env, tmp / f'run_{name}.json', lockstep_timeout=lockstep_timeout,
                             depth=depth)
                attempt += 1
                if not run['lockstep_timeouts']:
                    break
                lost.append(run['lockstep_timeouts'])  # the next replay jumps back again: a new trajectory
            runs.append(run)
        rss_run = node.rss_mb
    inside = (final_counts(node.log) or {}).get('latency_ms') or {}  # logged as the node stops
    fps = [run['frames'] / run['play_s'] if run['play_s'] > 0 else None for run in runs]
    measured = [f for f in fps if f is not None]
    return {'node_fps': float(np.median(measured)) if measured else None, 'node_fps_rounds': fps,
            'node_latency_ms': latency_summary([s for run in runs for s in run['latencies_s']]),
            'node_push_ms': inside.get('inference'), 'node_receipt_to_publish_ms': inside.get('receipt_to_publish'),
            'node_rss_mb': {'after_warmup': rss_warm, 'after_run': rss_run},
            'node_frames': sum(run['frames'] for run in runs),
            'node_answered': sum(run['frames_answered'] for run in runs),
            'node_timeouts': sum(run['lockstep_timeouts'] for run in runs), 'node_replays_repeated': lost,
            'node_lockstep_depth': depth, 'node_precision': node.precision_line}


def long_run(model_path: str, precision: str, bags: list[tuple[int, Path]], env: dict, tmp: Path,
             device: str = 'cpu', threads: int = 0, depth: int = 1) -> dict:
    """Lockstep replays of ``bags`` one after the other into one node; ``(frames so far, bag)`` each. RSS after each
    bag, its growth from the first mark at or after frame ``BASE_FRAME`` to the last, throughput of the whole."""
    rss, frames, answered, play_s, latencies = {}, 0, 0, 0.0, []
    with Node(model_path, precision, env, tmp / 'node_long.log', device, threads) as node:
        timeouts = 0
        for k, (mark, bag) in enumerate(bags):
            run = replay(bag, env, tmp / f'long_{k}.json', depth=depth)
            timeouts += run['lockstep_timeouts']
            rss[f'frame_{mark}'] = node.rss_mb
            frames, answered, play_s = frames + run['frames'], answered + run['frames_answered'], play_s + run['play_s']
            latencies += run['latencies_s']
        precision_line = node.precision_line
    marks = [(mark, rss[f'frame_{mark}']) for mark, _ in bags if rss.get(f'frame_{mark}') is not None]
    base = next(((m, v) for m, v in marks if m >= BASE_FRAME), marks[0] if marks else None)
    growth = (marks[-1][1] - base[1]) / base[1] * 100.0 if base and marks[-1][0] > base[0] else None
    return {'frames': frames, 'answered': answered, 'node_fps': frames / play_s if play_s else None,
            'node_latency_ms': latency_summary(latencies), 'node_rss_mb': rss,
            'rss_growth_pct': growth, 'rss_growth_from_frame': base[0] if base else None, 'timeouts': timeouts,
            'node_precision': precision_line}


SOAK_SAMPLE_S = 1.0  # RSS sampling period of a soak
SOAK_WARMUP = 0.1  # a soak's RSS growth is measured from this fraction of its play time on


def soak_run(model_path: str, bag: Path, env: dict, tmp: Path, precision: str = 'fp32', device: str = 'cpu',
             threads: int = 0) -> dict:
    """``bag`` replayed once in lockstep into one node (module docstring): ``frames``, ``answered``, ``timeouts``,
    ``node_counts`` (published, drops, resets), ``window_restarts``, ``rss_mb`` samples ``[s, MiB]``, RSS at the end
    of the warm-up (``SOAK_WARMUP`` of the play time) and at the end, its growth (%) and that over the second half of
    the play time (a leak grows in both; a one-off allocation in the first only), throughput and latency."""
    samples: list[tuple[float, float]] = []
    done = threading.Event()
    with Node(model_path, precision, env, tmp / 'node_soak.log', device, threads) as node:
        def sample() -> None:
            start = time.monotonic()
            while not done.wait(SOAK_SAMPLE_S):
                value = node.rss_mb
                if value is not None:
                    samples.append((time.monotonic() - start, value))
        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            run = replay(bag, env, tmp / 'soak.json', timeout=7200.0)
        finally:
            done.set()
            sampler.join()
        end_rss = node.rss_mb
        precision_line = node.precision_line
    counts = final_counts(tmp / 'node_soak.log')
    play_s = samples[-1][0] if samples else 0.0
    warm = next((v for t, v in samples if t >= SOAK_WARMUP * play_s), None)
    half = next((v for t, v in samples if t >= 0.5 * play_s), None)
    return {'frames': run['frames'], 'answered': run['frames_answered'], 'timeouts': run['lockstep_timeouts'],
            'node_fps': run['frames'] / run['play_s'] if run['play_s'] else None,
            'node_latency_ms': latency_summary(run['latencies_s']), 'node_counts': counts,
            'window_restarts': sum((counts or {}).get('resets', {}).values()) if counts else None,
            'rss_mb': [[round(t, 1), round(v, 1)] for t, v in samples],
            'rss_warm_mb': warm, 'rss_end_mb': end_rss,
            'rss_growth_pct': (end_rss - warm) / warm * 100.0 if warm and end_rss else None,
            'rss_growth_from': f'{SOAK_WARMUP:.0%} of the play time',
            'rss_growth_second_half_pct': (end_rss - half) / half * 100.0 if half and end_rss else None,
            'node_precision': precision_line}


def realtime_run(model_path: str, precision: str, bags: list[Path], env: dict, tmp: Path, device: str = 'cpu',
                 threads: int = 0) -> dict:
    """``bags`` replayed at rate 1 into one node (its default QoS, ``max_imu_wait`` and ``max_queue``), ``vift_record``
    on ``/odom``: odometry messages over frames that can have one (every frame but each bag's first), and the same
    without the poses the fallback filter bridged (camera drop-outs: images late or lost)."""
    record_out, record_log = tmp / 'realtime.tum', tmp / 'record.log'
    with Node(model_path, precision, env, tmp / 'node_realtime.log', device, threads,
              extra={'image_qos': 'sensor_data', 'max_imu_wait': 0.5}) as node:  # the node's defaults
        recorder = start_logged([console_script('vift_record'), '--topic', '/odom', '--out', str(record_out),
                                 '--format', 'tum', '--idle-timeout', '600'], record_log, env)
        try:
            wait_for_log(record_log, 'matched a publisher on /odom', recorder, timeout=120)
            runs = [replay(bag, env, tmp / f'realtime_{k}.json', lockstep=False) for k, bag in enumerate(bags)]
            time.sleep(2.0)  # the last frame's odometry in flight
        finally:
            stop(recorder, 30)  # SIGINT: the recorder writes what it received
        node_log = node.log
        precision_line = node.precision_line
    images = sum(next((n for topic, n in run['published'].items() if 'image' in topic), 0) for run in runs)
    expected = max(images - len(bags), 1)
    got = len(record_out.read_text().splitlines()) if record_out.exists() else 0
    counts = final_counts(node_log)
    bridged = (counts or {}).get('bridged')
    model = got - bridged if bridged is not None else None
    return {'frames': images, 'odometry': got, 'fraction': got / expected, 'bags': len(bags),
            'bridged': bridged, 'model_odometry': model,
            'model_fraction': model / expected if model is not None else None,
            'play_s': sum(run['play_s'] for run in runs), 'node_counts': counts,
            'window_restarts': sum((counts or {}).get('resets', {}).values()) if counts else None,
            'node_precision': precision_line}


def final_counts(log: Path) -> dict | None:
    """The node's last log line (``FINAL_COUNTS`` + JSON: published, drops and resets by reason), if logged."""
    for line in reversed(log.read_text(errors='replace').splitlines()):
        _, found, payload = line.partition(FINAL_COUNTS)
        if found:
            try:
                return json.loads(payload)
            except ValueError:
                return None
    return None


__all__ = ['RETRY_SHIFT_NS', 'WARMUP_SHIFT_NS', 'Node', 'final_counts',
           'latency_summary', 'lockstep_run', 'long_run', 'make_bag', 'realtime_run', 'replay', 'rss_mb', 'soak_run']
