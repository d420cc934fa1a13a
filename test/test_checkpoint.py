"""Checkpoints: the published Visual-Selective-VIO / VIFT files through load_official, our own format, load_model."""
from __future__ import annotations

import functools
import re
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from test_model import randomise_batch_norms, vift_pose_shapes, vsvio_feature_shapes

import vift_ros.checkpoints
from vift_ros.checkpoints import CheckpointError, load_checkpoint, load_model, load_official, save_checkpoint
from vift_ros.checkpoints import table as checkpoint_module
from vift_ros.model import VIFT, VIFTConfig

POSE_NET = {  # VSVIO's LSTM pose head and policy net: present in the file, not used by VIFT (docs/conventions.md §3)
    'Pose_net.rnn.weight_ih_l0': (4096, 768), 'Pose_net.rnn.weight_hh_l0': (4096, 1024),
    'Pose_net.rnn.bias_ih_l0': (4096,), 'Pose_net.rnn.bias_hh_l0': (4096,),
    'Pose_net.rnn.weight_ih_l1': (4096, 1024), 'Pose_net.rnn.weight_hh_l1': (4096, 1024),
    'Pose_net.rnn.bias_ih_l1': (4096,), 'Pose_net.rnn.bias_hh_l1': (4096,),
    'Pose_net.regressor.0.weight': (128, 1024), 'Pose_net.regressor.0.bias': (128,),
    'Pose_net.regressor.2.weight': (6, 128), 'Pose_net.regressor.2.bias': (6,),
    'Policy_net.net.0.weight': (256, 1280), 'Policy_net.net.0.bias': (256,),
    'Policy_net.net.3.weight': (32, 256), 'Policy_net.net.3.bias': (32,),
    'Policy_net.net.6.weight': (2, 32), 'Policy_net.net.6.bias': (2,),
    **{f'Policy_net.net.{i}.{entry}': (() if entry == 'num_batches_tracked' else (n,))
       for i, n in ((2, 256), (5, 32)) for entry in ('weight', 'bias', 'running_mean', 'running_var',
                                                     'num_batches_tracked')},
}


def placeholder(shape: tuple[int, ...]) -> torch.Tensor:
    """A tensor of ``shape`` that torch.save stores in a few bytes (a broadcast view of one element)."""
    return torch.zeros(1).reshape((1,) * len(shape)).expand(shape) if shape else torch.tensor(0)


def vsvio_file(feature_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A full 107-key DeepVIO state dict: our Feature_net tensors plus Pose_net / Policy_net of the listed shapes."""
    state = {f'Feature_net.{k}': v for k, v in feature_state.items()}
    state.update({k: placeholder(shape) for k, shape in POSE_NET.items()})
    assert len(state) == 107
    return state


def lightning_checkpoint(pose_state: dict[str, torch.Tensor], **extra) -> dict:
    """The layout of a VIFT Lightning .ckpt with only plain (weights_only-loadable) Python values around it."""
    return {
        'epoch': 199, 'global_step': 27000, 'pytorch-lightning_version': '2.4.0',
        'state_dict': {f'net.{k}': v for k, v in pose_state.items()},
        'loops': {'fit_loop': {'state_dict': {}, 'epoch_progress': {'total': {'ready': 200}}}},
        'callbacks': {"ModelCheckpoint{'monitor': 'val/loss', 'mode': 'min'}": {
            'best_model_score': torch.tensor(0.0123), 'best_model_path': 'checkpoints/epoch_199.ckpt'}},
        'optimizer_states': [{'state': {0: {'step': torch.tensor(27000.0), 'exp_avg': torch.zeros(3)}},
                              'param_groups': [{'lr': 1e-4, 'betas': (0.9, 0.999), 'weight_decay': 0.01,
                                                'params': [0]}]}],
        'lr_schedulers': [{'T_0': 25, 'T_mult': 1, 'eta_min': 0, 'base_lrs': [1e-4], 'last_epoch': 199}],
        'hparams_name': 'kwargs', 'hyper_parameters': {'compile': False, **extra},
    }


def light_pose_state(source: VIFT) -> dict[str, torch.Tensor]:
    """The source pose transformer's keys with placeholders for the matrices and the real (small) vectors."""
    return {k: v if v.ndim == 1 else placeholder(v.shape) for k, v in source.pose_net.state_dict().items()}


@pytest.fixture(scope='module')
def source_model() -> VIFT:
    torch.manual_seed(7)
    model = VIFT(VIFTConfig.paper(window=10))
    randomise_batch_norms(model, seed=8)
    return model.eval()


@pytest.fixture(scope='module')
def official_files(source_model, tmp_path_factory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp('official')
    encoder, pose = folder / 'vf_512_if_256_3e-05.model', folder / 'epoch_199.ckpt'
    torch.save(vsvio_file(source_model.feature_net.state_dict()), encoder)
    torch.save(lightning_checkpoint(source_model.pose_net.state_dict()), pose)
    return encoder, pose


@pytest.fixture(scope='module')
def shapes_only_encoder(tmp_path_factory) -> dict[str, torch.Tensor]:
    """A 107-key VSVIO state dict of placeholder tensors, for error tests (small files)."""
    return {k: placeholder(shape) for k, shape in {**vsvio_feature_shapes(), **POSE_NET}.items()}


def test_load_official_loads_the_published_key_layout(source_model, official_files):
    encoder, pose = official_files
    model = load_official(encoder, pose)
    assert not model.training and model.config.window == 10
    expected = source_model.state_dict()
    loaded = model.state_dict()
    assert loaded.keys() == expected.keys() and all(v.device.type == 'cpu' for v in loaded.values())
    assert all(torch.equal(loaded[k], expected[k]) for k in expected)
    assert model.feature_net.conv1[1].num_batches_tracked.item() == 1234
    latents = torch.randn(1, 10, 768)
    with torch.no_grad():
        torch.testing.assert_close(model.poses(latents), source_model.poses(latents), atol=0, rtol=0)
        imu = torch.randn(2, 11, 6)
        torch.testing.assert_close(model.feature_net.inertial_encoder(imu),
                                   source_model.feature_net.inertial_encoder(imu), atol=0, rtol=0)
    assert model.metadata['source'] == 'official' and model.metadata['epoch'] == 199
    assert model.metadata['random_pose_net'] is False and model.metadata['pose'] == str(pose)


def test_load_official_without_pose_checkpoint_keeps_seeded_pose_weights(official_files):
    encoder, _ = official_files
    first, second = load_official(encoder), load_official(encoder, window=11)
    assert first.metadata['random_pose_net'] is True and first.metadata['pose'] is None
    assert first.config.window == 10 and second.config.window == 11
    assert torch.equal(first.pose_net.fc1[0].weight, second.pose_net.fc1[0].weight)


def test_missing_unexpected_and_misshaped_encoder_keys_are_named(shapes_only_encoder, tmp_path):
    state = dict(shapes_only_encoder)
    del state['Feature_net.conv3_1.1.running_var']
    state['Feature_net.conv7.0.weight'] = placeholder((8, 8, 3, 3))
    state['Feature_net.visual_head.weight'] = placeholder((512, 16384))
    path = tmp_path / 'broken.model'
    torch.save(state, path)
    with pytest.raises(CheckpointError) as error:
        load_official(path)
    message = str(error.value)
    assert str(path) in message and '3 problems' in message
    assert 'missing Feature_net.conv3_1.1.running_var (expected shape (256,))' in message
    assert 'unexpected Feature_net.conv7.0.weight (shape (8, 8, 3, 3))' in message
    assert 'Feature_net.visual_head.weight has shape (512, 16384), expected (512, 32768)' in message


def test_encoder_file_without_feature_net_keys_is_refused(tmp_path):
    path = tmp_path / 'other.model'
    torch.save({'encoder.weight': torch.zeros(2)}, path)
    with pytest.raises(CheckpointError, match=r'has no Feature_net\.\* keys \(first keys: encoder\.weight\)'):
        load_official(path)


def test_module_prefix_is_stripped_with_a_warning(shapes_only_encoder, tmp_path):
    path = tmp_path / 'dataparallel.model'
    torch.save({f'module.{k}': v for k, v in shapes_only_encoder.items()}, path)
    with pytest.warns(UserWarning, match="outer 'module.' prefix"):
        model = load_official(path)
    assert model.metadata['encoder_prefix_stripped'] == 'module.'


def test_pose_checkpoint_key_problems_are_named(shapes_only_encoder, source_model, tmp_path):
    encoder = tmp_path / 'enc.model'
    torch.save(shapes_only_encoder, encoder)
    pose_state = {k: placeholder(v.shape) for k, v in source_model.pose_net.state_dict().items()}
    del pose_state['fc2.2.bias']
    pose_state['transformer_encoder.layers.0.linear1.weight'] = placeholder((256, 768))
    pose = tmp_path / 'bad.ckpt'
    torch.save(lightning_checkpoint(pose_state), pose)
    with pytest.raises(CheckpointError) as error:
        load_official(encoder, pose)
    message = str(error.value)
    assert 'missing net.fc2.2.bias (expected shape (6,))' in message
    assert 'net.transformer_encoder.layers.0.linear1.weight has shape (256, 768), expected (128, 768)' in message
    assert 'config=VIFTConfig.paper' in message
    no_net = tmp_path / 'no_net.ckpt'
    torch.save({'state_dict': {'model.fc1.0.weight': torch.zeros(2)}}, no_net)
    with pytest.raises(CheckpointError, match=r"has no 'state_dict' with net\.\* keys"):
        load_official(encoder, no_net)


def test_ablation_checkpoint_loads_with_a_matching_config(shapes_only_encoder, tmp_path):
    encoder, pose = tmp_path / 'enc.model', tmp_path / 'ff256.ckpt'
    torch.save(shapes_only_encoder, encoder)
    shapes = vift_pose_shapes(ff=256)
    torch.save(lightning_checkpoint({k[len('net.'):]: placeholder(s) for k, s in shapes.items()}), pose)
    model = load_official(encoder, pose, config=VIFTConfig.paper(window=10, dim_feedforward=256))
    assert model.pose_net.transformer_encoder.layers[3].linear1.weight.shape == (256, 768)


def test_pickle_needing_checkpoint_is_refused_unless_allowed(shapes_only_encoder, source_model, tmp_path):
    encoder, pose = tmp_path / 'enc.model', tmp_path / 'hydra.ckpt'
    torch.save(shapes_only_encoder, encoder)
    optimizer = functools.partial(torch.optim.AdamW, lr=1e-4)
    torch.save(lightning_checkpoint(light_pose_state(source_model), optimizer=optimizer), pose)
    with pytest.raises(CheckpointError) as error:
        load_official(encoder, pose)
    message = str(error.value)
    assert 'needs arbitrary unpickling' in message and 'functools.partial' in message
    assert 'allow_pickle=True' in message and str(pose) in message
    model = load_official(encoder, pose, allow_pickle=True)
    assert torch.equal(model.pose_net.fc2[2].bias, source_model.pose_net.fc2[2].bias)


def test_allow_pickle_tolerates_classes_that_cannot_be_imported(shapes_only_encoder, source_model, tmp_path,
                                                                monkeypatch):
    """VIFT pickles objects of its own ``src.*`` package (criterion, tester) into hyper_parameters."""
    package = tmp_path / 'fake_vift_src'
    package.mkdir()
    (package / '__init__.py').write_text('')
    (package / 'weighted_loss.py').write_text(textwrap.dedent('''
        import torch
        class RPMGPoseLoss(torch.nn.Module):
            def __init__(self, angle_weight):
                super().__init__()
                self.angle_weight = angle_weight
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    from fake_vift_src.weighted_loss import RPMGPoseLoss
    pose = tmp_path / 'vift.ckpt'
    torch.save(lightning_checkpoint(light_pose_state(source_model), criterion=RPMGPoseLoss(40)), pose)
    monkeypatch.delitem(sys.modules, 'fake_vift_src.weighted_loss')
    monkeypatch.delitem(sys.modules, 'fake_vift_src')
    (package / 'weighted_loss.py').unlink()
    encoder = tmp_path / 'enc.model'
    torch.save(shapes_only_encoder, encoder)
    with pytest.raises(CheckpointError, match='fake_vift_src.weighted_loss.RPMGPoseLoss'):
        load_official(encoder, pose)
    model = load_official(encoder, pose, allow_pickle=True)
    assert torch.equal(model.pose_net.fc1[0].bias, source_model.pose_net.fc1[0].bias)


def test_unreadable_and_missing_files(tmp_path):
    garbage = tmp_path / 'garbage.model'
    garbage.write_bytes(b'not a torch file at all')
    with pytest.raises(CheckpointError, match='garbage.model is not a readable torch file'):
        load_official(garbage)
    with pytest.raises(CheckpointError, match='encoder file not found: .*nothing.model'):
        load_official(tmp_path / 'nothing.model')
    with pytest.raises(CheckpointError, match='checkpoint not found'):
        load_checkpoint(tmp_path / 'nothing.pt')


@pytest.mark.parametrize('config', [VIFTConfig.paper(img_h=64, img_w=128, embed_dim=64, nhead=4, num_layers=2),
                                    VIFTConfig.inertial(embed_dim=32, nhead=2, num_layers=1, window=5)],
                         ids=['visual_inertial', 'inertial'])
def test_save_load_round_trip_gives_identical_outputs(config, tmp_path):
    torch.manual_seed(3)
    model = VIFT(config)
    randomise_batch_norms(model, seed=4)
    model.eval().metadata = {'trained_on': ['00', '01']}
    path = save_checkpoint(tmp_path / 'sub' / 'model.pt', model, {'metrics': {'t_rel': 2.5}, 'epochs': 3})
    assert sorted(p.name for p in path.parent.iterdir()) == ['model.pt']
    loaded = load_checkpoint(path)
    assert loaded.config == config and not loaded.training
    assert loaded.metadata == {'trained_on': ['00', '01'], 'metrics': {'t_rel': 2.5}, 'epochs': 3,
                               'checkpoint': str(path)}
    pair = torch.rand(2, 6, config.img_h, config.img_w) - 0.5
    imu = torch.randn(2, 11, 6)
    with torch.no_grad():
        torch.testing.assert_close(loaded.encode(pair, imu), model.encode(pair, imu), atol=0, rtol=0)
        latents = torch.randn(1, 5, config.latent_dim)
        torch.testing.assert_close(loaded.poses(latents), model.poses(latents), atol=0, rtol=0)


def test_save_is_atomic_and_metadata_must_be_plain(tmp_path, monkeypatch):
    model = VIFT(VIFTConfig.inertial(embed_dim=32, nhead=2, num_layers=1))
    path = save_checkpoint(tmp_path / 'model.pt', model, {'note': 'first'})
    before = path.read_bytes()

    def failing_save(*args, **kwargs):
        raise OSError('disk full')
    monkeypatch.setattr(checkpoint_module.torch, 'save', failing_save)
    with pytest.raises(OSError, match='disk full'):
        save_checkpoint(path, model, {'note': 'second'})
    monkeypatch.undo()
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ['model.pt']
    with pytest.raises(TypeError, match=r"metadata\['bad'\]\[1\] is a object"):
        save_checkpoint(tmp_path / 'other.pt', model, {'bad': [1, object()]})
    assert not (tmp_path / 'other.pt').exists()


def test_malformed_checkpoints_are_named(tmp_path):
    model = VIFT(VIFTConfig.inertial(embed_dim=32, nhead=2, num_layers=1))
    good = torch.load(save_checkpoint(tmp_path / 'good.pt', model), weights_only=True)
    cases = {
        'no_marker': ({'state_dict': good['state_dict']}, "not a vift_ros checkpoint .*use load_official"),
        'future': ({**good, 'version': 99}, 'format version 99; this vift_ros reads versions 1..3'),
        'no_config': ({k: v for k, v in good.items() if k != 'config'}, "'config' is missing or not a dict"),
        'bad_config': ({**good, 'config': {**good['config'], 'nhead': 0}}, "invalid 'config'.*nhead"),
        'missing_key': ({**good, 'state_dict': {k: v for k, v in good['state_dict'].items()
                                                if k != 'pose_net.fc1.0.bias'}},
                        r'missing pose_net\.fc1\.0\.bias \(expected shape \(32,\)\)'),
    }
    for name, (payload, pattern) in cases.items():
        torch.save(payload, tmp_path / f'{name}.pt')
        with pytest.raises(CheckpointError, match=pattern):
            load_checkpoint(tmp_path / f'{name}.pt')


def test_load_model_random_is_seeded_and_flagged():
    state = torch.random.get_rng_state()
    first, second = load_model('random'), load_model('random')
    assert torch.equal(torch.random.get_rng_state(), state)
    assert first.metadata['random'] is True and first.config == VIFTConfig.paper()
    assert not first.training
    assert torch.equal(first.feature_net.visual_head.weight, second.feature_net.visual_head.weight)


def test_load_model_default_and_path(tmp_path, monkeypatch):
    missing = tmp_path / 'packaged' / 'inertial.pt'
    monkeypatch.setattr(checkpoint_module, 'default_model_path', lambda name='default': missing)
    with pytest.raises(CheckpointError, match=f"no packaged model 'default' at {missing}"):
        load_model('default')
    model = VIFT(VIFTConfig.inertial(embed_dim=32, nhead=2, num_layers=1))
    save_checkpoint(missing, model, {'name': 'packaged'})
    assert torch.load(missing, weights_only=True)['engine'] == 'vift'
    assert load_model('default').metadata['name'] == 'packaged'
    assert load_model(str(missing)).metadata['name'] == 'packaged'
    with pytest.raises(ValueError, match="no packaged model 'nope'"):
        vift_ros.checkpoints.default_model_path('nope')  # the unpatched function


def test_packaged_models():
    """'default' is the inertial filter, 'vift-inertial' VIFT's inertial branch; files without 'engine' are VIFT."""
    from vift_ros.engines.inertial import InertialFilter

    assert isinstance(load_model('default'), InertialFilter)
    old = load_model('vift-inertial')
    assert isinstance(old, VIFT) and old.config.modality == 'inertial'


def test_checkpoint_without_engine_key_is_vift(tmp_path):
    model = VIFT(VIFTConfig.inertial(embed_dim=32, nhead=2, num_layers=1))
    path = save_checkpoint(tmp_path / 'm.pt', model)
    raw = torch.load(path, weights_only=True)
    del raw['engine']
    torch.save(raw, path)
    assert isinstance(load_checkpoint(path), VIFT)
    raw['engine'] = 'other'
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match="unknown engine 'other'"):
        load_checkpoint(path)


def test_inertial_config_takes_only_the_inertial_encoder_from_the_vsvio_file(shapes_only_encoder, tmp_path):
    encoder = tmp_path / 'enc.model'
    state = dict(shapes_only_encoder)
    state['Feature_net.inertial_encoder.proj.bias'] = torch.arange(256.0)
    torch.save(state, encoder)
    model = load_official(encoder, config=VIFTConfig.inertial(window=10))
    assert model.latent_dim == 256 and torch.equal(model.feature_net.inertial_encoder.proj.bias, torch.arange(256.0))
    assert {key.split('.')[0] for key in model.state_dict()} == {'feature_net', 'pose_net'}
    assert not any('conv1' in key for key in model.state_dict())


@pytest.mark.parametrize('storage, size_ratio', [('fp16', 0.55), ('int8', 0.3), ('int4', 0.16)])
def test_compact_storage_restores_fp32_weights(tmp_path, storage, size_ratio):
    model = VIFT(VIFTConfig.lite(window=4)).eval()
    full = save_checkpoint(tmp_path / 'full.pt', model)
    small = save_checkpoint(tmp_path / f'{storage}.pt', model, storage=storage)
    loaded = load_checkpoint(small)
    assert small.stat().st_size < full.stat().st_size * size_ratio
    assert loaded.metadata['storage'] == storage
    raw = torch.load(small, weights_only=True)
    assert raw['version'] == {'fp16': 1, 'int8': 2, 'int4': 3}[storage]
    for key, value in model.state_dict().items():
        got = loaded.state_dict()[key]
        assert got.dtype == value.dtype and got.shape == value.shape
        if not value.is_floating_point():
            continue
        # fp16: 2^-11 relative; int8: half a step of the row's max-abs / 127; int4: half a step of max-abs / 7 (a
        # group's max-abs is at most the tensor's; its fp16 scale adds 2^-11 relative)
        tol = {'fp16': value.abs().max() * 2 ** -10, 'int8': value.abs().max() / 254,
               'int4': value.abs().max() / 14 * (1 + 2 ** -8)}[storage] + 1e-7
        assert (got - value).abs().max() <= tol, key
        if key in raw.get('int4', {}):  # each group's largest weight is restored to fp16 precision
            assert raw['state_dict'][key].dtype == torch.uint8


def test_int4_quantises_convolutions_in_groups(tmp_path):
    model = VIFT(VIFTConfig.lite(window=4)).eval()
    raw = torch.load(save_checkpoint(tmp_path / 'q.pt', model, storage='int4'), weights_only=True)
    state = model.state_dict()
    quantised = raw['int4']
    assert any(state[key].ndim == 4 for key in quantised) and any(state[key].ndim == 2 for key in quantised)
    assert all(state[key].numel() >= 65536 for key in quantised)
    small = [key for key, value in state.items() if value.is_floating_point() and key not in quantised]
    assert small and all(raw['state_dict'][key].dtype == torch.float16 for key in small)
    key = next(key for key in quantised if state[key].ndim == 4)
    rows = state[key].reshape(state[key].shape[0], -1)
    assert tuple(quantised[key]['scales'].shape) == (rows.shape[0], -(-rows.shape[1] // quantised[key]['group']))
    group_max = rows[:, :quantised[key]['group']].abs().amax(dim=1)  # first group of each row: its scale * 7
    torch.testing.assert_close(quantised[key]['scales'][:, 0].float() * 7, group_max, rtol=2 ** -10, atol=2 ** -12)


@pytest.mark.parametrize('storage', ['int8', 'int4'])
def test_quantisation_tables_that_do_not_fit_are_refused(tmp_path, storage):
    path = save_checkpoint(tmp_path / 'q.pt', VIFT(VIFTConfig.lite(window=4)), storage=storage)
    raw = torch.load(path, weights_only=True)
    table = raw['scales' if storage == 'int8' else 'int4']
    key = next(iter(table))
    if storage == 'int8':
        table[key] = table[key][:-1]
        message = f'the int8 weight {key} and its scales do not fit'
    else:
        table[key]['scales'] = table[key]['scales'][:, :-1]
        message = f'the int4 weight {key}, its shape and its scales do not fit'
    torch.save(raw, tmp_path / 'bad.pt')
    with pytest.raises(CheckpointError, match=re.escape(message)):
        load_checkpoint(tmp_path / 'bad.pt')
