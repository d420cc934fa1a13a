"""Choosing the speed noise of the fused VIO (:mod:`vift_ros.engines.fused`) on validation data.

The visual network runs once per sequence (:func:`visual_steps`); every noise setting then replays its relative
poses through the real :class:`FusedOdometry` (:class:`ReplayedVisual` stands in for the network,
:class:`ReplayedDisparity` for the standstill detector and :class:`ReplayedGround` for the road plane, whose steps
:func:`ground_steps` takes from one run of the real engine), so a grid costs one filter run per setting. Scores:
t_rel / r_rel against the ground truth.
"""
from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from analysis.inertial_study import SequenceData, calibrate_scales, nees_parts
from vift_ros.data import KittiSequence
from vift_ros.engines.fused import FusedOdometry, SpeedNoise, VisualInertialFilter, run_fused
from vift_ros.engines.inertial import InertialFilter
from vift_ros.engines.offline import run_streaming
from vift_ros.engines.precision import Precision
from vift_ros.eval.metrics import evaluate, trajectory_distances
from vift_ros.geometry import chain_poses
from vift_ros.vision.road_plane import GroundStep
from vift_ros.vision.standstill import Disparity, grey_half


@dataclass(frozen=True)
class _Step:
    rel_pose: np.ndarray


class ReplayedVisual:
    """The visual engine's protocol (``push``, ``reset``, ``modality`` 'visual') over precomputed relative poses
    ``rel`` (N-1, 6): push ``k`` returns step ``k - 1`` (``None`` for the first frame)."""

    modality = 'visual'
    window = None
    precision = Precision('fp32', 'fp32', 'replayed poses')

    def __init__(self, rel: np.ndarray) -> None:
        self.rel = np.asarray(rel, dtype=np.float64)
        self.reset()

    def reset(self) -> None:
        self._k = 0

    def prepare_image(self, image, encoding=None):
        return image

    def push(self, stamp: float, imu=None, image=None, encoding=None) -> _Step | None:
        k, self._k = self._k, self._k + 1
        return None if k == 0 else _Step(self.rel[k - 1])


class ReplayedDisparity:
    """The standstill detector's protocol over precomputed disparities (N,) (NaN: no verdict)."""

    def __init__(self, values: np.ndarray) -> None:
        self.values = np.asarray(values, dtype=np.float64)
        self.reset()

    def reset(self) -> None:
        self._k = 0

    def push(self, grey) -> float | None:
        k, self._k = self._k, self._k + 1
        return None if np.isnan(self.values[k]) else float(self.values[k])


class ReplayedGround:
    """The road-plane protocol (``push``, ``step``, ``reset``) over precomputed speeds, standard deviations and
    contrasts (N-1,) (NaN speed: no step): ``step`` after push ``k`` returns interval ``k - 1``, whatever the
    filter predicts."""

    def __init__(self, speed: np.ndarray, sigma: np.ndarray, contrast: np.ndarray) -> None:
        self.speed, self.sigma, self.contrast = (np.asarray(a, dtype=np.float64) for a in (speed, sigma, contrast))
        self.reset()

    def reset(self) -> None:
        self._k = -1

    def push(self, grey) -> None:
        self._k += 1

    def step(self, rotation, dt, predicted_speed, turn_rate=0.0, forward=None) -> GroundStep | None:
        k = self._k - 1
        if k < 0 or np.isnan(self.speed[k]):
            return None
        return GroundStep(np.array([0.0, 0.0, self.speed[k] * dt]), float(self.speed[k]), float(self.sigma[k]), 0,
                          float(self.contrast[k]))


def ground_steps(inertial: InertialFilter, seq: KittiSequence, rel: np.ndarray, disparity: np.ndarray | None,
                 noise: SpeedNoise, imu_time_offset: float) -> dict[str, np.ndarray]:
    """The road plane's ``ground_speed`` / ``ground_sigma`` / ``ground_contrast`` (N-1,) over the images of ``seq``
    (the camera of its ``calib.txt``), from one run of the fused filter with the network's steps ``rel`` and
    ``noise`` (which sets how the filter predicts the speed the road plane starts from), for
    :class:`ReplayedGround`."""
    if noise.ground_scale <= 0:
        raise ValueError(f'{noise}: ground steps need a ground_scale > 0')
    engine = FusedOdometry(inertial.engine(imu_time_offset), ReplayedVisual(rel), noise,
                           ReplayedDisparity(disparity) if noise.still_below > 0 else None)
    engine.set_camera(seq.projection[:, :3])
    run = run_fused(engine, seq.load_image, seq.imu, seq.times)
    return {key: run[key] for key in ('ground_speed', 'ground_sigma', 'ground_contrast')}


def visual_steps(model, seq: KittiSequence) -> np.ndarray:
    """Relative poses (N-1, 6) of the visual network ``model`` streamed over the images of ``seq``."""
    return run_streaming(model, seq, seq.imu, seq.times)


def disparities(seq: KittiSequence) -> np.ndarray:
    """The standstill detector's disparity (N,) over the images of ``seq`` (NaN for frame 0 and no verdict)."""
    detector, out = Disparity(), np.full(seq.num_frames, np.nan)
    for k in range(seq.num_frames):
        image = seq.load_image(k)
        value = detector.push(grey_half(image, 'mono8' if image.ndim == 2 else 'rgb8'))
        if value is not None:
            out[k] = value
    return out


SPEED_BINS = (0.0, 0.1, 0.3, 0.6, 1.0, 2.0, 5.0, np.inf)  # m/s


def disparity_table(sequences: Sequence[tuple[KittiSequence, np.ndarray]]) -> list[dict]:
    """How the disparity (:func:`disparities`) follows the true speed (its ground truth over each frame interval):
    per speed bin (m/s) the frames with a verdict and the disparity's 0/10/50/90/100th percentiles (pixels)."""
    speeds, values = [], []
    for seq, disparity in sequences:
        speeds.append(np.diff(trajectory_distances(seq.poses)) / np.diff(np.asarray(seq.times)))
        values.append(np.asarray(disparity)[1:])
    speed, value = np.concatenate(speeds), np.concatenate(values)
    rows = []
    for low, high in zip(SPEED_BINS[:-1], SPEED_BINS[1:]):
        inside = (speed >= low) & (speed < high) & ~np.isnan(value)
        if inside.any():
            rows.append({'speed': [low, high], 'frames': int(inside.sum()),
                         'percentiles': np.percentile(value[inside], [0, 10, 50, 90, 100]).tolist()})
    return rows


def score(inertial: InertialFilter, seq: KittiSequence, rel: np.ndarray, noise: SpeedNoise,
          imu_time_offset: float, disparity: np.ndarray | None = None,
          ground: dict[str, np.ndarray] | None = None) -> dict[str, float]:
    """t_rel / r_rel (and the ATE, m) of the fused filter on ``seq`` with the network's steps ``rel``, the
    detector's ``disparity`` (:func:`disparities`; needed where ``noise.still_below`` is set), the road plane's
    steps ``ground`` (:func:`ground_steps`; needed where ``noise.ground_scale`` is set) and ``noise``."""
    if noise.still_below > 0 and disparity is None:
        raise ValueError(f'{noise}: the standstill detector needs the disparities of {seq.sequence}')
    if noise.ground_scale > 0 and ground is None:
        raise ValueError(f'{noise}: the road-plane speed needs the ground steps of {seq.sequence}')
    engine = FusedOdometry(inertial.engine(imu_time_offset), ReplayedVisual(rel), noise,
                           ReplayedDisparity(disparity) if noise.still_below > 0 else None,
                           ReplayedGround(ground['ground_speed'], ground['ground_sigma'], ground['ground_contrast'])
                           if noise.ground_scale > 0 else None)
    run = run_fused(engine, lambda k: None, seq.imu, seq.times)
    metrics = evaluate(seq.poses, chain_poses(run['rel'], start=seq.poses[0]))
    return {key: float(metrics[key]) for key in ('t_rel', 'r_rel', 'ate')}


def noise_grid(bases: Iterable[float], per_speeds: Iterable[float], stops: Iterable[float],
               scale_sigmas: Iterable[float] = (0.0,), scale_walks: Iterable[float] = (0.0,),
               stills: Iterable[float] = (0.0,), ground_scales: Iterable[float] = (0.0,),
               ground_floors: Iterable[float] = (0.0,), ground_gates: Iterable[float] = (0.0,),
               ground_contrasts: Iterable[float] = (0.0,)) -> list[SpeedNoise]:
    """Every combination (a scale walk only with a scale sigma; a ground floor, which must be > 0, gate and
    contrast only with a ground scale: without one they are 0)."""
    combos = itertools.product(bases, per_speeds, stops, scale_sigmas, scale_walks, stills, ground_scales,
                               ground_floors, ground_gates, ground_contrasts)
    grid = [values if values[6] > 0 else (*values[:7], 0.0, 0.0, 0.0) for values in combos
            if (values[3] > 0 or values[4] == 0) and (values[6] == 0 or values[7] > 0)]
    return [SpeedNoise(*values) for values in dict.fromkeys(grid)]


def study(inertial: InertialFilter, sequences: Sequence[tuple], noises: Sequence[SpeedNoise],
          imu_time_offset: float) -> list[dict]:
    """One row per noise: its settings, each sequence's t_rel / r_rel and their means; ``sequences`` holds
    (name, sequence, network steps, disparities or None, road-plane steps or None), names unique (one sequence may
    come in several worlds)."""
    rows = []
    for noise in noises:
        scores = {name: score(inertial, seq, rel, noise, imu_time_offset, disparity, ground)
                  for name, seq, rel, disparity, ground in sequences}
        mean = {key: float(np.mean([v[key] for v in scores.values()])) for key in ('t_rel', 'r_rel')}
        rows.append({**dataclasses.asdict(noise), 'sequences': scores, **mean})
    return rows


def covariance_scales(model: VisualInertialFilter, sequences: Sequence[KittiSequence],
                      imu_time_offset: float) -> dict:
    """The output covariance scales (``cov_scale_rot`` / ``_trans`` / ``_pos`` of the filter's configuration) that
    bring the mean per-dof NEES of the real fused engine on ``sequences`` (rendered validation worlds) to 1:
    ``{'scales': {...}, 'sequences': {name: NEES parts before}}``."""
    parts = {}
    for seq in sequences:
        engine = model.engine(imu_time_offset)
        engine.set_camera(seq.projection[:, :3])
        run = run_fused(engine, seq.load_image, seq.imu, seq.times)
        parts[str(seq.root)] = nees_parts(SequenceData(seq.sequence, seq.imu, seq.times, seq.poses), run)
    config = model.filter.config
    current = {key: getattr(config, key) for key in ('cov_scale_rot', 'cov_scale_trans', 'cov_scale_pos')}
    return {'scales': calibrate_scales(list(parts.values()), current), 'sequences': parts}


def road_plane_noise(model: VisualInertialFilter, sequences: Sequence[KittiSequence], imu_time_offset: float,
                     ground_scale: float = 1.0) -> dict:
    """The road plane's ``ground_floor`` and ``ground_contrast`` (with ``ground_scale`` fixed) that fit its errors
    against the true speed on ``sequences`` (rendered validation worlds), the steps of one run of the real fused
    engine of ``model``: maximum likelihood of a Gaussian with the std of :func:`ground_measurement`, each step's
    squared normalised error clipped at 9 (the filter's gate rejects beyond). Returns ``{'ground_floor',
    'ground_contrast', 'ground_scale', 'steps', 'mean_clipped_z2'}``."""
    errors, sigmas, speeds, contrasts = [], [], [], []
    for seq in sequences:
        engine = model.engine(imu_time_offset)
        engine.set_camera(seq.projection[:, :3])
        run = run_fused(engine, seq.load_image, seq.imu, seq.times)
        true = np.diff(trajectory_distances(seq.poses)) / np.diff(np.asarray(seq.times))
        used = ~np.isnan(run['ground_speed']) & (run['ground_contrast'] > 0) & (true > 0.5)
        errors.append(run['ground_speed'][used] - true[used])
        sigmas.append(run['ground_sigma'][used])
        speeds.append(np.abs(run['ground_speed'][used]))
        contrasts.append(run['ground_contrast'][used])
    return {**fit_road_plane_noise(*(np.concatenate(parts) for parts in (errors, sigmas, speeds, contrasts)),
                                   ground_scale=ground_scale), 'ground_scale': ground_scale}


def fit_road_plane_noise(errors: np.ndarray, fit_sigmas: np.ndarray, speeds: np.ndarray, contrasts: np.ndarray,
                         ground_scale: float = 1.0) -> dict:
    """Maximum likelihood of ``ground_floor`` and ``ground_contrast`` for road-plane ``errors`` (m/s) with the std
    ``floor + ground_scale * fit_sigma + ground_contrast * |speed| / contrast``, the squared normalised errors
    clipped at 9: ``{'ground_floor', 'ground_contrast', 'steps', 'mean_clipped_z2'}``."""
    e, fit, v, c = (np.asarray(a, dtype=np.float64) for a in (errors, fit_sigmas, speeds, contrasts))
    if len(e) == 0 or np.any(c <= 0):
        raise ValueError('road-plane errors with contrasts > 0 are needed')

    def std(params: np.ndarray) -> np.ndarray:
        return np.exp(params[0]) + ground_scale * fit + np.exp(params[1]) * np.abs(v) / c

    def loss(params: np.ndarray) -> float:
        sigma = std(params)
        return float(np.sum(np.log(sigma) + 0.5 * np.minimum((e / sigma) ** 2, 9.0)))

    best = minimize(loss, np.log([0.3, 0.05]), method='Nelder-Mead').x
    return {'ground_floor': float(np.exp(best[0])), 'ground_contrast': float(np.exp(best[1])), 'steps': int(len(e)),
            'mean_clipped_z2': float(np.mean(np.minimum((e / std(best)) ** 2, 9.0)))}


__all__ = ['SPEED_BINS', 'ReplayedDisparity', 'ReplayedGround', 'ReplayedVisual', 'covariance_scales', 'disparities',
           'disparity_table', 'fit_road_plane_noise', 'ground_steps', 'noise_grid', 'road_plane_noise', 'score',
           'study', 'visual_steps']
