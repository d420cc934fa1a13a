"""How far a reduced-precision engine (int8, bf16) strays from fp32 on the same real frames, for any VIFT network:
the image encoder's latent (relative L2 error, cosine similarity) and the relative pose of every frame (translation
in m, rotation in degrees). With random weights the poses mean nothing, but their agreement does: it is what the
official weights' architecture loses to the quantization, before any training."""
from __future__ import annotations

import numpy as np
import torch

from vift_ros.data import KittiSequence
from vift_ros.engines.vift import StreamingVIO
from vift_ros.geometry import pose6_to_matrix, rotation_angle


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


__all__ = ['agreement']
