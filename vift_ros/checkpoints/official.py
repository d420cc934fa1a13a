"""The published weights as one vift_ros checkpoint: Visual-Selective-VIO's encoder file and a VIFT Lightning
checkpoint, loaded as :func:`~vift_ros.checkpoints.load_official` loads them, written by
:func:`~vift_ros.model.save_checkpoint` (weights only: it loads without unpickling anything).

The node (``model_path``), ``vift_eval --checkpoint`` and ``vift_train --encoder`` (:func:`load_encoder`) then take
the one file. Its metadata records where the weights came from (``metadata['imported']``: both source files with
their size and SHA-256).
"""
from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from vift_ros.checkpoints.format import (
    FORMAT,
    CheckpointError,
    check_and_load,
    load_official,
    save_checkpoint,
    seeded,
    unmaterialised,
)
from vift_ros.checkpoints.table import load_checkpoint
from vift_ros.model.vift import VIFT, VIFTConfig, build_pose_net

_BLOCK = 1 << 20


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open('rb') as stream:
        for block in iter(lambda: stream.read(_BLOCK), b''):
            digest.update(block)
    return digest.hexdigest()


def _source(path: Path) -> dict[str, Any]:
    return {'path': str(path.resolve()), 'bytes': path.stat().st_size, 'sha256': sha256_file(path)}


def import_official(encoder_path: str | os.PathLike, pose_path: str | os.PathLike, out: str | os.PathLike, *,
                    window: int = 10, allow_pickle: bool = False, force: bool = False) -> VIFT:
    """Convert the official files into the vift_ros checkpoint ``out``; returns the model as written.

    ``window``, ``allow_pickle``: as in :func:`~vift_ros.checkpoints.load_official` (a file that needs unpickling is
    refused, naming what it would unpickle, unless ``allow_pickle``). An existing ``out`` is replaced only with
    ``force``. Raises :class:`~vift_ros.checkpoints.CheckpointError`; ``out`` is written atomically, and only once both
    files have loaded.
    """
    out = Path(out)
    if (out.exists() or out.is_symlink()) and not force:
        raise CheckpointError(f'{out} exists already; pass force=True (--force) to replace it')
    if out.is_dir():
        raise CheckpointError(f'{out} is a folder; name the checkpoint file to write')
    model = load_official(encoder_path, pose_path, window=window, allow_pickle=allow_pickle)
    try:
        imported = {'encoder': _source(Path(encoder_path)), 'pose': _source(Path(pose_path)),
                    'window': window, 'allow_pickle': allow_pickle}
    except OSError as error:
        raise CheckpointError(f'cannot read the official files back for their checksums: {error}') from error
    model.metadata['imported'] = imported
    try:
        save_checkpoint(out, model)
    except OSError as error:
        raise CheckpointError(f'cannot write {out}: {error}') from error
    return model


def _is_vift_ros_checkpoint(path: Path) -> bool:
    """Whether ``path`` carries our format marker (tensors memory-mapped, not read); anything else is not."""
    try:
        raw = torch.load(path, map_location='cpu', weights_only=True, mmap=True)
    except Exception:  # not ours: load_official names the problem
        return False
    return isinstance(raw, Mapping) and raw.get('format') == FORMAT


def load_encoder(path: str | os.PathLike, config: VIFTConfig) -> VIFT:
    """VIFT of ``config`` in eval mode with the encoders of ``path`` and the seeded random pose network of
    :func:`~vift_ros.checkpoints.load_official` without a pose checkpoint: ``path`` is Visual-Selective-VIO's encoder
    file or a vift_ros checkpoint (its ``feature_net``, e.g. ``vift_import_official``'s output). Both give the same
    model from the same encoder weights. Used by ``vift_train --encoder``."""
    path = Path(path)
    if not _is_vift_ros_checkpoint(path):
        return load_official(path, None, config=config)
    source = load_checkpoint(path)
    if not isinstance(source, VIFT):
        raise CheckpointError(f'{path} is a {type(source).__name__} checkpoint: it has no VIFT image encoder to load')
    model = unmaterialised(config)
    check_and_load(model.feature_net, source.feature_net.state_dict(), 'feature_net.', f'checkpoint {path}',
                   ' (its encoder does not fit the configured image size or latent dimensions)')
    model.pose_net = seeded(lambda: build_pose_net(config))
    model.metadata = {'source': 'checkpoint_encoder', 'encoder': str(path), 'random': False, 'random_pose_net': True,
                      'encoder_metadata': {k: v for k, v in source.metadata.items() if k != 'checkpoint'}}
    return model.eval()
