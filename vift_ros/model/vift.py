"""The VIFT networks: Visual-Selective-VIO's image and inertial encoders and VIFT's causal pose transformer.

Layer for layer as the public code (docs/conventions.md §1-§4), with submodule names chosen so that
``model.feature_net.state_dict()`` has exactly the Visual-Selective-VIO ``Feature_net.*`` keys without the prefix and
``model.pose_net.state_dict()`` exactly the VIFT Lightning ``net.*`` keys without the prefix.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

MODALITIES = ('visual_inertial', 'inertial', 'visual')
POSE_NETS = ('transformer', 'mlp')


@dataclass
class VIFTConfig:
    """Dimensions of a VIFT model. ``window`` is the number of latents (frame pairs) the pose transformer sees;
    ``pose_net`` ``'mlp'`` is the paper's MLP ablation in place of the pose transformer. ``modality`` ``'visual'``
    drops the inertial encoder (the visual-only ablation); ``encoder_width`` scales the image encoder's channels
    (1.0: the paper's encoder, the one the published weights fit)."""

    modality: str = 'visual_inertial'
    window: int = 11
    visual_dim: int = 512
    inertial_dim: int = 256
    embed_dim: int = 768
    num_layers: int = 4
    nhead: int = 6
    dim_feedforward: int = 128
    dropout: float = 0.0
    img_h: int = 256
    img_w: int = 512
    imu_len: int = 11
    imu_dropout: float = 0.0
    pose_net: str = 'transformer'
    encoder_width: float = 1.0

    def __post_init__(self) -> None:
        if self.modality not in MODALITIES:
            raise ValueError(f'VIFTConfig.modality must be one of {MODALITIES}, got {self.modality!r}')
        if self.pose_net not in POSE_NETS:
            raise ValueError(f'VIFTConfig.pose_net must be one of {POSE_NETS}, got {self.pose_net!r}')
        for name in ('window', 'visual_dim', 'inertial_dim', 'embed_dim', 'num_layers', 'nhead', 'dim_feedforward',
                     'img_h', 'img_w', 'imu_len'):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f'VIFTConfig.{name} must be a positive int, got {value!r}')
        if self.embed_dim % self.nhead or self.embed_dim % 2:
            raise ValueError(f'VIFTConfig.embed_dim ({self.embed_dim}) must be even and divisible by nhead '
                             f'({self.nhead})')
        if not 0.0 < self.encoder_width <= 1.0:
            raise ValueError(f'VIFTConfig.encoder_width must be in (0, 1], got {self.encoder_width!r}')
        for name in ('dropout', 'imu_dropout'):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f'VIFTConfig.{name} must be in [0, 1), got {getattr(self, name)!r}')

    @classmethod
    def paper(cls, **overrides: Any) -> 'VIFTConfig':
        """The paper's model: 512-d visual + 256-d inertial latent, 4 layers, 6 heads, feed-forward 128, window 11."""
        return cls(**overrides)

    @classmethod
    def inertial(cls, **overrides: Any) -> 'VIFTConfig':
        """Inertial-only variant: the 256-d inertial latent alone feeds the pose transformer (no image encoder)."""
        return cls(**{'modality': 'inertial', **overrides})

    @classmethod
    def lite(cls, **overrides: Any) -> 'VIFTConfig':
        """The lite model: the paper's encoders and pose transformer with a quarter of the image encoder's channels
        and a 64 x 208 input (about KITTI's aspect ratio), 1/120 of the paper encoder's FLOPs per pair."""
        return cls(**{'encoder_width': 0.25, 'img_h': 64, 'img_w': 208, **overrides})

    @property
    def uses_images(self) -> bool:
        return self.modality != 'inertial'

    @property
    def uses_imu(self) -> bool:
        return self.modality != 'visual'

    @property
    def latent_dim(self) -> int:
        """Size of one latent: [visual | inertial], each present where the modality uses it."""
        return self.visual_dim * self.uses_images + self.inertial_dim * self.uses_imu

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> 'VIFTConfig':
        """Build from ``to_dict()`` output; unknown keys are an error, missing keys take the defaults."""
        unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f'unknown VIFTConfig fields: {unknown}')
        return cls(**values)


def _conv_block(c_in: int, c_out: int, kernel: int, stride: int, dropout: float) -> nn.Sequential:
    """VSVIO ``conv(batchNorm=True, ...)``: Conv2d (no bias) -> BatchNorm2d -> LeakyReLU(0.1) -> Dropout."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel_size=kernel, stride=stride, padding=(kernel - 1) // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.LeakyReLU(0.1),
        nn.Dropout(dropout),
    )


# (name, c_in, c_out, kernel, stride, dropout) of the FlowNet-S style encoder, in forward order.
IMAGE_LAYERS = (
    ('conv1', 6, 64, 7, 2, 0.2),
    ('conv2', 64, 128, 5, 2, 0.2),
    ('conv3', 128, 256, 5, 2, 0.2),
    ('conv3_1', 256, 256, 3, 1, 0.2),
    ('conv4', 256, 512, 3, 2, 0.2),
    ('conv4_1', 512, 512, 3, 1, 0.2),
    ('conv5', 512, 512, 3, 2, 0.2),
    ('conv5_1', 512, 512, 3, 1, 0.2),
    ('conv6', 512, 1024, 3, 2, 0.5),
)


def image_layers(encoder_width: float = 1.0) -> tuple[tuple[str, int, int, int, int, float], ...]:
    """``IMAGE_LAYERS`` with every channel count but the 6 input channels scaled by ``encoder_width`` (multiples
    of 8)."""
    def scaled(channels: int) -> int:
        return channels if channels == 6 or encoder_width == 1.0 else max(8, 8 * round(channels * encoder_width / 8))
    return tuple((name, scaled(c_in), scaled(c_out), k, s, p) for name, c_in, c_out, k, s, p in IMAGE_LAYERS)


def conv_output_size(height: int, width: int, encoder_width: float = 1.0) -> tuple[int, int, int]:
    """(C, H, W) of the conv6 feature map for an input of height x width, (1024, 4, 8) for 256 x 512."""
    for _, _, _, kernel, stride, _ in IMAGE_LAYERS:
        pad = (kernel - 1) // 2
        height = (height + 2 * pad - kernel) // stride + 1
        width = (width + 2 * pad - kernel) // stride + 1
    return image_layers(encoder_width)[-1][2], height, width


def encoder_flops(config: 'VIFTConfig') -> int:
    """Multiply-adds x 2 of encoding one frame pair (image encoder and its head, inertial encoder), as used."""
    flops, height, width = 0, config.img_h, config.img_w
    if config.uses_images:
        for _, c_in, c_out, kernel, stride, _ in image_layers(config.encoder_width):
            pad = (kernel - 1) // 2
            height = (height + 2 * pad - kernel) // stride + 1
            width = (width + 2 * pad - kernel) // stride + 1
            flops += 2 * c_in * c_out * kernel * kernel * height * width
        channels, height, width = conv_output_size(config.img_h, config.img_w, config.encoder_width)
        flops += 2 * channels * height * width * config.visual_dim
    if config.uses_imu:
        flops += sum(2 * c_in * c_out * 3 * config.imu_len for c_in, c_out in ((6, 64), (64, 128), (128, 256)))
        flops += 2 * 256 * config.imu_len * config.inertial_dim
    return flops


class ImageEncoder(nn.Module):
    """VSVIO's visual encoder: 6-channel image pair (frame t RGB, frame t+1 RGB) -> ``visual_dim`` latent."""

    def __init__(self, visual_dim: int = 512, img_h: int = 256, img_w: int = 512, encoder_width: float = 1.0) -> None:
        super().__init__()
        for name, c_in, c_out, kernel, stride, dropout in image_layers(encoder_width):
            self.add_module(name, _conv_block(c_in, c_out, kernel, stride, dropout))
        channels, height, width = conv_output_size(img_h, img_w, encoder_width)
        self.visual_head = nn.Linear(channels * height * width, visual_dim)

    def encode_image(self, pair: torch.Tensor) -> torch.Tensor:
        """(B, 6, H, W) -> conv6 feature map (B, 1024 x encoder_width, H/64, W/64)."""
        for name, *_ in IMAGE_LAYERS:
            pair = getattr(self, name)(pair)
        return pair

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        return self.visual_head(self.encode_image(pair).flatten(1))


class InertialEncoder(nn.Module):
    """VSVIO's inertial encoder: (B, 11, 6) IMU samples [ax, ay, az, wx, wy, wz] -> ``inertial_dim`` latent."""

    def __init__(self, inertial_dim: int = 256, imu_len: int = 11, dropout: float = 0.0) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for c_in, c_out in ((6, 64), (64, 128), (128, 256)):
            layers += [nn.Conv1d(c_in, c_out, kernel_size=3, padding=1), nn.BatchNorm1d(c_out),
                       nn.LeakyReLU(0.1), nn.Dropout(dropout)]
        self.encoder_conv = nn.Sequential(*layers)
        self.proj = nn.Linear(256 * imu_len, inertial_dim)

    def forward(self, imu: torch.Tensor) -> torch.Tensor:
        return self.proj(self.encoder_conv(imu.transpose(1, 2)).flatten(1))


class FeatureNet(ImageEncoder):
    """VSVIO's ``Feature_net`` (its ``Encoder``): the image encoder's layers plus ``inertial_encoder`` (none for the
    visual modality)."""

    def __init__(self, config: VIFTConfig) -> None:
        super().__init__(config.visual_dim, config.img_h, config.img_w, config.encoder_width)
        if config.uses_imu:
            self.inertial_encoder = InertialEncoder(config.inertial_dim, config.imu_len, config.imu_dropout)

    def forward(self, pair: torch.Tensor, imu: torch.Tensor) -> torch.Tensor:
        """-> (B, visual_dim + inertial_dim) = [visual | inertial], or (B, visual_dim) without the IMU."""
        visual = super().forward(pair)
        return torch.cat([visual, self.inertial_encoder(imu)], dim=1) if hasattr(self, 'inertial_encoder') else visual


class InertialFeatureNet(nn.Module):
    """The inertial half of ``FeatureNet`` for the inertial modality (keys ``inertial_encoder.*``)."""

    def __init__(self, config: VIFTConfig) -> None:
        super().__init__()
        self.inertial_encoder = InertialEncoder(config.inertial_dim, config.imu_len, config.imu_dropout)

    def forward(self, pair: torch.Tensor | None, imu: torch.Tensor) -> torch.Tensor:
        return self.inertial_encoder(imu)


def positional_encoding(length: int, dim: int, device: torch.device | None = None) -> torch.Tensor:
    """Sinusoidal positions (length, dim): PE[p, 2k] = sin(p * d_k), PE[p, 2k+1] = cos(p * d_k),
    d_k = exp(-2k ln(10000) / dim), computed in float32 as VIFT does."""
    position = torch.arange(length, dtype=torch.float32, device=device).unsqueeze(1)
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32, device=device) * -(math.log(10000.0) / dim))
    encoding = torch.zeros(length, dim, device=device)
    encoding[:, 0::2] = torch.sin(position * div)
    encoding[:, 1::2] = torch.cos(position * div)
    return encoding


def causal_mask(length: int, device: torch.device | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(length, length) float mask: -inf strictly above the diagonal, 0 elsewhere."""
    return torch.triu(torch.full((length, length), float('-inf'), dtype=dtype, device=device), diagonal=1)


class PoseTransformer(nn.Module):
    """VIFT's pose transformer: Linear -> + sinusoidal PE -> causal post-norm TransformerEncoder ->
    Linear -> LeakyReLU(0.1) -> Linear(6). (B, S, input_dim) -> (B, S, 6) = [rx, ry, rz, tx, ty, tz]."""

    def __init__(self, input_dim: int = 768, embed_dim: int = 768, num_layers: int = 4, nhead: int = 6,
                 dim_feedforward: int = 128, dropout: float = 0.0) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.fc1 = nn.Sequential(nn.Linear(input_dim, embed_dim))
        layer = nn.TransformerEncoderLayer(d_model=embed_dim, nhead=nhead, dim_feedforward=dim_feedforward,
                                           dropout=dropout, batch_first=True)
        self.transformer_encoder = nn.TransformerEncoder(layer, num_layers=num_layers, enable_nested_tensor=False)
        self.fc2 = nn.Sequential(nn.Linear(embed_dim, embed_dim), nn.LeakyReLU(0.1), nn.Linear(embed_dim, 6))

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        length = latents.shape[1]
        tokens = self.fc1(latents) + positional_encoding(length, self.embed_dim, latents.device)
        mask = causal_mask(length, latents.device, tokens.dtype)
        return self.fc2(self.transformer_encoder(tokens, mask=mask, is_causal=True))


class MLPPoseNet(nn.Module):
    """The paper's MLP baseline (VIFT ``latent_simple_dense_net``): latent_dim-64-128-64-6 with ReLU, per latent."""

    def __init__(self, latent_dim: int) -> None:
        super().__init__()
        self.model = nn.Sequential(nn.Linear(latent_dim, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU(),
                                   nn.Linear(128, 64), nn.ReLU(), nn.Linear(64, 6))

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        return self.model(latents)


def build_pose_net(config: VIFTConfig) -> PoseTransformer | MLPPoseNet:
    """The pose network of ``config`` (input: one latent of ``config.latent_dim``)."""
    if config.pose_net == 'mlp':
        return MLPPoseNet(config.latent_dim)
    return PoseTransformer(config.latent_dim, config.embed_dim, config.num_layers, config.nhead,
                           config.dim_feedforward, config.dropout)


class VIFT(nn.Module):
    """VIFT: per frame pair ``encode`` -> latent, per window of latents ``poses`` -> relative poses.

    ``feature_net`` is VSVIO's ``Feature_net`` (``InertialFeatureNet`` for the inertial modality), ``pose_net`` is
    VIFT's ``net``. ``metadata`` says where the weights come from (filled by the loaders).
    """

    def __init__(self, config: VIFTConfig | None = None) -> None:
        super().__init__()
        self.config = config or VIFTConfig.paper()
        visual = self.config.uses_images
        self.feature_net: FeatureNet | InertialFeatureNet = (FeatureNet if visual else InertialFeatureNet)(self.config)
        self.pose_net = build_pose_net(self.config)
        self.metadata: dict[str, Any] = {}

    @property
    def latent_dim(self) -> int:
        return self.config.latent_dim

    @property
    def modality(self) -> str:
        """'visual_inertial', 'inertial' or 'visual' (``config.modality``), as every loaded model says."""
        return self.config.modality

    def encode(self, pair: torch.Tensor | None, imu: torch.Tensor) -> torch.Tensor:
        """Latent of frame pairs: pair (B, 6, img_h, img_w) float in [-0.5, 0.5] (frame t RGB, frame t+1 RGB;
        ignored, may be None, for the inertial modality), imu (B, imu_len, 6) (checked, not used by the visual
        modality) -> (B, latent_dim)."""
        cfg = self.config
        if imu.ndim != 3 or tuple(imu.shape[1:]) != (cfg.imu_len, 6):
            raise ValueError(f'imu must be (B, {cfg.imu_len}, 6), got {tuple(imu.shape)}')
        if cfg.modality == 'inertial':
            return self.feature_net(None, imu)
        if pair is None:
            raise ValueError(f'the {cfg.modality} model needs an image pair, got None')
        if pair.ndim != 4 or tuple(pair.shape[1:]) != (6, cfg.img_h, cfg.img_w):
            raise ValueError(f'pair must be (B, 6, {cfg.img_h}, {cfg.img_w}), got {tuple(pair.shape)}')
        if pair.shape[0] != imu.shape[0]:
            raise ValueError(f'pair and imu batch sizes differ: {pair.shape[0]} vs {imu.shape[0]}')
        return self.feature_net(pair, imu)

    def encode_sequence(self, images: torch.Tensor | None, imu: torch.Tensor) -> torch.Tensor:
        """Latents of a clip as upstream builds them: images (B, T, 3, H, W), imu (B, n(T-1)+1, 6) with
        n = imu_len - 1 rows per frame interval, row n*i at frame i -> (B, T-1, latent_dim);
        pair i = (image i, image i+1) with IMU rows n*i .. n*(i+1) (both ends)."""
        per_interval = self.config.imu_len - 1
        steps = (imu.shape[1] - 1) // per_interval if imu.ndim == 3 else 0
        if steps < 1 or imu.shape[1] != per_interval * steps + 1 or imu.shape[2] != 6:
            raise ValueError(f'imu must be (B, {per_interval}*(T-1)+1, 6), got {tuple(imu.shape)}')
        if images is not None and (images.ndim != 5 or images.shape[1] != steps + 1):
            raise ValueError(f'{steps * per_interval + 1} IMU rows need images (B, {steps + 1}, 3, H, W), got '
                             f'{tuple(images.shape)}')
        batch = imu.shape[0]
        imu_windows = imu.unfold(1, self.config.imu_len, per_interval).transpose(2, 3).flatten(0, 1)
        pairs = None
        if images is not None and self.config.uses_images:
            pairs = torch.cat([images[:, :-1], images[:, 1:]], dim=2).flatten(0, 1)
        return self.encode(pairs, imu_windows).reshape(batch, steps, self.latent_dim)

    def poses(self, latents: torch.Tensor) -> torch.Tensor:
        """Relative poses (B, S, 6) [rx, ry, rz, tx, ty, tz] of latents (B, S, latent_dim); pose s sees latents <= s."""
        if latents.ndim != 3 or latents.shape[2] != self.latent_dim:
            raise ValueError(f'latents must be (B, S, {self.latent_dim}), got {tuple(latents.shape)}')
        return self.pose_net(latents)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        """Same as ``poses`` (so the module can be called, hooked or compiled)."""
        return self.poses(latents)
