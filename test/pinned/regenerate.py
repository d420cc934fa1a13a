"""Regenerate ``trajectories.json``: the trajectories that a behaviour-preserving refactor must keep.

``python test/pinned/regenerate.py`` (minutes on 2 cores). ``test/test_pinned.py`` recomputes every case with the
code of the checkout and compares with this file (1e-9 relative). Regenerate only for a change that is meant to
change the figures, and say so in the commit.
"""
from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
DATA = HERE.parents[1] / 'data'
OUT = HERE / 'trajectories.json'
RENDER = {'sequence': '05', 'frames': (1000, 1016), 'seed': 11}  # an unseen rendered world (test_vio_rendered)
REAL = (('kitti_gray51', '06', 'image_0'), ('kitti_gray51', '01', 'image_0'))


def _arrays(run: dict) -> dict:
    return {'rel': np.asarray(run['rel']).tolist(),
            'rel_cov_diag': np.diagonal(np.asarray(run['rel_cov']), axis1=1, axis2=2).tolist()}


def inertial_cases() -> dict:
    """The packaged inertial filter, streaming, on the whole of 05, 07 and 10 with the KITTI .mat offset."""
    from vift_ros.checkpoints import load_model
    from vift_ros.data import KittiSequence
    from vift_ros.data.kitti import KITTI_MAT_IMU_TIME_OFFSET_S
    from vift_ros.engines.inertial import run_inertial

    cases = {}
    for name in ('05', '07', '10'):
        seq = KittiSequence(DATA / 'kitti', name, camera=None)
        engine = load_model('default').engine(KITTI_MAT_IMU_TIME_OFFSET_S)
        run = run_inertial(seq.imu, seq.times, engine.config, engine.cues)
        cases[f'inertial/{name}'] = _arrays(run)
    return cases


def fused_run(root: Path, name: str, camera: str) -> dict:
    """The packaged fused VIO (``vio-ekf-rendered``) over one sequence, with the road plane on that camera."""
    from vift_ros.checkpoints import load_model
    from vift_ros.data import KittiSequence
    from vift_ros.data.kitti import KITTI_MAT_IMU_TIME_OFFSET_S
    from vift_ros.engines.fused import run_fused

    seq = KittiSequence(root, name, camera=camera)
    engine = load_model('vio-ekf-rendered').engine(KITTI_MAT_IMU_TIME_OFFSET_S, 'cpu', 'fp32')
    engine.set_camera(seq.projection[:, :3])
    return _arrays(run_fused(engine, seq.load_image, seq.imu, seq.times))


def vift_run(root: Path, name: str, camera: str) -> dict:
    """The packaged lite VIFT (``vio-rendered``), streaming, over one sequence."""
    from vift_ros.checkpoints import load_model
    from vift_ros.data import KittiSequence
    from vift_ros.engines.offline import run_streaming

    seq = KittiSequence(root, name, camera=camera)
    images = [seq.load_image(i) for i in range(seq.num_frames)]
    return {'rel': np.asarray(run_streaming(load_model('vio-rendered'), images, seq.imu, seq.times)).tolist()}


def render_world(out: Path) -> Path:
    """Render the unseen world of ``RENDER`` into ``out`` and return its KITTI root."""
    from vift_ros.render import render_kitti

    render_kitti(DATA / 'kitti', [RENDER['sequence']], out, seed=RENDER['seed'], frames=RENDER['frames'])
    return out


def all_cases(rendered: Path) -> dict:
    torch.set_num_threads(1)
    cases = inertial_cases()
    for folder, name, camera in REAL:
        cases[f'fused/{folder}/{name}'] = fused_run(DATA / folder, name, camera)
        cases[f'vift/{folder}/{name}'] = vift_run(DATA / folder, name, camera)
    cases['fused/rendered/05'] = fused_run(rendered, RENDER['sequence'], 'image_2')
    cases['vift/rendered/05'] = vift_run(rendered, RENDER['sequence'], 'image_2')
    return cases


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        cases = all_cases(render_world(Path(tmp) / 'kitti'))
    OUT.write_text(json.dumps({'render': RENDER, 'cases': cases}) + '\n')
    print(f'{OUT}: {len(cases)} cases')
    return 0


if __name__ == '__main__':
    sys.exit(main())
