"""The table of checkpoint kinds: each ``engine`` key of a file, the function that reads it and the engine it runs
in; the packaged checkpoints by name; :func:`load_model` and :func:`make_engine`.

This is the one place that knows the kinds of model: everything above (the pipeline, the node, the tools) calls
:func:`load_model` and :func:`make_engine` and then only the engine interface
(:class:`vift_ros.engines.base.OdometryEngine`).
"""
from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from vift_ros.checkpoints.format import (
    FORMAT,
    VERSION,
    CheckpointError,
    read_torch_file,
    save_checkpoint,
    seeded,
    vift_from_payload,
)
from vift_ros.checkpoints.fused import fused_from_payload, save_fused
from vift_ros.checkpoints.inertial import filter_from_payload, save_filter
from vift_ros.engines.fused import VisualInertialFilter
from vift_ros.engines.inertial import InertialFilter
from vift_ros.engines.precision import filter_precision
from vift_ros.engines.vift import StreamingVIO
from vift_ros.model.vift import VIFT, VIFTConfig

PACKAGED = {'inertial': 'inertial.pt', 'vift-inertial': 'vift_inertial.pt',  # names -> checkpoints/packaged/
            'vio-rendered': 'vio_rendered.pt', 'vio-ekf-rendered': 'vio_ekf_rendered.pt'}
ALIASES = {'default': 'inertial'}  # 'default': the packaged checkpoint the node runs unless told otherwise
PACKAGED_DIR = Path(__file__).resolve().parent / 'packaged'


def packaged_name(name: str) -> str:
    """The packaged checkpoint ``name`` stands for (an alias resolved); ValueError for an unknown name."""
    name = ALIASES.get(name, name)
    if name not in PACKAGED:
        raise ValueError(f'no packaged model {name!r}; one of {", ".join([*PACKAGED, *ALIASES])}')
    return name


def default_model_path(name: str = 'default') -> Path:
    """The file of a packaged checkpoint (:data:`PACKAGED`, or an alias of :data:`ALIASES`): ``'inertial'`` the
    inertial filter, ``'vift-inertial'`` VIFT's inertial branch, ``'vio-rendered'`` the lite VIFT trained on rendered
    KITTI, ``'vio-ekf-rendered'`` the fused VIO (the filter with a visual speed network); ``'default'`` the node's."""
    return PACKAGED_DIR / PACKAGED[packaged_name(name)]


def _vift_engine(model: VIFT, window: int | None, device: str | torch.device, imu_time_offset: float,
                 precision: str, imu_noise: Mapping[str, float] | None) -> StreamingVIO:
    return StreamingVIO(model, window, device, precision)


def _no_window(kind: str, window: int | None) -> None:
    if window is not None:
        raise ValueError(f'window={window}: the {kind} has no window of latents to set; leave it unset')


def _filter_engine(model: InertialFilter, window: int | None, device: str | torch.device, imu_time_offset: float,
                   precision: str, imu_noise: Mapping[str, float] | None):
    _no_window('inertial filter', window)
    engine = model.engine(imu_time_offset, imu_noise)
    engine.precision = filter_precision(precision)
    return engine


def _fused_engine(model: VisualInertialFilter, window: int | None, device: str | torch.device,
                  imu_time_offset: float, precision: str, imu_noise: Mapping[str, float] | None):
    _no_window('fused VIO (its visual network keeps its own window)', window)
    return model.engine(imu_time_offset, device, precision, imu_noise)


def _save_vift(path: str | os.PathLike, model: VIFT) -> Path:
    return save_checkpoint(path, model.cpu(), storage=model.metadata.get('storage', 'fp32'))


def _save_filter(path: str | os.PathLike, model: InertialFilter) -> Path:
    return save_filter(path, model.config, model.variant, model.cues, model.metadata, model.cue_scales)


def _save_fused(path: str | os.PathLike, model: VisualInertialFilter) -> Path:
    return save_fused(path, model.filter, model.visual, model.noise, model.metadata,
                      model.visual.metadata.get('storage', 'fp32'))


@dataclass(frozen=True)
class Kind:
    """One kind of checkpoint: the ``engine`` key of its file, the model class :func:`load_model` returns, how the
    file's dict is read, how the model is saved, which engine runs it, the VIFT network it runs (``network``, None:
    none) and whether that engine is a filter (``is_filter``: streaming is its only protocol, it has its own
    covariances and applies the data's IMU time offset itself)."""

    key: str
    model: type
    read: Callable[[Mapping, str | os.PathLike, str | torch.device], Any]
    save: Callable[[str | os.PathLike, Any], Path]
    engine: Callable[..., Any]
    network: Callable[[Any], VIFT | None]
    is_filter: bool


KINDS = {kind.key: kind for kind in (
    Kind('vift', VIFT, vift_from_payload, _save_vift, _vift_engine, lambda model: model, is_filter=False),
    Kind('inertial_ekf', InertialFilter, lambda raw, path, device: filter_from_payload(raw, path), _save_filter,
         _filter_engine, lambda model: None, is_filter=True),
    Kind('visual_ekf', VisualInertialFilter, fused_from_payload, _save_fused, _fused_engine,
         lambda model: model.visual, is_filter=True),
)}


def kind_of(model: Any) -> Kind:
    """The :class:`Kind` of a loaded model; TypeError for anything :func:`load_model` does not return."""
    for kind in KINDS.values():
        if isinstance(model, kind.model):
            return kind
    raise TypeError(f'not a vift_ros model: {type(model).__name__} (one of '
                    f'{", ".join(kind.model.__name__ for kind in KINDS.values())})')


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = 'cpu'):
    """The model of a vift_ros checkpoint file, read by the :data:`KINDS` entry of its ``engine`` key ('vift' for
    files without one): a VIFT network in eval mode on ``device``, an ``InertialFilter`` or a
    ``VisualInertialFilter``."""
    raw = read_torch_file(path, 'checkpoint', allow_pickle=False)
    if not isinstance(raw, Mapping) or raw.get('format') != FORMAT:
        raise CheckpointError(f"{path} is not a vift_ros checkpoint (no 'format': {FORMAT!r} marker); for "
                              'Visual-Selective-VIO / VIFT files use load_official')
    version = raw.get('version')
    if not isinstance(version, int) or not 1 <= version <= VERSION:
        raise CheckpointError(f'{path} has format version {version!r}; this vift_ros reads versions 1..{VERSION}')
    key = raw.get('engine', 'vift')
    if key not in KINDS:
        raise CheckpointError(f'{path}: unknown engine {key!r}; this vift_ros reads '
                              + ', '.join(repr(k) for k in KINDS))
    return KINDS[key].read(raw, path, device)


def save_model(path: str | os.PathLike, model: Any) -> Path:
    """Write a loaded model back (its own kind's saver; a VIFT network in the storage its metadata names)."""
    return kind_of(model).save(path, model)


def load_model(spec: str | os.PathLike, device: str | torch.device = 'cpu'):
    """``'random'``: paper-size VIFT with seeded (seed 0) random weights, ``metadata['random'] = True``; a packaged
    name or alias (:func:`default_model_path`); anything else: a checkpoint file (:func:`load_checkpoint`)."""
    if spec == 'random':
        model = seeded(lambda: VIFT(VIFTConfig.paper()))
        model.metadata = {'source': 'random', 'random': True, 'seed': 0}
        return model.to(device).eval()
    if isinstance(spec, str) and (spec in PACKAGED or spec in ALIASES):
        path = default_model_path(spec)
        if not path.is_file():
            raise CheckpointError(f'no packaged model {spec!r} at {path}: pass a checkpoint path, or '
                                  "'random' for untrained weights")
        return load_checkpoint(path, device)
    return load_checkpoint(spec, device)


def make_engine(model: Any, window: int | None = None, device: str | torch.device = 'cpu',
                imu_time_offset: float = 0.0, precision: str = 'fp32', imu_noise: Mapping[str, float] | None = None):
    """The streaming engine of a loaded model (:class:`~vift_ros.engines.base.OdometryEngine`): ``StreamingVIO``
    for VIFT (``window`` None: the model's), ``InertialOdometry`` for an ``InertialFilter`` and ``FusedOdometry``
    for a ``VisualInertialFilter`` (both on the CPU, no window: ``window`` must be None). ``imu_time_offset`` reaches
    only the engines whose ``applies_time_offset`` is True; for VIFT the caller shifts the IMU stamps. ValueError for
    a bad ``window`` or ``precision``. ``imu_noise`` (:data:`vift_ros.filter.config.IMU_NOISE` names) replaces a
    filter's IMU noise; a VIFT network learnt its own and takes none."""
    return kind_of(model).engine(model, window, device, imu_time_offset, precision, imu_noise)


__all__ = ['ALIASES', 'KINDS', 'PACKAGED', 'PACKAGED_DIR', 'Kind', 'default_model_path', 'kind_of', 'load_checkpoint',
           'load_model', 'make_engine', 'packaged_name', 'save_model']
