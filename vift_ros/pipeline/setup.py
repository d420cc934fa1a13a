"""The node's engines: the model's (``load_model`` + ``make_engine``, :mod:`vift_ros.checkpoints`) and, for a model
that sees images, the inertial fallback that bridges camera drop-outs; every error names the parameter to fix.
The engines' interface is :mod:`vift_ros.engines.base`."""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from vift_ros.checkpoints import load_model, make_engine


class EngineSetupError(ValueError):
    """A model or fallback that cannot be loaded or run as asked; the message names the parameter and a fix."""


@dataclass
class LoadedEngines:
    """What :func:`load_engines` built, and what it has to say about it (``notes`` to log, ``warnings``);
    ``bridges``: camera drop-outs are bridged (by ``fallback``, or by an engine with its own ``bridge``)."""

    model: Any
    engine: Any
    fallback: Any | None
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    bridges: bool = False


def load_engines(model_path: str, *, window_size: int = 0, device: str = 'cpu', imu_time_offset: float = 0.0,
                 precision: str = 'fp32', fallback_model_path: str | None = None,
                 imu_noise: Mapping[str, float] | None = None) -> LoadedEngines:
    """The node's engines: ``make_engine`` of ``load_model(model_path)`` (``window_size`` 0: the model's window) and,
    for a model that sees images, the inertial engine of ``fallback_model_path`` that bridges camera drop-outs
    (None: no bridging; an engine with its own ``bridge``, the fused VIO, needs none). The fallback gets the IMU
    already shifted by ``imu_time_offset``, so it applies none. ``imu_noise`` (Kalibr names,
    :data:`vift_ros.filter.config.IMU_NOISE`) replaces the checkpoint's IMU noise in every filter that runs.
    :class:`EngineSetupError` names the parameter that is wrong and how to fix it."""
    try:
        model = load_model(model_path, device=device)
    except Exception as err:  # noqa: BLE001 - any loader failure is fatal, with the loader's own message
        raise EngineSetupError(f'cannot load model_path={model_path!r}: {err}. Set model_path:=default (the packaged '
                               f'model) or model_path:=/path/to/checkpoint.pt') from None
    try:
        engine = make_engine(model, window=window_size or None, device=device, imu_time_offset=imu_time_offset,
                             precision=precision, imu_noise=imu_noise)
    except ValueError as err:
        raise EngineSetupError(f'parameter window_size={window_size} with model_path={model_path!r}: {err}') from None
    loaded = LoadedEngines(model, engine, None)
    if model_path == 'random':
        loaded.warnings.append('model_path=random: RANDOM WEIGHTS (seeded, paper size). The odometry is meaningless; '
                               'use this only for tests and benchmarks.')
    if imu_noise:
        loaded.notes.append('IMU noise from the parameters (the checkpoint\'s elsewhere): '
                            + ', '.join(f'{name} {value:g}' for name, value in imu_noise.items()))
    window = f'{engine.window} latents' if engine.window else 'none (filter)'
    loaded.notes += [f'model {model_path!r}: modality={engine.modality}, window={window}, device={device}, '
                     f'metadata={model.metadata}',
                     f'precision {engine.precision.name}: {engine.precision.reason}']
    if engine.modality != 'inertial' and fallback_model_path is not None:
        loaded.bridges = True
        if engine.bridges_dropouts:
            loaded.notes.append('fallback: camera drop-outs are bridged by the model\'s own inertial filter '
                                f'(fallback_model_path={fallback_model_path!r} not loaded)')
        else:
            loaded.fallback = _load_fallback(fallback_model_path, imu_noise)
            loaded.notes.append(f'fallback: camera drop-outs are bridged by {fallback_model_path!r}')
    return loaded


def _load_fallback(spec: str, imu_noise: Mapping[str, float] | None):
    try:
        engine = make_engine(load_model(spec), imu_time_offset=0.0, imu_noise=imu_noise)
    except Exception as err:  # noqa: BLE001 - as for model_path
        raise EngineSetupError(f'cannot load fallback_model_path={spec!r}: {err}. Set fallback_model_path:=inertial '
                               f'(the packaged inertial filter), or fallback_model_path:=none (no bridging)') from None
    if engine.modality != 'inertial':
        raise EngineSetupError(f'fallback_model_path={spec!r} is a {engine.modality} model; the fallback needs an '
                               f'inertial one (default: the packaged inertial filter)')
    return engine


__all__ = ['EngineSetupError', 'LoadedEngines', 'load_engines']
