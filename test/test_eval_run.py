"""Running a checkpoint over whole real sequences: both protocols, baselines, files, and vift_eval --checkpoint."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vift_ros.checkpoints import load_checkpoint
from vift_ros.data import KittiSequence
from vift_ros.data.trajectory import read_trajectory
from vift_ros.engines.offline import run_streaming, run_vift_protocol
from vift_ros.eval.cli import main as eval_main
from vift_ros.eval.evaluate import evaluate_checkpoint
from vift_ros.eval.metrics import evaluate
from vift_ros.geometry import chain_poses
from vift_ros.train import TrainConfig, train


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory, kitti_root) -> Path:
    out = tmp_path_factory.mktemp('ckpt')
    config = TrainConfig(mode='inertial', kitti_root=str(kitti_root), out=str(out / 'run'), train_sequences=('04',),
                         test_sequences=(), window=6, batch_size=32, epochs=1, lr=3e-3, data_init=True, threads=1,
                         embed_dim=16, num_layers=1, nhead=2, dim_feedforward=32, inertial_dim=16)
    train(config, progress=False)
    return out / 'run' / 'best.pt'


@pytest.fixture(scope='module')
def inertial_root(tmp_path_factory, kitti_root) -> Path:
    """Only what an inertial checkpoint needs: poses/, imus/ and sequences/XX/times.txt."""
    root = tmp_path_factory.mktemp('root')
    for name in ('04', '07'):
        (root / 'sequences' / name).mkdir(parents=True)
        shutil.copy(kitti_root / 'sequences' / name / 'times.txt', root / 'sequences' / name)
        for folder, suffix in (('poses', '.txt'), ('imus', '.mat')):
            (root / folder).mkdir(exist_ok=True)
            shutil.copy(kitti_root / folder / f'{name}{suffix}', root / folder)
    return root


def test_both_protocols_baselines_and_files(checkpoint, inertial_root, tmp_path):
    report = evaluate_checkpoint(checkpoint, inertial_root, ['04'], tmp_path / 'eval', progress=False)
    metrics = json.loads((tmp_path / 'eval' / 'metrics.json').read_text())
    assert set(metrics) >= {'sequences', 'offline_sequences', 'baselines', 'checkpoint'}
    assert set(metrics['baselines']) == {'strapdown', 'gyro_oracle_speed'}
    for key in ('t_rel', 'r_rel', 't_rmse', 'r_rmse', 'ate'):
        assert np.isfinite(metrics['sequences']['04'][key])
    assert metrics['baselines']['gyro_oracle_speed']['04']['r_rel'] < 2.0

    model = load_checkpoint(checkpoint)
    seq = KittiSequence(inertial_root, '04', camera=None)
    streamed = chain_poses(run_streaming(model, None, seq.imu))
    offline = chain_poses(run_vift_protocol(model, None, seq.imu))
    np.testing.assert_allclose(read_trajectory(tmp_path / 'eval' / '04.txt').poses, streamed, atol=1e-6)
    np.testing.assert_allclose(read_trajectory(tmp_path / 'eval' / '04_offline.txt').poses, offline, atol=1e-6)
    assert metrics['sequences']['04']['t_rel'] == pytest.approx(evaluate(seq.poses, streamed)['t_rel'], rel=1e-6)
    assert (tmp_path / 'eval' / '04.png').stat().st_size > 10_000
    assert report.table.startswith('| method | 04 t_rel | 04 r_rel |')
    assert 'baseline: gyro integral rotation + GT speed (oracle' in (tmp_path / 'eval' / 'table.md').read_text()
    assert metrics['engine'] == 'vift' and metrics['imu_time_offset_s'] is None
    row = metrics['sequences']['04']
    assert row['nees'] is None and row['nees_pose'] is None and row['standstill_drift_m'] >= 0


def test_vift_eval_checkpoint_mode(checkpoint, inertial_root, tmp_path, capsys):
    code = eval_main(['--checkpoint', str(checkpoint), '--kitti-root', str(inertial_root), '--sequences', '04', '07',
                      '--out', str(tmp_path / 'cli'), '--no-baselines'])
    assert code == 0
    printed = capsys.readouterr().out
    assert '| model, streaming (StreamingVIO = node) |' in printed and 'plot/07:' in printed
    metrics = json.loads((tmp_path / 'cli' / 'metrics.json').read_text())
    assert list(metrics['sequences']) == ['04', '07'] and metrics['baselines'] == {}


def test_vift_eval_checkpoint_errors(checkpoint, inertial_root, tmp_path, capsys):
    assert eval_main(['--checkpoint', str(checkpoint), '--kitti-root', str(inertial_root), '--sequences', '05',
                      '--out', str(tmp_path / 'x')]) == 1
    assert 'sequence folder not found' in capsys.readouterr().err
    assert eval_main(['--checkpoint', str(tmp_path / 'missing.pt'), '--kitti-root', str(inertial_root),
                      '--out', str(tmp_path / 'x')]) == 1
    assert 'not found' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_main(['--checkpoint', str(checkpoint)])
