"""vift_eval --checkpoint default (the inertial filter) on a short real stretch, and the filter checkpoint round
trip."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch

from vift_ros.checkpoints import load_checkpoint, load_model
from vift_ros.checkpoints.inertial import save_filter
from vift_ros.data.kitti import IMU_KEY, KITTI_MAT_IMU_TIME_OFFSET_S
from vift_ros.engines.inertial import InertialFilter
from vift_ros.eval.cli import main as eval_main

FRAMES = 200


@pytest.fixture(scope='module')
def short_root(tmp_path_factory, kitti_root) -> Path:
    """Frames 0-199 of the training sequence 00: poses, times, IMU rows 0..10*199."""
    root = tmp_path_factory.mktemp('short')
    (root / 'sequences' / '00').mkdir(parents=True)
    (root / 'poses').mkdir()
    (root / 'imus').mkdir()
    times = (kitti_root / 'sequences' / '00' / 'times.txt').read_text().splitlines()[:FRAMES]
    (root / 'sequences' / '00' / 'times.txt').write_text('\n'.join(times) + '\n')
    poses = (kitti_root / 'poses' / '00.txt').read_text().splitlines()[:FRAMES]
    (root / 'poses' / '00.txt').write_text('\n'.join(poses) + '\n')
    imu = scipy.io.loadmat(kitti_root / 'imus' / '00.mat')[IMU_KEY][:10 * (FRAMES - 1) + 1]
    scipy.io.savemat(root / 'imus' / '00.mat', {IMU_KEY: imu})
    return root


def test_vift_eval_default_filter(short_root, tmp_path, capsys):
    out = tmp_path / 'eval'
    assert eval_main(['--checkpoint', 'default', '--kitti-root', str(short_root), '--sequences', '00',
                      '--out', str(out)]) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    assert set(metrics) >= {'sequences', 'offline_sequences', 'baselines'}
    assert metrics['engine'] == 'inertial_ekf' and metrics['window'] is None and metrics['offline_is_streaming']
    assert metrics['imu_time_offset_s'] == KITTI_MAT_IMU_TIME_OFFSET_S
    row = metrics['sequences']['00']
    assert row['nees'] > 0 and row['nees_pose'] > 0 and row['standstill_drift_m'] >= 0  # written, finite
    assert np.isfinite(row['t_rel']) and np.isfinite(row['r_rel'])  # (200 frames: not a figure to report)
    assert metrics['offline_sequences'] == metrics['sequences']
    assert set(metrics['baselines']) == {'strapdown', 'gyro_oracle_speed', 'vift-inertial'}
    for values in metrics['baselines'].values():
        assert values['00']['nees'] is None and values['00']['standstill_drift_m'] is not None
    table = (out / 'table.md').read_text()
    assert 'offline (= streaming' in table and 'IMU time offset applied to the filter: -0.058 s' in table
    assert eval_main(['--checkpoint', 'default', '--kitti-root', str(short_root), '--sequences', '00',
                      '--out', str(tmp_path / 'no_offset'), '--imu-time-offset', '0', '--no-baselines']) == 0
    other = json.loads((tmp_path / 'no_offset' / 'metrics.json').read_text())
    assert other['imu_time_offset_s'] == 0.0 and other['sequences']['00']['t_rel'] != row['t_rel']


def test_filter_checkpoint_round_trip(tmp_path):
    model = load_model('default')
    assert isinstance(model, InertialFilter) and model.modality == 'inertial'
    path = save_filter(tmp_path / 'f.pt', model.config, model.variant, model.cues, {'note': 'copy'},
                       model.cue_scales)
    raw = torch.load(path, weights_only=True)
    assert raw['engine'] == 'inertial_ekf' and raw['variant'] == 'fixed'
    again = load_checkpoint(path)
    assert again.config == model.config and again.cues == model.cues and again.metadata['note'] == 'copy'
    rows = np.zeros((11, 6))
    rows[:, 2] = 9.81
    results = []
    for filt in (model, again):
        engine = filt.engine(KITTI_MAT_IMU_TIME_OFFSET_S)
        engine.push(0.0)
        noise = np.random.default_rng(1)
        for k in range(1, 30):
            step = engine.push(0.1 * k, rows + 0.01 * noise.standard_normal((11, 6)))
        results.append(step)
    np.testing.assert_array_equal(results[0].pose, results[1].pose)
    np.testing.assert_array_equal(results[0].pose_cov, results[1].pose_cov)
    with pytest.raises(ValueError, match='unknown variant'):
        save_filter(tmp_path / 'g.pt', model.config, 'nope', None, {})
    with pytest.raises(ValueError, match='needs learned cue parameters'):
        save_filter(tmp_path / 'g.pt', model.config, 'fixed', None, {})
