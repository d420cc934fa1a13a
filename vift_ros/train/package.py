"""Every packager of the shipped checkpoints, in one place: a training run's selected network (:func:`package_run`),
the fused VIO (:func:`package_fused`, :func:`refit_fused`) and the inertial filter (:func:`package_filter`), each
with what it was trained or tuned on in its metadata. The tools (``tools/package_vio.py``,
``tools/inertial_study.py package``) only parse their command lines."""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from vift_ros.checkpoints import kind_of, load_checkpoint, load_model, save_checkpoint
from vift_ros.checkpoints.fused import save_fused
from vift_ros.checkpoints.inertial import save_filter
from vift_ros.engines.fused import SpeedNoise
from vift_ros.filter.config import EKFConfig


def _best(run: str | os.PathLike):
    best = Path(run) / 'best.pt'
    if not best.is_file():
        raise FileNotFoundError(f'{run} holds no best.pt: not a finished vift_train run')
    model = load_checkpoint(best)
    if model.metadata.get('source') != 'vift_train':
        raise ValueError(f'{best} is not a vift_train checkpoint (source {model.metadata.get("source")!r})')
    model.metadata.pop('checkpoint', None)
    return model


def package_run(run: str | os.PathLike, out: str | os.PathLike, trained_on: str, storage: str = 'int4',
                extra: dict[str, Any] | None = None) -> Path:
    """Write ``run/best.pt`` (the validation-selected epoch) to ``out`` in ``storage`` with ``trained_on`` (plain
    words: which images, which IMU, which sequences) and ``extra`` in its metadata; returns ``out``."""
    model = _best(run)
    return save_checkpoint(out, model, {'trained_on': trained_on, 'run': str(run), **(extra or {})}, storage=storage)


def package_fused(run: str | os.PathLike, out: str | os.PathLike, trained_on: str, noise: SpeedNoise,
                  storage: str = 'int4', extra: dict[str, Any] | None = None, inertial: str = 'inertial') -> Path:
    """The fused VIO (:mod:`vift_ros.engines.fused`): the visual-only network of ``run/best.pt`` measuring the speed
    of the inertial filter ``inertial`` (a ``load_model`` name or path) with ``noise``; written to ``out``."""
    visual = _best(run)
    if visual.config.modality != 'visual':
        raise ValueError(f'{run}: the speed network must be visual-only (vift_train --no-imu), got '
                         f'{visual.config.modality!r}')
    model = load_model(inertial)
    if kind_of(model).key != 'inertial_ekf':
        raise ValueError(f'{inertial!r} is not an inertial filter checkpoint')
    model.metadata.pop('checkpoint', None)
    metadata = {'trained_on': trained_on, 'run': str(run), 'inertial': inertial,
                'train_config': visual.metadata.get('train_config', {}), **(extra or {})}
    return save_fused(out, model, visual, noise, metadata, storage)


def refit_fused(checkpoint: str | os.PathLike, out: str | os.PathLike, noise: SpeedNoise, tuned_on: str,
                storage: str = 'int4', covariance: Mapping[str, float] | None = None,
                covariance_on: str | None = None) -> Path:
    """A packaged fused VIO (a ``load_model`` name or path) with new measurement ``noise`` (chosen on
    ``tuned_on``) and, where given, new output ``covariance`` scales (``cov_scale_rot`` / ``_trans`` / ``_pos``,
    calibrated on ``covariance_on``): the same network as stored, written to ``out``."""
    model = load_model(checkpoint)
    if kind_of(model).key != 'visual_ekf':
        raise ValueError(f'{checkpoint!r} is not a fused VIO checkpoint')
    metadata = {key: value for key, value in model.metadata.items() if key != 'checkpoint'}
    model.filter.metadata.pop('checkpoint', None)
    model.visual.metadata.pop('checkpoint', None)
    if covariance:
        if not covariance_on:
            raise ValueError('new covariance scales need the data they were calibrated on (covariance_on)')
        unknown = set(covariance) - {'cov_scale_rot', 'cov_scale_trans', 'cov_scale_pos'}
        if unknown or not all(value > 0 for value in covariance.values()):
            raise ValueError(f'covariance scales are cov_scale_rot / _trans / _pos > 0, got {dict(covariance)}')
        model.filter.config = dataclasses.replace(model.filter.config, **covariance)
        metadata['covariance_calibrated_on'] = covariance_on
    return save_fused(out, model.filter, model.visual, noise, {**metadata, 'noise_tuned_on': tuned_on}, storage)


def package_filter(out: str | os.PathLike, config: EKFConfig, variant: str, cues: dict | None,
                   cue_scales: dict | None, metadata: dict[str, Any]) -> Path:
    """The inertial filter checkpoint: ``config`` with its IMU time offset set to 0 (a property of the data, applied
    by whoever runs the filter on it), the learned ``cues`` of ``variant`` (None: fixed noise) and ``metadata``."""
    config = EKFConfig.from_dict({**config.to_dict(), 'imu_time_offset': 0.0})
    return save_filter(out, config, variant, cues, metadata, cue_scales or {})
