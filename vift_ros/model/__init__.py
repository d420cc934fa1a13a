"""The exact VIFT networks, checkpoint loading / saving, RPMG and the training losses."""
from vift_ros.model.checkpoint import (CheckpointError, default_model_path, load_checkpoint, load_model,
                                       load_official, save_checkpoint)
from vift_ros.model.official import import_official, load_encoder
from vift_ros.model.vift import VIFT, FeatureNet, ImageEncoder, InertialEncoder, PoseTransformer, VIFTConfig

__all__ = ['VIFT', 'VIFTConfig', 'ImageEncoder', 'InertialEncoder', 'FeatureNet', 'PoseTransformer', 'CheckpointError',
           'load_official', 'load_checkpoint', 'save_checkpoint', 'load_model', 'default_model_path',
           'import_official', 'load_encoder']
