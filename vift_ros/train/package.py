"""Ship a training run's selected checkpoint as a packaged model: compact storage plus what it was trained on."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from vift_ros.model import load_checkpoint, save_checkpoint


def package_run(run: str | os.PathLike, out: str | os.PathLike, trained_on: str, storage: str = 'int4',
                extra: dict[str, Any] | None = None) -> Path:
    """Write ``run/best.pt`` (the validation-selected epoch) to ``out`` in ``storage`` with ``trained_on`` (plain
    words: which images, which IMU, which sequences) and ``extra`` in its metadata; returns ``out``."""
    best = Path(run) / 'best.pt'
    if not best.is_file():
        raise FileNotFoundError(f'{run} holds no best.pt: not a finished vift_train run')
    model = load_checkpoint(best)
    if model.metadata.get('source') != 'vift_train':
        raise ValueError(f'{best} is not a vift_train checkpoint (source {model.metadata.get("source")!r})')
    model.metadata.pop('checkpoint', None)
    return save_checkpoint(out, model, {'trained_on': trained_on, 'run': str(run), **(extra or {})}, storage=storage)
