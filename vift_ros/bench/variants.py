"""What was tried to bring the engine near the machine's limit, each form timed round-robin (one call of each per
round, so that a load change on a shared machine hits every form alike), with the largest difference of its output
from the model's own (fp32 eager) relative to that output's largest magnitude.

- The image encoder (:func:`measure_variants`): one frame pair through the paper-size image encoder (random
  weights; the visual latent only). The engine uses ``fp32 BN folded, channels_last, oneDNN prepacked`` for fp32
  (where oneDNN runs: a CPU; else the model as it is) and ``bf16 weights, BN folded, channels_last, oneDNN
  prepacked`` for bf16 (where oneDNN computes bf16; else the same unpacked; ``vift_ros.engines.precision``); the
  prepacked forms are measured where they run, ``torch.compile`` (inductor, with freezing) where asked, with its
  compile time.
- The pose transformer (:func:`measure_pose_variants`): its newest output over a full window of latents. The engine
  uses ``fp32 oneDNN prepacked, newest position only`` where oneDNN runs, in either precision
  (``vift_ros.engines.onednn.PrepackedPoseTransformer``); the bf16 form is measured where oneDNN computes bf16.
"""
from __future__ import annotations

import copy
import statistics
import time
from collections.abc import Callable

import torch

from vift_ros.engines.onednn import PrepackedPoseTransformer, prepack_supported
from vift_ros.engines.precision import FoldedImageEncoder

FP32_EAGER = 'fp32 eager (the model as it is)'
FP32_FOLDED = 'fp32 BN folded, channels_last'
BF16_FOLDED = 'bf16 weights, BN folded, channels_last'
PREPACKED = ', oneDNN prepacked'
POSE_EAGER = 'fp32 eager (the model as it is)'
POSE_PREPACKED = 'oneDNN prepacked, newest position only'


def adopted(device: torch.device = torch.device('cpu')) -> dict[str, str]:
    """``{precision: the form the engine runs here}`` (``vift_ros.engines.precision.engine_image_encoder``)."""
    fp32 = FP32_FOLDED + PREPACKED if prepack_supported(torch.float32, device) else FP32_EAGER
    return {'fp32': fp32, 'bf16': BF16_FOLDED + (PREPACKED if prepack_supported(torch.bfloat16, device) else '')}


def _visual(module: torch.nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda pair: module.visual_head(module.encode_image(pair).flatten(1)).float()


def encoder_variants(model: torch.nn.Module, compile_models: bool = False,
                     bf16: bool = True) -> dict[str, tuple[Callable[[torch.Tensor], torch.Tensor], torch.dtype, bool]]:
    """``{name: (function of a (1, 6, H, W) pair, input dtype, channels_last input)}``."""
    encoder, height, width = model.feature_net, model.config.img_h, model.config.img_w
    device = next(encoder.parameters()).device
    channels_last = copy.deepcopy(encoder).to(memory_format=torch.channels_last)
    variants = {
        FP32_EAGER: (_visual(encoder), torch.float32, False),
        'fp32 channels_last': (_visual(channels_last), torch.float32, True),
        FP32_FOLDED: (FoldedImageEncoder(encoder, torch.float32, True), torch.float32, True),
    }
    if prepack_supported(torch.float32, device):
        variants[FP32_FOLDED + PREPACKED] = (
            FoldedImageEncoder(encoder, torch.float32, True).prepack(height, width), torch.float32, True)
    if bf16:
        def autocast(pair: torch.Tensor, module=channels_last) -> torch.Tensor:
            with torch.autocast('cpu', torch.bfloat16):
                return _visual(module)(pair)
        unfolded = copy.deepcopy(encoder).to(torch.bfloat16).to(memory_format=torch.channels_last)
        variants.update({
            'bf16 torch.autocast, channels_last': (autocast, torch.float32, True),
            'bf16 weights, BN unfolded, channels_last': (_visual(unfolded), torch.bfloat16, True),
            'bf16 weights, BN folded, NCHW': (FoldedImageEncoder(encoder, torch.bfloat16, False), torch.bfloat16,
                                              False),
            BF16_FOLDED: (FoldedImageEncoder(encoder, torch.bfloat16, True), torch.bfloat16, True),
        })
        if prepack_supported(torch.bfloat16, device):
            variants[BF16_FOLDED + PREPACKED] = (
                FoldedImageEncoder(encoder, torch.bfloat16, True).prepack(height, width), torch.bfloat16, True)
    if compile_models:
        import torch._inductor.config as inductor_config

        inductor_config.freezing = True
        variants['fp32 BN folded, channels_last, torch.compile'] = (
            torch.compile(FoldedImageEncoder(encoder, torch.float32, True)), torch.float32, True)
        if bf16:
            variants['bf16 weights, BN folded, channels_last, torch.compile'] = (
                torch.compile(FoldedImageEncoder(encoder, torch.bfloat16, True)), torch.bfloat16, True)
    return variants


def _race(forms: dict[str, tuple[Callable[[torch.Tensor], torch.Tensor], torch.Tensor]], rounds: int,
          used: set[str]) -> dict[str, dict]:
    """Each form's ``function(input)`` timed round-robin; the first form is the reference (module docstring)."""
    from vift_ros.bench.timing import summary_ms

    reference, results, times = None, {}, {}
    for name, (function, value) in list(forms.items()):
        started = time.perf_counter()
        try:
            out = function(value)
        except Exception as err:  # noqa: BLE001 - a runtime that does not work here is a result too
            results[name] = {'error': f'{type(err).__name__}: {str(err)[:300]}'}
            del forms[name]
            continue
        results[name] = {'setup_s': time.perf_counter() - started}
        if reference is None:
            reference = out
        scale = float(reference.abs().max()) or 1.0
        results[name]['max_rel_diff'] = float((out - reference).abs().max()) / scale
        times[name] = []
    for _ in range(rounds):
        for name, (function, value) in forms.items():
            started = time.perf_counter()
            function(value)
            times[name].append(time.perf_counter() - started)
    base = statistics.median(next(iter(times.values())))
    for name, samples in times.items():
        results[name].update(ms=summary_ms(samples), speedup=base / statistics.median(samples), adopted=name in used)
    return results


@torch.inference_mode()
def measure_variants(model: torch.nn.Module, pair: torch.Tensor, rounds: int = 10, compile_models: bool = False,
                     bf16: bool = True) -> dict[str, dict]:
    """``{name: {'ms': {'median', 'p95'}, 'speedup': vs fp32 eager, 'max_rel_diff': vs fp32 eager, 'adopted': bool,
    'setup_s': first call (compile time for torch.compile)}}`` (or ``{'error': ...}`` for a variant that fails)."""
    forms = {}
    for name, (function, dtype, channels_last) in encoder_variants(model.eval(), compile_models, bf16).items():
        memory_format = torch.channels_last if channels_last else torch.contiguous_format
        forms[name] = (function, pair.to(dtype).contiguous(memory_format=memory_format))
    return _race(forms, rounds, set(adopted(pair.device).values()))


@torch.inference_mode()
def measure_pose_variants(model: torch.nn.Module, latents: torch.Tensor, rounds: int = 10,
                          bf16: bool = True) -> dict[str, dict]:
    """The pose transformer's forms on ``latents`` (window, latent_dim), as :func:`measure_variants`."""
    model, window, device = model.eval(), latents.shape[0], latents.device
    forms = {POSE_EAGER: (lambda x: model.poses(x[None])[0, -1], latents)}
    for label, dtype in (('fp32', torch.float32), ('bf16 weights', torch.bfloat16)):
        if prepack_supported(dtype, device) and (bf16 or dtype == torch.float32):
            forms[f'{label} {POSE_PREPACKED}'] = (PrepackedPoseTransformer(model.pose_net, window, dtype), latents)
    used = {f'fp32 {POSE_PREPACKED}' if prepack_supported(torch.float32, device) else POSE_EAGER}
    return _race(forms, rounds, used)


__all__ = ['BF16_FOLDED', 'FP32_EAGER', 'FP32_FOLDED', 'POSE_EAGER', 'POSE_PREPACKED', 'PREPACKED', 'adopted',
           'encoder_variants', 'measure_pose_variants', 'measure_variants']
