"""vift_train on small real slices: it learns, resumes exactly, runs under DDP, and every mode gives a checkpoint
that vift_eval scores."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.io
import torch

from vift_ros.checkpoints import load_checkpoint, save_checkpoint
from vift_ros.data import KittiSequence, read_imu_mat
from vift_ros.engines.offline import run_streaming
from vift_ros.eval.cli import main as eval_main
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.train import TrainConfig, build_model, streaming_poses, train
from vift_ros.train.cli import build_parser, config_from_args
from vift_ros.train.cli import main as train_main
from vift_ros.train.data import build_data, cache_latents
from vift_ros.vision.preprocess import preprocess_image

TINY = dict(embed_dim=16, num_layers=1, nhead=2, dim_feedforward=32, inertial_dim=16)


@pytest.fixture(scope='module')
def short_root(tmp_path_factory, gray51_root) -> Path:
    """Frames 0-11 of 06 of ``gray51_root`` as a KITTI root: evaluation in a second, not several."""
    root = tmp_path_factory.mktemp('short')
    seq, frames = root / 'sequences' / '06', 12
    (seq / 'image_0').mkdir(parents=True)
    source = gray51_root / 'sequences' / '06'
    for i in range(frames):
        (seq / 'image_0' / f'{i:06d}.png').symlink_to(source / 'image_0' / f'{i:06d}.png')
    (seq / 'times.txt').write_text(''.join((source / 'times.txt').read_text().splitlines(True)[:frames]))
    (root / 'poses').mkdir()
    (root / 'poses' / '06.txt').write_text(
        ''.join((gray51_root / 'poses' / '06.txt').read_text().splitlines(True)[:frames]))
    (root / 'imus').mkdir()
    scipy.io.savemat(root / 'imus' / '06.mat', {'imu_data_interp': read_imu_mat(gray51_root / 'imus' / '06.mat')
                                                [:10 * (frames - 1) + 1]})
    return root


def assert_vift_eval_scores(checkpoint: Path, root: Path, sequence: str, out: Path) -> None:
    """The checkpoint loads and ``vift_eval --checkpoint`` scores it in both protocols."""
    assert eval_main(['--checkpoint', str(checkpoint), '--kitti-root', str(root), '--sequences', sequence,
                      '--out', str(out), '--no-baselines']) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    for protocol in ('sequences', 'offline_sequences'):
        assert metrics[protocol][sequence]['ate'] is not None
    assert (out / f'{sequence}.txt').is_file() and (out / f'{sequence}_offline.txt').is_file()


def inertial_config(tmp_path: Path, kitti_root: Path, name: str, **overrides) -> TrainConfig:
    values = dict(mode='inertial', kitti_root=str(kitti_root), out=str(tmp_path / name), train_sequences=('04',),
                  test_sequences=(), window=5, batch_size=32, epochs=3, lr=3e-3, scheduler='cosine',
                  data_init=True, threads=1, **TINY)
    values.update(overrides)
    return TrainConfig(**values)


def test_training_lowers_the_loss_with_rpmg(tmp_path, kitti_root):
    result = train(inertial_config(tmp_path, kitti_root, 'rpmg', loss='rpmg', epochs=4), progress=False)
    losses = [row['train_loss'] for row in result.history]
    assert losses[-1] < 0.7 * losses[0]
    assert result.history[-1]['val_loss'] < result.history[0]['val_loss']
    out = Path(result.out)
    for name in ('best.pt', 'last.pt', 'state.pt', 'history.csv', 'history.json', 'curves.png', 'config.json'):
        assert (out / name).is_file(), name
    model = load_checkpoint(out / 'best.pt')
    meta = model.metadata
    assert model.config.modality == 'inertial' and model.config.window == 5
    assert meta['best_epoch'] == result.best_epoch and meta['train_config']['loss'] == 'rpmg'
    assert meta['data']['train'] == {'04': [0, 244]} and meta['data']['val'] == {'04': [244, 271]}
    assert set(meta['val']) >= {'val_loss', 'val_t_rel', 'val_r_rel'}


def test_data_balanced_rpmg_trains(tmp_path, kitti_root):
    result = train(inertial_config(tmp_path, kitti_root, 'data', loss='data_rpmg', epochs=3), progress=False)
    losses = [row['train_loss'] for row in result.history]
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]


def test_resume_equals_uninterrupted_run(tmp_path, kitti_root):
    full = train(inertial_config(tmp_path, kitti_root, 'full', chunk=4), progress=False)
    cut = inertial_config(tmp_path, kitti_root, 'cut', chunk=4)
    train(cut, progress=False, stop_after=1)  # as if interrupted after the first epoch
    with pytest.raises(FileExistsError, match='--resume'):
        train(cut, progress=False)
    resumed = train(cut, resume=True, progress=False)
    a = torch.load(Path(full.out) / 'state.pt', weights_only=False)
    b = torch.load(Path(resumed.out) / 'state.pt', weights_only=False)
    for key, value in a['model'].items():
        torch.testing.assert_close(b['model'][key], value, atol=1e-6, rtol=0)
    assert [r['train_loss'] for r in resumed.history] == pytest.approx([r['train_loss'] for r in full.history],
                                                                       abs=1e-6)
    changed = inertial_config(tmp_path, kitti_root, 'cut', chunk=4, epochs=3, lr=1e-2)
    with pytest.raises(ValueError, match="differs from the saved run in \\['lr'\\]"):
        train(changed, resume=True, progress=False)


def test_ddp_two_processes_gloo(tmp_path, kitti_root):
    out = tmp_path / 'ddp'
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'MASTER_ADDR': '127.0.0.1'}
    command = [sys.executable, '-m', 'torch.distributed.run', '--nproc_per_node', '2', '--master_port',
               str(29500 + os.getpid() % 1000), '-m', 'vift_ros.train.cli', '--mode', 'inertial', '--kitti-root',
               str(kitti_root), '--out', str(out), '--train-sequences', '04', '--test-sequences', '--window', '5',
               '--epochs', '2', '--batch-size', '32', '--lr', '3e-3', '--no-progress', '--threads', '1',
               '--embed-dim', '16', '--num-layers', '1', '--nhead', '2', '--dim-feedforward', '32',
               '--inertial-dim', '16']
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    history = json.loads((out / 'history.json').read_text())
    assert len(history) == 2 and history[-1]['train_loss'] < history[0]['train_loss']
    assert history[0]['windows'] == (244 - 6) // 32 * 32  # both ranks' halves of every global batch
    assert load_checkpoint(out / 'last.pt').config.window == 5


def test_batched_streaming_equals_run_streaming(tmp_path, kitti_root):
    result = train(inertial_config(tmp_path, kitti_root, 'stream', epochs=1), progress=False)
    model = load_checkpoint(Path(result.out) / 'last.pt')
    seq = KittiSequence(kitti_root, '04', camera=None)
    np.testing.assert_allclose(streaming_poses(model, seq.imu, chunk=50), run_streaming(model, None, seq.imu),
                               atol=1e-5)
    assert_vift_eval_scores(Path(result.out) / 'last.pt', kitti_root, '04', tmp_path / 'eval')


def test_latent_mode_with_random_encoder_on_real_frames(tmp_path, gray51_root, short_root, capsys):
    out = tmp_path / 'latent'
    code = train_main(['--mode', 'latent', '--encoder', 'random', '--kitti-root', str(gray51_root), '--camera',
                       'image_0', '--train-sequences', '06', '01', '--test-sequences', '--out', str(out),
                       '--window', '5', '--epochs', '2', '--batch-size', '16', '--img-h', '64', '--img-w', '128',
                       '--no-progress', '--threads', '2'])
    assert code == 0
    assert 'best epoch' in capsys.readouterr().out
    model = load_checkpoint(out / 'best.pt')
    assert model.config.modality == 'visual_inertial' and model.metadata['train_config']['loss'] == 'rpmg'
    history = json.loads((out / 'history.json').read_text())
    assert history[-1]['train_loss'] < history[0]['train_loss']
    assert_vift_eval_scores(out / 'best.pt', short_root, '06', tmp_path / 'eval')


def test_end2end_smoke_on_real_frames(tmp_path, gray51_root, short_root):
    config = TrainConfig(mode='end2end', encoder='random', kitti_root=str(gray51_root), camera='image_0',
                         train_sequences=('06',), test_sequences=(), out=str(tmp_path / 'e2e'), window=2,
                         batch_size=4, epochs=1, epoch_fraction=0.2, img_h=64, img_w=128, loss='l1', threads=2,
                         **TINY)
    result = train(config, progress=False)
    assert np.isfinite(result.history[0]['train_loss']) and result.history[0]['windows'] == 8
    assert_vift_eval_scores(Path(result.out) / 'best.pt', short_root, '06', tmp_path / 'eval')


def test_cli_rejects_bad_options(capsys):
    with pytest.raises(SystemExit):
        train_main(['--mode', 'latent'])
    assert 'needs an encoder' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train_main(['--mode', 'inertial', '--train-sequences', '05', '--test-sequences', '05'])
    assert "both training and test" in capsys.readouterr().err


def test_mlp_baseline_ablation_in_latent_mode(tmp_path, gray51_root, short_root):
    config = TrainConfig(mode='latent', encoder='random', pose_net='mlp', kitti_root=str(gray51_root),
                         camera='image_0', train_sequences=('06',), test_sequences=(), out=str(tmp_path / 'mlp'),
                         window=1, batch_size=8, epochs=3, lr=1e-3, loss='l1', img_h=64, img_w=128, threads=2)
    result = train(config, progress=False)
    assert result.history[-1]['train_loss'] < result.history[0]['train_loss']
    saved = torch.load(Path(result.out) / 'best.pt', weights_only=True)
    assert saved['config']['pose_net'] == 'mlp' and 'pose_net.model.0.weight' in saved['state_dict']
    assert load_checkpoint(Path(result.out) / 'best.pt').config.pose_net == 'mlp'
    assert_vift_eval_scores(Path(result.out) / 'best.pt', short_root, '06', tmp_path / 'eval')


def every_other_row(imu: np.ndarray) -> np.ndarray:
    """Real IMU at 5 rows per frame interval (row 5 i at frame i): the input of a model with imu_len 6."""
    return imu[::2]


def test_streaming_poses_follow_the_model_imu_len(kitti_root):
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.inertial(imu_len=6, window=4, embed_dim=16, num_layers=1, nhead=2,
                                     dim_feedforward=32, inertial_dim=16)).eval()
    imu = every_other_row(KittiSequence(kitti_root, '04', camera=None).imu[:10 * 30 + 1])
    poses = streaming_poses(model, imu, chunk=7)
    assert poses.shape == (30, 6)
    np.testing.assert_allclose(poses, run_streaming(model, None, imu), atol=1e-5)


def test_cached_latents_follow_the_model_imu_len(gray51_root):
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.paper(imu_len=6, img_h=64, img_w=128, **TINY)).eval()
    seq = KittiSequence(gray51_root, '06', camera='image_0', frames=(0, 12))
    imu = every_other_row(seq.imu)
    frames = [preprocess_image(seq.load_image(i), 'mono8', size=(64, 128)) for i in range(seq.num_frames)]
    parts = [SimpleNamespace(name='06', imu=imu, num_frames=seq.num_frames, first_frame=0)]
    cache = cache_latents(model, parts, lambda name, frame: frames[frame], torch.device('cpu'), batch=4)
    with torch.inference_mode():
        expected = torch.cat([model.encode(torch.cat(frames[i:i + 2])[None], torch.from_numpy(
            imu[5 * i:5 * i + 6]).float()[None]) for i in range(seq.num_frames - 1)])
    assert cache['06'].shape == (11, model.latent_dim)
    torch.testing.assert_close(cache['06'], expected, atol=1e-5, rtol=0)


def test_latent_data_init_keeps_the_encoder_whose_latents_were_cached(tmp_path, gray51_root):
    out = tmp_path / 'latent'
    assert train_main(['--mode', 'latent', '--encoder', 'random', '--kitti-root', str(gray51_root), '--camera',
                       'image_0', '--train-sequences', '06', '--test-sequences', '--out', str(out), '--window', '3',
                       '--epochs', '1', '--batch-size', '16', '--img-h', '64', '--img-w', '128', '--data-init',
                       '--no-progress', '--threads', '1', *sum(([f'--{k.replace("_", "-")}', str(v)]
                                                                for k, v in TINY.items()), [])]) == 0
    config = TrainConfig.from_dict(json.loads((out / 'config.json').read_text()))
    torch.manual_seed(config.seed)
    cached_with = build_model(config).feature_net.state_dict()
    saved = load_checkpoint(out / 'best.pt')
    assert saved.metadata['train_config']['data_init']
    for key, value in saved.feature_net.state_dict().items():
        torch.testing.assert_close(value, cached_with[key], msg=key)


def test_image_cache_is_the_test_time_preprocessing(gray51_root):
    from vift_ros.train.data import ImageCache
    reader = KittiSequence(gray51_root, '06', camera='image_0', frames=(3, 9))
    cache = ImageCache({'06': reader}, (64, 208))
    for frame in (3, 8):
        expected = preprocess_image(reader.load_image(frame - 3), 'mono8', size=(64, 208))
        assert torch.equal(cache('06', frame), expected)
    assert torch.equal(cache.clip('06', 4, 7)[1], cache('06', 5))


def test_lite_visual_only_end2end_in_chunks_streams_like_the_engine(tmp_path, gray51_root, short_root):
    """The visual-only ablation of the lite model, trained end to end in runs of consecutive windows with
    photometric jitter; the validation's batched streaming equals run_streaming on the real frames."""
    config = TrainConfig(mode='end2end', encoder='random', kitti_root=str(gray51_root), camera='image_0',
                         train_sequences=('06',), test_sequences=(), out=str(tmp_path / 'visual'), window=3,
                         batch_size=4, chunk=2, epochs=1, img_h=64, img_w=208, encoder_width=0.25, use_imu=False,
                         augment=True, data_init=True, loss='l1', threads=2, **TINY)
    result = train(config, progress=False)
    assert np.isfinite(result.history[0]['train_loss']) and result.history[0]['windows'] % 4 == 0
    model = load_checkpoint(Path(result.out) / 'best.pt')
    assert model.config.modality == 'visual' and model.config.encoder_width == 0.25
    reader = KittiSequence(gray51_root, '06', camera='image_0', frames=(0, 14))
    images = torch.stack([preprocess_image(reader.load_image(i), 'mono8', size=(64, 208)) for i in range(14)])
    frames = [reader.load_image(i) for i in range(14)]
    np.testing.assert_allclose(streaming_poses(model, reader.imu, chunk=5, images=images, pairs=4),
                               run_streaming(model, frames, reader.imu), atol=1e-5)
    assert_vift_eval_scores(Path(result.out) / 'best.pt', short_root, '06', tmp_path / 'eval')


def test_chunked_end2end_batches_hold_the_same_windows(gray51_root):
    """A run of ``chunk`` consecutive windows encodes each frame pair once and cuts the same windows, images
    included, as gathering the windows one by one."""
    from vift_ros.data.windows import unfold_windows
    from vift_ros.train.loop import WindowModel, dataset_batch
    config = TrainConfig(mode='end2end', encoder='random', kitti_root=str(gray51_root), camera='image_0',
                         train_sequences=('06',), test_sequences=(), window=3, batch_size=4, chunk=2,
                         img_h=64, img_w=208, encoder_width=0.25, **TINY)
    data = build_data(config)
    model = build_model(config).eval()
    wrapped = WindowModel(model, 'end2end')
    first = data.train.chunk_starts(2)[[0, 5]]
    chunked = dataset_batch(data.train, first, 'end2end', chunk=2)
    single = dataset_batch(data.train, np.stack([first, first + 1], axis=1).ravel(), 'end2end')
    assert chunked['images'].shape == (2, 3 + 2, 3, 64, 208)
    np.testing.assert_array_equal(unfold_windows(chunked['images'][:, 1:], 3).numpy(),
                                  single['images'][:, 1:].numpy())
    with torch.no_grad():
        torch.testing.assert_close(wrapped(chunked), wrapped(single), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(chunked['gt'], single['gt'])


def test_cli_lite_and_visual_only_options(capsys):
    with pytest.raises(SystemExit):
        train_main(['--mode', 'end2end', '--encoder', 'random', '--lite', '--img-h', '32'])
    assert '--lite sets the encoder width and image size: drop --img-h' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train_main(['--mode', 'inertial', '--no-imu'])
    assert 'use_imu=False (the visual-only model) needs an image mode' in capsys.readouterr().err


def test_head_init_scatters_the_first_outputs_like_the_poses(gray51_root):
    """Without head_init the first outputs spread by ~0.3 rad per frame; with it by about the data's own spread."""
    from vift_ros.geometry import matrix_to_pose6, relative_poses
    from vift_ros.train.loop import data_init
    config = TrainConfig(mode='end2end', encoder='random', kitti_root=str(gray51_root), camera='image_0',
                         train_sequences=('06',), test_sequences=(), img_h=64, img_w=208, encoder_width=0.25,
                         data_init=True, head_init=True)
    data = build_data(config)
    gt = matrix_to_pose6(relative_poses(data.train.sequences[0].poses))
    latents = torch.randn(8, 10, 768)
    spread = {}
    for head in (False, True):
        torch.manual_seed(0)
        model = build_model(config).eval()
        stats = data_init(model, data.train.sequences, head=head)
        with torch.no_grad():
            spread[head] = model.poses(latents).std(dim=(0, 1)).numpy()
    assert np.all(spread[False][:3] > 0.05) and np.all(spread[True][:3] < 0.05)
    np.testing.assert_allclose(stats['pose_std'], gt.std(axis=0), rtol=1e-6)
    with pytest.raises(ValueError, match='head_init .* needs data_init'):
        TrainConfig(mode='inertial', head_init=True)


def test_speed_weighted_training_learns_and_is_recorded(tmp_path, kitti_root):
    """--speed-weight wraps the run's loss (training and validation) and is kept in the checkpoint's config."""
    result = train(inertial_config(tmp_path, kitti_root, 'speed', loss='l1', speed_weight=0.1, epochs=3),
                   progress=False)
    losses = [row['train_loss'] for row in result.history]
    assert losses[-1] < 0.7 * losses[0]
    assert load_checkpoint(Path(result.out) / 'best.pt').metadata['train_config']['speed_weight'] == 0.1
    with pytest.raises(ValueError, match='speed_weight .* must be > 0'):
        TrainConfig(mode='inertial', speed_weight=0.0)


def test_qat_int4_validates_the_model_that_int4_storage_restores(tmp_path, gray51_root):
    """A latent run started (--init) from a trained run and trained through the int4 rounding (--qat int4) with
    lr 0 keeps its weights; its validation is that of its checkpoint stored as int4 and loaded again (scored by a
    third run started from that file), not that of the float weights."""
    base = dict(mode='latent', encoder='random', kitti_root=str(gray51_root), camera='image_0',
                train_sequences=('06',), test_sequences=(), window=5, batch_size=16, epochs=1, img_h=64, img_w=128,
                threads=2)
    plain = train(TrainConfig(out=str(tmp_path / 'plain'), lr=1e-4, **base), progress=False)
    qat = train(TrainConfig(out=str(tmp_path / 'qat'), lr=0.0, init=str(tmp_path / 'plain' / 'best.pt'), qat='int4',
                            **base), progress=False)
    masters = load_checkpoint(tmp_path / 'qat' / 'best.pt')
    for key, value in plain.model.state_dict().items():
        if key.startswith('pose_net.'):  # lr 0: the trained weights are kept, as floats
            assert torch.equal(masters.state_dict()[key], value), key
    stored = save_checkpoint(tmp_path / 'int4.pt', masters, storage='int4')
    scored = train(TrainConfig(out=str(tmp_path / 'scored'), lr=0.0, init=str(stored), **base), progress=False)
    qat_val, plain_val = qat.history[0]['val_loss'], plain.history[0]['val_loss']
    assert scored.history[0]['val_loss'] == pytest.approx(qat_val, rel=1e-5)
    assert abs(qat_val - plain_val) > 1e-4 * abs(plain_val)  # the rounding shows in the validation


def test_init_and_qat_are_checked():
    with pytest.raises(ValueError, match="qat must be one of"):
        TrainConfig(mode='latent', encoder='random', qat='int3')
    with pytest.raises(ValueError, match='qat trains the pose network on frozen encoders: it needs mode latent'):
        TrainConfig(mode='inertial', qat='int4')
    with pytest.raises(ValueError, match='init starts from trained weights, data_init from new ones'):
        TrainConfig(mode='inertial', init='run/best.pt', data_init=True)


def test_pairs_mode_pretrains_the_encoders_that_the_latent_stage_takes(tmp_path, gray51_root):
    """Mode pairs trains the encoders and a linear pair head (kept in the run state, not the checkpoint) on single
    frame pairs; the loss falls, the validation chains the head's pair poses, and a latent run with the checkpoint
    as --encoder starts from exactly those encoders."""
    from vift_ros.train.loop import STATE_FILE, WindowModel, dataset_batch
    from vift_ros.train.pairs import PairHead, pair_poses
    base = dict(encoder='random', kitti_root=str(gray51_root), camera='image_0', train_sequences=('06',),
                test_sequences=(), img_h=64, img_w=208, encoder_width=0.25, threads=2)
    result = train(TrainConfig(mode='pairs', out=str(tmp_path / 'pairs'), window=1, batch_size=8, epochs=4, lr=1e-3,
                               weight_decay=1e-4, scheduler='constant', data_init=True, augment=True, **base),
                   progress=False)
    losses = [row['train_loss'] for row in result.history]
    assert losses[-1] < losses[0]
    pretrained = load_checkpoint(tmp_path / 'pairs' / 'last.pt')
    assert pretrained.metadata['mode'] == 'pairs' and pretrained.metadata['random_pose_net']
    assert not any(key.startswith('head.') for key in pretrained.state_dict())
    state = torch.load(tmp_path / 'pairs' / STATE_FILE, weights_only=False)
    data = build_data(TrainConfig(mode='pairs', window=1, **base))
    head = PairHead.for_sequences(pretrained.latent_dim, data.train.sequences)
    head.load_state_dict(state['head'])
    wrapped = WindowModel(pretrained, 'pairs', head).eval()
    seq = data.val_sequences[0]
    images = data.images.clip(seq.name, seq.first_frame, seq.first_frame + seq.num_frames)
    batch = dataset_batch(data.val, np.arange(len(data.val)), 'pairs')
    with torch.no_grad():
        # windows drop the last pair of a sequence, as upstream's
        np.testing.assert_allclose(pair_poses(pretrained, head, seq.imu, images, pairs=2)[:len(data.val)],
                                   wrapped(batch)[:, 0].double().numpy(), atol=1e-5)
    base['encoder'] = str(tmp_path / 'pairs' / 'last.pt')
    latent = build_model(TrainConfig(mode='latent', window=5, **base))
    for key, value in pretrained.feature_net.state_dict().items():
        assert torch.equal(latent.feature_net.state_dict()[key], value), key


def test_pairs_mode_is_checked(capsys):
    with pytest.raises(ValueError, match='mode pairs trains on single frame pairs: window must be 1, got 10'):
        TrainConfig(mode='pairs', encoder='random', window=10)
    with pytest.raises(ValueError, match='chunk 2 needs mode inertial or end2end'):
        TrainConfig(mode='pairs', encoder='random', window=1, chunk=2, batch_size=4)
    assert TrainConfig(mode='pairs', encoder='random', window=1, use_imu=False).modality == 'visual'
    with pytest.raises(SystemExit):
        train_main(['--mode', 'pairs', '--lite'])
    assert 'needs an encoder' in capsys.readouterr().err


def test_drop_imu_zeroes_the_inertial_half_of_training_latents(tmp_path, gray51_root):
    """Modality dropout: a batch's ``imu_keep`` mask zeroes the inertial half of the latents it marks (the pose
    network then sees only the visual half there); the mask drops at the asked rate; a pairs run trains with it."""
    from vift_ros.train.data import imu_keep
    from vift_ros.train.loop import WindowModel
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.paper(window=4, img_h=64, img_w=128, **TINY)).eval()
    latents = torch.randn(3, 4, model.latent_dim)
    visual_only = torch.cat([latents[..., :model.config.visual_dim],
                             torch.zeros_like(latents[..., model.config.visual_dim:])], dim=-1)
    wrapped = WindowModel(model, 'latent')
    with torch.no_grad():
        kept = wrapped({'latents': latents, 'imu_keep': torch.ones(3, 4, 1)})
        dropped = wrapped({'latents': latents, 'imu_keep': torch.zeros(3, 4, 1)})
        torch.testing.assert_close(kept, model.poses(latents))
        torch.testing.assert_close(dropped, model.poses(visual_only))
    assert not torch.allclose(kept, dropped)
    mask = imu_keep((1000, 10), 0.3, torch.Generator().manual_seed(0))
    assert mask.shape == (1000, 10, 1) and set(mask.unique().tolist()) == {0.0, 1.0}
    assert abs(float(mask.mean()) - 0.7) < 0.02
    result = train(TrainConfig(mode='pairs', encoder='random', kitti_root=str(gray51_root), camera='image_0',
                               train_sequences=('06',), test_sequences=(), out=str(tmp_path / 'drop'), window=1,
                               batch_size=8, epochs=1, img_h=64, img_w=208, encoder_width=0.25, drop_imu=0.5,
                               threads=2), progress=False)
    assert np.isfinite(result.history[0]['train_loss'])
    for bad, message in (({'drop_imu': 1.0}, r'drop_imu must be in \[0, 1\)'),
                         ({'drop_imu': 0.5, 'use_imu': False}, 'drop_imu zeroes the inertial half')):
        with pytest.raises(ValueError, match=message):
            TrainConfig(mode='latent', encoder='random', **bad)


def test_visual_only_pairs_then_latent_stage(tmp_path, gray51_root, short_root):
    """The visual-only ablation of the two stages: pairs without the IMU, then the latent stage on its encoder."""
    base = dict(kitti_root=str(gray51_root), camera='image_0', train_sequences=('06',), test_sequences=(), img_h=64,
                img_w=208, encoder_width=0.25, use_imu=False, threads=2, **TINY)
    train(TrainConfig(mode='pairs', encoder='random', out=str(tmp_path / 'pairs'), window=1, batch_size=8, epochs=1,
                      **base), progress=False)
    result = train(TrainConfig(mode='latent', encoder=str(tmp_path / 'pairs' / 'last.pt'), out=str(tmp_path / 'pose'),
                               window=3, batch_size=8, epochs=1, **base), progress=False)
    assert result.model.config.modality == 'visual' and np.isfinite(result.history[0]['val_loss'])
    assert_vift_eval_scores(Path(result.out) / 'best.pt', short_root, '06', tmp_path / 'eval')


def test_latent_validation_streams_the_cached_latents_as_the_node_streams_images(gray51_root):
    """Latent mode's validation trajectory (rolling windows over the cached latents of a tail) equals
    run_streaming of the same model on the tail's real frames, so val_t_rel can select latent runs too."""
    from vift_ros.train.loop import WindowModel, val_trajectory
    config = TrainConfig(mode='latent', encoder='random', kitti_root=str(gray51_root), camera='image_0',
                         train_sequences=('06',), test_sequences=(), window=3, val_fraction=0.3, img_h=64, img_w=208,
                         encoder_width=0.25, **TINY)
    model = build_model(config).eval()
    data = build_data(config, latent_model=model)
    seq = data.val_sequences[0]
    reader = KittiSequence(gray51_root, '06', camera='image_0', frames=(seq.first_frame,
                                                                        seq.first_frame + seq.num_frames))
    frames = [reader.load_image(i) for i in range(reader.num_frames)]
    np.testing.assert_allclose(val_trajectory(model, WindowModel(model, 'latent'), data, seq, 'latent'),
                               run_streaming(model, frames, reader.imu), atol=1e-5)


def test_standstills_repeat_frames_at_rest_in_the_training_data(tmp_path, gray51_root):
    """Synthetic stops: each repeated frame shows its original image, its relative pose is the identity, the
    inserted share is as asked; the training split gets them, the validation tails do not; a visual-only pairs run
    trains on them, and the IMU modes refuse them."""
    from vift_ros.data.windows import SequenceArrays
    from vift_ros.geometry import relative_poses
    from vift_ros.train.data import with_standstills
    n = 400
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = 0.8 * np.arange(n)
    seq = SequenceArrays('00@0', np.random.default_rng(0).normal(size=(10 * (n - 1) + 1, 6)), poses,
                         0.1 * np.arange(n), first_frame=0)
    stopped, shown = with_standstills(seq, 0.1, np.random.default_rng(1))
    assert stopped.num_frames == len(shown) and abs(stopped.num_frames - n / 0.9) <= 1
    np.testing.assert_array_equal(np.unique(shown), np.arange(n))  # every frame is still there, in order
    assert np.all(np.diff(shown) >= 0)
    step = relative_poses(stopped.poses)[:, 2, 3]
    np.testing.assert_array_equal(step == 0, np.diff(shown) == 0)  # at rest exactly where a frame repeats
    np.testing.assert_allclose(stopped.poses, poses[shown])
    assert np.all(np.diff(stopped.times) > 0)
    config = TrainConfig(mode='pairs', encoder='random', kitti_root=str(gray51_root), camera='image_0',
                         train_sequences=('06',), test_sequences=(), out=str(tmp_path / 'stops'), window=1,
                         batch_size=8, epochs=1, img_h=64, img_w=208, encoder_width=0.25, use_imu=False,
                         standstills=0.2, threads=2)
    data = build_data(config)
    head = data.train.sequences[0]
    assert data.described['standstill_frames'] == head.num_frames - (data.described['train']['06'][1]
                                                                     - data.described['train']['06'][0]) > 0

    def at_rest(windows) -> np.ndarray:
        return np.all(np.abs(windows.batch(np.arange(len(windows)))['gt'][:, 0].numpy()) < 1e-6, axis=1)
    rest = np.nonzero(at_rest(data.train))[0]
    assert len(rest) == data.described['standstill_frames']
    images = data.train[int(rest[0])]['images']
    torch.testing.assert_close(images[0], images[1])  # the same picture twice
    assert not np.any(at_rest(data.val))
    result = train(config, progress=False)
    assert np.isfinite(result.history[0]['train_loss'])
    with pytest.raises(ValueError, match='standstills repeat frames'):
        TrainConfig(mode='pairs', encoder='random', window=1, standstills=0.1)
    with pytest.raises(ValueError, match=r'standstills must be in \[0, 1\)'):
        TrainConfig(mode='pairs', encoder='random', window=1, use_imu=False, standstills=1.0)


def test_more_roots_add_each_worlds_sequences_under_their_own_names(tmp_path, gray51_root, short_root):
    """``more_roots``: the training set holds every root's sequences, each named by its root and read from it
    (images included), each with its own validation tail; the option survives the config round trip and the CLI."""
    from PIL import Image
    world = tmp_path / 'world'  # short_root with every picture inverted: another "world" along the same path
    shutil.copytree(short_root, world, symlinks=False)
    for path in sorted((world / 'sequences' / '06' / 'image_0').glob('*.png')):
        pixels = np.asarray(Image.open(path))
        path.unlink()
        Image.fromarray(255 - pixels).save(path)
    config = TrainConfig(mode='pairs', encoder='random', kitti_root=str(gray51_root), more_roots=(str(world),),
                         camera='image_0', train_sequences=('06',), test_sequences=(), out=str(tmp_path / 'run'),
                         window=1, batch_size=8, epochs=1, img_h=64, img_w=208, encoder_width=0.25, use_imu=False,
                         threads=2)
    data = build_data(config)
    assert data.described['more_roots'] == [str(world)]
    assert sorted(data.described['train']) == sorted(data.described['val']) == ['06', '06-w1']
    assert data.described['val']['06-w1'][1] == 12 and data.described['val']['06'][1] == 51
    frame = 3
    for name, root in (('06', gray51_root), ('06-w1', world)):
        expected = preprocess_image(np.asarray(Image.open(root / 'sequences' / '06' / 'image_0' / f'{frame:06d}.png')),
                                    'mono8', (64, 208))
        torch.testing.assert_close(data.images(name, frame), expected)
    assert TrainConfig.from_dict(config.to_dict()) == config
    result = train(config, progress=False)
    assert np.isfinite(result.history[0]['train_loss'])
    args = build_parser().parse_args(['--mode', 'pairs', '--encoder', 'random', '--more-roots', 'a', 'b'])
    assert config_from_args(args).more_roots == ('a', 'b')
