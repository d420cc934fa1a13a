"""The demo pipeline (bag -> replay --lockstep -> node with the packaged filter and the KITTI IMU offset -> record ->
vift_eval), on the short real sequence 04 so that it stays fast; ``make demo`` runs the same code on 05."""
from __future__ import annotations

import json

import numpy as np
import pytest

from vift_ros.data import KittiSequence
from vift_ros.data.kitti import KITTI_MAT_IMU_TIME_OFFSET_S, imu_row_times
from vift_ros.demo import run_demo
from vift_ros.eval.trajectory import read_trajectory
from vift_ros.inference import make_engine
from vift_ros.inference.imu import ImuBuffer
from vift_ros.model import default_model_path, load_model


def node_emulation(seq: KittiSequence, frames: int) -> np.ndarray:
    """What the node computes: IMU stamps shifted by the offset, resampled at the frame stamps (ImuBuffer), the
    packaged filter engine (its own offset 0) pushed frame by frame; poses (frames, 4, 4) from identity."""
    times_ns = np.round(seq.times * 1e9).astype(np.int64)
    buffer = ImuBuffer()
    offset_ns = int(round(KITTI_MAT_IMU_TIME_OFFSET_S * 1e9))
    for stamp, row in zip(imu_row_times(times_ns), seq.imu):
        buffer.add(int(stamp) + offset_ns, row[:3], row[3:])
    engine = make_engine(load_model('default'))
    poses = [np.eye(4)]
    engine.push(times_ns[0] * 1e-9)
    for k in range(1, frames):
        poses.append(engine.push(times_ns[k] * 1e-9, buffer.interval_samples(times_ns[k - 1], times_ns[k])).pose)
    return np.stack(poses)


@pytest.mark.skipif(not default_model_path().is_file(), reason='no packaged default model')
def test_demo_pipeline_on_04_matches_offline_streaming(kitti_root, tmp_path, ros_domain, capsys):
    plot = run_demo('04', kitti_root, tmp_path / 'demo', 'default', domain=ros_domain)
    printed = capsys.readouterr().out
    assert plot.is_file() and 't_rel' in printed and f'plot: {plot}' in printed
    summary = json.loads((tmp_path / 'demo' / 'replay.json').read_text())
    assert summary['lockstep_timeouts'] == 0
    seq = KittiSequence(kitti_root, '04', camera=None)
    recorded = read_trajectory(tmp_path / 'demo' / '04_node.txt')
    assert len(recorded) >= seq.num_frames - 1  # the shifted IMU ends 58 ms before the last frame
    expected = node_emulation(seq, len(recorded))
    np.testing.assert_allclose(recorded.poses, expected, atol=1e-3)  # the ROS layer changes nothing
    metrics = json.loads((tmp_path / 'demo' / '04_node.json').read_text())
    assert np.isfinite(metrics['t_rel']) and np.isfinite(metrics['r_rel'])
