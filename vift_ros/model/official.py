"""The published weights as one vift_ros checkpoint: Visual-Selective-VIO's encoder file and a VIFT Lightning
checkpoint, loaded as :func:`~vift_ros.model.load_official` loads them, written by
:func:`~vift_ros.model.save_checkpoint` (weights only: it loads without unpickling anything).

The node (``model_path``), ``vift_eval --checkpoint`` and ``vift_train`` then take the one file. Its metadata
records where the weights came from (``metadata['imported']``: both source files with their size and SHA-256).
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

from vift_ros.model.checkpoint import CheckpointError, load_official, save_checkpoint
from vift_ros.model.vift import VIFT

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

    ``window``, ``allow_pickle``: as in :func:`~vift_ros.model.load_official` (a file that needs unpickling is
    refused, naming what it would unpickle, unless ``allow_pickle``). An existing ``out`` is replaced only with
    ``force``. Raises :class:`~vift_ros.model.CheckpointError`; ``out`` is written atomically, and only once both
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
