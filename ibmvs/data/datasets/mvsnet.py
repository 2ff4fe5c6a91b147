"""The DTU training set and BlendedMVS in the layouts distributed for MVSNet-family training.

* DTU training set: ``Cameras/train/{view:08d}_cam.txt`` (or ``Cameras/{view:08d}_cam.txt``,
  ``cams/...``), ``Cameras/pair.txt``, ``Rectified/scanX_train/rect_{view+1:03d}_{light}_r5000.png``
  and ``Depths/scanX_train/depth_map_{view:04d}.pfm`` (or ``Depths/scanX/``). When a
  ``Depths_raw/`` folder exists it is preferred (full-resolution GT, brought onto the image
  grid as :mod:`ibmvs.data.datasets.views` describes).
* BlendedMVS: ``<scene>/blended_images/{id:08d}.jpg``, ``<scene>/cams/{id:08d}_cam.txt``,
  ``<scene>/cams/pair.txt``, ``<scene>/rendered_depth_maps/{id:08d}.pfm``.
"""
from __future__ import annotations

from pathlib import Path

from ibmvs.data.datasets.layout import detect_layout, is_blended_scene
from ibmvs.data.datasets.views import SampleRecord, ViewDataset, ViewRecord, cam_view, first_existing
from ibmvs.errors import InputError
from ibmvs.io import read_cam_txt, read_pair_txt


def dtu_records(root: Path, scans: list[str] | None = None, lights=range(7), depth_dir: str | None = None) -> list[SampleRecord]:
    """Samples of the DTU training layout (one per scan, reference view and light)."""
    root = Path(root)
    pair_path = first_existing([root / "Cameras" / "pair.txt", root / "Cameras" / "train" / "pair.txt", root / "pair.txt"], "DTU pair.txt")
    pairs = read_pair_txt(pair_path)
    cam_dirs = [root / "Cameras" / "train", root / "Cameras", root / "cams"]
    cam_dir = next((d for d in cam_dirs if (d / f"{pairs[0][0]:08d}_cam.txt").is_file()), None)
    if cam_dir is None:
        raise InputError(f"{root}: no DTU cam files ({cam_dirs[0]}/{pairs[0][0]:08d}_cam.txt or {cam_dirs[1]}/...)")
    if depth_dir is None:
        depth_dir = "Depths_raw" if (root / "Depths_raw").is_dir() else "Depths"
    rect = root / "Rectified"
    if scans is None:
        if not rect.is_dir():
            raise InputError(f"{rect}: DTU image folder not found")
        scans = sorted(p.name.removesuffix("_train") for p in rect.iterdir() if p.is_dir() and p.name.startswith("scan"))
    if not scans:
        raise InputError(f"{rect}: no scan folders")
    views: dict[int, tuple] = {}
    records = []
    for scan in scans:
        img_dir = next((d for d in (rect / f"{scan}_train", rect / scan) if d.is_dir()), None)
        if img_dir is None:
            raise InputError(f"{rect / (scan + '_train')}: DTU images of {scan} not found")
        dep_dir = next((d for d in (root / depth_dir / f"{scan}_train", root / depth_dir / scan) if d.is_dir()), None)
        if dep_dir is None:
            raise InputError(f"{root / depth_dir / (scan + '_train')}: DTU depth maps of {scan} not found")
        for light in lights:
            for ref, srcs in pairs:
                def view(i):
                    if i not in views:
                        views[i] = read_cam_txt(cam_dir / f"{i:08d}_cam.txt")
                    ext, K, d0, d1 = views[i]
                    return ViewRecord(img_dir / f"rect_{i + 1:03d}_{light}_r5000.png", K, ext[:3, :3].copy(), ext[:3, 3].copy(), d0, d1)

                records.append(SampleRecord(view(ref), dep_dir / f"depth_map_{ref:04d}.pfm", [view(s) for s, _ in srcs]))
    return records


def blendedmvs_records(root: Path, scenes: list[str] | None = None) -> list[SampleRecord]:
    """Samples of BlendedMVS scenes (``root`` is one scene or a folder of scenes)."""
    root = Path(root)
    if is_blended_scene(root):
        scene_dirs = [root]
    else:
        if scenes is None:
            for list_name in ("training_list.txt", "all_list.txt"):
                if (root / list_name).is_file():
                    scenes = [s for s in (root / list_name).read_text().split() if s]
                    break
        if scenes is None:
            scene_dirs = sorted(p for p in root.iterdir() if p.is_dir() and is_blended_scene(p)) if root.is_dir() else []
        else:
            scene_dirs = [root / s for s in scenes]
    if not scene_dirs:
        raise InputError(f"{root}: no BlendedMVS scene (<scene>/cams/pair.txt and <scene>/blended_images/)")
    records = []
    for sd in scene_dirs:
        pairs = read_pair_txt(sd / "cams" / "pair.txt")
        cache: dict[int, ViewRecord] = {}

        def view(i):
            if i not in cache:
                cache[i] = cam_view(sd / "cams" / f"{i:08d}_cam.txt", sd / "blended_images" / f"{i:08d}.jpg")
            return cache[i]

        for ref, srcs in pairs:
            records.append(SampleRecord(view(ref), sd / "rendered_depth_maps" / f"{ref:08d}.pfm", [view(s) for s, _ in srcs]))
    return records


class MVSNetDataset(ViewDataset):
    """DTU training set or BlendedMVS in the common MVSNet layout (see the module docstring).

    Args:
        root: the dataset folder (DTU: holding ``Cameras/``, ``Rectified/``, ``Depths/``;
            BlendedMVS: one scene or a folder of scenes).
        layout: ``"auto"``, ``"dtu"`` or ``"blendedmvs"``.
        scans: DTU scans (``["scan1", ...]``) or BlendedMVS scene names; default: all found
            (BlendedMVS: ``training_list.txt`` when present).
        lights: DTU light indices (0..6).
        depth_dir: DTU depth folder (default ``Depths_raw`` when present, else ``Depths``).
        **kwargs: see :class:`ViewDataset`.
    """

    def __init__(self, root, layout: str = "auto", scans=None, lights=range(7), depth_dir=None, **kwargs):
        root = Path(root)
        if layout == "auto":
            layout = detect_layout(root)
        if layout == "dtu":
            records = dtu_records(root, scans, lights, depth_dir)
        elif layout == "blendedmvs":
            records = blendedmvs_records(root, scans)
        else:
            raise InputError(f"{root}: MVSNetDataset layout must be 'dtu' or 'blendedmvs', got {layout!r}")
        self.layout = layout
        super().__init__(records, name=str(root), **kwargs)
