"""Quantisation-aware training: the passes of a training step see the weights as a storage format will restore them.

The optimiser keeps the float weights (masters). Inside :func:`quantised` each weight holds its round trip through
the storage (``vift_ros.checkpoints.format.storage_roundtrip``: int4 codes for the large weights, fp16 for the rest);
the gradient computed there is applied to the master (the straight-through estimator). Frozen weights are rounded
once, for good (:func:`round_in_place`). A checkpoint of the masters saved in that storage is then the model that
was trained and validated.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager

import torch

from vift_ros.checkpoints.format import storage_roundtrip


def round_in_place(tensors: Iterable[torch.Tensor], storage: str) -> None:
    """Replace each float tensor by its round trip through ``storage`` for good (frozen weights and buffers)."""
    with torch.no_grad():
        for tensor in tensors:
            if tensor.is_floating_point():
                tensor.copy_(storage_roundtrip(tensor, storage))


@contextmanager
def quantised(weights: list[torch.nn.Parameter], storage: str | None) -> Iterator[None]:
    """Within the block each float weight holds its round trip through ``storage`` (``None``: nothing changes); on
    leaving, the masters come back (their gradients stay)."""
    weights = [w for w in weights if w.is_floating_point()] if storage else []
    masters = [weight.data for weight in weights]
    try:
        for weight in weights:
            weight.data = storage_roundtrip(weight.data, storage)
        yield
    finally:
        for weight, master in zip(weights, masters):
            weight.data = master


__all__ = ['quantised', 'round_in_place']
