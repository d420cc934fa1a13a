"""The training configuration of ``vift_train``: one dataclass, the paper's recipe as defaults."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

MODES = ('latent', 'inertial', 'end2end', 'pairs')
SCHEDULERS = ('restarts', 'cosine', 'constant')
POSE_NETS = ('transformer', 'mlp')
SELECT = ('val_loss', 'val_t_rel')
QAT_FORMATS = (None, 'fp16', 'int8', 'int4')  # storages to train through (None: none)
TRAIN_SEQUENCES = ('00', '01', '02', '04', '06', '08', '09')
TEST_SEQUENCES = ('05', '07', '10')


@dataclass
class TrainConfig:
    """Everything a training run depends on (saved in every checkpoint and in ``config.json``).

    Defaults are the paper's recipe (docs/conventions.md §6, §7, §11): AdamW lr 1e-4, betas (0.9, 0.999), weight
    decay 0.01, cosine annealing with warm restarts every 25 epochs (stepped per epoch), batch 128, 200 epochs,
    L1 + RPMG with rotation weight 40 (tau 1/4, lambda 0.01), windows of 10 latents (11 images), seed 42.
    """

    mode: str = 'latent'
    kitti_root: str = 'data/kitti'
    # more KITTI roots (e.g. other rendered worlds) whose train_sequences are added; root k's sequence XX is named
    # 'XX-wk' (not in the paper)
    more_roots: tuple[str, ...] = ()
    out: str = 'runs/vift'
    train_sequences: tuple[str, ...] = TRAIN_SEQUENCES
    val_fraction: float = 0.1          # the last fraction of every training sequence is held out for validation
    test_sequences: tuple[str, ...] = TEST_SEQUENCES
    camera: str = 'image_2'
    window: int = 10                    # latents per training window (11 images)
    epoch_fraction: float = 1.0         # share of the training windows drawn (without replacement) each epoch
    # inertial/end2end: runs of this many consecutive windows share their encoder pass
    chunk: int = 1
    epochs: int = 200
    batch_size: int = 128
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.01
    scheduler: str = 'restarts'
    restart_epochs: int = 25
    warmup_epochs: int = 0
    loss: str = 'rpmg'                  # vift_ros.model.losses.LOSSES: l1, l2, data_l1, rpmg, data_rpmg
    angle_weight: float | None = None   # None: the paper's weight of that loss (10, 100, 10, 40, 40)
    speed_weight: float | None = None   # translation error / max(|t_gt|, this m per frame) (losses.SpeedWeighted)
    pose_net: str = 'transformer'
    embed_dim: int = 768
    num_layers: int = 4
    nhead: int = 6
    dim_feedforward: int = 128
    inertial_dim: int = 256
    img_h: int = 256
    img_w: int = 512
    encoder_width: float = 1.0          # image encoder channel multiplier (VIFTConfig.lite: 0.25 at 64 x 208)
    use_imu: bool = True                # False: the visual-only ablation (no inertial encoder)
    augment: bool = False               # end2end, pairs: photometric jitter (gain, bias per channel) per window
    # image modes with IMU: each training latent's inertial half is zeroed with this probability (modality dropout; not
    # in the paper)
    drop_imu: float = 0.0
    # visual-only image modes: this fraction of extra training frames are synthetic stops (a frame repeated 1-20 times;
    # not in the paper)
    standstills: float = 0.0
    dropout: float = 0.0
    data_init: bool = False             # standardise the IMU input in the first conv's init, mean pose as bias
    head_init: bool = False             # with data_init: last layer rows scaled by the pose components' std
    # latent / end2end: Visual-Selective-VIO encoder file, a vift_ros checkpoint (vift_import_official), or 'random'
    encoder: str | None = None
    select: str = 'val_loss'
    # a vift_ros checkpoint of the same dimensions whose weights the run starts from (fine-tuning)
    init: str | None = None
    qat: str | None = None              # latent mode: train through this storage's rounding (vift_ros.train.qat)
    seed: int = 42
    device: str = 'cpu'
    threads: int = 0                    # torch intra-op threads (0: leave torch's default)
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.more_roots = tuple(str(r) for r in self.more_roots)
        self.train_sequences = tuple(str(s) for s in self.train_sequences)
        self.test_sequences = tuple(str(s) for s in self.test_sequences)
        self.betas = tuple(float(b) for b in self.betas)
        for name, allowed in (('mode', MODES), ('scheduler', SCHEDULERS), ('pose_net', POSE_NETS),
                              ('select', SELECT)):
            if getattr(self, name) not in allowed:
                raise ValueError(f'TrainConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}')
        for name in ('window', 'epochs', 'batch_size', 'restart_epochs', 'chunk'):
            if getattr(self, name) < 1:
                raise ValueError(f'TrainConfig.{name} must be >= 1, got {getattr(self, name)}')
        if not 0.0 < self.epoch_fraction <= 1.0:
            raise ValueError(f'TrainConfig.epoch_fraction must be in (0, 1], got {self.epoch_fraction}')
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f'TrainConfig.val_fraction must be in (0, 1), got {self.val_fraction}')
        if self.chunk > 1 and (self.mode in ('latent', 'pairs') or self.batch_size % self.chunk):
            raise ValueError(f'chunk {self.chunk} needs mode inertial or end2end and a batch size divisible by it '
                             f'(got mode {self.mode!r}, batch {self.batch_size})')
        if not self.use_imu and self.mode == 'inertial':
            raise ValueError('use_imu=False (the visual-only model) needs an image mode (latent, end2end, pairs), '
                             "got 'inertial'")
        if self.mode == 'pairs' and self.window != 1:
            raise ValueError(f'mode pairs trains on single frame pairs: window must be 1, got {self.window}')
        if self.head_init and not self.data_init:
            raise ValueError('head_init scales the output layer data_init sets up: it needs data_init')
        if not 0.0 <= self.drop_imu < 1.0:
            raise ValueError(f'TrainConfig.drop_imu must be in [0, 1), got {self.drop_imu}')
        if self.drop_imu and (self.mode == 'inertial' or not self.use_imu):
            raise ValueError('drop_imu zeroes the inertial half of visual-inertial latents: it needs an image mode '
                             f'with the IMU (got mode {self.mode!r}, use_imu {self.use_imu})')
        if not 0.0 <= self.standstills < 1.0:
            raise ValueError(f'TrainConfig.standstills must be in [0, 1), got {self.standstills}')
        if self.standstills and (self.mode == 'inertial' or self.use_imu):
            raise ValueError('standstills repeat frames, and the IMU of a stop cannot be made from a moving car\'s: '
                             f'they need the visual-only model (use_imu False; got mode {self.mode!r}, '
                             f'use_imu {self.use_imu})')
        if self.augment and self.mode not in ('end2end', 'pairs'):
            raise ValueError(f'augment applies to modes end2end and pairs (images are trained on), got {self.mode!r}')
        if not self.train_sequences:
            raise ValueError('TrainConfig.train_sequences is empty')
        overlap = sorted(set(self.train_sequences) & set(self.test_sequences))
        if overlap:
            raise ValueError(f'sequences {overlap} are both training and test sequences')
        if self.mode in ('latent', 'end2end', 'pairs') and self.encoder is None:
            raise ValueError(f"mode {self.mode!r} needs an encoder: a Visual-Selective-VIO file or 'random'")
        if self.qat not in QAT_FORMATS:
            raise ValueError(f'TrainConfig.qat must be one of {QAT_FORMATS}, got {self.qat!r}')
        if self.qat and self.mode != 'latent':
            raise ValueError(f'qat trains the pose network on frozen encoders: it needs mode latent, got {self.mode!r}')
        if self.speed_weight is not None and not self.speed_weight > 0.0:
            raise ValueError(f'TrainConfig.speed_weight (m per frame) must be > 0, got {self.speed_weight}')
        if self.init and self.data_init:
            raise ValueError('init starts from trained weights, data_init from new ones: choose one')
        if self.pose_net == 'mlp' and self.mode != 'latent':
            raise ValueError("the MLP baseline (pose_net='mlp') is a latent-mode ablation")

    @property
    def modality(self) -> str:
        if self.mode == 'inertial':
            return 'inertial'
        return 'visual_inertial' if self.use_imu else 'visual'

    def to_dict(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        values['more_roots'] = list(self.more_roots)
        values['train_sequences'] = list(self.train_sequences)
        values['test_sequences'] = list(self.test_sequences)
        values['betas'] = list(self.betas)
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> 'TrainConfig':
        unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f'unknown TrainConfig fields: {unknown}')
        return cls(**values)
