"""The inertial filter as a checkpoint: :class:`InertialFilter` (what ``load_model`` returns for it) and
:func:`save_filter` (the builder of ``vift_ros/models/default.pt``).

A filter checkpoint is a torch file that loads with ``weights_only=True`` (dicts, lists, numbers, strings only)::

    {'format': 'vift_ros.checkpoint', 'version': 1, 'engine': 'inertial_ekf', 'ekf_config': EKFConfig.to_dict(),
     'variant': 'fixed', 'cues': <LearnedCues parameters> | None, 'cue_scales': {...}, 'metadata': {...}}

``variant`` names the learned parts used (:data:`vift_ros.inertial.learn.VARIANTS`).
"""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from vift_ros.inertial.ekf import EKFConfig
from vift_ros.inertial.engine import InertialOdometry
from vift_ros.io import atomic_write
from vift_ros.model.checkpoint import FORMAT, VERSION, CheckpointError, _plain

ENGINE = 'inertial_ekf'


@dataclasses.dataclass
class InertialFilter:
    """A loaded filter checkpoint; :meth:`engine` (or ``make_engine``) builds a fresh streaming engine from it."""

    config: EKFConfig
    variant: str = 'fixed'
    cues: dict | None = None
    cue_scales: dict = dataclasses.field(default_factory=dict)
    metadata: dict = dataclasses.field(default_factory=dict)
    modality = 'inertial'

    def engine(self, imu_time_offset: float | None = None) -> InertialOdometry:
        """An :class:`InertialOdometry`; ``imu_time_offset`` (s) replaces the config's (e.g. the KITTI ``.mat``
        offset, :data:`vift_ros.data.kitti.KITTI_MAT_IMU_TIME_OFFSET_S`)."""
        from vift_ros.inertial.learn import make_cues

        config = self.config if imu_time_offset is None else dataclasses.replace(
            self.config, imu_time_offset=float(imu_time_offset))
        return InertialOdometry(config, make_cues(self.variant, self.cues, None, self.cue_scales or None))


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
    from vift_ros.inertial.learn import VARIANTS, make_cues

    if variant not in VARIANTS:
        raise ValueError(f'unknown variant {variant!r}; one of {", ".join(VARIANTS)}')
    make_cues(variant, None if cues is None else dict(cues), None, dict(cue_scales or {}))  # raises if unusable
    return {'format': FORMAT, 'version': VERSION, 'engine': ENGINE,
            'ekf_config': _plain(config.to_dict(), 'ekf_config'), 'variant': variant,
            'cues': _plain(None if cues is None else dict(cues), 'cues'),
            'cue_scales': _plain(dict(cue_scales or {}), 'cue_scales'), 'metadata': _plain(dict(metadata), 'metadata')}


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


__all__ = ['ENGINE', 'InertialFilter', 'filter_from_payload', 'filter_payload', 'save_filter']
