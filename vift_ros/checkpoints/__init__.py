"""Checkpoints: vift_ros's file format (``format``), the official weights (``official``), the filters' files
(``inertial``, ``fused``) and the one table of model kinds with :func:`load_model` and :func:`make_engine`
(``table``)."""
from vift_ros.checkpoints.format import CheckpointError, load_official, save_checkpoint
from vift_ros.checkpoints.official import import_official, load_encoder
from vift_ros.checkpoints.table import (
                                        ALIASES,
                                        PACKAGED,
                                        default_model_path,
                                        kind_of,
                                        load_checkpoint,
                                        load_model,
                                        make_engine,
                                        save_model,
)

__all__ = ['ALIASES', 'PACKAGED', 'CheckpointError', 'default_model_path', 'import_official', 'kind_of',
           'load_checkpoint', 'load_encoder', 'load_model', 'load_official', 'make_engine', 'save_checkpoint',
           'save_model']
