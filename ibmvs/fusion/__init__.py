"""Fusion of per-view depth maps into one point cloud by geometric consistency (MVSNet-style).

* :mod:`.config` — :class:`FusionConfig` and the paper's presets (``S_g``, ``g``).
* :mod:`.normals` — camera-frame normals from a depth map.
* :mod:`.consistency` — the per-pixel cross-view check, batched torch on any device.
* :mod:`.diagnostics` — what was kept and which threshold rejected the rest.
* :mod:`.cloud` — :func:`fuse_point_cloud`: points, normals, colours and visibility.
"""
from ibmvs.fusion.cloud import FusedCloud, Visibility, fuse_point_cloud
from ibmvs.fusion.config import DEFAULT_PRESET, PAPER_PRESETS, FusionConfig
from ibmvs.fusion.consistency import check_geometric_consistency, sample_depth
from ibmvs.fusion.diagnostics import FusionDiagnostics
from ibmvs.fusion.normals import normals_from_depth

__all__ = [
    "DEFAULT_PRESET",
    "PAPER_PRESETS",
    "FusedCloud",
    "FusionConfig",
    "FusionDiagnostics",
    "Visibility",
    "check_geometric_consistency",
    "fuse_point_cloud",
    "normals_from_depth",
    "sample_depth",
]
