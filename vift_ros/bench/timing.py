"""The models ``vift_bench`` measures, and the engine timings: one encoder pass per frame pair, one
``StreamingVIO.push`` (or filter push) per frame, on the real frames.

Model names: ``random`` (paper-size VIFT, seeded random weights), the packaged ``inertial`` (alias ``default``: the
inertial filter, float64, not a network), ``vift-inertial`` and ``vio-rendered`` (skipped with a message while its
file does not exist), ``vio-ekf-rendered`` (the inertial filter with the visual-only network's speed, timed as that
network and the fused push), ``random-lite`` (``VIFTConfig.lite()`` with seeded random weights: the lite model's cost
before its trained file exists, and the tiny configuration of the tests), or a checkpoint path.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vift_ros.bench.machine import in_worker_thread, synchronize
from vift_ros.checkpoints import ALIASES, kind_of, make_engine
from vift_ros.checkpoints import PACKAGED as CHECKPOINTS
from vift_ros.engines.precision import Precision, filter_precision
from vift_ros.engines.vift import model_precision

PACKAGED = tuple(CHECKPOINTS)  # the packaged checkpoints' names (vift_ros.checkpoints.PACKAGED)
DEFAULT_MODELS = ('random', *PACKAGED)
RANDOM_LITE = 'random-lite'


class SkipModel(Exception):
    """A model (or a model and precision) that is not measured, with the reason printed and written instead."""


@dataclass
class BenchModel:
    """A loaded model: ``name`` as asked, ``node_model_path`` what the node is given (a temporary checkpoint for
    ``random-lite``), ``model`` a VIFT or an ``InertialFilter``."""

    name: str
    model: object
    node_model_path: str

    @property
    def network(self):
        """The VIFT network that is timed (the fused filter's visual one), ``None`` for the inertial filter."""
        return kind_of(self.model).network(self.model)

    @property
    def is_filter(self) -> bool:
        """The inertial filter alone: no network to time."""
        return self.network is None

    @property
    def visual(self) -> bool:
        return not self.is_filter and self.network.config.uses_images

    def precision(self, requested: str, device: torch.device) -> Precision:
        if self.is_filter:
            return filter_precision(requested)
        return model_precision(self.network.config, requested, device)

    def skip_reason(self, requested: str, measured: dict[str, Precision], device: torch.device) -> str | None:
        """Why ``requested`` is not measured for this model: the filter has no bf16; a precision that resolves to
        one already measured (bf16 of a model without an image encoder) is the same engine."""
        if self.is_filter and requested != 'fp32':
            return filter_precision(requested).reason
        resolved = self.precision(requested, device)
        for other, done in measured.items():
            if done.name == resolved.name:
                return f'{resolved.reason}: the same engine as {other}'
        return None


def load_bench_model(name: str, workdir: Path) -> BenchModel:
    """Load ``name`` (module docstring); :class:`SkipModel` when a packaged file is missing."""
    from vift_ros.checkpoints import default_model_path, load_model, save_checkpoint
    from vift_ros.model import VIFT, VIFTConfig

    if name == RANDOM_LITE:
        torch.manual_seed(0)
        model = VIFT(VIFTConfig.lite()).eval()
        model.metadata = {'source': 'random', 'random': True, 'seed': 0}
        path = save_checkpoint(Path(workdir) / 'random_lite.pt', model)
        return BenchModel(name, model, str(path))
    packaged = name in CHECKPOINTS or name in ALIASES
    if packaged and not default_model_path(name).is_file():
        raise SkipModel(f'no file {default_model_path(name)} (packaged model {name!r} not trained / installed yet)')
    if not packaged and name != 'random' and not Path(name).is_file():
        raise SkipModel(f'no checkpoint file {name}')
    return BenchModel(name, load_model(name), name if packaged or name == 'random' else str(Path(name).resolve()))


def pose_flops(config, window: int) -> int:
    """FLOPs (2 x multiply-adds) of one pose-network pass over a full window of ``window`` latents: the transformer's
    input and output layers, attention (projections, scores, weighted sum) and feed-forward per layer; or the MLP."""
    w, d = window, config.latent_dim
    if config.pose_net == 'mlp':
        return 2 * w * (d * 64 + 64 * 128 + 128 * 64 + 64 * 6)
    e, f = config.embed_dim, config.dim_feedforward
    per_layer = 2 * w * e * 3 * e + 2 * 2 * w * w * e + 2 * w * e * e + 2 * 2 * w * e * f
    return 2 * w * d * e + config.num_layers * per_layer + 2 * w * e * e + 2 * w * e * 6


def model_flops(bench: BenchModel) -> dict:
    """``flops_per_frame`` (encoder pass + pose pass over the full window) and its parts; ``None`` for the filter."""
    if bench.is_filter:
        return {'flops_per_frame': None, 'encoder_flops': None, 'pose_flops': None,
                'flops_counted': 'the inertial filter: a small EKF, not a network'}
    return config_flops(bench.network.config)


def config_flops(config) -> dict:
    """:func:`model_flops` of a VIFT config."""
    from vift_ros.model.vift import encoder_flops

    encoder, pose = encoder_flops(config), pose_flops(config, config.window)
    return {'flops_per_frame': encoder + pose, 'encoder_flops': encoder, 'pose_flops': pose,
            'flops_counted': 'encoder_flops (image + inertial encoders, one frame pair) + one pose-network pass over '
                             f'a full window of {config.window} latents; multiply-add = 2 FLOPs'}


def summary_ms(seconds: list[float]) -> dict:
    """``{'median': ..., 'p95': ...}`` in ms (``None`` for no samples)."""
    if not seconds:
        return {'median': None, 'p95': None}
    ms = np.asarray(seconds) * 1e3
    return {'median': float(np.median(ms)), 'p95': float(np.percentile(ms, 95))}


def load_frames(kitti_root: Path, sequence: str, frames: int):
    """The real frames (image_0, mono8) and IMU of ``sequence``: (images, imu intervals, stamps, the camera matrix
    (3, 3), which the node has from camera_info)."""
    from vift_ros.data import KittiSequence

    seq = KittiSequence(kitti_root, sequence, camera='image_0', frames=(0, frames))
    images = [seq.load_image(i) for i in range(seq.num_frames)]
    intervals = [seq.imu_interval(i - 1) if i else None for i in range(seq.num_frames)]
    return images, intervals, np.asarray(seq.times, dtype=np.float64), seq.projection[:, :3]


def time_engine(bench: BenchModel, requested: str, frames, device: torch.device,
                threads: int | None = None) -> dict:
    """Push timings of one model at one precision on ``frames`` (:func:`load_frames`), on a worker thread as the node
    runs its engine (on a loaded machine, the same pushes on the main thread's OpenMP team were measured several
    times slower), with the node's thread count: ``threads`` (its ``num_threads``) or ``default_threads``."""
    return in_worker_thread(_time_engine, bench, requested, frames, device, threads)


def _time_engine(bench: BenchModel, requested: str, frames, device: torch.device, threads: int | None) -> dict:
    engine = _engine(bench, requested, frames, device)
    with _node_threads(engine, threads):
        return _timings(bench, engine, frames, device)


def _engine(bench: BenchModel, requested: str, frames, device: torch.device):
    engine = make_engine(bench.model, device=device, precision=requested, imu_time_offset=0.0)
    engine.set_camera(frames[3])  # as the node, from camera_info (the fused VIO's road plane)
    return engine


@contextlib.contextmanager
def _node_threads(engine, threads: int | None) -> Iterator[None]:
    """torch's threads as the node sets them for ``engine`` (``threads``, else its ``default_threads``), restored
    after."""
    wanted, restore = threads or engine.default_threads, torch.get_num_threads()
    if wanted and wanted != restore:
        torch.set_num_threads(wanted)
    try:
        yield
    finally:
        if torch.get_num_threads() != restore:
            torch.set_num_threads(restore)


def _timings(bench: BenchModel, engine, frames, device: torch.device) -> dict:
    images, intervals, stamps, _ = frames
    pushes = []
    for image, imu, stamp in zip(images, intervals, stamps):
        synchronize(device)
        started = time.perf_counter()
        result = engine.push(stamp, imu=imu, image=image if bench.visual else None)
        synchronize(device)
        if result is not None:
            pushes.append(time.perf_counter() - started)
    push = summary_ms(pushes[1:] if len(pushes) > 2 else pushes)  # the first pass sets up oneDNN primitives
    return {'precision': engine.precision.name, 'precision_reason': engine.precision.reason,
            'push_ms': push, 'engine_fps': 1e3 / push['median'] if push['median'] else None,
            'engine_frames': len(pushes), 'push_samples_s': pushes[1:] if len(pushes) > 2 else pushes}


def time_encoders(bench: BenchModel, precisions: list[str], frames, device: torch.device, repeats: int,
                  threads: int | None = None) -> dict[str, dict]:
    """The encoder pass (image and inertial encoders on one frame pair, ``StreamingVIO.encoder_pass``) of one model
    in each of ``precisions``, timed round-robin: ``repeats`` rounds of one call per precision after an untimed one,
    so that a host whose speed drifts (shared hosts drift by 20-30 % within minutes) moves every precision alike and
    their ratios hold. On a worker thread, each engine with the node's threads (:func:`time_engine`). ``{precision:
    {'median', 'p95'}}`` in ms."""
    return in_worker_thread(_time_encoders, bench, precisions, frames, device, repeats, threads)


def _time_encoders(bench: BenchModel, precisions: list[str], frames, device: torch.device, repeats: int,
                   threads: int | None) -> dict[str, dict]:
    images, intervals, stamps, _ = frames
    built = {}
    for requested in precisions:
        engine = built[requested] = _engine(bench, requested, frames, device)
        with _node_threads(engine, threads):
            for k in range(2):  # the encoder input then holds a real pair
                engine.push(stamps[k], imu=intervals[k], image=images[k] if bench.visual else None)
    imu = torch.from_numpy(np.asarray(intervals[1], dtype=np.float32))[None].to(device)
    times: dict[str, list[float]] = {requested: [] for requested in precisions}
    for rounds in range(repeats + 1):
        for requested, engine in built.items():
            with _node_threads(engine, threads):
                synchronize(device)
                started = time.perf_counter()
                engine.network_engine.encoder_pass(imu)
                synchronize(device)
            if rounds:
                times[requested].append(time.perf_counter() - started)
    return {requested: summary_ms(samples) for requested, samples in times.items()}


def pooled_timing(before: dict, *rounds: dict) -> dict:
    """``before`` (:func:`time_engine`) with the push figures of every run pooled: the engine timed before the node
    and again before each of its rounds, so that a machine whose speed drifts meanwhile (shared hosts drift by
    20-30 % within minutes) moves the engine figure with the node's. Each run's own median is kept
    (``push_ms_before_node``, ``push_ms_rounds``)."""
    runs = (before, *rounds)
    pushes = [sample for run in runs for sample in run['push_samples_s']]
    push = summary_ms(pushes)
    return {**before, 'push_ms': push, 'engine_fps': 1e3 / push['median'] if push['median'] else None,
            'engine_frames': sum(run['engine_frames'] for run in runs), 'push_samples_s': pushes,
            'push_ms_before_node': before['push_ms'], 'push_ms_rounds': [run['push_ms'] for run in rounds]}


def workdir(parent: str | os.PathLike | None = None) -> tempfile.TemporaryDirectory:
    return tempfile.TemporaryDirectory(prefix='vift_bench_', dir=parent)


__all__ = ['DEFAULT_MODELS', 'PACKAGED', 'RANDOM_LITE', 'BenchModel', 'SkipModel', 'load_bench_model', 'load_frames',
           'config_flops', 'model_flops', 'pooled_timing', 'pose_flops', 'summary_ms', 'time_encoders', 'time_engine',
           'workdir']
