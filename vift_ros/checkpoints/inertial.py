"""The inertial filter's checkpoint: :func:`save_filter` / :func:`filter_payload` write an
:class:`~vift_ros.engines.inertial.InertialFilter`, :func:`filter_from_payload` reads one back.

A filter checkpoint is a torch file that loads with ``weights_only=True`` (dicts, lists, numbers, strings only)::

    {'format': 'vift_ros.checkpoint', 'version': 1, 'engine': 'inertial_ekf', 'ekf_config': EKFConfig.to_dict(),
     'variant': 'fixed', 'cues': <LearnedCues parameters> | None, 'cue_scales': {...}, 'metadata': {...}}

``variant`` names the learned parts used (:data:`vift_ros.filter.cues.VARIANTS`).
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from vift_ros.checkpoints.format import FORMAT, VERSION, CheckpointError, plain
from vift_ros.engines.inertial import InertialFilter
from vift_ros.filter.config import EKFConfig
from vift_ros.io import atomic_write

ENGINE = 'inertial_ekf'


def save_filter(path: str | os.PathLike, config: EKFConfig, variant: str, cues: Mapping | None,
                metadata: Mapping[str, Any], cue_scales: Mapping | None = None) -> Path:
    """Write a filter checkpoint atomically (checked as :func:`filter_payload`)."""
    payload = filter_payload(config, variant, cues, metadata, cue_scales)
    path = Path(path)
    with atomic_write(path) as stream:
        torch.save(payload, stream)
    return path


def filter_payload(config: EKFConfig, variant: str, cues: Mapping | None, metadata: Mapping[str, Any],
                   cue_scales: Mapping | None = None) -> dict[str, Any]:
    """The checkpoint dict of a filter (checked: the variant must exist and get the cues it needs)."""
    from vift_ros.filter.cues import VARIANTS, make_cues

    if variant not in VARIANTS:
        raise ValueError(f'unknown variant {variant!r}; one of {", ".join(VARIANTS)}')
    make_cues(variant, None if cues is None else dict(cues), None, dict(cue_scales or {}))  # raises if unusable
    return {'format': FORMAT, 'version': VERSION, 'engine': ENGINE,
            'ekf_config': plain(config.to_dict(), 'ekf_config'), 'variant': variant,
            'cues': plain(None if cues is None else dict(cues), 'cues'),
            'cue_scales': plain(dict(cue_scales or {}), 'cue_scales'), 'metadata': plain(dict(metadata), 'metadata')}


def filter_from_payload(raw: Mapping, path: str | os.PathLike) -> InertialFilter:
    """The :class:`InertialFilter` of a loaded checkpoint dict whose ``engine`` is ``'inertial_ekf'``."""
    for key, kind in (('ekf_config', Mapping), ('variant', str), ('metadata', Mapping), ('cue_scales', Mapping)):
        if not isinstance(raw.get(key), kind):
            raise CheckpointError(f"{path}: '{key}' is missing or not a {kind.__name__} "
                                  f'(got {type(raw.get(key)).__name__})')
    if raw.get('cues') is not None and not isinstance(raw['cues'], Mapping):
        raise CheckpointError(f"{path}: 'cues' must be a dict or None, got {type(raw['cues']).__name__}")
    try:
        config = EKFConfig.from_dict(dict(raw['ekf_config']))
        model = InertialFilter(config, raw['variant'], None if raw['cues'] is None else dict(raw['cues']),
                               dict(raw['cue_scales']), {**raw['metadata'], 'checkpoint': str(path)})
        model.engine()  # the variant and its cues must build
    except (TypeError, ValueError, KeyError) as error:
        raise CheckpointError(f'{path}: invalid inertial filter: {error}') from error
    return model


__all__ = ['ENGINE', 'filter_from_payload', 'filter_payload', 'save_filter']
