"""Evaluation against ground truth: depth maps (:mod:`.depth`) and point clouds (:mod:`.cloud`)."""
from ibmvs.eval.cloud import CloudEvalConfig, evaluate_cloud
from ibmvs.eval.depth import DepthEvalConfig, depth_metrics, evaluate_depth_dirs

__all__ = ["CloudEvalConfig", "DepthEvalConfig", "depth_metrics", "evaluate_cloud", "evaluate_depth_dirs"]
