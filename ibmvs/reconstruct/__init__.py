"""The reconstruction pipeline: COLMAP scene -> IB-MVS depth maps -> fused point cloud."""
from ibmvs.reconstruct.config import DEFAULT_MAX_SIZE, ReconstructConfig
from ibmvs.reconstruct.pipeline import reconstruct

__all__ = ["DEFAULT_MAX_SIZE", "ReconstructConfig", "reconstruct"]
