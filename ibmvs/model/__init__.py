"""The IB-MVS network (pure PyTorch; the compiled ops are used when available)."""
from ibmvs.model.checkpoint import DEFAULT_WEIGHTS, load_model, read_checkpoint, save_checkpoint
from ibmvs.model.config import ModelConfig
from ibmvs.model.inference import estimate_depth, pad_to_multiple
from ibmvs.model.network import IBMVS, Context, DepthOutput, Features, Iteration, LevelOutput, ViewCameras

__all__ = [
    "IBMVS", "ModelConfig", "Features", "ViewCameras", "Context", "DepthOutput", "Iteration", "LevelOutput",
    "estimate_depth", "pad_to_multiple", "save_checkpoint", "load_model", "read_checkpoint", "DEFAULT_WEIGHTS",
]
