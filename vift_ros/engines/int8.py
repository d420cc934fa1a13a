"""The int8 image encoder: VIFT's image encoder quantized by NNCF and run by OpenVINO on the CPU.

OpenVINO's CPU plugin runs int8 convolutions on VNNI / AMX where the CPU has them and on AVX2's 8-bit multiplies
(``vpmaddubsw``) elsewhere; NNCF's post-training quantization (``nncf.quantize``, the mixed preset: symmetric weights,
asymmetric activations) chooses the scales from calibration pairs. The calibration pairs are rendered, never taken
from evaluation data: :func:`calibration_pairs` renders :data:`CALIBRATION_PAIRS` consecutive pairs in each of the
procedural street worlds of :data:`CALIBRATION_SEEDS` (:mod:`vift_ros.render`) along a synthetic 10 m/s arc with KITTI
05's camera and prepares each frame as the engine does. Six worlds of 16 pairs kept the trained lite network's
int8 poses closer to its fp32 ones on the rendered validation tails than one world of 32 pairs or three of 32
(``docs/results/int8_recipes.json``). Building the encoder (render, convert, quantize, compile) takes seconds;
it happens once per engine.

An :class:`Int8Recipe` says what the encoder is calibrated on and which layers stay in float. The default keeps the
first convolution (6 input channels, a tenth of the FLOPs) and the visual head (the fully connected layer whose
output is the latent) in float: on the rendered validation tails an int8 first convolution moved the int8 poses
further from fp32 frame by frame, and an int8 head four times as far (``docs/results/int8_recipes.json``).
"""
from __future__ import annotations

import importlib.util
import logging
import os
import statistics
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

CALIBRATION_SEEDS = tuple((2027, k) for k in range(5, 11))  # the calibration worlds
CALIBRATION_PAIRS = 16  # consecutive pairs in each world
INT8_PACKAGES = ('openvino', 'nncf')


@dataclass(frozen=True)
class Int8Recipe:
    """How the image encoder is quantized: :func:`calibration_pairs` with ``pairs_per_world`` pairs in each world of
    ``seeds``, and which layers stay in float."""

    pairs_per_world: int = CALIBRATION_PAIRS
    seeds: tuple[tuple[int, int], ...] = CALIBRATION_SEEDS
    float_first_convolution: bool = True
    float_head: bool = True

    def __post_init__(self) -> None:
        if self.pairs_per_world < 1 or not self.seeds:
            raise ValueError(f'an int8 recipe needs at least one pair in one world, got {self.pairs_per_world} '
                             f'pairs in {len(self.seeds)} worlds')


def int8_missing() -> list[str]:
    """The packages of :data:`INT8_PACKAGES` that are not installed."""
    return [name for name in INT8_PACKAGES if importlib.util.find_spec(name) is None]


def calibration_frames(size: tuple[int, int], count: int = CALIBRATION_PAIRS + 1,
                       seed: tuple[int, int] = CALIBRATION_SEEDS[0]) -> list[torch.Tensor]:
    """``count`` rendered frames, uint8 (3, H, W) at the model's input ``size`` (H, W), consecutive along a 10 m/s arc
    (0.1 s apart) through the world of ``seed``. RuntimeError where no OpenGL context opens."""
    from vift_ros.data import read_calib
    from vift_ros.render.gl import ContextError, Renderer, create_context
    from vift_ros.render.root import NATIVE_SIZES, shipped_calib
    from vift_ros.render.world import generate_world
    from vift_ros.vision.preprocess import resize_image

    poses = np.tile(np.eye(4), (count, 1, 1))
    position, yaw = np.zeros(3), 0.0
    for k in range(count):  # KITTI camera-0 axes: x right, y down, z forward; a gentle left-hand arc
        c, s = np.cos(yaw), np.sin(yaw)
        poses[k, :3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
        poses[k, :3, 3] = position
        position = position + 1.0 * poses[k, :3, 2]
        yaw += 0.008
    width, height = NATIVE_SIZES['05']
    try:
        ctx = create_context()
    except ContextError as err:
        raise RuntimeError(f'int8 calibration renders its frames and needs OpenGL: {err}') from None
    world = generate_world(poses, seed=seed)
    renderer = Renderer(ctx, world, read_calib(shipped_calib('05'))['P2'], width, height)
    frame, frames = np.empty((height, width, 3), np.uint8), []
    try:
        for k in range(count):
            renderer.render(poses[k], world.hidden[k])
            renderer.read_into(frame)
            frames.append(resize_image(frame, 'rgb8', size))
    finally:
        renderer.release()
        ctx.release()
    return frames


def calibration_pairs(size: tuple[int, int], count: int = CALIBRATION_PAIRS,
                      seeds: tuple[tuple[int, int], ...] = CALIBRATION_SEEDS
                      ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``count`` pairs of consecutive rendered frames (uint8 (3, H, W) each, :func:`calibration_frames`) in each world
    of ``seeds``, kept in uint8 (the float inputs of a paper-size network's 96 pairs would hold 300 MB);
    :func:`encoder_input` scales a pair as the engine does."""
    pairs = []
    for seed in seeds:
        frames = calibration_frames(size, count + 1, seed)
        pairs += list(zip(frames[:-1], frames[1:]))
    return pairs


def encoder_input(pair: tuple[torch.Tensor, torch.Tensor]) -> np.ndarray:
    """The encoder input (1, 6, H, W) float32 of a pair of uint8 frames, scaled as the engine scales them
    (uint8 / 255 - 0.5)."""
    return torch.cat(pair).float().div_(255.0).sub_(0.5)[None].numpy()


class Int8Unavailable(RuntimeError):
    """OpenVINO could not build or run the int8 encoder on this CPU (the engine then runs fp32 and says why)."""


class Int8ImageEncoder:
    """The BatchNorm-folded image encoder (:class:`~vift_ros.engines.precision.FoldedImageEncoder` in float32)
    quantized to int8 by ``recipe`` (None: the default :class:`Int8Recipe`; module docstring) for (1, 6, ``height``,
    ``width``) pairs, compiled for
    ``threads`` CPU threads (latency hint: one request at a time). Called like the other encoders: ``encoder(pair)``
    -> latent (1, visual_dim) float32."""

    dtype = torch.float32
    memory_format = torch.contiguous_format  # OpenVINO takes NCHW: the engine writes its pairs so, no copy a frame

    def __init__(self, folded: nn.Module, height: int, width: int, threads: int,
                 recipe: Int8Recipe | None = None) -> None:
        import nncf
        import openvino as ov

        nncf.set_log_level(logging.ERROR)  # its per-layer notes and progress bars: once per engine, not for users

        recipe = recipe or Int8Recipe()
        calibration = calibration_pairs((height, width), recipe.pairs_per_world, recipe.seeds)
        example = encoder_input(calibration[0])
        with torch.inference_mode(), warnings.catch_warnings():
            warnings.simplefilter('ignore', DeprecationWarning)  # OpenVINO's converter traces with torch.jit
            model = ov.convert_model(folded.eval(), example_input=torch.from_numpy(example))
        convolutions = [op.get_friendly_name() for op in model.get_ordered_ops() if op.get_type_name() == 'Convolution']
        matmuls = [op.get_friendly_name() for op in model.get_ordered_ops() if op.get_type_name() == 'MatMul']
        kept = (convolutions[:1] if recipe.float_first_convolution else []) + (matmuls if recipe.float_head else [])
        self.recipe, self.kept_in_float = recipe, kept
        quantized = nncf.quantize(model, nncf.Dataset(calibration, encoder_input), preset=nncf.QuantizationPreset.MIXED,
                                  subset_size=len(calibration), ignored_scope=nncf.IgnoredScope(names=kept))
        settings = {'PERFORMANCE_HINT': 'LATENCY', 'INFERENCE_NUM_THREADS': int(threads)}
        self.shape = (1, 6, height, width)
        try:
            self.compiled = ov.Core().compile_model(quantized, 'CPU', settings)
            self._request = self.compiled.create_infer_request()
            self._smoke(example)
        except RuntimeError as err:  # OpenVINO's errors are RuntimeErrors: one clear reason, not its stack
            first = str(err).strip().splitlines()[-1] if str(err).strip() else type(err).__name__
            onednn, openvino = os.environ.get('ONEDNN_MAX_CPU_ISA'), os.environ.get('OV_CPU_MAX_ISA')
            hint = (f'; ONEDNN_MAX_CPU_ISA={onednn} needs OV_CPU_MAX_ISA={onednn} too' if onednn and openvino != onednn
                    else '')
            raise Int8Unavailable(f'OpenVINO could not run the int8 image encoder on this CPU ({first}{hint})'
                                  ) from None

    def _smoke(self, pair: np.ndarray) -> None:
        """One inference at build time, so that a CPU or runtime that cannot run it fails here, not at a frame."""
        self._request.infer({0: pair})
        if not np.all(np.isfinite(self._request.get_output_tensor(0).data)):
            raise RuntimeError('the int8 encoder gave a non-finite latent')

    def __call__(self, pair: torch.Tensor) -> torch.Tensor:
        if tuple(pair.shape) != self.shape:
            raise ValueError(f'the int8 encoder takes pairs of shape {self.shape}, got {tuple(pair.shape)}')
        self._request.infer({0: pair.contiguous().numpy()})  # contiguous already where the engine wrote it
        return torch.from_numpy(self._request.get_output_tensor(0).data.copy())


def int8_gemm_gops(size: int = 2048, repeats: int = 5, threads: int | None = None) -> float:
    """GOP/s of an int8 matrix product on this CPU through the runtime the int8 encoder uses: a ``size`` x
    ``size`` linear layer on ``size`` rows, quantized by NNCF (weights and activations int8) and compiled by
    OpenVINO with the encoder's settings; 2 size^3 operations, the median of ``repeats`` timed calls after one."""
    import nncf
    import openvino as ov

    nncf.set_log_level(logging.ERROR)
    generator = torch.Generator().manual_seed(0)
    layer = nn.Linear(size, size, bias=False)
    example = torch.rand(size, size, generator=generator)
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter('ignore', DeprecationWarning)
        model = ov.convert_model(layer.eval(), example_input=example)
    quantized = nncf.quantize(model, nncf.Dataset([example.numpy()]), subset_size=1)
    settings = {'PERFORMANCE_HINT': 'LATENCY', 'INFERENCE_NUM_THREADS': int(threads or torch.get_num_threads())}
    request = ov.Core().compile_model(quantized, 'CPU', settings).create_infer_request()
    data = {0: example.numpy()}
    request.infer(data)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        request.infer(data)
        times.append(time.perf_counter() - start)
    return 2.0 * size ** 3 / statistics.median(times) / 1e9


__all__ = ['CALIBRATION_PAIRS', 'CALIBRATION_SEEDS', 'INT8_PACKAGES', 'Int8ImageEncoder', 'Int8Recipe',
           'Int8Unavailable', 'calibration_frames', 'calibration_pairs', 'encoder_input', 'int8_gemm_gops',
           'int8_missing']
