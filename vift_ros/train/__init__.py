"""``vift_train``: the paper's latent recipe, the inertial branch trained end to end on IMU windows, end2end."""
from vift_ros.train.config import MODES, TrainConfig
from vift_ros.train.loop import RunResult, build_model, data_init, streaming_poses, train

__all__ = ['MODES', 'RunResult', 'TrainConfig', 'build_model', 'data_init', 'streaming_poses', 'train']
