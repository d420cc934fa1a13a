"""The pure networks: exact VIFT (``vift``), RPMG (``rpmg``) and the training losses (``losses``)."""
from vift_ros.model.vift import VIFT, FeatureNet, ImageEncoder, InertialEncoder, PoseTransformer, VIFTConfig

__all__ = ['VIFT', 'VIFTConfig', 'ImageEncoder', 'InertialEncoder', 'FeatureNet', 'PoseTransformer']
