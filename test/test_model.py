"""VIFT networks: exact key names / shapes / parameter counts of the published models, and forward passes checked
against independent re-computations from the state dict with torch.nn.functional primitives."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from vift_ros.model import VIFT, VIFTConfig
from vift_ros.model.vift import conv_output_size, positional_encoding

CONVS = {  # docs/conventions.md §3: conv weight shapes of the image encoder
    'conv1': (64, 6, 7, 7), 'conv2': (128, 64, 5, 5), 'conv3': (256, 128, 5, 5), 'conv3_1': (256, 256, 3, 3),
    'conv4': (512, 256, 3, 3), 'conv4_1': (512, 512, 3, 3), 'conv5': (512, 512, 3, 3), 'conv5_1': (512, 512, 3, 3),
    'conv6': (1024, 512, 3, 3),
}
STRIDES = {'conv1': 2, 'conv2': 2, 'conv3': 2, 'conv3_1': 1, 'conv4': 2, 'conv4_1': 1, 'conv5': 2, 'conv5_1': 1,
           'conv6': 2}


def vsvio_feature_shapes() -> dict[str, tuple[int, ...]]:
    """The 79 ``Feature_net.*`` keys of vf_512_if_256_3e-05.model with their shapes, written out from the facts."""
    shapes: dict[str, tuple[int, ...]] = {}
    bn = ('weight', 'bias', 'running_mean', 'running_var', 'num_batches_tracked')
    for name, shape in CONVS.items():
        shapes[f'Feature_net.{name}.0.weight'] = shape
        for entry in bn:
            shapes[f'Feature_net.{name}.1.{entry}'] = () if entry == 'num_batches_tracked' else (shape[0],)
    shapes['Feature_net.visual_head.weight'] = (512, 32768)
    shapes['Feature_net.visual_head.bias'] = (512,)
    for conv, norm, (c_in, c_out) in ((0, 1, (6, 64)), (4, 5, (64, 128)), (8, 9, (128, 256))):
        shapes[f'Feature_net.inertial_encoder.encoder_conv.{conv}.weight'] = (c_out, c_in, 3)
        shapes[f'Feature_net.inertial_encoder.encoder_conv.{conv}.bias'] = (c_out,)
        for entry in bn:
            shapes[f'Feature_net.inertial_encoder.encoder_conv.{norm}.{entry}'] = (
                () if entry == 'num_batches_tracked' else (c_out,))
    shapes['Feature_net.inertial_encoder.proj.weight'] = (256, 2816)
    shapes['Feature_net.inertial_encoder.proj.bias'] = (256,)
    return shapes


def vift_pose_shapes(input_dim: int = 768, embed: int = 768, ff: int = 128, layers: int = 4) -> dict:
    """The 54 ``net.*`` keys of a VIFT Lightning checkpoint with their shapes."""
    shapes = {'net.fc1.0.weight': (embed, input_dim), 'net.fc1.0.bias': (embed,)}
    for i in range(layers):
        p = f'net.transformer_encoder.layers.{i}.'
        shapes.update({
            p + 'self_attn.in_proj_weight': (3 * embed, embed), p + 'self_attn.in_proj_bias': (3 * embed,),
            p + 'self_attn.out_proj.weight': (embed, embed), p + 'self_attn.out_proj.bias': (embed,),
            p + 'linear1.weight': (ff, embed), p + 'linear1.bias': (ff,),
            p + 'linear2.weight': (embed, ff), p + 'linear2.bias': (embed,),
            p + 'norm1.weight': (embed,), p + 'norm1.bias': (embed,),
            p + 'norm2.weight': (embed,), p + 'norm2.bias': (embed,),
        })
    shapes.update({'net.fc2.0.weight': (embed, embed), 'net.fc2.0.bias': (embed,), 'net.fc2.2.weight': (6, embed),
                   'net.fc2.2.bias': (6,)})
    return shapes


def randomise_batch_norms(model: torch.nn.Module, seed: int = 1) -> None:
    """Non-trivial BN statistics and affine parameters, so that a wrong BN use cannot pass unnoticed."""
    generator = torch.Generator().manual_seed(seed)
    for module in model.modules():
        if isinstance(module, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            n = module.num_features
            module.running_mean.copy_(torch.randn(n, generator=generator) * 0.1)
            module.running_var.copy_(torch.rand(n, generator=generator) + 0.5)
            module.weight.data.copy_(torch.rand(n, generator=generator) + 0.5)
            module.bias.data.copy_(torch.randn(n, generator=generator) * 0.1)
            module.num_batches_tracked.fill_(1234)


@pytest.fixture(scope='module')
def paper_model() -> VIFT:
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.paper())
    randomise_batch_norms(model)
    return model.eval()


@pytest.fixture(scope='module')
def pair_and_imu() -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(2)
    return torch.rand(1, 6, 256, 512, generator=generator) - 0.5, torch.randn(1, 11, 6, generator=generator)


def test_feature_net_has_the_exact_vsvio_keys_shapes_and_parameter_count(paper_model):
    state = {f'Feature_net.{k}': tuple(v.shape) for k, v in paper_model.feature_net.state_dict().items()}
    assert state == vsvio_feature_shapes()
    assert len(state) == 79
    assert sum(p.numel() for p in paper_model.feature_net.parameters()) == 32_240_576


def test_pose_net_has_the_exact_vift_keys_shapes_and_parameter_count(paper_model):
    state = {f'net.{k}': tuple(v.shape) for k, v in paper_model.pose_net.state_dict().items()}
    assert state == vift_pose_shapes()
    assert len(state) == 54
    assert sum(p.numel() for p in paper_model.pose_net.parameters()) == 11_437_574


def test_paper_preset_dimensions():
    config = VIFTConfig.paper()
    assert (config.embed_dim, config.num_layers, config.nhead, config.dim_feedforward, config.dropout) == (
        768, 4, 6, 128, 0.0)
    assert (config.window, config.latent_dim, config.img_h, config.img_w, config.imu_len) == (11, 768, 256, 512, 11)
    layer = VIFT(config).pose_net.transformer_encoder.layers[0]
    assert layer.norm_first is False and layer.self_attn.batch_first and layer.self_attn.num_heads == 6
    assert layer.activation is F.relu and layer.norm1.eps == 1e-5


def image_encoder_by_hand(state: dict[str, torch.Tensor], pair: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """conv (no bias) -> eval BN -> LeakyReLU(0.1) per layer, then flatten C-major and Linear; (conv6 map, latent)."""
    x = pair
    for name, shape in CONVS.items():
        x = F.conv2d(x, state[f'{name}.0.weight'], stride=STRIDES[name], padding=(shape[-1] - 1) // 2)
        x = F.batch_norm(x, state[f'{name}.1.running_mean'], state[f'{name}.1.running_var'],
                         state[f'{name}.1.weight'], state[f'{name}.1.bias'], training=False, eps=1e-5)
        x = F.leaky_relu(x, 0.1)
    return x, F.linear(x.reshape(x.shape[0], -1), state['visual_head.weight'], state['visual_head.bias'])


def inertial_encoder_by_hand(state: dict[str, torch.Tensor], imu: torch.Tensor) -> torch.Tensor:
    x = imu.permute(0, 2, 1)
    for conv, norm in ((0, 1), (4, 5), (8, 9)):
        p = 'inertial_encoder.encoder_conv.'
        x = F.conv1d(x, state[f'{p}{conv}.weight'], state[f'{p}{conv}.bias'], padding=1)
        x = F.batch_norm(x, state[f'{p}{norm}.running_mean'], state[f'{p}{norm}.running_var'],
                         state[f'{p}{norm}.weight'], state[f'{p}{norm}.bias'], training=False, eps=1e-5)
        x = F.leaky_relu(x, 0.1)
    proj = 'inertial_encoder.proj.'
    return F.linear(x.reshape(x.shape[0], -1), state[proj + 'weight'], state[proj + 'bias'])


def test_encode_matches_a_functional_recomputation(paper_model, pair_and_imu):
    pair, imu = pair_and_imu
    state = paper_model.feature_net.state_dict()
    with torch.no_grad():
        conv6 = paper_model.feature_net.encode_image(pair)
        latent = paper_model.encode(pair, imu)
        conv6_ref, visual_ref = image_encoder_by_hand(state, pair)
        inertial_ref = inertial_encoder_by_hand(state, imu)
    assert conv6.shape == (1, 1024, 4, 8) and conv_output_size(256, 512) == (1024, 4, 8)
    assert latent.shape == (1, 768) and latent.dtype == torch.float32
    torch.testing.assert_close(conv6, conv6_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(latent[:, :512], visual_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(latent[:, 512:], inertial_ref, atol=1e-5, rtol=1e-5)


def pose_transformer_by_hand(state: dict[str, torch.Tensor], latents: torch.Tensor, nhead: int,
                             layers: int) -> torch.Tensor:
    """VIFT's pose transformer written out: fc1, + PE (math module), masked multi-head attention, post-norm."""
    batch, length, _ = latents.shape
    x = F.linear(latents, state['fc1.0.weight'], state['fc1.0.bias'])
    embed = x.shape[-1]
    pe = torch.tensor([[math.sin(p * math.exp(-(k - k % 2) * math.log(10000.0) / embed)) if k % 2 == 0 else
                        math.cos(p * math.exp(-(k - k % 2) * math.log(10000.0) / embed)) for k in range(embed)]
                       for p in range(length)], dtype=torch.float32)
    x = x + pe
    allowed = torch.tril(torch.ones(length, length, dtype=torch.bool))
    head = embed // nhead
    for i in range(layers):
        p = f'transformer_encoder.layers.{i}.'
        q, k, v = F.linear(x, state[p + 'self_attn.in_proj_weight'], state[p + 'self_attn.in_proj_bias']).chunk(3, -1)
        q, k, v = (t.reshape(batch, length, nhead, head).transpose(1, 2) for t in (q, k, v))
        scores = (q @ k.transpose(-1, -2)) / math.sqrt(head)
        attention = torch.softmax(scores.masked_fill(~allowed, float('-inf')), dim=-1) @ v
        attention = attention.transpose(1, 2).reshape(batch, length, embed)
        attention = F.linear(attention, state[p + 'self_attn.out_proj.weight'], state[p + 'self_attn.out_proj.bias'])
        x = F.layer_norm(x + attention, (embed,), state[p + 'norm1.weight'], state[p + 'norm1.bias'], eps=1e-5)
        hidden = F.relu(F.linear(x, state[p + 'linear1.weight'], state[p + 'linear1.bias']))
        x = F.layer_norm(x + F.linear(hidden, state[p + 'linear2.weight'], state[p + 'linear2.bias']), (embed,),
                         state[p + 'norm2.weight'], state[p + 'norm2.bias'], eps=1e-5)
    x = F.leaky_relu(F.linear(x, state['fc2.0.weight'], state['fc2.0.bias']), 0.1)
    return F.linear(x, state['fc2.2.weight'], state['fc2.2.bias'])


@pytest.mark.parametrize('grad', [False, True], ids=['inference', 'autograd'])
def test_poses_match_a_functional_recomputation(paper_model, grad):
    latents = torch.randn(2, 10, 768, generator=torch.Generator().manual_seed(3))
    with torch.set_grad_enabled(grad):
        poses = paper_model.poses(latents)
        expected = pose_transformer_by_hand(paper_model.pose_net.state_dict(), latents, nhead=6, layers=4)
    assert poses.shape == (2, 10, 6)
    torch.testing.assert_close(poses, expected, atol=1e-5, rtol=1e-5)


def test_poses_are_causal(paper_model):
    latents = torch.randn(1, 10, 768, generator=torch.Generator().manual_seed(4))
    changed = latents.clone()
    changed[:, 5:] = torch.randn(1, 5, 768, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        before, after = paper_model.poses(latents), paper_model.poses(changed)
    torch.testing.assert_close(before[:, :5], after[:, :5], atol=1e-6, rtol=0)
    assert (before[:, 5:] - after[:, 5:]).abs().min() > 1e-4


def test_positional_encoding_formula():
    pe = positional_encoding(11, 768)
    assert pe.shape == (11, 768)
    for p, k in ((0, 0), (1, 0), (3, 10), (7, 383), (10, 200)):
        div = math.exp(-(2 * k) * math.log(10000.0) / 768)
        assert pe[p, 2 * k].item() == pytest.approx(math.sin(p * div), abs=1e-6)
        assert pe[p, 2 * k + 1].item() == pytest.approx(math.cos(p * div), abs=1e-6)


def test_inertial_modality_uses_only_the_inertial_latent():
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.inertial(embed_dim=64, nhead=4, num_layers=2, dim_feedforward=32)).eval()
    assert model.latent_dim == 256 and model.config.modality == 'inertial'
    assert {k.split('.')[0] for k in model.feature_net.state_dict()} == {'inertial_encoder'}
    assert model.pose_net.state_dict()['fc1.0.weight'].shape == (64, 256)
    imu = torch.randn(3, 11, 6)
    with torch.no_grad():
        latent = model.encode(None, imu)
        torch.testing.assert_close(latent, inertial_encoder_by_hand(model.feature_net.state_dict(), imu))
        poses = model.poses(latent.reshape(1, 3, 256))
        torch.testing.assert_close(poses, pose_transformer_by_hand(model.pose_net.state_dict(),
                                                                   latent.reshape(1, 3, 256), 4, 2))
    assert poses.shape == (1, 3, 6)


def test_encode_sequence_builds_pairs_and_imu_slices_as_upstream():
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.paper(img_h=64, img_w=64, embed_dim=32, nhead=2, num_layers=1)).eval()
    images = torch.rand(2, 3, 3, 64, 64) - 0.5
    imu = torch.randn(2, 21, 6)
    with torch.no_grad():
        latents = model.encode_sequence(images, imu)
        for b in range(2):
            for i in range(2):
                pair = torch.cat([images[b, i], images[b, i + 1]], dim=0)[None]
                expected = model.encode(pair, imu[b:b + 1, 10 * i:10 * i + 11])
                torch.testing.assert_close(latents[b, i], expected[0])
    assert latents.shape == (2, 2, 768)
    with pytest.raises(ValueError, match=r'imu must be \(B, 10\*\(T-1\)\+1, 6\), got \(2, 20, 6\)'):
        model.encode_sequence(images, imu[:, :20])
    with pytest.raises(ValueError, match='need images'):
        model.encode_sequence(images[:, :2], imu)


def test_bad_inputs_are_named():
    model = VIFT(VIFTConfig.inertial(embed_dim=32, nhead=2, num_layers=1))
    with pytest.raises(ValueError, match=r'imu must be \(B, 11, 6\), got \(2, 10, 6\)'):
        model.encode(None, torch.zeros(2, 10, 6))
    with pytest.raises(ValueError, match=r'latents must be \(B, S, 256\), got \(1, 4, 768\)'):
        model.poses(torch.zeros(1, 4, 768))
    visual = VIFT(VIFTConfig.paper(img_h=64, img_w=64, embed_dim=32, nhead=2, num_layers=1))
    with pytest.raises(ValueError, match='needs an image pair'):
        visual.encode(None, torch.zeros(1, 11, 6))
    with pytest.raises(ValueError, match=r'pair must be \(B, 6, 64, 64\), got \(1, 3, 64, 64\)'):
        visual.encode(torch.zeros(1, 3, 64, 64), torch.zeros(1, 11, 6))
    with pytest.raises(ValueError, match='batch sizes differ: 2 vs 1'):
        visual.encode(torch.zeros(2, 6, 64, 64), torch.zeros(1, 11, 6))


def test_config_round_trip_and_validation():
    config = VIFTConfig.inertial(embed_dim=64, nhead=4, window=7)
    assert VIFTConfig.from_dict(config.to_dict()) == config
    assert VIFTConfig.from_dict({'window': 10}) == VIFTConfig.paper(window=10)
    with pytest.raises(ValueError, match=r"unknown VIFTConfig fields: \['heads'\]"):
        VIFTConfig.from_dict({'heads': 4})
    with pytest.raises(ValueError, match='modality must be one of'):
        VIFTConfig(modality='stereo')
    with pytest.raises(ValueError, match=r'embed_dim \(100\) must be even and divisible by nhead \(6\)'):
        VIFTConfig(embed_dim=100)
    with pytest.raises(ValueError, match='window must be a positive int'):
        VIFTConfig(window=0)


def test_lite_encoder_scales_channels_and_flops() -> None:
    """Paper encoder: 15.53 GFLOP per pair (issue 11's 15.5); the lite one keeps the layers with a quarter of the
    channels on a 64 x 208 input."""
    from vift_ros.model.vift import encoder_flops
    paper, lite = VIFTConfig.paper(), VIFTConfig.lite()
    # conv1 of the paper encoder by hand: 2 * 6 * 64 * 7 * 7 MACs at 128 x 256 outputs.
    assert encoder_flops(paper) > 2 * 6 * 64 * 49 * 128 * 256
    assert encoder_flops(paper) == pytest.approx(15.53e9, rel=1e-3)
    model = VIFT(lite)
    shapes = {name: tuple(p.shape) for name, p in model.feature_net.named_parameters() if name.endswith('0.weight')}
    assert shapes['conv1.0.weight'] == (16, 6, 7, 7) and shapes['conv6.0.weight'] == (256, 128, 3, 3)
    assert conv_output_size(64, 208, 0.25) == (256, 1, 4)
    assert model.feature_net.visual_head.in_features == 256 * 4
    assert 100 < encoder_flops(paper) / encoder_flops(lite) < 140
    latents = model.encode(torch.rand(2, 6, 64, 208) - 0.5, torch.randn(2, 11, 6))
    assert latents.shape == (2, lite.latent_dim) == (2, 768)
    with pytest.raises(ValueError, match=r'encoder_width must be in \(0, 1\]'):
        VIFTConfig(encoder_width=0)


def test_visual_modality_has_no_inertial_encoder() -> None:
    config = VIFTConfig.lite(modality='visual')
    model = VIFT(config).eval()
    assert config.latent_dim == config.visual_dim and not config.uses_imu and config.uses_images
    assert not any(name.startswith('inertial_encoder') for name in model.feature_net.state_dict())
    pair = torch.rand(1, 6, 64, 208) - 0.5
    # the IMU is checked for its shape but does not change the latent
    still = model.encode(pair, torch.zeros(1, 11, 6))
    moving = model.encode(pair, torch.randn(1, 11, 6))
    assert torch.equal(still, moving) and still.shape == (1, 512)
    with pytest.raises(ValueError, match='the visual model needs an image pair'):
        model.encode(None, torch.zeros(1, 11, 6))
