"""``make demo``: the packaged model on real KITTI 05 through the whole ROS pipeline, then its metrics.

KITTI 05 (IMU + ground truth; the repository has no images for it) -> ``vift_kitti_to_bag`` -> ``vift_replay
--lockstep`` -> ``vift_node`` (default model: the inertial filter) -> ``vift_record`` -> ``vift_eval``. The node gets
``imu_time_offset:=`` the KITTI ``.mat`` IMU offset (``KITTI_MAT_IMU_TIME_OFFSET_S``: the bag's IMU is late by
58 ms). The ROS processes run in their own DDS domain with localhost-only discovery, so they never meet other ROS
processes on the machine.

``make demo-vio`` (``--vio``): first renders a minute of 05 (``vift_render_kitti``, a world seed the model never saw
in training), then runs the same pipeline with images and ``model_path:=vio-ekf-rendered`` (the fused VIO: a
filter, so it gets the ``.mat`` offset as ``make demo``); ``--model vio-rendered`` runs the VIFT network, which learnt
the ``.mat`` IMU timing as it is and gets ``imu_time_offset:=0``.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from vift_ros.data.kitti import KITTI_MAT_IMU_TIME_OFFSET_S
from vift_ros.processes import (
    claim_domain,
    console_script,
    dds_profile_env,
    isolated_ros_env,
    start_logged,
    stop,
    wait_for_log,
)
from vift_ros.ros.log_lines import NODE_READY

REPO = Path(__file__).resolve().parents[1]
DEMO_SEED = 7  # a world the packaged VIO models were not trained on (training seed: see their model cards)


def _run(args: list[str], env: dict[str, str], log: Path, timeout: float) -> None:
    with open(log, 'wb') as handle:
        done = subprocess.run(args, env=env, stdout=handle, stderr=subprocess.STDOUT, timeout=timeout)
    if done.returncode:
        raise RuntimeError(f'{Path(args[0]).name} failed with exit code {done.returncode}; see {log}:\n'
                           + log.read_text(errors='replace')[-2000:])


def run_demo(sequence: str = '05', kitti_root: Path = REPO / 'data' / 'kitti', out: Path = REPO / 'out' / 'demo',
             model: str = 'default', domain: int | None = None, camera: str = 'none',
             imu_time_offset: float = KITTI_MAT_IMU_TIME_OFFSET_S) -> Path:
    """Run the pipeline on ``sequence`` in ROS domain ``domain`` (default: one claimed for the run); returns the plot
    path. Logs and files go to ``out``; ``camera`` is the image folder put in the bag (``none``: IMU only)."""
    if domain is None:
        with claim_domain() as claim:
            return run_demo(sequence, kitti_root, out, model, claim.domain, camera, imu_time_offset)
    out.mkdir(parents=True, exist_ok=True)
    env = dds_profile_env(isolated_ros_env(domain))  # images over shared memory, a 0.1 s DDS heartbeat
    frames = sum(1 for line in (kitti_root / 'sequences' / sequence / 'times.txt').read_text().splitlines()
                 if line.strip())
    bag, traj = out / f'kitti_{sequence}_bag', out / f'{sequence}_node.txt'
    tic = time.monotonic()
    content = 'IMU + ground truth' if camera == 'none' else f'{camera}, IMU + ground truth'
    print(f'[1/4] vift_kitti_to_bag: KITTI {sequence} ({frames} frames, {content}) -> {bag}', flush=True)
    _run([console_script('vift_kitti_to_bag'), '--kitti-root', str(kitti_root), '--sequence', sequence,
          '--out', str(bag), '--camera', camera, '--force', '--quiet'], env, out / 'convert.log', 600)
    print(f'[2/4] vift_node (model_path:={model}, imu_time_offset:={imu_time_offset}) and vift_record '
          f'on ROS_DOMAIN_ID={domain}', flush=True)
    node = start_logged([console_script('vift_node'), '--ros-args', '-p', f'model_path:={model}',
                         '-p', 'device:=cpu', '-p', f'imu_time_offset:={imu_time_offset}',
                         '-p', 'image_qos:=reliable',
                         # lockstep: an IMU message lost at start-up is re-sent by reliable DDS after its heartbeat
                         # period (about 3 s), and its frame must wait for it rather than be dropped
                         '-p', 'max_imu_wait:=10.0'], out / 'node.log', env)
    record = start_logged([console_script('vift_record'), '--topic', '/odom', '--out', str(traj),
                           '--count', str(frames - 1), '--idle-timeout', '1800'], out / 'record.log', env)
    try:
        wait_for_log(out / 'node.log', NODE_READY, node, 120)
        wait_for_log(out / 'record.log', 'matched a publisher on /odom', record, 120)  # nothing of /odom is lost
        print(f'[3/4] vift_replay --lockstep {bag.name}', flush=True)
        _run([console_script('vift_replay'), str(bag), '--lockstep', '--quiet', '--wait-for-subscribers', '60',
              '--summary-json', str(out / 'replay.json')], env, out / 'replay.log', 1800)
        if record.wait(120):
            raise RuntimeError(f'vift_record failed; see {out / "record.log"}')
    finally:
        stop(record)
        stop(node)
    print(f'[4/4] vift_eval {traj.name} against poses/{sequence}.txt ({time.monotonic() - tic:.0f} s so far)',
          flush=True)
    plot = out / f'{sequence}_node.png'
    from vift_ros.eval.cli import main as eval_main
    code = eval_main(['--gt', str(kitti_root / 'poses' / f'{sequence}.txt'), '--est', str(traj), '--gt-times',
                      str(kitti_root / 'sequences' / sequence / 'times.txt'),
                      '--json', str(out / f'{sequence}_node.json'),
                      '--plot', str(plot), '--title', f'KITTI {sequence}: vift_node, {model} model ({content})'])
    if code:
        raise RuntimeError(f'vift_eval failed with exit code {code}')
    print(f'demo finished in {time.monotonic() - tic:.0f} s; plot: {plot}')
    return plot


def run_demo_vio(out: Path = REPO / 'out' / 'demo_vio', frames: tuple[int, int] = (0, 600), seed: int = DEMO_SEED,
                 model: str = 'vio-ekf-rendered') -> Path:
    """Render frames ``frames`` of 05 (world ``seed``) into ``out/kitti``, then :func:`run_demo` with images. The IMU
    time offset: 0 for a VIFT network (it learnt the ``.mat`` timing), the KITTI ``.mat`` offset for the filters."""
    from vift_ros.checkpoints import kind_of, load_model
    from vift_ros.render import render_kitti

    tic = time.monotonic()
    print(f'[0/4] vift_render_kitti: 05 frames {frames[0]}:{frames[1]}, world seed {seed} -> {out / "kitti"}',
          flush=True)
    render_kitti(REPO / 'data' / 'kitti', ['05'], out / 'kitti', seed=seed, frames=frames, overwrite=True)
    print(f'rendered in {time.monotonic() - tic:.0f} s', flush=True)
    offset = KITTI_MAT_IMU_TIME_OFFSET_S if kind_of(load_model(model)).is_filter else 0.0
    return run_demo('05', out / 'kitti', out, model, camera='image_2', imu_time_offset=offset)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m vift_ros.demo', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--sequence', default='05', help='KITTI sequence (default: %(default)s)')
    parser.add_argument('--kitti-root', type=Path, default=REPO / 'data' / 'kitti')
    parser.add_argument('--out', type=Path, default=REPO / 'out' / 'demo', help='work folder (default: out/demo)')
    parser.add_argument('--model', help='node model_path (default: the packaged model; with --vio: vio-ekf-rendered)')
    parser.add_argument('--vio', action='store_true', help='render a minute of 05 and run the VIO model on it')
    args = parser.parse_args(argv)
    if args.vio and (args.sequence != '05' or args.kitti_root != REPO / 'data' / 'kitti'):
        parser.error('--vio renders its own stretch of 05: drop --sequence / --kitti-root')
    try:
        if args.vio:
            run_demo_vio(args.out if args.out != REPO / 'out' / 'demo' else REPO / 'out' / 'demo_vio',
                         model=args.model or 'vio-ekf-rendered')
        else:
            run_demo(args.sequence, args.kitti_root, args.out, args.model or 'default')
    except (RuntimeError, ValueError, FileNotFoundError, subprocess.TimeoutExpired) as exc:
        print(f'demo: error: {exc}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
