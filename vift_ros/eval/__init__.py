"""KITTI odometry evaluation: devkit segment errors, relative RMSE, ATE, RPE, trajectory files, plots, vift_eval.

``vift_ros.eval.plot`` (matplotlib) is not imported here; import it where a plot is drawn.
"""
from vift_ros.data.trajectory import (
                                   Trajectory,
                                   TrajectoryError,
                                   match_frames,
                                   read_times,
                                   read_trajectory,
                                   write_kitti,
                                   write_tum,
)
from vift_ros.eval.metrics import (
                                   ALIGN_MODES,
                                   METRIC_KEYS,
                                   METRIC_UNITS,
                                   Evaluation,
                                   SegmentErrors,
                                   ate,
                                   evaluate,
                                   evaluate_detailed,
                                   kitti_segment_errors,
                                   relative_rmse,
                                   rpe,
)

__all__ = [
    'ALIGN_MODES', 'METRIC_KEYS', 'METRIC_UNITS', 'Evaluation', 'SegmentErrors', 'Trajectory', 'TrajectoryError',
    'ate', 'evaluate', 'evaluate_detailed', 'kitti_segment_errors', 'match_frames', 'read_times', 'read_trajectory',
    'relative_rmse', 'rpe', 'write_kitti', 'write_tum',
]
