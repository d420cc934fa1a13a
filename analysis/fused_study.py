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
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from analysis.inertial_study import SequenceData, calibrate_scales, nees_parts
from vift_ros.data import KittiSequence
from vift_ros.engines.fused import FusedOdometry, SpeedNoise, VisualInertialFilter, run_fused
from vift_ros.engines.inertial import InertialFilter
from vift_ros.engines.offline import run_streaming
from vift_ros.engines.precision import Precision
from vift_ros.eval.metrics import evaluate, interval_speeds
from vift_ros.geometry import chain_poses
from vift_ros.render.camera_effects import CameraEffects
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
    default_threads = None  # no torch work: torch's threads as they are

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
        speeds.append(interval_speeds(seq.poses, seq.times))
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


def seen_through_cameras(sequences: Sequence[KittiSequence], camera_seed: int | None
                         ) -> list[tuple[KittiSequence, Callable[[int], np.ndarray], dict | None]]:
    """Each sequence with its frame loader and camera settings: with a ``camera_seed``, sequence ``i`` seen through
    the camera :meth:`CameraEffects.sample` draws from ``(camera_seed, i)`` (its noise drawn per frame, in order);
    without, as rendered (settings None)."""
    seen = []
    for index, seq in enumerate(sequences):
        if camera_seed is None:
            seen.append((seq, seq.load_image, None))
            continue
        rng = np.random.default_rng([camera_seed, index])
        camera = CameraEffects.sample(rng)
        seen.append((seq, lambda k, camera=camera, rng=rng, load=seq.load_image: camera.apply(load(k), rng),
                     dataclasses.asdict(camera)))
    return seen


def covariance_scales(model: VisualInertialFilter, sequences: Sequence[KittiSequence],
                      imu_time_offset: float, camera_seed: int | None = None) -> dict:
    """The output covariance scales (``cov_scale_rot`` / ``_trans`` / ``_pos`` of the filter's configuration) that
    bring the mean per-dof NEES of the real fused engine on ``sequences`` (rendered validation worlds; with
    ``camera_seed`` seen through cameras as :func:`seen_through_cameras`) to 1: ``{'scales': {...}, 'sequences':
    {name: NEES parts before}, 'cameras': [...]}``."""
    parts, cameras = {}, []
    for seq, load, camera in seen_through_cameras(sequences, camera_seed):
        engine = model.engine(imu_time_offset)
        engine.set_camera(seq.projection[:, :3])
        run = run_fused(engine, load, seq.imu, seq.times)
        parts[str(seq.root)] = nees_parts(SequenceData(seq.sequence, seq.imu, seq.times, seq.poses), run)
        cameras.append(camera)
    config = model.filter.config
    current = {key: getattr(config, key) for key in ('cov_scale_rot', 'cov_scale_trans', 'cov_scale_pos')}
    return {'scales': calibrate_scales(list(parts.values()), current), 'sequences': parts, 'cameras': cameras}


def measurement_noise(model: VisualInertialFilter, sequences: Sequence[KittiSequence], imu_time_offset: float,
                      camera_seed: int | None = None) -> dict:
    """The noise of the fused VIO's two speed measurements fitted to their errors against the true speed on
    ``sequences`` (rendered validation worlds), from one run of the real fused engine of ``model`` on each: the road
    plane's ``ground_floor`` and ``ground_contrast`` (its fit's std taken at face value; :func:`fit_road_plane_noise`)
    and the network's ``base`` and ``per_speed`` (:func:`fit_speed_noise`), each per frame as if the errors were
    independent; then, as they are not (a speed error persists over frames), each measurement's ``filter`` values:
    those times :func:`ar1_inflation` of its normalised errors, the std of a white measurement with the same
    long-run effect on the filter. ``camera_seed``: each sequence seen through a camera as
    :func:`seen_through_cameras` (real cameras differ from the renderer's). Returns ``{'road_plane': {...},
    'visual_speed': {...}, 'cameras': [settings per sequence or None]}``."""
    ground: list[list[np.ndarray]] = [[], [], [], []]
    visual: list[list[np.ndarray]] = [[], []]
    cameras = []
    for seq, load, camera in seen_through_cameras(sequences, camera_seed):
        cameras.append(camera)
        engine = model.engine(imu_time_offset)
        engine.set_camera(seq.projection[:, :3])
        run = run_fused(engine, load, seq.imu, seq.times)
        true = interval_speeds(seq.poses, seq.times)
        unused = np.isnan(run['ground_speed']) | ~(run['ground_contrast'] > 0) | (true <= 0.5)
        for part, values in zip(ground, (run['ground_speed'] - true, run['ground_sigma'], np.abs(run['ground_speed']),
                                         run['ground_contrast'])):
            part.append(np.where(unused, np.nan, values))  # NaN keeps the frames in step for the autocorrelation
        visual[0].append(np.where(true > 0.5, run['visual_speed'] - true, np.nan))
        visual[1].append(np.abs(run['visual_speed']))

    def used(parts: list[np.ndarray], keep: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([values[~np.isnan(k)] for values, k in zip(parts, keep)])

    road = fit_road_plane_noise(*(used(part, ground[0]) for part in ground))
    road_std = [road['ground_floor'] + fit + road['ground_contrast'] * v / np.where(c > 0, c, np.nan)
                for fit, v, c in zip(*ground[1:])]
    rho, factor = ar1_inflation([e / sigma for e, sigma in zip(ground[0], road_std)])
    road.update(lag1_autocorrelation=rho, inflation=factor,
                filter={'ground_scale': factor, 'ground_floor': road['ground_floor'] * factor,
                        'ground_contrast': road['ground_contrast'] * factor})
    speed = fit_speed_noise(*(used(part, visual[0]) for part in visual))
    rho, factor = ar1_inflation([e / (speed['base'] + speed['per_speed'] * v) for e, v in zip(*visual)])
    speed.update(lag1_autocorrelation=rho, inflation=factor,
                 filter={'base': speed['base'] * factor, 'per_speed': speed['per_speed'] * factor})
    return {'road_plane': road, 'visual_speed': speed, 'cameras': cameras}


def ar1_inflation(normalised: Sequence[np.ndarray], limit: float = 3.0) -> tuple[float, float]:
    """``(rho, sqrt((1 + rho) / (1 - rho)))``: the lag-1 autocorrelation of normalised errors (one array per
    sequence, frame after frame, NaN where there is no measurement; pairs of consecutive frames with both, each
    error within ``limit``, which the filter's gate would reject beyond), clipped to [0, 0.99], and the factor by
    which an AR(1) error's long-run std exceeds its per-frame std."""
    first, second = [], []
    for z in normalised:
        z = np.where(np.abs(z) <= limit, z, np.nan)
        both = ~np.isnan(z[:-1]) & ~np.isnan(z[1:])
        first.append(z[:-1][both])
        second.append(z[1:][both])
    a, b = np.concatenate(first), np.concatenate(second)
    if len(a) < 3:
        raise ValueError('the autocorrelation needs at least 3 pairs of consecutive measurements')
    rho = float(np.clip(np.corrcoef(a, b)[0, 1], 0.0, 0.99))
    return rho, float(np.sqrt((1.0 + rho) / (1.0 - rho)))


OUTLIER_FRACTION, OUTLIER_WIDTH = 0.02, 100.0  # the noise fits' outlier model: 2 % uniform over 100 m/s


def _robust_gaussian_fit(errors: np.ndarray, std, start: Sequence[float]) -> tuple[np.ndarray, float]:
    """Maximum likelihood of the log-parameters of ``std(params)`` for zero-mean Gaussian ``errors`` with a
    :data:`OUTLIER_FRACTION` of outliers uniform over :data:`OUTLIER_WIDTH` (which the filter's gate rejects; a
    plain Gaussian would let a few of them set the std, and a clipped one has no maximum): the parameters and the
    mean squared normalised error of those within 3 std."""
    floor = OUTLIER_FRACTION / OUTLIER_WIDTH

    def loss(params: np.ndarray) -> float:
        sigma = std(params)
        inlier = (1.0 - OUTLIER_FRACTION) * np.exp(-0.5 * (errors / sigma) ** 2) / (np.sqrt(2.0 * np.pi) * sigma)
        return float(-np.sum(np.log(inlier + floor)))

    best = np.exp(minimize(loss, np.log(start), method='Nelder-Mead').x)
    z = errors / std(np.log(best))
    return best, float(np.mean(z[np.abs(z) <= 3.0] ** 2))


def fit_speed_noise(errors: np.ndarray, speeds: np.ndarray) -> dict:
    """Maximum likelihood of the network's speed noise ``base + per_speed * |speed|`` for its ``errors`` (m/s):
    ``{'base', 'per_speed', 'steps', 'mean_inlier_z2'}`` (:func:`_robust_gaussian_fit`)."""
    e, v = np.asarray(errors, dtype=np.float64), np.abs(np.asarray(speeds, dtype=np.float64))
    if len(e) == 0:
        raise ValueError('speed errors are needed')
    (base, per_speed), z2 = _robust_gaussian_fit(e, lambda p: np.exp(p[0]) + np.exp(p[1]) * v, (0.5, 0.02))
    return {'base': float(base), 'per_speed': float(per_speed), 'steps': int(len(e)), 'mean_inlier_z2': z2}


def fit_road_plane_noise(errors: np.ndarray, fit_sigmas: np.ndarray, speeds: np.ndarray, contrasts: np.ndarray
                         ) -> dict:
    """Maximum likelihood of ``ground_floor`` and ``ground_contrast`` for road-plane ``errors`` (m/s) with the std
    ``floor + fit_sigma + ground_contrast * |speed| / contrast`` (:func:`_robust_gaussian_fit`):
    ``{'ground_floor', 'ground_contrast', 'steps', 'mean_inlier_z2'}``."""
    e, fit, v, c = (np.asarray(a, dtype=np.float64) for a in (errors, fit_sigmas, speeds, contrasts))
    if len(e) == 0 or np.any(c <= 0):
        raise ValueError('road-plane errors with contrasts > 0 are needed')
    (floor, contrast), z2 = _robust_gaussian_fit(
        e, lambda p: np.exp(p[0]) + fit + np.exp(p[1]) * np.abs(v) / c, (0.3, 0.05))
    return {'ground_floor': float(floor), 'ground_contrast': float(contrast), 'steps': int(len(e)),
            'mean_inlier_z2': z2}


__all__ = ['SPEED_BINS', 'ReplayedDisparity', 'ReplayedGround', 'ReplayedVisual', 'ar1_inflation', 'covariance_scales',
           'disparities', 'disparity_table', 'fit_road_plane_noise', 'fit_speed_noise', 'ground_steps',
           'measurement_noise', 'noise_grid', 'score', 'seen_through_cameras', 'study', 'visual_steps']
