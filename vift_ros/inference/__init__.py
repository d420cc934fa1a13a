"""Streaming and offline VIFT inference (no ROS): preprocessing, ``StreamingVIO``, VIFT's test protocol.

The IMU buffer that turns timestamped samples into 11 samples per frame interval is ``vift_ros.inference.imu``; the
frame scheduling of the node (queue, gating, window and trajectory restarts) is ``vift_ros.inference.scheduler``;
``make_engine`` (``vift_ros.inference.engines``) builds the streaming engine of any loaded model (VIFT or filter).
"""
from vift_ros.inference.engines import make_engine
from vift_ros.inference.offline import run_streaming, run_vift_protocol, vift_partitions
from vift_ros.inference.preprocess import IMAGE_SIZE, image_pair, infer_encoding, preprocess_batch, preprocess_image
from vift_ros.inference.scheduler import FrameScheduler, SchedulerConfig
from vift_ros.inference.precision import PRECISIONS, Precision, resolve_precision
from vift_ros.inference.streaming import PreparedImage, StepResult, StreamingVIO, check_stamp, resolve_device

__all__ = ['IMAGE_SIZE', 'PRECISIONS', 'FrameScheduler', 'Precision', 'PreparedImage', 'SchedulerConfig', 'StepResult',
           'StreamingVIO', 'check_stamp', 'resolve_precision',
           'image_pair', 'infer_encoding', 'make_engine', 'preprocess_batch', 'preprocess_image', 'resolve_device',
           'run_streaming', 'run_vift_protocol', 'vift_partitions']
