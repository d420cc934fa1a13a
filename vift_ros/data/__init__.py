"""KITTI odometry data: the sequence reader (``kitti``) and VIFT training windows (``windows``)."""
from vift_ros.data.kitti import (
    KittiDataError,
    KittiSequence,
    read_calib,
    read_imu_mat,
    read_poses,
    read_times,
)

__all__ = ['KittiDataError', 'KittiSequence', 'read_calib', 'read_imu_mat', 'read_poses', 'read_times']
