"""vift_import_official: files in the published formats -> one weights-only vift_ros checkpoint, equal to
load_official of the same files, refused when they need unpickling (the payload never runs), run by vift_node."""
from __future__ import annotations

import functools
import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from bag_fixtures import kitti_copy
from nav_msgs.msg import Odometry
from ros_harness import kitti_stream
import test_checkpoint
from test_checkpoint import lightning_checkpoint
from test_node import Sensors

from vift_ros.checkpoints import CheckpointError, load_model, load_official
from vift_ros.checkpoints.cli import main
from vift_ros.checkpoints.official import load_encoder
from vift_ros.engines.offline import run_streaming
from vift_ros.geometry import base_to_camera, chain_poses
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.ros.conversions import odometry_to_matrix, stamp_to_ns
from vift_ros.train.cli import main as train_main

NODE_FRAMES = 11  # 10 latents: the window of an official checkpoint, full at the last frame

# test_checkpoint's fixtures, shared: pytest finds them among this module's names
official_files = test_checkpoint.official_files
source_model = test_checkpoint.source_model


def _touch(path: str) -> None:
    Path(path).write_text('unpickled')


class Payload:
    """Unpickling this object writes a marker file: proof that a refused file's pickle never ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return _touch, (self.marker,)


class WeightedLoss(torch.nn.Module):
    """Stands in for VIFT's loss object that Hydra pickles into hyper_parameters."""

    def __init__(self, angle_weight: float) -> None:
        super().__init__()
        self.angle_weight = angle_weight


@pytest.fixture(scope='module')
def converted(official_files, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp('converted') / 'vift_paper.pt'
    assert main(['--encoder', str(official_files[0]), '--pose', str(official_files[1]), '--out', str(out)]) == 0
    return out


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _assert_same_model(got: VIFT, want: VIFT) -> None:
    assert got.config == want.config
    got_state, want_state = got.state_dict(), want.state_dict()
    assert got_state.keys() == want_state.keys()
    assert all(torch.equal(got_state[k], want_state[k]) for k in want_state)
    generator = torch.Generator().manual_seed(5)
    latents = torch.randn(2, 10, 768, generator=generator)
    pair = torch.rand(1, 6, 256, 512, generator=generator) - 0.5
    imu = torch.randn(1, 11, 6, generator=generator)
    with torch.no_grad():
        torch.testing.assert_close(got.poses(latents), want.poses(latents), atol=0, rtol=0)
        torch.testing.assert_close(got.encode(pair, imu), want.encode(pair, imu), atol=0, rtol=0)


def test_converted_checkpoint_equals_load_official(official_files, converted, capsys) -> None:
    torch.set_num_threads(1)
    encoder, pose = official_files
    model = load_model(str(converted))
    _assert_same_model(model, load_official(encoder, pose))
    assert model.config.window == 10 and not model.training
    imported = model.metadata['imported']
    for role, path in (('encoder', encoder), ('pose', pose)):
        assert imported[role] == {'path': str(path.resolve()), 'bytes': path.stat().st_size, 'sha256': _sha256(path)}
    assert imported['allow_pickle'] is False and model.metadata['epoch'] == 199
    assert model.metadata['random'] is False and model.metadata['random_pose_net'] is False
    raw = torch.load(converted, weights_only=True)  # nothing in it needs unpickling
    assert raw['format'] == 'vift_ros.checkpoint'


def test_pickling_checkpoint_is_refused_and_its_payload_never_runs(official_files, source_model, tmp_path,
                                                                   capsys) -> None:
    encoder = official_files[0]
    marker = tmp_path / 'payload_ran'
    hydra = tmp_path / 'hydra.ckpt'
    torch.save(lightning_checkpoint(source_model.pose_net.state_dict(),
                                    optimizer=functools.partial(torch.optim.AdamW, lr=1e-4),
                                    criterion=WeightedLoss(40.0), tester=Payload(marker)), hydra)
    out = tmp_path / 'out.pt'
    args = ['--encoder', str(encoder), '--pose', str(hydra), '--out', str(out)]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.startswith('vift_import_official: error: ') and 'needs arbitrary unpickling' in err
    for name in ('functools.partial', 'test_import_official.WeightedLoss', 'test_import_official._touch'):
        assert name in err, name
    assert 'run again with --allow-pickle' in err
    assert not marker.exists() and not out.exists()

    assert main([*args, '--allow-pickle']) == 0
    assert marker.exists()  # what the refusal protected from: with --allow-pickle the file's code ran
    model = load_model(str(out))
    _assert_same_model(model, load_official(encoder, hydra, allow_pickle=True))
    assert model.metadata['imported']['allow_pickle'] is True
    assert model.metadata['imported']['pose']['sha256'] == _sha256(hydra)


def test_errors_write_nothing_and_window_is_passed_on(official_files, tmp_path, capsys) -> None:
    encoder, pose = official_files
    out = tmp_path / 'out.pt'
    assert main(['--encoder', str(tmp_path / 'missing.model'), '--pose', str(pose), '--out', str(out)]) == 1
    assert 'Visual-Selective-VIO encoder file not found' in capsys.readouterr().err
    assert main(['--encoder', str(pose), '--pose', str(pose), '--out', str(out)]) == 1
    assert 'has no Feature_net.* keys' in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit) as exit_info:
        main(['--encoder', str(encoder), '--pose', str(pose), '--out', str(out), '--window', '0'])
    assert exit_info.value.code == 2 and '--window: must be >= 1, got 0' in capsys.readouterr().err

    assert main(['--encoder', str(encoder), '--pose', str(pose), '--out', str(out), '--window', '12']) == 0
    assert f'wrote {out}: VIFT visual_inertial, window 12' in capsys.readouterr().out
    before = out.read_bytes()
    assert main(['--encoder', str(encoder), '--pose', str(pose), '--out', str(out)]) == 1
    assert 'exists already; pass force=True (--force)' in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main(['--encoder', str(encoder), '--pose', str(pose), '--out', str(out), '--force']) == 0
    assert load_model(str(out)).config.window == 10
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out.pt']


def test_tools_wrapper(repo_root) -> None:
    result = subprocess.run([sys.executable, str(repo_root / 'tools' / 'import_official.py'), '--help'],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.startswith('usage: vift_import_official')
    for option in ('--encoder', '--pose', '--out', '--allow-pickle', '--window', '--force'):
        assert option in result.stdout


def test_trainer_takes_the_converted_checkpoint_as_encoder(official_files, converted, tmp_path, gray51_root) -> None:
    """vift_train --encoder OUT.pt: the same start as from the encoder file, and a latent run on real frames."""
    torch.set_num_threads(1)
    config = VIFTConfig.paper(window=10)
    from_checkpoint, from_file = load_encoder(converted, config), load_official(official_files[0], None, config=config)
    assert from_checkpoint.metadata['random_pose_net'] is True and from_checkpoint.metadata['encoder'] == str(converted)
    assert from_checkpoint.metadata['encoder_metadata']['imported']['encoder']['sha256'] == _sha256(official_files[0])
    want = from_file.state_dict()
    assert all(torch.equal(value, want[key]) for key, value in from_checkpoint.state_dict().items())
    with pytest.raises(CheckpointError, match=r'visual_head.weight has shape \(512, 32768\), expected \(512, 2048\)'):
        load_encoder(converted, VIFTConfig.paper(img_h=64, img_w=128))

    root = kitti_copy(gray51_root, tmp_path / 'kitti', '06', 16)
    out = tmp_path / 'run'
    assert train_main(['--mode', 'latent', '--encoder', str(converted), '--kitti-root', str(root), '--camera',
                       'image_0', '--train-sequences', '06', '--test-sequences', '--val-fraction', '0.4',
                       '--window', '3', '--epochs', '1', '--batch-size', '4', '--embed-dim', '16', '--num-layers',
                       '1', '--nhead', '2', '--dim-feedforward', '32', '--out', str(out), '--no-progress',
                       '--threads', '1']) == 0
    trained = load_model(str(out / 'best.pt'))
    assert trained.metadata['train_config']['encoder'] == str(converted)
    frozen = trained.feature_net.state_dict()
    assert all(torch.equal(value, frozen[key]) for key, value in from_file.feature_net.state_dict().items())


def test_node_runs_the_converted_checkpoint_like_load_official(ros, official_files, converted, gray51_root) -> None:
    stream = kitti_stream(gray51_root, NODE_FRAMES)
    ros.start_vift(model_path=str(converted), device='cpu', num_threads=1)
    odom = ros.subscribe(Odometry, '/odom')
    sensors = Sensors(ros)
    ros.wait_matched(sensors.image)
    ros.wait_matched(sensors.imu)
    for k in range(NODE_FRAMES):
        sensors.frame(stream, k)
        if k:
            odom.wait_for(k, timeout=120, what='odometry')
    msgs = odom.wait_for(NODE_FRAMES - 1)
    assert [stamp_to_ns(m.header.stamp) for m in msgs] == stream.frame_ns[1:].tolist()
    torch.set_num_threads(1)
    model = load_official(*official_files)
    expected = chain_poses(run_streaming(model, stream.images, stream.imu, stream.frame_ns / 1e9))[1:]
    got = base_to_camera(np.stack([odometry_to_matrix(m)[1] for m in msgs]))
    np.testing.assert_allclose(got[:, :3, 3], expected[:, :3, 3], atol=1e-5, rtol=0)
    np.testing.assert_allclose(got[:, :3, :3], expected[:, :3, :3], atol=1e-5, rtol=0)
