"""Learning-free baselines the trained network is measured against."""
from ibmvs.baselines.plane_sweep import plane_depths, plane_sweep_depth, plane_sweep_scores, windowed_ncc

__all__ = ["plane_sweep_depth", "plane_sweep_scores", "plane_depths", "windowed_ncc"]
