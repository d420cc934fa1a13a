"""``make demo``: the packaged model on real KITTI 05 through the whole ROS pipeline, then its metrics.

KITTI 05 (IMU + ground truth; the repository has no images for it) -> ``vift_kitti_to_bag`` -> ``vift_replay
--lockstep`` -> ``vift_node`` (default model, inertial mode) -> ``vift_record`` -> ``vift_eval``. The ROS processes
run in their own DDS domain with localhost-only discovery, so they never meet other ROS processes on the machine.
"""
from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _env(domain: int) -> dict[str, str]:
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp', 'PYTHONUNBUFFERED': '1', 'RCUTILS_LOGGING_BUFFERED_STREAM': '0'}
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


def _tool(name: str) -> str:
    path = BIN / name
    if not path.exists():
        raise FileNotFoundError(f'{path} not found: run `make setup` (the package installs its console scripts)')
    return str(path)


def _run(args: list[str], env: dict[str, str], log: Path, timeout: float) -> None:
    with open(log, 'wb') as handle:
        done = subprocess.run(args, env=env, stdout=handle, stderr=subprocess.STDOUT, timeout=timeout)
    if done.returncode:
        raise RuntimeError(f'{Path(args[0]).name} failed with exit code {done.returncode}; see {log}:\n'
                           + log.read_text(errors='replace')[-2000:])


def _start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(args, env=env, stdout=open(log, 'wb'), stderr=subprocess.STDOUT)


def _wait_for_log(log: Path, text: str, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in (log.read_text(errors='replace') if log.exists() else ''):
            return
        if proc.poll() is not None:
            raise RuntimeError(f'{Path(proc.args[0]).name} exited ({proc.returncode}) before it was ready; see '
                               f'{log}:\n' + log.read_text(errors='replace')[-2000:])
        time.sleep(0.2)
    raise RuntimeError(f'{Path(proc.args[0]).name} not ready within {timeout:.0f} s; see {log}')


def _stop(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def run_demo(sequence: str = '05', kitti_root: Path = REPO / 'data' / 'kitti', out: Path = REPO / 'out' / 'demo',
             model: str = 'default', domain: int | None = None) -> Path:
    """Run the pipeline on ``sequence``; returns the plot path. Logs and files go to ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    domain = domain if domain is not None else random.Random(os.getpid() ^ int(time.time())).randint(100, 230)
    env = _env(domain)
    frames = sum(1 for line in (kitti_root / 'sequences' / sequence / 'times.txt').read_text().splitlines()
                 if line.strip())
    bag, traj = out / f'kitti_{sequence}_bag', out / f'{sequence}_node.txt'
    tic = time.monotonic()
    print(f'[1/4] vift_kitti_to_bag: KITTI {sequence} ({frames} frames, IMU + ground truth) -> {bag}', flush=True)
    _run([_tool('vift_kitti_to_bag'), '--kitti-root', str(kitti_root), '--sequence', sequence, '--out', str(bag),
          '--camera', 'none', '--force', '--quiet'], env, out / 'convert.log', 600)
    print(f'[2/4] vift_node (model_path:={model}) and vift_record on ROS_DOMAIN_ID={domain}', flush=True)
    node = _start([_tool('vift_node'), '--ros-args', '-p', f'model_path:={model}', '-p', 'device:=cpu'], env,
                  out / 'node.log')
    record = _start([_tool('vift_record'), '--topic', '/odom', '--out', str(traj), '--count', str(frames - 1),
                     '--idle-timeout', '120'], env, out / 'record.log')
    try:
        _wait_for_log(out / 'node.log', 'inertial-only model', node, 120)
        print(f'[3/4] vift_replay --lockstep {bag.name}', flush=True)
        _run([_tool('vift_replay'), str(bag), '--lockstep', '--quiet', '--wait-for-subscribers', '60',
              '--summary-json', str(out / 'replay.json')], env, out / 'replay.log', 1800)
        if record.wait(120):
            raise RuntimeError(f'vift_record failed; see {out / "record.log"}')
    finally:
        _stop(record)
        _stop(node)
    print(f'[4/4] vift_eval {traj.name} against poses/{sequence}.txt ({time.monotonic() - tic:.0f} s so far)',
          flush=True)
    plot = out / f'{sequence}_node.png'
    from vift_ros.eval.cli import main as eval_main
    code = eval_main(['--gt', str(kitti_root / 'poses' / f'{sequence}.txt'), '--est', str(traj), '--gt-times',
                      str(kitti_root / 'sequences' / sequence / 'times.txt'), '--json', str(out / f'{sequence}_node.json'),
                      '--plot', str(plot), '--title', f'KITTI {sequence}: vift_node, {model} model (IMU only)'])
    if code:
        raise RuntimeError(f'vift_eval failed with exit code {code}')
    print(f'demo finished in {time.monotonic() - tic:.0f} s; plot: {plot}')
    return plot


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m vift_ros.demo', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--sequence', default='05', help='KITTI sequence (default: %(default)s)')
    parser.add_argument('--kitti-root', type=Path, default=REPO / 'data' / 'kitti')
    parser.add_argument('--out', type=Path, default=REPO / 'out' / 'demo', help='work folder (default: out/demo)')
    parser.add_argument('--model', default='default', help="node model_path (default: the packaged model)")
    args = parser.parse_args(argv)
    try:
        run_demo(args.sequence, args.kitti_root, args.out, args.model)
    except (RuntimeError, FileNotFoundError, subprocess.TimeoutExpired) as exc:
        print(f'demo: error: {exc}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
