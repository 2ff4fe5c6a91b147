"""The dense workspace in COLMAP's layout (what ``colmap stereo_fusion`` and meshers read).

::

    <workspace>/images/<name>                       undistorted image at depth-map resolution (PNG data)
    <workspace>/sparse/{cameras,images,points3D}.bin  PINHOLE model at depth-map resolution
    <workspace>/stereo/depth_maps/<name>.photometric.bin   raw IB-MVS depth
    <workspace>/stereo/depth_maps/<name>.geometric.bin     after consistency filtering (0 = rejected)
    <workspace>/stereo/normal_maps/<name>.{photometric,geometric}.bin
    <workspace>/stereo/confidence_maps/<name>.bin           IB-MVS confidence in [0, 1]
    <workspace>/stereo/patch-match.cfg, fusion.cfg
    <workspace>/stereo/ibmvs_state/<name>.json              resume record of a finished view
    <workspace>/previews/<name>.{depth,confidence}.png
    <workspace>/ibmvs_config.json, ibmvs_summary.json
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image as PILImage

from ibmvs.io.atomic import atomic_open, atomic_write_text
from ibmvs.io.colmap import Camera, Image, SparseModel, write_model
from ibmvs.io.dense import read_dense_map, write_dense_map
from ibmvs.io.undistort import undistort_points
from ibmvs.errors import IbmvsError
from ibmvs.reconstruct.views import WorkView
from ibmvs.scene import Scene


@dataclass
class Workspace:
    root: Path

    def depth_map(self, name: str, kind: str) -> Path:
        return self.root / "stereo" / "depth_maps" / f"{name}.{kind}.bin"

    def normal_map(self, name: str, kind: str) -> Path:
        return self.root / "stereo" / "normal_maps" / f"{name}.{kind}.bin"

    def confidence_map(self, name: str) -> Path:
        return self.root / "stereo" / "confidence_maps" / f"{name}.bin"

    def state(self, name: str) -> Path:
        return self.root / "stereo" / "ibmvs_state" / f"{name}.json"

    def preview(self, name: str, what: str) -> Path:
        return self.root / "previews" / f"{name}.{what}.png"

    def image(self, name: str) -> Path:
        return self.root / "images" / name

    # ------------------------------------------------------------------ per-view results
    def view_done(self, name: str, key: dict) -> bool:
        """True when the view's results exist and were computed with the same settings."""
        path = self.state(name)
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            return False
        if record.get("key") != key:
            return False
        try:
            depth = read_dense_map(self.depth_map(name, "photometric"))
            read_dense_map(self.confidence_map(name))
        except IbmvsError:
            return False
        return depth.shape[:2] == (key["size"][1], key["size"][0])

    def write_view(self, name: str, key: dict, depth: np.ndarray, confidence: np.ndarray, normals: np.ndarray,
                   seconds: float) -> None:
        """Every file atomically, the resume record last."""
        for p in (self.depth_map(name, "photometric"), self.normal_map(name, "photometric"),
                  self.confidence_map(name), self.state(name)):
            p.parent.mkdir(parents=True, exist_ok=True)
        write_dense_map(self.depth_map(name, "photometric"), depth)
        write_dense_map(self.normal_map(name, "photometric"), normals)
        write_dense_map(self.confidence_map(name), confidence)
        atomic_write_text(self.state(name), json.dumps({"key": key, "seconds": seconds}, indent=1))

    def read_view(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        return read_dense_map(self.depth_map(name, "photometric")), read_dense_map(self.confidence_map(name))

    # ------------------------------------------------------------------ scene files
    def write_images(self, views: list[WorkView], images) -> None:
        """Depth-map-resolution images (``images(i) -> [3, H, W]`` float) as PNG data."""
        for i, v in enumerate(views):
            path = self.image(v.name)
            if path.is_file():
                try:
                    with PILImage.open(path) as im:
                        if im.size == tuple(v.size):
                            continue
                except OSError:
                    pass
            path.parent.mkdir(parents=True, exist_ok=True)
            rgb = (images(i).permute(1, 2, 0).numpy() * 255 + 0.5).clip(0, 255).astype(np.uint8)
            with atomic_open(path, "wb") as fh:
                PILImage.fromarray(rgb).save(fh, format="PNG")

    def write_sparse(self, scene: Scene, views: list[WorkView]) -> None:
        """The PINHOLE model at depth-map resolution, with 2D points undistorted and rescaled."""
        cams, imgs = {}, {}
        for k, (sv, wv) in enumerate(zip(scene.views, views), start=1):
            fx, fy, cx, cy = wv.K[0, 0], wv.K[1, 1], wv.K[0, 2], wv.K[1, 2]
            cams[k] = Camera(k, "PINHOLE", wv.size[0], wv.size[1], np.array([fx, fy, cx, cy]))
            src_img = scene.model.images[sv.image_id]
            xys = np.asarray(src_img.xys, np.float64).reshape(-1, 2)
            if len(xys):
                full = Camera(k, "PINHOLE", wv.full_size[0], wv.full_size[1],
                              np.array([fx * wv.full_size[0] / wv.size[0], fy * wv.full_size[1] / wv.size[1],
                                        cx * wv.full_size[0] / wv.size[0], cy * wv.full_size[1] / wv.size[1]]))
                if sv.needs_undistortion:
                    xys = undistort_points(xys, sv.camera, full)
                xys = xys * np.array([wv.size[0] / wv.full_size[0], wv.size[1] / wv.full_size[1]])
            imgs[src_img.id] = Image(src_img.id, np.asarray(src_img.qvec, np.float64), np.asarray(src_img.tvec, np.float64),
                                     k, src_img.name, xys, np.asarray(src_img.point3D_ids, np.int64))
        registered = set(imgs)
        points = {}
        for pid, p in scene.model.points3D.items():
            keep = np.isin(np.asarray(p.image_ids), list(registered))
            points[pid] = type(p)(p.id, p.xyz, p.rgb, p.error, np.asarray(p.image_ids)[keep], np.asarray(p.point2D_idxs)[keep])
        (self.root / "sparse").mkdir(parents=True, exist_ok=True)
        write_model(SparseModel(cams, imgs, points), self.root / "sparse", ".bin")

    def write_cfgs(self, views: list[WorkView], sources: list[list[int]]) -> None:
        stereo = self.root / "stereo"
        stereo.mkdir(parents=True, exist_ok=True)
        lines = []
        for v, src in zip(views, sources):
            lines += [v.name, ", ".join(views[s].name for s in src)]
        atomic_write_text(stereo / "patch-match.cfg", "\n".join(lines) + "\n")
        atomic_write_text(stereo / "fusion.cfg", "\n".join(v.name for v in views) + "\n")
