"""The demo pipeline (bag -> replay --lockstep -> node with the packaged filter and the KITTI IMU offset -> record ->
vift_eval), on the short real sequence 04 so that it stays fast; ``make demo`` runs the same code on 05."""
from __future__ import annotations

import json

import numpy as np
import pytest

from vift_ros.checkpoints import default_model_path, load_model, make_engine
from vift_ros.data import KittiSequence
from vift_ros.data.kitti import KITTI_MAT_IMU_TIME_OFFSET_S
from vift_ros.data.trajectory import read_trajectory
from vift_ros.demo import run_demo


def offline_engine(seq: KittiSequence) -> np.ndarray:
    """The packaged filter with the KITTI offset pushed frame by frame with the .mat rows; poses from identity."""
    engine = make_engine(load_model('default'), imu_time_offset=KITTI_MAT_IMU_TIME_OFFSET_S)
    engine.push(seq.times[0])
    poses = [np.eye(4)] + [engine.push(seq.times[k], seq.imu[10 * (k - 1):10 * k + 1]).pose
                           for k in range(1, seq.num_frames)]
    return np.stack(poses)


@pytest.mark.skipif(not default_model_path().is_file(), reason='no packaged default model')
def test_demo_pipeline_on_04_matches_the_offline_engine(kitti_root, tmp_path, ros_domain, capsys):
    plot = run_demo('04', kitti_root, tmp_path / 'demo', 'default', domain=ros_domain)
    printed = capsys.readouterr().out
    assert plot.is_file() and 't_rel' in printed and f'plot: {plot}' in printed
    summary = json.loads((tmp_path / 'demo' / 'replay.json').read_text())
    assert summary['lockstep_timeouts'] == 0
    seq = KittiSequence(kitti_root, '04', camera=None)
    recorded = read_trajectory(tmp_path / 'demo' / '04_node.txt')
    assert len(recorded) == seq.num_frames
    # the ROS layer changes nothing: it resamples the IMU at ns stamps (sub-ns shifts of the spread rows)
    np.testing.assert_allclose(recorded.poses, offline_engine(seq), atol=1e-4)
    metrics = json.loads((tmp_path / 'demo' / '04_node.json').read_text())
    assert np.isfinite(metrics['t_rel']) and np.isfinite(metrics['r_rel'])
