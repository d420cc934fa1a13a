"""How far a reduced-precision engine (int8, bf16) strays from fp32 on the same real frames, for any VIFT network:
the image encoder's latent (relative L2 error, cosine similarity) and the relative pose of every frame (translation
in m, rotation in degrees). With random weights the poses mean nothing, but their agreement does: it is what the
official weights' architecture loses to the quantization, before any training. :func:`recipe_study` compares int8
recipes (calibration, layers kept in float) by how close they keep a trained network to its fp32 self on rendered
validation worlds."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from vift_ros.data import KittiSequence
from vift_ros.engines.int8 import Int8Recipe
from vift_ros.engines.offline import run_engine
from vift_ros.engines.vift import StreamingVIO
from vift_ros.eval.metrics import evaluate
from vift_ros.geometry import chain_poses, pose6_to_matrix, rotation_angle


def _run(model, precision: str, seq: KittiSequence, window: int) -> tuple[StreamingVIO, np.ndarray, torch.Tensor]:
    engine = StreamingVIO(model, window=window, precision=precision)
    rel, latents = [], []
    for i in range(seq.num_frames):
        imu = seq.imu_interval(i - 1) if i else None
        result = engine.push(seq.times[i], imu=imu, image=engine.prepare_image(seq.load_image(i)))
        if result is not None:
            rel.append(result.rel_pose)
            latents.append(engine.encoder_pass(torch.from_numpy(imu.astype(np.float32))[None]))
    return engine, np.stack(rel), torch.stack(latents).reshape(len(latents), -1)


def agreement(model, seq: KittiSequence, precision: str = 'int8', window: int | None = None) -> dict:
    """``precision`` against fp32 for ``model`` on ``seq``: per-frame figures summarised (median, max)."""
    window = window or model.config.window
    reference, rel32, lat32 = _run(model, 'fp32', seq, window)
    other, rel_other, lat_other = _run(model, precision, seq, window)
    visual = model.config.visual_dim  # the image encoder's part of the latent
    a, b = lat32[:, :visual].double(), lat_other[:, :visual].double()
    rel_error = (torch.linalg.norm(b - a, dim=1) / torch.linalg.norm(a, dim=1)).numpy()
    cosine = torch.nn.functional.cosine_similarity(a, b, dim=1).numpy()
    trans = np.linalg.norm(rel_other[:, 3:] - rel32[:, 3:], axis=1)
    rot = np.degrees(rotation_angle(pose6_to_matrix(rel32), pose6_to_matrix(rel_other)))
    moved = np.linalg.norm(rel32[:, 3:], axis=1)

    def summary(values: np.ndarray) -> dict:
        return {'median': float(np.median(values)), 'max': float(np.max(values))}
    return {'precision': other.precision.name, 'reason': other.precision.reason,
            'reference': reference.precision.name, 'frames': int(len(rel32)),
            'latent_relative_error': summary(rel_error),
            'latent_cosine': {'min': float(cosine.min()), 'median': float(np.median(cosine))},
            'translation_m': summary(trans), 'rotation_deg': summary(rot),
            'translation_per_frame_fp32_m': float(np.median(moved)),
            'image_size': [int(model.config.img_h), int(model.config.img_w)]}


def recipe_study(model, sequences: Sequence[KittiSequence], recipes: dict[str, Int8Recipe]) -> dict:
    """How close the int8 engine of the VIFT network ``model`` stays to its fp32 engine on ``sequences`` (rendered
    validation worlds, never evaluation data) for each of ``recipes``. Per recipe and sequence the t_rel (%) of both
    and their difference; over all frames the median and 99th percentile of the per-frame translation difference
    (m)."""
    def streamed(engine: StreamingVIO) -> dict[str, np.ndarray]:
        return {seq.sequence: run_engine(engine, seq.times, seq.imu, seq.load_image)['rel'] for seq in sequences}

    def t_rel(seq: KittiSequence, rel: np.ndarray) -> float:
        return float(evaluate(seq.poses, chain_poses(rel, start=seq.poses[0]))['t_rel'])

    fp32 = streamed(StreamingVIO(model, precision='fp32'))
    result = {'fp32_t_rel': {seq.sequence: t_rel(seq, fp32[seq.sequence]) for seq in sequences}, 'recipes': {}}
    for name, recipe in recipes.items():
        engine = StreamingVIO(model, precision='int8', int8_recipe=recipe)
        if engine.precision.name != 'int8':
            raise RuntimeError(f'no int8 engine here: {engine.precision.reason}')
        int8 = streamed(engine)
        per_seq = {seq.sequence: t_rel(seq, int8[seq.sequence]) for seq in sequences}
        frames = np.concatenate([np.linalg.norm(int8[k][:, 3:] - fp32[k][:, 3:], axis=1) for k in int8])
        result['recipes'][name] = {
            'pairs_per_world': recipe.pairs_per_world, 'seeds': [list(seed) for seed in recipe.seeds],
            'float_first_convolution': recipe.float_first_convolution, 'float_head': recipe.float_head,
            'default': recipe == Int8Recipe(), 't_rel': per_seq,
            't_rel_difference': {k: per_seq[k] - result['fp32_t_rel'][k] for k in per_seq},
            'mean_abs_t_rel_difference': float(np.mean([abs(per_seq[k] - result['fp32_t_rel'][k]) for k in per_seq])),
            'translation_difference_m': {'median': float(np.median(frames)), 'p99': float(np.percentile(frames, 99))}}
    return result


__all__ = ['agreement', 'recipe_study']
