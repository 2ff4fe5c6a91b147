"""Working views: undistorted, resized to the depth-map resolution, with exact intrinsics."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ibmvs.io.images import load_image
from ibmvs.io.undistort import undistort_scene_images, undistorted_camera
from ibmvs.scene import Scene, pinhole_matrix


@dataclass
class WorkView:
    """One view as the network sees it (depth-map resolution, PINHOLE)."""

    name: str
    source_path: Path  # undistorted (or original, for pinhole cameras) full-resolution image
    full_size: tuple[int, int]  # (W, H) of source_path
    size: tuple[int, int]  # (W, H) of the depth map
    K: np.ndarray  # [3, 3] float64 at the depth-map grid
    R: np.ndarray  # [3, 3] cam_from_world
    t: np.ndarray  # [3]

    def load(self) -> torch.Tensor:
        """The image at depth-map resolution, ``[3, H, W]`` float32 in [0, 1] (antialiased)."""
        img = torch.from_numpy(load_image(self.source_path)).permute(2, 0, 1)[None]
        W, H = self.size
        if (W, H) != self.full_size:
            img = F.interpolate(img, size=(H, W), mode="bilinear", align_corners=False, antialias=True)
        return img[0].clamp(0, 1).contiguous()


def working_size(width: int, height: int, max_size: int | None) -> tuple[int, int]:
    """``(W, H)`` with the longer side at most ``max_size`` (never upscaled)."""
    if max_size is None or max(width, height) <= max_size:
        return width, height
    s = max_size / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def undistorted_sizes(scene: Scene) -> list[tuple[int, int]]:
    """``(W, H)`` of every view after undistortion, without touching the images."""
    cams = {}
    out = []
    for v in scene.views:
        if v.needs_undistortion:
            if v.camera.id not in cams:
                cams[v.camera.id] = undistorted_camera(v.camera)
            out.append((int(cams[v.camera.id].width), int(cams[v.camera.id].height)))
        else:
            out.append((v.width, v.height))
    return out


def undistorted_views(scene: Scene, workspace: Path) -> list[tuple[str, Path, tuple[int, int], np.ndarray]]:
    """Per view ``(name, image path, (W, H), K)`` after undistortion to PINHOLE.

    Distorted cameras are undistorted the way ``colmap image_undistorter`` does, into the cache
    ``<workspace>/cache/undistorted`` (reused on later runs); pinhole cameras use the original file.
    """
    new_cameras, undist_dir = {}, None
    if scene.needs_undistortion:
        new_cameras, undist_dir = undistort_scene_images(scene.model, scene.image_dir, workspace / "cache" / "undistorted")
    out = []
    for v in scene.views:
        if v.needs_undistortion:
            cam = new_cameras[v.camera.id]
            out.append((v.name, undist_dir / v.name, (int(cam.width), int(cam.height)), pinhole_matrix(cam)))
        else:
            out.append((v.name, v.image_path, (v.width, v.height), np.asarray(v.K, np.float64)))
    return out


def make_work_views(scene: Scene, workspace: Path, max_size: int | None) -> list[WorkView]:
    """Undistort (cached) and choose each view's depth-map size and intrinsics."""
    views = []
    for (name, path, (W, H), K), v in zip(undistorted_views(scene, workspace), scene.views):
        w, h = working_size(W, H, max_size)
        K = np.diag([w / W, h / H, 1.0]) @ K  # exact under the corner-origin convention
        views.append(WorkView(name, Path(path), (W, H), (w, h), K, np.asarray(v.R, np.float64), np.asarray(v.t, np.float64)))
    return views


