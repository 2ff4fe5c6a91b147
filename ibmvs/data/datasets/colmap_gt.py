"""COLMAP scenes with GT depth maps (e.g. what ``ibmvs synth`` writes)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ibmvs.data.datasets.views import SampleRecord, ViewDataset, ViewRecord
from ibmvs.errors import InputError


def _gt_depth_path(gt_dir: Path, name: str) -> Path:
    stem = name.rsplit(".", 1)[0] if "." in Path(name).name else name
    bases = dict.fromkeys([name, stem, Path(name).stem])  # e.g. "a/0001.png", "a/0001", "0001"
    candidates = [gt_dir / f"{b}{ext}" for b in bases for ext in (".pfm", ".npy")]
    for c in candidates:
        if c.is_file():
            return c
    raise InputError(f"{candidates[0]}: GT depth map of image {name!r} not found (.pfm or .npy)")


def colmap_gt_records(root: Path, src_pool: int = 10, depth_range: tuple[float, float] | None = None) -> list[SampleRecord]:
    """Samples of a COLMAP scene ``root/{sparse,images,gt/depth}`` (sources and depth ranges
    from the sparse model, as at inference; ``depth_range`` overrides the ranges)."""
    from ibmvs.scene import Scene  # noqa: PLC0415
    from ibmvs.view_selection import ViewSelectionConfig, plan_views  # noqa: PLC0415

    root = Path(root)
    sparse = next((p for p in (root / "sparse",) if p.is_dir()), None)
    if sparse is None:
        raise InputError(f"{root / 'sparse'}: COLMAP sparse model folder not found")
    scene = Scene.load(sparse, root / "images")
    for v in scene.views:
        if v.needs_undistortion:
            raise InputError(f"{root}: image {v.name!r} has a distorted camera; undistort the scene first")
    plan = plan_views(scene, ViewSelectionConfig(num_src=src_pool), depth_range=depth_range)
    gt_dir = root / "gt" / "depth"
    views = [
        ViewRecord(v.image_path, np.asarray(v.K, np.float64), np.asarray(v.R, np.float64), np.asarray(v.t, np.float64),
                   float(plan.depth.ranges[i, 0]), float(plan.depth.ranges[i, 1]))
        for i, v in enumerate(scene.views)
    ]
    return [SampleRecord(views[i], _gt_depth_path(gt_dir, v.name), [views[j] for j in plan.sources[i]])
            for i, v in enumerate(scene.views)]


class ColmapGTDataset(ViewDataset):
    """COLMAP scenes with GT depth maps: ``<scene>/sparse/``, ``<scene>/images/``,
    ``<scene>/gt/depth/<image name>.pfm|.npy`` (e.g. what ``ibmvs synth`` writes).

    ``root`` is one scene or a folder of scenes. The cameras' K is used as is (intrinsics_scale 1).

    Args:
        root: scene folder(s).
        depth_range: ``(d_min, d_max)`` for every view instead of the sparse-model ranges.
        **kwargs: see :class:`ViewDataset`.
    """

    def __init__(self, root, depth_range=None, **kwargs):
        root = Path(root)
        scene_dirs = [root] if (root / "sparse").is_dir() else sorted(
            p for p in (root.iterdir() if root.is_dir() else []) if (p / "sparse").is_dir() and (p / "gt").is_dir())
        if not scene_dirs:
            raise InputError(f"{root}: no COLMAP scene with GT (sparse/, images/, gt/depth/)")
        records = []
        for sd in scene_dirs:
            records += colmap_gt_records(sd, kwargs.get("src_pool", 10), depth_range)
        kwargs.setdefault("intrinsics_scale", 1.0)
        super().__init__(records, name=str(root), **kwargs)
