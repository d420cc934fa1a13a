"""The demo pipeline (bag -> replay --lockstep -> node with the packaged model -> record -> vift_eval), on the
short real sequence 04 so that it stays fast; ``make demo`` runs the same code on 05."""
from __future__ import annotations

import json

import numpy as np
import pytest

from vift_ros.data import KittiSequence
from vift_ros.demo import run_demo
from vift_ros.eval.trajectory import read_trajectory
from vift_ros.geometry import chain_poses
from vift_ros.inference import run_streaming
from vift_ros.model import default_model_path, load_model


@pytest.mark.skipif(not default_model_path().is_file(), reason='no packaged default model')
def test_demo_pipeline_on_04_matches_offline_streaming(kitti_root, tmp_path, ros_domain, capsys):
    plot = run_demo('04', kitti_root, tmp_path / 'demo', 'default', domain=ros_domain)
    printed = capsys.readouterr().out
    assert plot.is_file() and 't_rel' in printed and f'plot: {plot}' in printed
    summary = json.loads((tmp_path / 'demo' / 'replay.json').read_text())
    assert summary['lockstep_timeouts'] == 0
    seq = KittiSequence(kitti_root, '04', camera=None)
    recorded = read_trajectory(tmp_path / 'demo' / '04_node.txt')
    assert len(recorded) == seq.num_frames
    expected = chain_poses(run_streaming(load_model('default'), None, seq.imu, seq.times))
    np.testing.assert_allclose(recorded.poses, expected, atol=1e-4)  # the ROS layer changes nothing
    metrics = json.loads((tmp_path / 'demo' / '04_node.json').read_text())
    assert np.isfinite(metrics['t_rel']) and np.isfinite(metrics['r_rel'])
