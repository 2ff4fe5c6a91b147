"""The IB-MVS network (pure PyTorch; the compiled ops are used when available)."""
from ibmvs.model.checkpoint import DEFAULT_WEIGHTS, average_checkpoints, half_precision_copy, load_model, read_checkpoint, save_checkpoint, write_checkpoint
from ibmvs.model.config import ModelConfig
from ibmvs.model.inference import (auto_image_chunk, auto_source_chunk, autocast, default_dtype, estimate_depth, pad_to_multiple,
                                   use_channels_last, use_compile)
from ibmvs.model.network import IBMVS, Context, DepthOutput, Features, Iteration, LevelOutput, ViewCameras

__all__ = [
    "IBMVS", "ModelConfig", "Features", "ViewCameras", "Context", "DepthOutput", "Iteration", "LevelOutput",
    "estimate_depth", "pad_to_multiple", "auto_image_chunk", "auto_source_chunk", "use_channels_last", "save_checkpoint", "load_model",
    "default_dtype", "autocast", "use_compile",
    "read_checkpoint", "average_checkpoints", "half_precision_copy", "write_checkpoint", "DEFAULT_WEIGHTS",
]
