"""Loading the published weights (Visual-Selective-VIO encoder file, VIFT Lightning checkpoint) and our own format.

Files are read with ``torch.load(weights_only=True)``: a file that needs arbitrary unpickling (which can run code from
the file) is refused unless the caller passes ``allow_pickle=True``. Every key problem is reported by name.
"""
from __future__ import annotations

import os
import pickle
import re
import types
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np
import torch
from torch import nn

from vift_ros.io import atomic_write
from vift_ros.model.vift import VIFT, VIFTConfig, build_pose_net

FORMAT = 'vift_ros.checkpoint'
VERSION = 3  # 2 adds 'scales' (int8 storage), 3 'int4'; each file is written with the lowest version it needs
STORAGES = ('fp32', 'fp16', 'int8', 'int4')
ENCODER_PREFIX = 'Feature_net.'
POSE_PREFIX = 'net.'
MAX_LISTED = 20
ModuleT = TypeVar('ModuleT', bound=nn.Module)


class CheckpointError(Exception):
    """A weight file is missing, unreadable, unsafe to unpickle, or does not fit the model."""


class _Unavailable:
    """Stands in for a pickled class or function that cannot be imported here (e.g. VIFT's ``src.*`` objects in
    a Lightning checkpoint's ``hyper_parameters``); it accepts and discards whatever the pickle gives it."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        pass


class _TolerantUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        try:
            return super().find_class(module, name)
        except (ImportError, AttributeError):
            return type(name, (_Unavailable,), {'__module__': module})


_TOLERANT_PICKLE = types.SimpleNamespace(__name__='pickle', Unpickler=_TolerantUnpickler, load=pickle.load)


def read_torch_file(path: str | os.PathLike, what: str, allow_pickle: bool) -> Any:
    """torch.load on CPU, weights only unless ``allow_pickle``; every failure becomes a CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f'{what} not found: {path}')
    try:
        if allow_pickle:
            return torch.load(path, map_location='cpu', weights_only=False, pickle_module=_TOLERANT_PICKLE)
        return torch.load(path, map_location='cpu', weights_only=True)
    except pickle.UnpicklingError as error:
        unsafe = re.findall(r'Unsupported global: GLOBAL (\S+)', str(error))
        if allow_pickle or not unsafe:
            raise CheckpointError(f'{what} {path} is not a readable torch file ({error})') from error
        try:  # every unsafe global of a zip checkpoint, not only the first one
            unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(path) or unsafe
        except Exception:  # legacy (non-zip) files cannot be disassembled
            pass
        raise CheckpointError(
            f'{what} {path} needs arbitrary unpickling ({", ".join(unsafe)}), which can run code from the file, so it '
            'is refused. If you trust this file, pass allow_pickle=True (Lightning checkpoints typically pickle '
            "optimizer / scheduler objects in 'hyper_parameters'; classes that cannot be imported here are then "
            'replaced by inert placeholders, only the tensors are used).') from error
    except Exception as error:
        raise CheckpointError(f'{what} {path} is not a readable torch file '
                              f'({type(error).__name__}: {error})') from error


def check_and_load(module: nn.Module, state: Mapping[str, Any], prefix: str, source: str, hint: str = '') -> None:
    """Strict load that first names every missing, unexpected, non-tensor or wrongly shaped key (with ``prefix``).

    ``module`` may live on the meta device: the loaded tensors (cast to the module's dtypes) become its parameters."""
    expected = module.state_dict()
    problems = [f'missing {prefix}{key} (expected shape {tuple(value.shape)})'
                for key, value in expected.items() if key not in state]
    problems += [f'unexpected {prefix}{key}' + (f' (shape {tuple(value.shape)})' if torch.is_tensor(value) else '')
                 for key, value in state.items() if key not in expected]
    for key, value in state.items():
        if key not in expected:
            continue
        if not torch.is_tensor(value):
            problems.append(f'{prefix}{key} is not a tensor (got {type(value).__name__})')
        elif value.shape != expected[key].shape:
            problems.append(f'{prefix}{key} has shape {tuple(value.shape)}, expected {tuple(expected[key].shape)}')
    if problems:
        listed = problems[:MAX_LISTED] + ([f'... and {len(problems) - MAX_LISTED} more']
                                          if len(problems) > MAX_LISTED else [])
        raise CheckpointError(f'{source} does not fit the model ({len(problems)} problems){hint}:\n  '
                              + '\n  '.join(listed))
    module.load_state_dict({key: value.to(dtype=expected[key].dtype).contiguous() for key, value in state.items()},
                           strict=True, assign=True)


def seeded(build: Callable[[], ModuleT], seed: int = 0) -> ModuleT:
    """``build()`` with reproducible random weights, leaving the caller's RNG state untouched."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


def unmaterialised(config: VIFTConfig) -> VIFT:
    """The model's structure on the meta device (no memory, no init), to be filled by ``check_and_load``."""
    with torch.device('meta'):
        return VIFT(config)


def _encoder_state(raw: Any, path: str, config: VIFTConfig) -> tuple[dict[str, Any], str]:
    """The ``Feature_net.*`` entries of a VSVIO state dict (prefix removed) and the outer prefix that was stripped."""
    if not isinstance(raw, Mapping):
        raise CheckpointError(f'Visual-Selective-VIO encoder file {path} holds a {type(raw).__name__}, '
                              'expected a state dict')
    stripped = ''
    if not any(key.startswith(ENCODER_PREFIX) for key in raw) and any(
            key.startswith('module.' + ENCODER_PREFIX) for key in raw):
        stripped = 'module.'
        raw = {key[len(stripped):]: value for key, value in raw.items() if key.startswith(stripped)}
    state = {key[len(ENCODER_PREFIX):]: value for key, value in raw.items() if key.startswith(ENCODER_PREFIX)}
    if not state:
        shown = ', '.join(list(map(str, raw))[:8])
        raise CheckpointError(f'Visual-Selective-VIO encoder file {path} has no {ENCODER_PREFIX}* keys '
                              f'(first keys: {shown})')
    if config.modality == 'inertial':
        state = {key: value for key, value in state.items() if key.startswith('inertial_encoder.')}
    return state, stripped


def _pose_state(raw: Any, path: str) -> dict[str, Any]:
    """The ``net.*`` entries (prefix removed) of a VIFT Lightning checkpoint's ``state_dict`` (or of a bare one)."""
    if isinstance(raw, Mapping) and isinstance(raw.get('state_dict'), Mapping):
        raw = raw['state_dict']
    state = {key[len(POSE_PREFIX):]: value for key, value in raw.items()
             if isinstance(key, str) and key.startswith(POSE_PREFIX)} if isinstance(raw, Mapping) else {}
    if not state:
        raise CheckpointError(f"VIFT checkpoint {path} has no 'state_dict' with {POSE_PREFIX}* keys")
    return state


def load_official(encoder_path: str | os.PathLike, pose_path: str | os.PathLike | None = None, *, window: int = 10,
                  allow_pickle: bool = False, config: VIFTConfig | None = None) -> VIFT:
    """VIFT in eval mode from Visual-Selective-VIO's encoder file and, optionally, a VIFT Lightning checkpoint.

    The 79 ``Feature_net.*`` keys are loaded strictly (other keys of the file, e.g. ``Pose_net.*``, ``Policy_net.*``,
    are ignored; an outer ``module.`` prefix is stripped with a warning). The checkpoint's ``state_dict`` (or a bare
    state dict) must hold exactly the pose transformer's ``net.*`` keys; keys of other modules are ignored. Without
    ``pose_path`` the pose transformer keeps seeded random weights (``metadata['random_pose_net']``). ``window`` is
    10: official checkpoints were trained on 10 latents. ``config`` replaces the paper dimensions and ``window``
    (e.g. an ablation with another ``dim_feedforward``, or ``VIFTConfig.inertial``).
    """
    config = config or VIFTConfig.paper(window=window)
    encoder_raw = read_torch_file(encoder_path, 'Visual-Selective-VIO encoder file', allow_pickle)
    encoder_state, stripped = _encoder_state(encoder_raw, str(encoder_path), config)
    pose_raw = None if pose_path is None else read_torch_file(pose_path, 'VIFT checkpoint', allow_pickle)
    if stripped:
        warnings.warn(f"{encoder_path}: keys carry an outer 'module.' prefix (a DataParallel save); stripped it",
                      stacklevel=2)
    model = unmaterialised(config)
    check_and_load(model.feature_net, encoder_state, ENCODER_PREFIX, f'encoder file {encoder_path}')
    metadata: dict[str, Any] = {'source': 'official', 'encoder': str(encoder_path), 'encoder_prefix_stripped':
                                stripped, 'pose': None, 'random': False, 'random_pose_net': pose_path is None}
    if pose_path is None:
        model.pose_net = seeded(lambda: build_pose_net(config))
    else:
        hint = ' (pass config=VIFTConfig.paper(...) with the dimensions it was trained with)'
        check_and_load(model.pose_net, _pose_state(pose_raw, str(pose_path)), POSE_PREFIX,
                       f'VIFT checkpoint {pose_path}', hint)
        metadata['pose'] = str(pose_path)
        if isinstance(pose_raw, Mapping):
            metadata.update({key: pose_raw[key] for key in ('epoch', 'global_step')
                             if isinstance(pose_raw.get(key), int)})
    model.metadata = metadata
    return model.eval()


def plain(value: Any, where: str) -> Any:
    """``value`` as types that load with weights_only (numpy and paths converted); anything else is an error."""
    if value is None or isinstance(value, (bool, int, float, str, torch.Tensor)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, Mapping):
        return {key: plain(item, f'{where}[{key!r}]') for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(plain(item, f'{where}[{i}]') for i, item in enumerate(value))
    raise TypeError(f'{where} is a {type(value).__name__}; checkpoint metadata may hold only numbers, strings, '
                    'bools, None, tensors, lists and dicts')


QUANTISED_MIN = 65536  # int8 / int4 storage quantises only weights of at least this many entries
INT4_GROUP = 64  # int4: one fp16 scale per this many consecutive weights of a row


def _int8(value: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A 2-d weight as int8 with one fp32 scale per output row (symmetric, max-abs)."""
    scale = value.abs().amax(dim=1).clamp_min(1e-12) / 127.0
    return torch.round(value / scale[:, None]).to(torch.int8), scale.float()


def _int4(value: torch.Tensor) -> tuple[torch.Tensor, dict[str, Any]]:
    """A weight of any shape as rows (dim 0) of 4-bit codes, two to a byte (low nibble first), with one fp16 scale
    per ``INT4_GROUP`` weights of a row (symmetric, max-abs / 7, codes -7..7 stored as 1..15; rows padded)."""
    rows = value.float().reshape(value.shape[0], -1)
    groups = -(-rows.shape[1] // INT4_GROUP)
    grouped = torch.nn.functional.pad(rows, (0, groups * INT4_GROUP - rows.shape[1])).reshape(len(rows), groups, -1)
    scale = (grouped.abs().amax(dim=2) / 7.0).clamp_min(2.0 ** -14).half()  # fp16 normals only
    codes = (torch.round(grouped / scale.float()[..., None]).clamp(-7, 7) + 8).to(torch.uint8).reshape(len(rows), -1)
    packed = codes[:, 0::2] | (codes[:, 1::2] << 4)
    return packed, {'shape': list(value.shape), 'group': INT4_GROUP, 'scales': scale}


def storage_roundtrip(value: torch.Tensor, storage: str) -> torch.Tensor:
    """``value`` as ``storage`` stores and loading restores it (float32, same shape, on its own device): what
    quantisation-aware training (``vift_ros.train.qat``) trains through, at every step."""
    state, quantised = _stored({'value': value.detach()}, storage)
    scales, int4 = (quantised, {}) if storage == 'int8' else ({}, quantised)
    return _restored(state, scales, int4, f'{storage} round trip')['value'].float()


def _stored(state: Mapping[str, torch.Tensor], storage: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The state dict as stored: floats as fp16 (``fp16``, ``int8``, ``int4``) except the weights of at least
    ``QUANTISED_MIN`` entries, which ``int8`` stores as int8 with per-row scales (2-d weights only) and ``int4`` as
    4-bit codes with per-group scales (any shape, convolutions included). Returns (state, quantisation): the scales
    of each int8 weight (``'scales'`` of the file) or the shape, group and scales of each int4 one (``'int4'``)."""
    if storage not in STORAGES:
        raise ValueError(f'storage must be one of {STORAGES}, got {storage!r}')
    stored, quantised = {}, {}
    for key, value in state.items():
        if storage != 'fp32' and value.is_floating_point():
            if storage == 'int8' and value.ndim == 2 and value.numel() >= QUANTISED_MIN:
                stored[key], quantised[key] = _int8(value)
                continue
            if storage == 'int4' and value.ndim >= 2 and value.numel() >= QUANTISED_MIN:
                stored[key], quantised[key] = _int4(value)
                continue
            value = value.half()
        stored[key] = value
    return stored, quantised


def _unpacked_int4(packed: Any, entry: Any, key: str, path: str | os.PathLike) -> torch.Tensor:
    """Undo :func:`_int4`; a CheckpointError naming ``key`` when its codes, shape and scales do not fit."""
    try:
        shape, group, scale = [int(n) for n in entry['shape']], int(entry['group']), entry['scales']
        rows, cols = shape[0], int(np.prod(shape[1:]))
        groups = -(-cols // group)
        fits = (torch.is_tensor(packed) and packed.dtype == torch.uint8 and torch.is_tensor(scale)
                and tuple(scale.shape) == (rows, groups) and tuple(packed.shape) == (rows, groups * group // 2)
                and group % 2 == 0)
    except (KeyError, TypeError, ValueError, IndexError):
        fits = False
    if not fits:
        raise CheckpointError(f'{path}: the int4 weight {key}, its shape and its scales do not fit each other')
    codes = torch.stack((packed & 15, packed >> 4), dim=2).reshape(rows, groups, group).float() - 8.0
    return (codes * scale.float()[..., None]).reshape(rows, -1)[:, :cols].reshape(shape)


def _restored(state: Mapping[str, Any], scales: Mapping[str, Any], int4: Mapping[str, Any],
              path: str | os.PathLike) -> dict[str, Any]:
    """Undo :func:`_stored`'s int8 and int4 quantisation (the other dtypes are cast when the weights are loaded)."""
    for name, table in (('scales', scales), ('int4', int4)):
        unknown = sorted(set(table) - set(state))
        if unknown:
            raise CheckpointError(f"{path}: '{name}' names weights the state dict lacks: {unknown[:MAX_LISTED]}")
    restored = dict(state)
    for key, scale in scales.items():
        weight = state[key]
        if not (torch.is_tensor(weight) and torch.is_tensor(scale) and weight.ndim == 2
                and scale.shape == (weight.shape[0],)):
            raise CheckpointError(f'{path}: the int8 weight {key} and its scales do not fit each other')
        restored[key] = weight.float() * scale.float()[:, None]
    for key, entry in int4.items():
        restored[key] = _unpacked_int4(state[key], entry, key, path)
    return restored


def save_checkpoint(path: str | os.PathLike, model: VIFT, metadata: Mapping[str, Any] | None = None,
                    storage: str = 'fp32') -> Path:
    """Write ``model`` (config, weights, ``model.metadata`` updated by ``metadata``) to one file, atomically.

    ``storage`` ``fp16`` halves the file, ``int8`` stores the large matrices (the pose transformer) as int8 with
    per-row scales and the rest as fp16 (about a quarter), ``int4`` every large weight (convolutions too) in 4 bits
    with per-group scales (about an eighth); loading restores fp32 weights in every case."""
    path = Path(path)
    payload = vift_payload(model, metadata, storage)
    with atomic_write(path) as stream:
        torch.save(payload, stream)
    return path


def vift_payload(model: VIFT, metadata: Mapping[str, Any] | None = None, storage: str = 'fp32') -> dict[str, Any]:
    """The checkpoint dict :func:`save_checkpoint` writes."""
    state, quantised = _stored({key: value.detach().cpu() for key, value in model.state_dict().items()}, storage)
    compact = {'storage': storage} if storage != 'fp32' else {}
    payload = {
        'format': FORMAT,
        'version': {'int8': 2, 'int4': 3}.get(storage, 1) if quantised else 1,
        'engine': 'vift',
        'config': model.config.to_dict(),
        'state_dict': state,
        'metadata': plain({**model.metadata, **(metadata or {}), **compact}, 'metadata'),
    }
    if quantised:
        payload['int4' if storage == 'int4' else 'scales'] = quantised
    return payload


def vift_from_payload(raw: Mapping[str, Any], path: str | os.PathLike, device: str | torch.device = 'cpu') -> VIFT:
    """The VIFT model of a checkpoint dict (:func:`vift_payload`), in eval mode on ``device``."""
    for key, kind in (('config', Mapping), ('state_dict', Mapping), ('metadata', Mapping)):
        if not isinstance(raw.get(key), kind):
            raise CheckpointError(f"{path}: '{key}' is missing or not a dict (got {type(raw.get(key)).__name__})")
    try:
        config = VIFTConfig.from_dict(dict(raw['config']))
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: invalid 'config': {error}") from error
    scales, int4 = raw.get('scales', {}), raw.get('int4', {})
    for key, table in (('scales', scales), ('int4', int4)):
        if not isinstance(table, Mapping):
            raise CheckpointError(f"{path}: '{key}' is not a dict (got {type(table).__name__})")
    model = unmaterialised(config)
    check_and_load(model, _restored(raw['state_dict'], scales, int4, path), '', f'checkpoint {path}')
    model.metadata = {**raw['metadata'], 'checkpoint': str(path)}
    return model.to(device).eval()
