"""The fused VIO's checkpoint (``engine`` ``'visual_ekf'``): the inertial filter's payload, the visual network's
payload and the speed noise in one file; :func:`save_fused` writes a
:class:`~vift_ros.engines.fused.VisualInertialFilter`, :func:`fused_from_payload` reads one back."""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from vift_ros.checkpoints.format import FORMAT, CheckpointError, plain, vift_from_payload, vift_payload
from vift_ros.checkpoints.inertial import filter_from_payload, filter_payload
from vift_ros.engines.fused import SpeedNoise, VisualInertialFilter
from vift_ros.engines.inertial import InertialFilter
from vift_ros.io import atomic_write

ENGINE = 'visual_ekf'


def save_fused(path: str | os.PathLike, inertial: InertialFilter, visual: torch.nn.Module, noise: SpeedNoise,
               metadata: Mapping[str, Any], storage: str = 'fp32') -> Path:
    """Write a ``'visual_ekf'`` checkpoint atomically (the network's weights in ``storage``, as save_checkpoint)."""
    if visual.config.modality != 'visual':
        raise ValueError(f'the speed network must be visual-only, got modality {visual.config.modality!r}')
    payload = {'format': FORMAT, 'version': 1, 'engine': ENGINE,
               'filter': filter_payload(inertial.config, inertial.variant, inertial.cues, inertial.metadata,
                                        inertial.cue_scales),
               'visual': vift_payload(visual, None, storage),
               'speed_noise': dataclasses.asdict(noise), 'metadata': plain(dict(metadata), 'metadata')}
    path = Path(path)
    with atomic_write(path) as stream:
        torch.save(payload, stream)
    return path


def fused_from_payload(raw: Mapping, path: str | os.PathLike, device: str | torch.device = 'cpu'
                       ) -> VisualInertialFilter:
    """The :class:`VisualInertialFilter` of a loaded checkpoint dict whose ``engine`` is ``'visual_ekf'``."""
    for key in ('filter', 'visual', 'speed_noise', 'metadata'):
        if not isinstance(raw.get(key), Mapping):
            raise CheckpointError(f"{path}: '{key}' is missing or not a dict (got {type(raw.get(key)).__name__})")
    inertial = filter_from_payload(raw['filter'], path)
    visual = vift_from_payload(raw['visual'], path, device)
    if visual.config.modality != 'visual':
        raise CheckpointError(f'{path}: the speed network must be visual-only, got {visual.config.modality!r}')
    try:
        noise = SpeedNoise(**raw['speed_noise'])
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: invalid 'speed_noise': {error}") from error
    metadata = {**raw['metadata'], 'checkpoint': str(path)}
    metadata.setdefault('train_config', visual.metadata.get('train_config', {}))
    return VisualInertialFilter(inertial, visual, noise, metadata)


__all__ = ['ENGINE', 'fused_from_payload', 'save_fused']
