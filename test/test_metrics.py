"""KITTI segment metric, relative RMSE, ATE and RPE on constructed trajectories with known answers and on real GT."""
from __future__ import annotations

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core.trajectory import PosePath3D
from scipy.spatial.transform import Rotation

from vift_ros.data.trajectory import read_trajectory
from vift_ros.eval.metrics import (
    KITTI_LENGTHS,
    ate,
    evaluate,
    evaluate_detailed,
    kitti_segment_errors,
    relative_rmse,
    rpe,
)
from vift_ros.geometry import chain_poses, matrix_to_pose6, relative_poses


def straight_line(num_frames: int, step_m: float = 1.0) -> np.ndarray:
    """Camera driving forward (+z) ``step_m`` per frame: cumulative distances are exact multiples of ``step_m``."""
    return chain_poses(np.tile([0.0, 0.0, 0.0, 0.0, 0.0, step_m], (num_frames - 1, 1)))


def expected_segment_mean(num_frames: int, per_segment, lengths=KITTI_LENGTHS, step: int = 10) -> float:
    """Mean of ``per_segment(L)`` over the devkit segments of a 1 m/frame straight line (last = first + L + 1)."""
    values = [per_segment(length) for first in range(0, num_frames, step) for length in lengths
              if first + length + 1 <= num_frames - 1]
    return float(np.mean(values))


@pytest.fixture(scope='module')
def gt07(kitti_root) -> np.ndarray:
    return read_trajectory(kitti_root / 'poses' / '07.txt').poses


def noisy_copy(gt: np.ndarray, seed: int = 0) -> np.ndarray:
    """The ground truth re-chained from its relative poses with rotation noise and per-frame speed errors."""
    rng = np.random.default_rng(seed)
    rel = matrix_to_pose6(relative_poses(gt))
    rel[:, :3] += rng.normal(0.0, 3e-4, rel[:, :3].shape)
    rel[:, 3:] *= 1.0 + rng.normal(0.0, 0.03, (len(rel), 1))
    return chain_poses(rel)


def test_hand_counted_segments_and_strict_last_frame():
    # 30 frames, 1 m apart, starts every 10 frames, lengths 5 and 10 m. Frame f + L lies exactly L metres on, which
    # the devkit does not accept (dist[i] > dist[f] + L), so the last frame is f + L + 1; f = 20, L = 10 would need
    # frame 31 and is skipped.
    gt = straight_line(30)
    seg = kitti_segment_errors(gt, gt, lengths=(5.0, 10.0), step=10)
    assert list(zip(seg.first_frames, seg.last_frames, seg.lengths)) == [
        (0, 6, 5.0), (0, 11, 10.0), (10, 16, 5.0), (10, 21, 10.0), (20, 26, 5.0)]
    np.testing.assert_allclose(seg.t_err, 0.0, atol=1e-12)


def test_segments_skip_missing_frames():
    gt = straight_line(30)
    keep = np.setdiff1d(np.arange(30), [16, 20])  # the end of (10, 16) and the start of (20, 26) are missing
    seg = kitti_segment_errors(gt, gt[keep], lengths=(5.0, 10.0), step=10, est_frames=keep)
    assert list(zip(seg.first_frames, seg.last_frames)) == [(0, 6), (0, 11), (10, 21)]


def test_pure_translation_drift():
    num = 1001
    gt = straight_line(num)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    result = evaluate_detailed(gt, est)
    # ||t_E|| = 0.01 * (L + 1) over a segment of length L.
    assert result.t_rel == pytest.approx(expected_segment_mean(num, lambda L: (L + 1) / L), rel=1e-9)
    assert result.t_rel == pytest.approx(1.0, abs=0.01)
    assert result.r_rel == pytest.approx(0.0, abs=1e-9)
    assert result.t_rmse == pytest.approx(0.01, rel=1e-9)  # every step is 1.01 m instead of 1 m
    assert result.r_rmse == pytest.approx(0.0, abs=1e-12)
    assert result.rpe_t == pytest.approx(0.01, rel=1e-9)
    assert result.ate == pytest.approx(0.01 * np.sqrt(np.mean(np.arange(num) ** 2.0)), rel=1e-9)
    assert len(result.segments) == sum(1 for f in range(0, num, 10) for L in KITTI_LENGTHS if f + L + 1 < num)


def test_pure_yaw_drift():
    num, yaw_per_m = 1001, 1e-3
    gt = straight_line(num)
    est = chain_poses(np.tile([0.0, yaw_per_m, 0.0, 0.0, 0.0, 1.0], (num - 1, 1)))  # extra yaw about camera y
    result = evaluate(gt, est)
    expected = expected_segment_mean(num, lambda L: (L + 1) * yaw_per_m / L) * np.degrees(1.0) * 100.0
    assert result['r_rel'] == pytest.approx(expected, rel=1e-6)
    assert result['r_rel'] == pytest.approx(np.degrees(yaw_per_m) * 100.0, rel=0.01)
    assert result['r_rmse'] == pytest.approx(np.degrees(yaw_per_m), rel=1e-9)
    assert result['rpe_r'] == pytest.approx(np.degrees(yaw_per_m), rel=1e-6)
    assert result['t_rmse'] == pytest.approx(0.0, abs=1e-12)
    assert result['rpe_t'] == pytest.approx(0.0, abs=1e-12)
    assert result['t_rel'] > 1.0  # the curving estimate leaves the straight line


def test_skipped_frame_uses_common_frames_only():
    num = 1001
    gt = straight_line(num)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    keep = np.setdiff1d(np.arange(num), [500])
    full = evaluate_detailed(gt, est)
    partial = evaluate_detailed(gt, est[keep], est_frames=keep)
    assert partial.num_frames == num - 1
    assert partial.num_pairs == num - 3  # (499, 500) and (500, 501) have no estimate
    missing = np.isin(full.segments.first_frames, 500) | np.isin(full.segments.last_frames, 500)
    assert missing.sum() > 0
    assert len(partial.segments) == len(full.segments) - missing.sum()
    assert partial.t_rel == pytest.approx(np.mean(full.segments.t_err[~missing]) * 100.0, rel=1e-12)
    assert partial.t_rmse == pytest.approx(0.01, rel=1e-9)
    with pytest.raises(ValueError, match='est_frames'):
        evaluate(gt, est[keep])


def test_relative_rmse_hand_example():
    gt = np.zeros((2, 6))
    est = np.array([[0.01, 0.0, 0.0, 0.3, 0.0, 0.4], [0.0] * 6])
    t_rmse, r_rmse = relative_rmse(gt, est)
    assert t_rmse == pytest.approx(np.sqrt((0.25 + 0.0) / 2))
    assert r_rmse == pytest.approx(np.degrees(np.sqrt(0.01 ** 2 / 2)))
    with pytest.raises(ValueError, match=r'\(M, 6\)'):
        relative_rmse(gt, est[:1])


def random_sim3(seed: int, scale: float) -> tuple[np.ndarray, float]:
    transform = np.eye(4)
    transform[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    transform[:3, 3] = [12.0, -3.0, 40.0]
    return transform, scale


def transformed(poses: np.ndarray, transform: np.ndarray, scale: float) -> np.ndarray:
    out = transform @ poses
    out[:, :3, 3] = scale * (poses[:, :3, 3] @ transform[:3, :3].T) + transform[:3, 3]
    return out


def test_alignment_recovers_transformed_real_trajectory(gt07):
    transform, _ = random_sim3(3, 1.0)
    rigid = transformed(gt07, transform, 1.0)
    none = evaluate(gt07, rigid, 'none')
    assert none['ate'] > 10.0
    for key in ('t_rel', 'r_rel', 't_rmse', 'r_rmse', 'rpe_t', 'rpe_r'):  # invariant to a change of world frame
        assert none[key] == pytest.approx(0.0, abs=1e-6), key
    assert evaluate(gt07, rigid, 'se3')['ate'] == pytest.approx(0.0, abs=1e-6)

    similar = transformed(gt07, *random_sim3(4, 0.8))
    assert ate(gt07, similar, 'se3') > 1.0
    assert ate(gt07, similar, 'sim3') == pytest.approx(0.0, abs=1e-6)
    sim3 = evaluate_detailed(gt07, similar, 'sim3')
    assert sim3.ate == pytest.approx(0.0, abs=1e-6)
    assert sim3.scale == pytest.approx(1.25, rel=1e-9)
    assert sim3.t_rel > 5.0  # sim3 aligns for ATE only: the 20 % scale error stays in t_rel
    seven = evaluate(gt07, similar, '7dof')
    for key, value in seven.items():
        assert value == pytest.approx(0.0, abs=1e-6), key


def test_alignment_needs_non_collinear_positions():
    gt = straight_line(50)
    with pytest.raises(ValueError, match='not on one line'):
        evaluate(gt, gt, 'se3')


def test_ate_and_rpe_agree_with_evo(gt07):
    est = noisy_copy(gt07)
    ref_path, est_path = PosePath3D(poses_se3=list(gt07)), PosePath3D(poses_se3=list(est))
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref_path, est_path))
    assert ate(gt07, est) == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)

    aligned = PosePath3D(poses_se3=list(est))
    aligned.align(ref_path, correct_scale=True)
    ape.process_data((ref_path, aligned))
    assert ate(gt07, est, 'sim3') == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)

    rpe_t, rpe_r = rpe(gt07, est)
    for relation, ours in ((evo_metrics.PoseRelation.translation_part, rpe_t),
                           (evo_metrics.PoseRelation.rotation_angle_deg, rpe_r)):
        metric = evo_metrics.RPE(relation, delta=1, delta_unit=evo_metrics.Unit.frames)
        metric.process_data((ref_path, est_path))
        assert ours == pytest.approx(metric.get_statistic(evo_metrics.StatisticsType.mean), rel=1e-6)


def test_real_ground_truth_against_itself_and_perturbed(kitti_root):
    gt = read_trajectory(kitti_root / 'poses' / '05.txt').poses
    same = evaluate(gt, gt)
    for key, value in same.items():
        assert value == pytest.approx(0.0, abs=1e-6), key
    est = noisy_copy(gt, seed=1)
    noisy = evaluate_detailed(gt, est)
    assert 0.05 < noisy.t_rel < 50.0 and 0.01 < noisy.r_rel < 10.0
    assert noisy.t_rmse > 0.01 and noisy.r_rmse > 0.01
    # The segment mean is the mean of the per-segment errors, each a full SE(3) comparison, not a norm ratio.
    assert noisy.t_rel == pytest.approx(np.mean(noisy.segments.t_err) * 100.0)
    assert len(noisy.segments) == len(kitti_segment_errors(gt, gt))


def test_short_trajectory_has_no_segments(gray51_root):
    gt = read_trajectory(gray51_root / 'poses' / '06.txt').poses  # 51 frames, 60 m
    result = evaluate(gt, noisy_copy(gt))
    assert np.isnan(result['t_rel']) and np.isnan(result['r_rel'])
    assert np.isfinite(result['t_rmse']) and np.isfinite(result['ate'])


def test_bad_inputs_are_named():
    gt = straight_line(20)
    with pytest.raises(ValueError, match='align must be one of'):
        evaluate(gt, gt, 'scale')
    with pytest.raises(ValueError, match=r'est must have shape \(N, 4, 4\)'):
        evaluate(gt, gt[:, :3])
    bad = gt.copy()
    bad[7, 0, 3] = np.nan
    with pytest.raises(ValueError, match='first at pose 7'):
        evaluate(gt, bad)
    with pytest.raises(ValueError, match='increase strictly'):
        evaluate(gt, gt[:3], est_frames=np.array([0, 2, 2]))
