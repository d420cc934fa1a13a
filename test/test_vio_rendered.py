"""The packaged VIO (``vio-rendered``) on a freshly rendered slice of 05: render -> KITTI root -> bag -> node ->
record -> eval, with the node's /odom equal to the offline engine; and the model card's facts about the file."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vift_ros.checkpoints import default_model_path, load_model
from vift_ros.data import KittiSequence
from vift_ros.data.trajectory import read_trajectory
from vift_ros.demo import run_demo
from vift_ros.engines.offline import run_streaming
from vift_ros.geometry import chain_poses
from vift_ros.model import VIFTConfig
from vift_ros.render import render_kitti

FRAMES = (1000, 1016)  # 15 latents: the window of 11 fills, then slides
SEED = 11              # a world never used in training


@pytest.fixture(scope='module')
def rendered(kitti_root, tmp_path_factory):
    root = tmp_path_factory.mktemp('rendered') / 'kitti'
    render_kitti(kitti_root, ['05'], root, seed=SEED, frames=FRAMES, progress=False)
    return root


def test_packaged_vio_is_the_lite_model_trained_on_rendered_images() -> None:
    path = default_model_path('vio-rendered')
    assert path.stat().st_size < 8 * 2 ** 20  # the issue allows 20 MB; the repository keeps files under 8 MiB
    model = load_model('vio-rendered')
    lite = VIFTConfig.lite()
    assert model.config.modality == 'visual_inertial'
    assert (model.config.encoder_width, model.config.img_h, model.config.img_w) == \
        (lite.encoder_width, lite.img_h, lite.img_w)
    config = model.metadata['train_config']
    assert not set(config['train_sequences']) & {'05', '07', '10'}
    assert 'rendered' in model.metadata['trained_on']
    # two stages: the encoders on frame pairs from random weights, then the paper's stage (the pose transformer on
    # the frozen encoders' latents), selected on the validation tails
    assert config['mode'] == 'latent' and model.metadata['first_stage'].startswith('pairs')
    assert config['select'] == 'val_t_rel' and model.metadata['val']['val_t_rel'] < 10
    # stored int4 after training through that rounding
    assert model.metadata['storage'] == 'int4' and config['qat'] == 'int4'


def test_render_bag_node_record_eval_equals_the_offline_engine(rendered, tmp_path, ros_domain) -> None:
    plot = run_demo('05', rendered, tmp_path / 'demo', 'vio-rendered', domain=ros_domain, camera='image_2',
                    imu_time_offset=0.0)
    assert plot.is_file()
    summary = json.loads((tmp_path / 'demo' / 'replay.json').read_text())
    count = FRAMES[1] - FRAMES[0]
    assert (summary['frames'], summary['lockstep_timeouts']) == (count, 0)
    seq = KittiSequence(rendered, '05')
    torch.set_num_threads(1)
    expected = chain_poses(run_streaming(load_model('vio-rendered'), [seq.load_image(i) for i in range(count)],
                                         seq.imu, seq.times))
    recorded = read_trajectory(tmp_path / 'demo' / '05_node.txt')
    assert len(recorded) == count
    np.testing.assert_allclose(recorded.poses, expected, atol=1e-4)
    metrics = json.loads((tmp_path / 'demo' / '05_node.json').read_text())
    assert np.isfinite(metrics['ate'])
