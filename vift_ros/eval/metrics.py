"""Odometry metrics: the KITTI devkit segment errors, VIFT's relative RMSE, ATE and per-frame RPE.

Conventions: absolute poses (N, 4, 4) in one world frame (KITTI: camera 0 at frame 0). Where the estimate lacks
frames, ``est_frames`` (M,) gives the ground-truth row of every estimated pose (strictly increasing), as produced by
:func:`vift_ros.data.trajectory.match_frames`; the metrics then use only what both trajectories have, like
kitti-odom-eval: a segment needs its first and last frame, a relative pose two consecutive frames, ATE the common
frames. Ground-truth distances always come from the complete ground truth.

The segment metric follows the devkit line by line, in float64 where the devkit accumulates distances in float32
(on KITTI 05 that moves t_rel in the sixth significant digit, through a few last-frame ties).
Filter diagnostics: :func:`nees` (covariance consistency) and :func:`standstill_drift`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from evo.core.geometry import GeometryException, umeyama_alignment
from scipy.spatial.transform import Rotation

from vift_ros.geometry import matrix_to_pose6, relative_poses

KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP = 10
ALIGN_MODES = ('none', 'se3', 'sim3', '7dof')
METRIC_KEYS = ('t_rel', 'r_rel', 't_rmse', 'r_rmse', 'ate', 'rpe_t', 'rpe_r')
METRIC_UNITS = {'t_rel': '%', 'r_rel': 'deg/100m', 't_rmse': 'm', 'r_rmse': 'deg', 'ate': 'm', 'rpe_t': 'm',
                'rpe_r': 'deg'}


@dataclass(frozen=True, eq=False)
class SegmentErrors:
    """Per-segment KITTI errors in devkit units (``t_err`` = ||t_E||/L, ``r_err`` = angle(R_E)/L in rad/m)."""

    first_frames: np.ndarray  # (S,) ground-truth rows
    last_frames: np.ndarray  # (S,)
    lengths: np.ndarray  # (S,) metres
    t_err: np.ndarray  # (S,)
    r_err: np.ndarray  # (S,)

    def __len__(self) -> int:
        return len(self.lengths)

    @property
    def t_rel(self) -> float:
        """Mean translation error over all segments, in % (NaN without segments)."""
        return float(np.mean(self.t_err) * 100.0) if len(self) else float('nan')

    @property
    def r_rel(self) -> float:
        """Mean rotation error over all segments, in deg/100 m (NaN without segments)."""
        return float(np.mean(self.r_err) * (180.0 / np.pi) * 100.0) if len(self) else float('nan')


@dataclass(frozen=True, eq=False)
class Evaluation:
    """All metrics of one estimate, with what they were computed on."""

    t_rel: float
    r_rel: float
    t_rmse: float
    r_rmse: float
    ate: float
    rpe_t: float
    rpe_r: float
    segments: SegmentErrors
    align: str
    scale: float  # scale of the alignment (1.0 unless sim3 / 7dof)
    num_frames: int  # estimated poses matched to the ground truth
    num_pairs: int  # consecutive pairs used by t_rmse / r_rmse / RPE

    def metrics(self) -> dict[str, float]:
        """The seven metrics, keyed as :data:`METRIC_KEYS`."""
        return {key: getattr(self, key) for key in METRIC_KEYS}


def _check_poses(poses: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f'{name} must have shape (N, 4, 4), got {p.shape}')
    if not np.isfinite(p).all():
        first = np.flatnonzero(~np.isfinite(p).all(axis=(1, 2)))[0]
        raise ValueError(f'{name} has non-finite values (first at pose {first})')
    return p


def _frames_for(gt: np.ndarray, est: np.ndarray, est_frames: np.ndarray | None) -> np.ndarray:
    if est_frames is None:
        if len(est) != len(gt):
            raise ValueError(f'est has {len(est)} poses and gt {len(gt)}: pass est_frames for a partial estimate')
        return np.arange(len(gt))
    frames = np.asarray(est_frames)
    if frames.shape != (len(est),) or not np.issubdtype(frames.dtype, np.integer):
        raise ValueError(f'est_frames must be {len(est)} integers, got shape {frames.shape} dtype {frames.dtype}')
    if len(frames) and (frames[0] < 0 or frames[-1] >= len(gt) or np.any(np.diff(frames) <= 0)):
        raise ValueError(f'est_frames must increase strictly within 0..{len(gt) - 1}')
    return frames.astype(np.int64)


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length (N,) along the positions, starting at 0 (devkit ``trajectoryDistances``)."""
    steps = np.linalg.norm(np.diff(np.asarray(poses)[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def interval_speeds(poses: np.ndarray, times) -> np.ndarray:
    """The ground truth's speed (m/s) over each frame interval (N-1,): path length over the interval's time."""
    return np.diff(trajectory_distances(poses)) / np.diff(np.asarray(times, dtype=np.float64))


def _rotation_angle(rot: np.ndarray) -> np.ndarray:
    """Angle (rad) of rotation matrices (..., 3, 3), devkit ``rotationError``."""
    return np.arccos(np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))


def _rotation_angle_log(rot: np.ndarray) -> np.ndarray:
    """Angle (rad) of the rotation vector of (..., 3, 3) matrices (scipy, as evo): unlike ``arccos`` of the trace,
    not biased by the slightly non-orthonormal rotations of 6-digit pose files at per-frame angles."""
    return Rotation.from_matrix(rot.reshape(-1, 3, 3)).magnitude().reshape(rot.shape[:-2])


def kitti_segment_errors(gt: np.ndarray, est: np.ndarray, lengths: tuple[float, ...] = KITTI_LENGTHS,
                         step: int = KITTI_STEP, est_frames: np.ndarray | None = None) -> SegmentErrors:
    """KITTI devkit ``calcSequenceErrors``: segments of ``lengths`` metres starting every ``step`` frames.

    For every first frame ``f`` in ``range(0, N, step)`` and length ``L``: the last frame is the first ``i`` with
    ``dist[i] > dist[f] + L`` (ground-truth distances; no segment if none), and
    ``E = inv(inv(P_est[f]) P_est[l]) @ inv(P_gt[f]) P_gt[l]`` gives ``t_err = ||t_E|| / L`` and
    ``r_err = arccos(clip((tr R_E - 1) / 2)) / L``. With ``est_frames``, segments whose first or last frame has no
    estimate are skipped (kitti-odom-eval).
    """
    gt = _check_poses(gt, 'gt')
    est = _check_poses(est, 'est')
    frames = _frames_for(gt, est, est_frames)
    if step < 1:
        raise ValueError(f'step must be >= 1, got {step}')
    est_row = np.full(len(gt), -1)
    est_row[frames] = np.arange(len(frames))
    dist = trajectory_distances(gt)
    starts = np.arange(0, len(gt), step)
    first = np.repeat(starts, len(lengths))  # devkit order: first frame outer, length inner
    length = np.tile(np.asarray(lengths, dtype=np.float64), len(starts))
    last = np.searchsorted(dist, dist[first] + length, side='right')  # first i with dist[i] > dist[f] + L
    valid = last < len(gt)
    first, last, length = first[valid], last[valid], length[valid]
    both = (est_row[first] >= 0) & (est_row[last] >= 0)
    first, last, length = first[both], last[both], length[both]
    delta_gt = np.linalg.inv(gt[first]) @ gt[last]
    delta_est = np.linalg.inv(est[est_row[first]]) @ est[est_row[last]]
    error = np.linalg.inv(delta_est) @ delta_gt
    return SegmentErrors(first_frames=first, last_frames=last, lengths=length,
                         t_err=np.linalg.norm(error[:, :3, 3], axis=1) / length,
                         r_err=_rotation_angle(error[:, :3, :3]) / length)


def relative_rmse(gt_rel6: np.ndarray, est_rel6: np.ndarray) -> tuple[float, float]:
    """VIFT's ``rmse_err_cal`` on relative 6-vectors ``[rx, ry, rz, tx, ty, tz]`` (M, 6).

    Returns ``(t_rmse, r_rmse)``: ``sqrt(mean ||dt||^2)`` in metres and ``sqrt(mean ||d euler||^2)`` in degrees.
    """
    gt_rel6 = np.asarray(gt_rel6, dtype=np.float64)
    est_rel6 = np.asarray(est_rel6, dtype=np.float64)
    if gt_rel6.shape != est_rel6.shape or gt_rel6.ndim != 2 or gt_rel6.shape[1] != 6:
        raise ValueError(f'relative poses must both be (M, 6), got {gt_rel6.shape} and {est_rel6.shape}')
    if not len(gt_rel6):
        return float('nan'), float('nan')
    diff = est_rel6 - gt_rel6
    t_rmse = np.sqrt(np.mean(np.sum(diff[:, 3:] ** 2, axis=1)))
    r_rmse = np.sqrt(np.mean(np.sum(diff[:, :3] ** 2, axis=1)))
    return float(t_rmse), float(np.degrees(r_rmse))


def umeyama(gt: np.ndarray, est: np.ndarray, with_scale: bool) -> tuple[np.ndarray, float]:
    """Umeyama ``p_gt ~ s R p_est + t`` on the positions: returns ``[R | t]`` (4, 4) and ``s``."""
    try:
        rot, trans, scale = umeyama_alignment(est[:, :3, 3].T, gt[:, :3, 3].T, with_scale)
    except GeometryException as exc:
        raise ValueError(f'cannot align {len(est)} positions: {exc} (alignment needs at least 3 positions that '
                         'are not on one line)') from None
    transform = np.eye(4)
    transform[:3, :3] = rot
    transform[:3, 3] = trans
    return transform, float(scale)


def apply_sim3(poses: np.ndarray, transform: np.ndarray, scale: float) -> np.ndarray:
    """``p' = s R p + t`` and ``R' = R R_pose`` for every pose (scale acts on positions only)."""
    out = np.array(poses, dtype=np.float64)
    out[:, :3, :3] = transform[:3, :3] @ out[:, :3, :3]
    out[:, :3, 3] = scale * out[:, :3, 3] @ transform[:3, :3].T + transform[:3, 3]
    return out


def ate(gt: np.ndarray, est: np.ndarray, align: str = 'none') -> float:
    """RMSE (m) of position differences between matched poses (M, 4, 4), after ``se3`` / ``sim3`` Umeyama or none."""
    gt = _check_poses(gt, 'gt')
    est = _check_poses(est, 'est')
    if len(gt) != len(est):
        raise ValueError(f'ate needs matched poses, got {len(gt)} gt and {len(est)} est')
    if align not in ('none', 'se3', 'sim3'):
        raise ValueError(f'ate align must be none, se3 or sim3, got {align!r}')
    if align != 'none':
        est = apply_sim3(est, *umeyama(gt, est, with_scale=align == 'sim3'))
    return float(np.sqrt(np.mean(np.sum((gt[:, :3, 3] - est[:, :3, 3]) ** 2, axis=1))))


def _consecutive(frames: np.ndarray) -> np.ndarray:
    """Indices ``j`` of estimated poses whose successor ``j + 1`` is the next ground-truth frame."""
    return np.flatnonzero(np.diff(frames) == 1)


def rpe(gt: np.ndarray, est: np.ndarray, est_frames: np.ndarray | None = None) -> tuple[float, float]:
    """Per-frame relative pose error: mean ``||t(E)||`` (m) and mean ``angle(R(E))`` (deg) over consecutive frames.

    ``E = inv(inv(G_k) G_k+1) @ inv(P_k) P_k+1``, the angle from the rotation vector: evo's RPE with delta 1 frame.
    """
    gt = _check_poses(gt, 'gt')
    est = _check_poses(est, 'est')
    frames = _frames_for(gt, est, est_frames)
    pairs = _consecutive(frames)
    if not len(pairs):
        return float('nan'), float('nan')
    rel_gt = np.linalg.inv(gt[frames[pairs]]) @ gt[frames[pairs] + 1]
    rel_est = np.linalg.inv(est[pairs]) @ est[pairs + 1]
    error = np.linalg.inv(rel_gt) @ rel_est
    return (float(np.mean(np.linalg.norm(error[:, :3, 3], axis=1))),
            float(np.degrees(np.mean(_rotation_angle_log(error[:, :3, :3])))))


def evaluate_detailed(gt: np.ndarray, est: np.ndarray, align: str = 'none',
                      est_frames: np.ndarray | None = None) -> Evaluation:
    """All metrics of ``est`` against ``gt``; see :func:`evaluate` for ``align``."""
    if align not in ALIGN_MODES:
        raise ValueError(f'align must be one of {", ".join(ALIGN_MODES)}, got {align!r}')
    gt = _check_poses(gt, 'gt')
    est = _check_poses(est, 'est')
    frames = _frames_for(gt, est, est_frames)
    if not len(frames):
        raise ValueError('no estimated pose to evaluate')
    transform, scale = np.eye(4), 1.0
    if align != 'none':
        transform, scale = umeyama(gt[frames], est, with_scale=align in ('sim3', '7dof'))
    aligned = apply_sim3(est, transform, scale)
    if align == '7dof':
        est = aligned
    segments = kitti_segment_errors(gt, est, est_frames=frames)
    pairs = _consecutive(frames)
    gt_rel6 = matrix_to_pose6(np.linalg.inv(gt[frames[pairs]]) @ gt[frames[pairs] + 1])
    est_rel6 = matrix_to_pose6(np.linalg.inv(est[pairs]) @ est[pairs + 1])
    t_rmse, r_rmse = relative_rmse(gt_rel6, est_rel6)
    rpe_t, rpe_r = rpe(gt, est, est_frames=frames)
    return Evaluation(t_rel=segments.t_rel, r_rel=segments.r_rel, t_rmse=t_rmse, r_rmse=r_rmse,
                      ate=ate(gt[frames], aligned), rpe_t=rpe_t, rpe_r=rpe_r,
                      segments=segments, align=align, scale=scale, num_frames=len(frames), num_pairs=len(pairs))


def evaluate(gt: np.ndarray, est: np.ndarray, align: str = 'none',
             est_frames: np.ndarray | None = None) -> dict[str, float]:
    """``{t_rel %, r_rel deg/100 m, t_rmse m, r_rmse deg, ate m, rpe_t m, rpe_r deg}`` of ``est`` against ``gt``.

    ``align``: ``none``; ``se3`` / ``sim3``: Umeyama on the common positions for ATE only (the other metrics are
    invariant to a rigid change of world frame; ``sim3`` leaves their scale alone, like ``evo_ape -as``);
    ``7dof``: Sim(3) Umeyama applied to the estimate before every metric (kitti-odom-eval ``--align 7dof``).
    NaN where a metric has nothing to average (no segment of 100 m, no consecutive pair).
    """
    return evaluate_detailed(gt, est, align, est_frames).metrics()


STANDSTILL_M = 0.05  # ground-truth motion per frame below which a frame counts as standing still


def nees(gt: np.ndarray, est: np.ndarray, rel_cov: np.ndarray, pos_cov: np.ndarray) -> tuple[float, float]:
    """Mean normalised estimation error squared per degree of freedom: ``(nees, nees_pose)``.

    ``nees``: of the relative pose error ``e = [log(R_est^T R_gt), t_gt - t_est]`` of every frame interval against
    ``rel_cov`` (N-1, 6, 6) (rotation right-perturbed in the new frame, translation in the previous one), / 6;
    ``nees_pose``: of the absolute position error (in the first frame's axes) of frames 1.. against ``pos_cov``
    (N-1, 3, 3), / 3. ``gt``, ``est`` (N, 4, 4) start at the same pose. 1 for a consistent filter.
    """
    rel_gt, rel_est = relative_poses(gt), relative_poses(est)
    e_rot = Rotation.from_matrix(np.swapaxes(rel_est[:, :3, :3], 1, 2) @ rel_gt[:, :3, :3]).as_rotvec()
    e = np.concatenate([e_rot, rel_gt[:, :3, 3] - rel_est[:, :3, 3]], axis=1)
    rel_terms = np.einsum('ni,ni->n', e, np.linalg.solve(rel_cov, e[..., None])[..., 0])
    e_pos = (gt[1:, :3, 3] - est[1:, :3, 3]) @ gt[0, :3, :3]  # R0^T (p_gt - p_est)
    pos_terms = np.einsum('ni,ni->n', e_pos, np.linalg.solve(pos_cov, e_pos[..., None])[..., 0])
    return float(np.mean(rel_terms) / 6.0), float(np.mean(pos_terms) / 3.0)


def update_counts(engine) -> dict[str, dict[str, int]]:
    """A filter engine's measurement updates as the metrics report them: ``{cue: {'accepted', 'rejected'}}``."""
    return {cue: {'accepted': a, 'rejected': r} for cue, (a, r) in engine.update_counts.items()}


def standstill_drift(gt: np.ndarray, est: np.ndarray, threshold: float = STANDSTILL_M) -> tuple[float, int]:
    """``(metres, frames)``: the distance the estimate travels over the frame intervals where the ground truth moves
    less than ``threshold`` metres, and how many such intervals there are."""
    still = np.linalg.norm(relative_poses(gt)[:, :3, 3], axis=1) < threshold
    return float(np.sum(np.linalg.norm(relative_poses(est)[still, :3, 3], axis=1))), int(still.sum())
