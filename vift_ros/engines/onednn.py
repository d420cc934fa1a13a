"""VIFT's inference forms on prepacked oneDNN primitives (CPU): weights re-laid out once, at load, into the blocked
format oneDNN computes in (AMX / AVX-512 tiles for bf16). :class:`PrepackedEncoder`, the folded image encoder: each
convolution fused with its LeakyReLU, the head a prepacked linear layer. Eager PyTorch hands oneDNN plain weights on
every call, which it re-lays out each time (62.8 MB of bf16 weights a frame at paper size); inductor's freezing pass
prepacks the same way, but compiles at every start and needs a C++ compiler. :class:`PrepackedPoseTransformer`, the
pose transformer's newest output for one window on prepacked linear layers (1.4-2x faster than the model's own
modules: ``vift_bench``'s pose transformer forms). The ops are the ones inductor emits
(``torch.ops.mkldnn._convolution_pointwise`` / ``_linear_pointwise``); :func:`prepack_supported` says where they
run (a CPU build with oneDNN, and for bf16 a CPU that oneDNN computes bf16 on).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from vift_ros.model.vift import PoseTransformer, positional_encoding

ONE = [1, 1]  # dilation


def prepack_supported(dtype: torch.dtype, device: torch.device) -> bool:
    """Whether the prepacked forms (:class:`PrepackedEncoder`, :class:`PrepackedPoseTransformer`) run here for ``dtype``
    on ``device``."""
    if torch.device(device).type != 'cpu' or not torch.backends.mkldnn.is_available():
        return False
    if dtype == torch.bfloat16:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return dtype == torch.float32


Packed = tuple[torch.Tensor, torch.Tensor | None]  # a linear layer's prepacked weight and its bias
Norm = tuple[torch.Tensor, torch.Tensor, float]  # a layer norm's weight, bias and eps


def _packed(weight: torch.Tensor, bias: torch.Tensor | None, rows: int, dtype: torch.dtype) -> Packed:
    """A linear layer's (prepacked weight, bias) for inputs of ``rows`` rows, in ``dtype``."""
    weight = weight.detach().to(dtype)
    return (torch.ops.mkldnn._reorder_linear_weight(weight, rows),
            None if bias is None else bias.detach().to(dtype).clone())


def _linear(x: torch.Tensor, layer: Packed, activation: str = 'none', scalars: list | None = None) -> torch.Tensor:
    weight, bias = layer
    return torch.ops.mkldnn._linear_pointwise(x.to(weight.dtype), weight, bias, activation, scalars or [], '')


def _norm(norm: nn.LayerNorm) -> Norm:
    return norm.weight.detach().clone(), norm.bias.detach().clone(), norm.eps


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
            self.head = _packed(head.weight, head.bias, 1, head.weight.dtype)

    def __call__(self, pair: torch.Tensor) -> torch.Tensor:
        features = pair
        for weight, bias, padding, stride, slope in self.layers:
            features = torch.ops.mkldnn._convolution_pointwise(features, weight, bias, padding, stride, ONE, 1,
                                                               'leaky_relu', slope, '')
        return _linear(features.flatten(1), self.head)


@dataclass(frozen=True, eq=False)
class _Layer:
    """One post-norm encoder layer, prepacked. ``qkv``: the in-projection of every position; the last layer has
    ``q`` (the newest position's query) and ``kv`` (every position's keys and values) instead."""

    heads: int
    out: Packed
    ff1: Packed
    ff2: Packed
    norm1: Norm
    norm2: Norm
    qkv: Packed | None = None
    q: Packed | None = None
    kv: Packed | None = None


class PrepackedPoseTransformer:
    """VIFT's pose transformer (:class:`~vift_ros.model.vift.PoseTransformer`, post-norm ReLU layers) for one window:
    calling it maps latents (S, input_dim), S <= ``window``, to the output at the newest position (6,) in float32,
    all that streaming needs. Every linear layer is prepacked in ``dtype`` (the layer norms, attention and residuals
    stay float32); the last layer computes its query, attention, feed-forward and head for the newest position alone
    (the model is causal: it sees the other positions through their keys and values only). In float32 it equals the
    model's own output to rounding (within 1e-5 of its magnitude in the tests). Holds its own copies of the weights."""

    def __init__(self, net: PoseTransformer, window: int, dtype: torch.dtype = torch.float32) -> None:
        layers = list(net.transformer_encoder.layers)
        for layer in layers:
            if layer.norm_first or layer.activation_relu_or_gelu != 1 or not layer.self_attn.batch_first:
                raise TypeError('PrepackedPoseTransformer needs post-norm ReLU layers with batch_first attention')
        self.embed_dim, self.window = net.embed_dim, window
        with torch.no_grad():
            self.fc1 = _packed(net.fc1[0].weight, net.fc1[0].bias, window, dtype)
            self.layers = [self._layer(layer, window, dtype, last=k == len(layers) - 1)
                           for k, layer in enumerate(layers)]
            hidden, activation, out = net.fc2
            self.fc2 = (_packed(hidden.weight, hidden.bias, 1, dtype), [activation.negative_slope],
                        _packed(out.weight, out.bias, 1, dtype))
        self.positions = positional_encoding(window, self.embed_dim)

    def _layer(self, layer: nn.TransformerEncoderLayer, window: int, dtype: torch.dtype, last: bool) -> _Layer:
        attention, dim = layer.self_attn, self.embed_dim
        weight, bias = attention.in_proj_weight, attention.in_proj_bias
        rows = 1 if last else window  # the last layer's rows after attention: the newest position only
        projections = ({'q': _packed(weight[:dim], bias[:dim], 1, dtype),
                        'kv': _packed(weight[dim:], bias[dim:], window, dtype)} if last
                       else {'qkv': _packed(weight, bias, window, dtype)})
        return _Layer(attention.num_heads, _packed(attention.out_proj.weight, attention.out_proj.bias, rows, dtype),
                      _packed(layer.linear1.weight, layer.linear1.bias, rows, dtype),
                      _packed(layer.linear2.weight, layer.linear2.bias, rows, dtype),
                      _norm(layer.norm1), _norm(layer.norm2), **projections)

    def __call__(self, latents: torch.Tensor) -> torch.Tensor:
        length, dim = latents.shape[0], self.embed_dim
        if not 1 <= length <= self.window:
            raise ValueError(f'a window of 1-{self.window} latents, got {length}')
        tokens = _linear(latents, self.fc1).float() + self.positions[:length]
        for layer in self.layers:
            def split(x: torch.Tensor, heads: int = layer.heads) -> torch.Tensor:  # (heads, rows, head_dim)
                return x.view(x.shape[0], heads, dim // heads).transpose(0, 1)

            if layer.qkv is None:  # the last layer: the newest position's query against every key
                query = split(_linear(tokens[-1:], layer.q).float())
                keys_values = _linear(tokens, layer.kv).float()
                mixed = F.scaled_dot_product_attention(query, split(keys_values[:, :dim]), split(keys_values[:, dim:]))
                tokens = tokens[-1:]
            else:
                qkv = _linear(tokens, layer.qkv).float()
                mixed = F.scaled_dot_product_attention(*(split(qkv[:, k * dim:(k + 1) * dim]) for k in range(3)),
                                                       is_causal=True)
            mixed = _linear(mixed.transpose(0, 1).reshape(tokens.shape[0], dim), layer.out).float()
            tokens = F.layer_norm(tokens + mixed, (dim,), *layer.norm1)
            feed = _linear(_linear(tokens, layer.ff1, 'relu'), layer.ff2).float()
            tokens = F.layer_norm(tokens + feed, (dim,), *layer.norm2)
        hidden, slope, out = self.fc2
        return _linear(_linear(tokens, hidden, 'leaky_relu', slope), out).float()[0]


def prepacked_pose_net(model: nn.Module, window: int, device: torch.device,
                       dtype: torch.dtype = torch.float32) -> PrepackedPoseTransformer | None:
    """The prepacked form of ``model.pose_net`` for ``window`` latents where it runs (a pose transformer, on a CPU
    where :func:`prepack_supported` for ``dtype``); None elsewhere (the MLP pose net, CUDA): the model's own."""
    if not isinstance(model.pose_net, PoseTransformer) or not prepack_supported(dtype, device):
        return None
    return PrepackedPoseTransformer(model.pose_net, window, dtype)


__all__ = ['PrepackedEncoder', 'PrepackedPoseTransformer', 'prepack_supported', 'prepacked_pose_net']
