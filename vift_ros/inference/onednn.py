"""The folded image encoder on prepacked oneDNN primitives (CPU): every convolution's weight re-laid out once, at
load, into the blocked format oneDNN computes in (AMX / AVX-512 tiles for bf16), each convolution fused with its
LeakyReLU, and the head a prepacked linear layer. Eager PyTorch hands oneDNN plain weights on every call, which it
re-lays out each time (62.8 MB of bf16 weights a frame at paper size); inductor's freezing pass prepacks the same
way, but compiles at every start and needs a C++ compiler. The ops are the ones inductor emits
(``torch.ops.mkldnn._convolution_pointwise`` / ``_linear_pointwise``); :func:`prepack_supported` says where they
run (a CPU build with oneDNN, and for bf16 a CPU that oneDNN computes bf16 on).
"""
from __future__ import annotations

import torch
from torch import nn

ONE = [1, 1]  # dilation


def prepack_supported(dtype: torch.dtype, device: torch.device) -> bool:
    """Whether :class:`PrepackedEncoder` runs here for ``dtype`` on ``device``."""
    if torch.device(device).type != 'cpu' or not torch.backends.mkldnn.is_available():
        return False
    if dtype == torch.bfloat16:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return dtype == torch.float32


class PrepackedEncoder:
    """``convs`` (``Conv2d -> LeakyReLU`` blocks, BatchNorm already folded) and ``head`` (``nn.Linear``) for a
    (1, C, ``height``, ``width``) input in their dtype, channels_last. Calling it maps a channels_last pair to the
    head's output (in the weights' dtype). Holds its own copies of the weights: later changes to the modules are not
    seen. Not an ``nn.Module``: the packed weights are opaque oneDNN tensors, neither saved nor moved."""

    def __init__(self, convs: nn.Sequential, head: nn.Linear, height: int, width: int) -> None:
        self.layers = []
        with torch.no_grad():
            for block in convs:
                conv, activation = block
                if not isinstance(conv, nn.Conv2d) or not isinstance(activation, nn.LeakyReLU) or conv.groups != 1:
                    raise TypeError(f'expected Conv2d -> LeakyReLU blocks, got {[type(m).__name__ for m in block]}')
                padding, stride = list(conv.padding), list(conv.stride)
                size = [1, conv.in_channels, height, width]
                weight = torch.ops.mkldnn._reorder_convolution_weight(conv.weight, padding, stride, ONE, 1, size)
                bias = None if conv.bias is None else conv.bias.detach().clone()
                self.layers.append((weight, bias, padding, stride, [activation.negative_slope]))
                (kh, kw), (sh, sw), (ph, pw) = conv.kernel_size, conv.stride, conv.padding
                height, width = (height + 2 * ph - kh) // sh + 1, (width + 2 * pw - kw) // sw + 1
            self.head_weight = torch.ops.mkldnn._reorder_linear_weight(head.weight, 1)
            self.head_bias = None if head.bias is None else head.bias.detach().clone()

    def __call__(self, pair: torch.Tensor) -> torch.Tensor:
        features = pair
        for weight, bias, padding, stride, slope in self.layers:
            features = torch.ops.mkldnn._convolution_pointwise(features, weight, bias, padding, stride, ONE, 1,
                                                               'leaky_relu', slope, '')
        return torch.ops.mkldnn._linear_pointwise(features.flatten(1), self.head_weight, self.head_bias, 'none', [],
                                                  '')


__all__ = ['PrepackedEncoder', 'prepack_supported']
