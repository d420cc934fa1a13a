"""Synthetic KITTI images: a procedural street world (``world``) along real ground-truth paths, rendered headless
with OpenGL (``gl``, moderngl on EGL) into a KITTI root (``root``; ``vift_render_kitti`` in ``cli``)."""
from vift_ros.render.root import NATIVE_SIZES, RenderError, render_kitti

__all__ = ['NATIVE_SIZES', 'RenderError', 'render_kitti']
