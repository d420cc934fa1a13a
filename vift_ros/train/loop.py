"""The training loop of ``vift_train``: model set-up, epochs, validation, checkpoints, resume, DDP, curves.

A run directory holds ``config.json``, ``state.pt`` (everything needed to resume: weights, optimizer, scheduler,
RNG states, history; written atomically after every epoch), ``last.pt`` and ``best.pt`` (our checkpoint format,
``vift_ros.model.save_checkpoint``), ``history.csv`` / ``history.json`` and ``curves.png``.

Distributed: started under ``torchrun`` (``WORLD_SIZE`` > 1) the loop joins a process group (gloo on CPU, nccl on
CUDA), wraps the model in DistributedDataParallel and gives every rank a disjoint share of each epoch's batches;
rank 0 validates and writes files.
"""
from __future__ import annotations

import csv
import json
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from vift_ros.checkpoints import load_checkpoint, load_model, save_checkpoint
from vift_ros.checkpoints.official import load_encoder
from vift_ros.data.windows import SequenceArrays, WindowDataset, unfold_windows
from vift_ros.engines.vift import rolling_poses
from vift_ros.eval.metrics import evaluate
from vift_ros.geometry import chain_poses, matrix_to_pose6, relative_poses
from vift_ros.io import atomic_write
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.model.losses import SpeedWeighted, build_loss
from vift_ros.train.config import TrainConfig
from vift_ros.train.data import TrainData, build_data, imu_keep, jitter, part_key, pose_statistics, sequence_latents
from vift_ros.train.pairs import PairHead, PairLoss, pair_poses
from vift_ros.train.qat import quantised, round_in_place

STATE_FILE = 'state.pt'


class WindowModel(nn.Module):
    """One training step's forward: a batch of windows -> (B, S, 6). Wraps VIFT (and in pairs mode the pair head)
    so that DDP sees one forward."""

    def __init__(self, model: VIFT, mode: str, head: PairHead | None = None) -> None:
        super().__init__()
        self.model, self.mode, self.head = model, mode, head

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.mode == 'latent':
            latents = batch['latents']
        else:  # images (B, S+1, 3, H, W) in end2end mode, IMU (B, 10S+1, 6)
            latents = self.model.encode_sequence(batch.get('images'), batch['imu'])
        if 'chunk' in batch:  # runs of consecutive windows: each latent was encoded once, now cut the windows
            latents = unfold_windows(latents, self.model.config.window)
        if 'imu_keep' in batch:  # modality dropout (training only): (B, S, 1) of 0 / 1 on the inertial half
            split = self.model.config.visual_dim
            latents = torch.cat([latents[..., :split], latents[..., split:] * batch['imu_keep']], dim=-1)
        if self.head is not None:  # pairs: one latent per window, straight to its pose
            return self.head(latents)
        return self.model.poses(latents)


@dataclass
class RunResult:
    """What :func:`train` returns."""

    out: Path
    best_epoch: int
    best: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    model: VIFT | None = None


def build_model(config: TrainConfig) -> VIFT:
    """The model to train: VIFT with the configured dimensions (encoders from ``config.encoder`` where needed)."""
    kwargs = dict(window=config.window, embed_dim=config.embed_dim, num_layers=config.num_layers, nhead=config.nhead,
                  dim_feedforward=config.dim_feedforward, inertial_dim=config.inertial_dim, dropout=config.dropout,
                  pose_net=config.pose_net)
    if config.mode == 'inertial':
        return VIFT(VIFTConfig.inertial(**kwargs))
    vconf = VIFTConfig.paper(modality=config.modality, img_h=config.img_h, img_w=config.img_w,
                             encoder_width=config.encoder_width, **kwargs)
    if config.encoder == 'random':
        model = VIFT(vconf)
        model.metadata = {'source': 'random_encoder', 'random': True}
    else:  # a Visual-Selective-VIO encoder file or a vift_ros checkpoint (vift_import_official)
        model = load_encoder(config.encoder, vconf)
    return model


def start_from(model: VIFT, path: str) -> None:
    """Load every weight of the vift_ros checkpoint ``path`` (``TrainConfig.init``) into ``model`` (same dims)."""
    start = load_checkpoint(path)
    if not isinstance(start, VIFT) or start.config != model.config:
        got = start.config if isinstance(start, VIFT) else type(start).__name__
        raise ValueError(f'init {path}: its model ({got}) is not the one configured ({model.config})')
    model.load_state_dict(start.state_dict())


def data_init(model: VIFT, sequences: list[SequenceArrays], encoder: bool = True,
              head: bool = False) -> dict[str, list[float]]:
    """Standardise the raw IMU inside the first convolution's initial weights, and start the output at the mean pose.

    ``conv(x)`` with weights ``W / std`` and bias ``b - sum(W mean / std)`` equals the initial ``conv`` applied to
    the standardised input: the gyro (about 0.1 rad/s) starts on the same footing as the specific force (about
    10 m/s^2). The last layer's bias starts at the mean relative pose of the training data. Only the initial weights
    change; the network is the same and still takes raw IMU. ``encoder=False`` (latent mode: the encoder is frozen and
    its latents already cached) or a model without an inertial encoder (visual only) leaves the convolution alone and
    only sets the output bias. ``head`` (``head_init``) also scales each row of the last layer's weights by the spread
    (std) of its pose component, so that the first outputs scatter around the mean pose as the data do instead of by
    about 0.3 rad and m whatever the component (rotations per frame are about 0.01 rad).
    """
    imu = np.concatenate([s.imu for s in sequences])
    mean, std = imu.mean(axis=0), imu.std(axis=0)
    gt_mean, gt_std = pose_statistics(sequences)
    with torch.no_grad():
        if encoder and model.config.uses_imu:
            conv = model.feature_net.inertial_encoder.encoder_conv[0]
            conv.weight /= torch.as_tensor(std, dtype=conv.weight.dtype)[None, :, None]
            conv.bias -= (conv.weight * torch.as_tensor(mean, dtype=conv.weight.dtype)[None, :, None]).sum(dim=(1, 2))
        last = [m for m in model.pose_net.modules() if isinstance(m, nn.Linear)][-1]
        last.bias.copy_(torch.as_tensor(gt_mean, dtype=torch.float32))
        if head:
            last.weight *= torch.as_tensor(gt_std, dtype=torch.float32)[:, None]
    stats = {'imu_mean': mean.tolist(), 'imu_std': std.tolist(), 'pose_mean': gt_mean.tolist()}
    return {**stats, 'pose_std': gt_std.tolist()} if head else stats


def trainable(model: VIFT, mode: str, head: PairHead | None = None) -> list[nn.Parameter]:
    """Parameters the optimiser updates: the pose network in latent mode (frozen encoders), the encoders and the
    pair head in pairs mode (the pose network unused), everything otherwise."""
    frozen = {'latent': model.feature_net, 'pairs': model.pose_net}.get(mode)
    if frozen is not None:
        for p in frozen.parameters():
            p.requires_grad_(False)
    if mode == 'latent':
        return list(model.pose_net.parameters())
    if mode == 'pairs':
        return [*model.feature_net.parameters(), *head.parameters()]
    return list(model.parameters())


def make_scheduler(optimizer: torch.optim.Optimizer, config: TrainConfig) -> torch.optim.lr_scheduler.LRScheduler:
    """Per-epoch learning-rate schedule (optional linear warm-up, then restarts / cosine / constant)."""
    if config.scheduler == 'restarts':
        main = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(optimizer, T_0=config.restart_epochs, T_mult=1)
    elif config.scheduler == 'cosine':
        main = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(config.epochs - config.warmup_epochs, 1))
    else:
        main = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda epoch: 1.0)
    if config.warmup_epochs <= 0:
        return main
    warm = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda e: (e + 1) / (config.warmup_epochs + 1))
    return torch.optim.lr_scheduler.SequentialLR(optimizer, [warm, main], milestones=[config.warmup_epochs])


def epoch_indices(dataset: WindowDataset, fraction: float, seed: int, epoch: int, chunk: int = 1) -> np.ndarray:
    """The windows of one epoch (with ``chunk`` > 1: the first windows of runs of ``chunk``), shuffled by a
    generator seeded with (seed, epoch); the first ``fraction`` of them. Runs lie on a grid of step ``chunk`` with
    a phase drawn per epoch, so an epoch covers every window about once."""
    rng = np.random.default_rng([seed, epoch])
    if chunk == 1:
        candidates = np.arange(len(dataset))
    else:
        starts = dataset.chunk_starts(chunk)
        phase = int(rng.integers(chunk))
        candidates = starts[(dataset.starts[starts] - phase) % chunk == 0]
    order = candidates[rng.permutation(len(candidates))]
    return order[:max(1, int(round(len(order) * fraction)))]


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {key: value.to(device, non_blocking=True) for key, value in batch.items()}


def dataset_batch(dataset: WindowDataset, indices: np.ndarray, mode: str, chunk: int = 1) -> dict[str, torch.Tensor]:
    """Gather windows (or runs of ``chunk`` windows); in end2end mode also their images."""
    if chunk > 1:
        batch = dataset.chunk_batch(indices, chunk)
        batch['gt'] = unfold_windows(batch['gt'], dataset.latents)
        batch['weight'] = batch['weight'].reshape(-1)
        batch['chunk'] = torch.tensor(chunk)
        return batch
    batch = dataset.batch(indices)
    if mode in ('end2end', 'pairs'):
        batch['images'] = torch.stack([dataset[int(i)]['images'] for i in indices])
    return batch


@torch.no_grad()
def streaming_poses(model: VIFT, imu: np.ndarray, window: int | None = None, chunk: int = 512,
                    images: torch.Tensor | None = None, pairs: int = 64) -> np.ndarray:
    """Relative poses (N-1, 6) of a model over a whole sequence in the node's streaming protocol, batched.

    ``imu`` has ``imu_len - 1`` rows per frame interval; ``images`` (N, 3, H, W) preprocessed, for models that use
    them. The latents are encoded ``pairs`` frame pairs at a time, then
    :func:`vift_ros.engines.vift.rolling_poses` runs ``chunk`` windows at a time: the numbers of
    :func:`vift_ros.engines.offline.run_streaming` (a test checks it), on the model's device, leaving its train/eval
    mode.
    """
    was_training = model.training
    model.eval()
    latents = sequence_latents(model, imu, images, pairs)
    poses = rolling_poses(model, latents, int(window or model.config.window), chunk=chunk)
    model.train(was_training)
    return poses.double().cpu().numpy()


def validate(model: VIFT, wrapped: WindowModel, data: TrainData, loss_fn: nn.Module, config: TrainConfig,
             device: torch.device) -> dict[str, float]:
    """Unweighted validation loss over the validation windows, and streaming trajectory metrics of the validation
    tails (:func:`val_trajectory`): their mean t_rel / r_rel over the tails long enough for 100 m segments."""
    model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for start in range(0, len(data.val), config.batch_size):
            indices = np.arange(start, min(start + config.batch_size, len(data.val)))
            batch = to_device(dataset_batch(data.val, indices, config.mode), device)
            total += float(loss_fn(wrapped(batch), batch['gt'])) * len(indices)
            count += len(indices)
    result = {'val_loss': total / count}
    t_rel, r_rel, speed = [], [], []
    for seq in data.val_sequences:
        est = val_trajectory(model, wrapped, data, seq, config.mode)
        gt_rel = matrix_to_pose6(relative_poses(seq.poses))
        speed.append(abs(np.linalg.norm(est[:, 3:], axis=1).sum() / np.linalg.norm(gt_rel[:, 3:], axis=1).sum() - 1.0))
        metrics = evaluate(seq.poses, chain_poses(est, start=seq.poses[0]))
        if math.isfinite(metrics['t_rel']):
            t_rel.append(metrics['t_rel'])
            r_rel.append(metrics['r_rel'])
    result.update(val_t_rel=float(np.mean(t_rel)) if t_rel else float('nan'),
                  val_r_rel=float(np.mean(r_rel)) if r_rel else float('nan'),
                  val_distance_err=float(np.mean(speed)))
    model.train()
    return result


def val_trajectory(model: VIFT, wrapped: WindowModel, data: TrainData, seq: SequenceArrays, mode: str) -> np.ndarray:
    """Relative poses (N-1, 6) of a validation tail as the node would stream them (in pairs mode: the pair head's
    pose of every pair). Latent mode streams the latents cached for the tail, which are those the frozen encoder
    gives the node."""
    if mode == 'latent':
        latents = data.val.latent_cache[part_key(seq)].to(next(model.parameters()).device)
        was_training = model.training
        model.eval()
        with torch.no_grad():
            poses = rolling_poses(model, latents, model.config.window)
        model.train(was_training)
        return poses.double().cpu().numpy()
    images = None if data.images is None else data.images.clip(seq.name, seq.first_frame,
                                                               seq.first_frame + seq.num_frames)
    if mode == 'pairs':
        return pair_poses(model, wrapped.head, seq.imu, images)
    return streaming_poses(model, seq.imu, images=images)


def _distributed() -> tuple[int, int]:
    world = int(os.environ.get('WORLD_SIZE', '1'))
    return (int(os.environ.get('RANK', '0')), world) if world > 1 else (0, 1)


def _rng_state() -> dict[str, Any]:
    return {'torch': torch.get_rng_state(), 'numpy': np.random.get_state(), 'python': random.getstate(),
            'cuda': torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state['torch'])
    np.random.set_state(state['numpy'])
    random.setstate(state['python'])
    if state.get('cuda') and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state['cuda'])


def write_history(out: Path, history: list[dict[str, float]]) -> None:
    """history.json, history.csv and curves.png (losses, learning rate, validation trajectory errors)."""
    (out / 'history.json').write_text(json.dumps(history, indent=1) + '\n')
    keys = sorted({key for row in history for key in row}, key=lambda k: (k != 'epoch', k))
    with open(out / 'history.csv', 'w', newline='') as stream:
        writer = csv.DictWriter(stream, fieldnames=keys)
        writer.writeheader()
        writer.writerows(history)
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    epochs = [row['epoch'] for row in history]
    panels = [('loss', ['train_loss', 'val_loss']), ('val trajectory', ['val_t_rel', 'val_r_rel']), ('lr', ['lr'])]
    fig, axes = plt.subplots(1, len(panels), figsize=(13, 3.6))
    for axis, (title, names) in zip(axes, panels):
        for name in names:
            values = [row.get(name, float('nan')) for row in history]
            if any(math.isfinite(v) for v in values):
                axis.plot(epochs, values, label=name)
        axis.set_title(title)
        axis.set_xlabel('epoch')
        if axis.lines:
            axis.legend()
            if title != 'lr':
                axis.set_yscale('log')
    fig.tight_layout()
    fig.savefig(out / 'curves.png', dpi=90)
    plt.close(fig)


def train(config: TrainConfig, resume: bool = False, progress: bool = True, stop_after: int | None = None) -> RunResult:
    """Train (or resume) the run of ``config`` in ``config.out``; returns the best epoch and its validation metrics.

    Model selection uses ``config.select`` on the validation split only; test sequences are not touched here.
    ``stop_after`` ends this call after that many epochs (the run stays resumable, as after an interruption).
    """
    rank, world = _distributed()
    device = torch.device(config.device if config.device != 'cuda' or world == 1 else f'cuda:{rank}')
    if world > 1 and not dist.is_initialized():
        dist.init_process_group('nccl' if device.type == 'cuda' else 'gloo')
    if config.threads:
        torch.set_num_threads(config.threads)
    out = Path(config.out)
    state_path = out / STATE_FILE
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        if not resume and state_path.exists():
            raise FileExistsError(f'{out} already holds a run ({STATE_FILE}); pass resume=True (--resume) to continue '
                                  'it, or choose another --out')
        (out / 'config.json').write_text(json.dumps(config.to_dict(), indent=1) + '\n')

    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    model = build_model(config)
    if config.init:
        start_from(model, config.init)
    if config.qat:  # latent mode: the frozen encoder as it will be stored caches the latents; buffers do not train
        round_in_place([*model.feature_net.parameters(), *model.buffers()], config.qat)
    data = build_data(config, latent_model=model if config.mode == 'latent' else None, device=device)
    init_stats = data_init(model, data.train.sequences, encoder=config.mode != 'latent',
                           head=config.head_init) if config.data_init else {}
    head = PairHead.for_sequences(model.latent_dim, data.train.sequences) if config.mode == 'pairs' else None
    model.to(device)
    if head is not None:
        head.to(device)
    params = trainable(model, config.mode, head)
    optimizer = torch.optim.AdamW(params, lr=config.lr, betas=config.betas, weight_decay=config.weight_decay)
    scheduler = make_scheduler(optimizer, config)
    loss_fn = PairLoss(head) if head is not None else build_loss(config.loss, config.angle_weight)
    if config.speed_weight is not None:
        loss_fn = SpeedWeighted(loss_fn, config.speed_weight)
    balanced = config.loss.startswith('data_')

    start_epoch, history, best = 0, [], {'epoch': -1, 'score': float('inf')}
    if resume:
        if not state_path.is_file():
            raise FileNotFoundError(f'--resume: no {STATE_FILE} in {out}')
        state = torch.load(state_path, map_location='cpu', weights_only=False)
        saved = TrainConfig.from_dict(state['config'])
        free = ('device', 'threads') + (('epochs',) if config.scheduler != 'cosine' else ())
        changed = [k for k, v in saved.to_dict().items() if k not in free and v != config.to_dict()[k]]
        if changed:
            raise ValueError(f'--resume: the configuration differs from the saved run in {changed}')
        model.load_state_dict(state['model'])
        if head is not None:
            head.load_state_dict(state['head'])
        optimizer.load_state_dict(state['optimizer'])
        scheduler.load_state_dict(state['scheduler'])
        start_epoch, history, best, init_stats = state['epoch'] + 1, state['history'], state['best'], state['init']
        _set_rng_state(state['rng'])

    wrapped: nn.Module = WindowModel(model, config.mode, head)
    if world > 1:
        wrapped = nn.parallel.DistributedDataParallel(wrapped, device_ids=[rank] if device.type == 'cuda' else None)
    plain = wrapped.module if world > 1 else wrapped
    model.train()
    if config.mode == 'latent':
        model.feature_net.eval()

    last_epoch = config.epochs if stop_after is None else min(config.epochs, start_epoch + stop_after)
    for epoch in range(start_epoch, last_epoch):
        indices = epoch_indices(data.train, config.epoch_fraction, config.seed, epoch, config.chunk)
        runs = config.batch_size // config.chunk
        batches = [indices[b:b + runs] for b in range(0, len(indices), runs)]
        batches = [b for b in batches if len(b) == runs or len(batches) == 1]
        tic, total, seen = time.time(), 0.0, 0
        augment = torch.Generator().manual_seed(config.seed * 100_003 + epoch)
        bar = tqdm(batches, desc=f'epoch {epoch + 1}/{config.epochs}', unit='batch', disable=not progress or rank,
                   leave=False)
        for chunk in bar:
            shard = chunk[rank::world]  # every rank takes its share of the same global batch
            batch = dataset_batch(data.train, shard, config.mode, config.chunk)
            if config.augment:
                batch['images'] = jitter(batch['images'], augment)
            if config.drop_imu:
                batch['imu_keep'] = imu_keep(batch['gt'].shape[:2], config.drop_imu, augment)
            batch = to_device(batch, device)
            optimizer.zero_grad(set_to_none=True)
            with quantised(params, config.qat):
                loss = loss_fn(wrapped(batch), batch['gt'], batch['weight'] if balanced else None)
                loss.backward()
            optimizer.step()
            total += loss.item() * len(shard) * config.chunk
            seen += len(shard) * config.chunk
            bar.set_postfix(loss=f'{total / seen:.4f}', win_s=f'{seen * world / (time.time() - tic):.0f}')
        bar.close()
        lr = optimizer.param_groups[0]['lr']
        scheduler.step()
        if rank == 0:
            row = {'epoch': epoch, 'train_loss': total / max(seen, 1), 'lr': lr, 'seconds': time.time() - tic,
                   'windows': seen * world}
            with quantised(params, config.qat):
                row.update(validate(model, plain, data, loss_fn, config, device))
            history.append(row)
            score = row[config.select]
            if math.isfinite(score) and score < best['score']:
                best = {'epoch': epoch, 'score': score, **{k: v for k, v in row.items() if k.startswith('val_')}}
            meta = _metadata(config, data, history, best, init_stats)
            if best['epoch'] == epoch:
                save_checkpoint(out / 'best.pt', model, meta)
            save_checkpoint(out / 'last.pt', model, meta)
            with atomic_write(state_path) as stream:
                torch.save({'config': config.to_dict(), 'epoch': epoch, 'model': model.state_dict(),
                            'head': None if head is None else head.state_dict(),
                            'optimizer': optimizer.state_dict(), 'scheduler': scheduler.state_dict(),
                            'history': history, 'best': best, 'init': init_stats, 'rng': _rng_state()}, stream)
            write_history(out, history)
            shown = ' '.join(f'{k} {v:.4g}' for k, v in row.items() if k != 'epoch')
            tqdm.write(f'epoch {epoch + 1}/{config.epochs} {shown}')
        if world > 1:
            dist.barrier()
    result = RunResult(out, best['epoch'], best, history)
    if rank == 0 and (out / 'best.pt').is_file():
        result.model = load_model(str(out / 'best.pt'))
    return result


def _metadata(config: TrainConfig, data: TrainData, history: list[dict[str, float]], best: dict[str, float],
              init_stats: dict) -> dict[str, Any]:
    """Checkpoint metadata; ``random``/``random_pose_net`` False: the trained weights are not the seeded start
    (a frozen ``--encoder random`` stays visible in ``train_config``)."""
    return {'source': 'vift_train', 'mode': config.mode, 'train_config': config.to_dict(), 'data': data.described,
            'random': False, 'random_pose_net': config.mode == 'pairs',
            'epochs_trained': len(history), 'best_epoch': best['epoch'], 'selected_by': config.select,
            'val': {k: v for k, v in best.items() if k.startswith('val_')},
            'last_val': {k: v for k, v in history[-1].items() if k.startswith('val_')}, 'data_init': init_stats}
