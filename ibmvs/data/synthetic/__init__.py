"""Synthetic multi-view scenes with exact ground truth, rendered by ray casting in batched torch.

Procedural layouts (an object cluster on a turntable ring of cameras, DTU-like; a furnished room
seen with wide baselines, ETH3D-like) of planes, boxes, spheres, cylinders, height fields and
blobs, with view-consistent textures (solid noise, uv patterns, natural images), Lambertian
shading and shadows, per-view exposure and sensor noise, and empty background (depth 0).

Entry points: :func:`generate_scene` (+ :func:`write_colmap_scene`) for files, tests and demos;
:func:`sample_training_batch` for training samples rendered on the fly (on the GPU).
"""
from .generate import DEPTH_MARGIN_RANGE, KINDS, SynthConfig, SynthScene, generate_scene, sample_training_batch
from .sparse import SparsePoints
from .writer import write_colmap_scene

__all__ = [
    "DEPTH_MARGIN_RANGE", "KINDS", "SparsePoints", "SynthConfig", "SynthScene",
    "generate_scene", "sample_training_batch", "write_colmap_scene",
]
