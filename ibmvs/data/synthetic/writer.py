"""Write a :class:`SynthScene` as a COLMAP user would have it, plus its ground truth.

Layout under ``out_dir``::

    images/<name>.png                     8-bit RGB
    sparse/0/{cameras,images,points3D}.bin  one PINHOLE camera per image, sparse points with tracks
    gt/depth/<stem>.pfm and .npy          z-depth float32 [H, W], 0 = background (invalid)
    gt/points.ply                         GT point cloud from all GT depth maps, with normals, colours
    gt/scene.json                         config, seed, scale, depth ranges, texture sources
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from PIL import Image as PILImage

from ...geometry import backproject, pixel_centers, rotation_to_quaternion, transform
from ...io.atomic import atomic_open, atomic_write_text
from ...io.colmap import Camera, Image, Point3D, SparseModel, write_model
from ...io.pfm import write_pfm
from ...io.ply import write_point_cloud
from .textures import num_textures

#: the GT point cloud is randomly subsampled to at most this many points
MAX_GT_POINTS = 200_000
FORMAT_VERSION = 1


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy()


def sparse_model(scene) -> SparseModel:
    """The scene's cameras, poses and sparse points as a COLMAP :class:`SparseModel` (ids from 1)."""
    K, R, t = (_np(x).astype(np.float64) for x in (scene.K, scene.R, scene.t))
    H, W = scene.images.shape[-2:]
    q = _np(rotation_to_quaternion(scene.R.double().cpu()))
    sp = scene.sparse
    views = _np(sp.track_view)
    points = _np(sp.track_point)
    uv = _np(sp.track_uv).astype(np.float64)
    # index of each observation inside its image's 2D point list (observation order)
    order = np.argsort(views, kind="stable")
    point2d = np.empty_like(views)
    counts = np.bincount(views, minlength=scene.num_views)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    point2d[order] = np.arange(len(views)) - np.repeat(starts, counts)
    cameras, images = {}, {}
    for v in range(scene.num_views):
        cameras[v + 1] = Camera(v + 1, "PINHOLE", int(W), int(H), np.array([K[v, 0, 0], K[v, 1, 1], K[v, 0, 2], K[v, 1, 2]]))
        sel = order[starts[v] : starts[v] + counts[v]]
        images[v + 1] = Image(v + 1, q[v].astype(np.float64), t[v], v + 1, scene.names[v], uv[sel], points[sel].astype(np.int64) + 1)
    xyz, rgb, err = _np(sp.xyz).astype(np.float64), _np(sp.rgb), _np(sp.error).astype(np.float64)
    by_point = np.argsort(points, kind="stable")
    pc = np.bincount(points, minlength=xyz.shape[0])
    ps = np.concatenate([[0], np.cumsum(pc)[:-1]]).astype(np.int64)
    points3d = {}
    for p in range(xyz.shape[0]):
        obs = by_point[ps[p] : ps[p] + pc[p]]
        points3d[p + 1] = Point3D(p + 1, xyz[p], rgb[p], float(err[p]), views[obs].astype(np.int64) + 1, point2d[obs].astype(np.int64))
    return SparseModel(cameras=cameras, images=images, points3D=points3d)


def gt_point_cloud(scene, max_points: int = MAX_GT_POINTS, seed: int = 0):
    """World points of every valid GT depth pixel of every view, randomly subsampled.

    Returns:
        ``(xyz [N, 3] float32, normals [N, 3] float32, rgb [N, 3] uint8)`` numpy arrays.
    """
    V, _, H, W = scene.images.shape
    uv = pixel_centers(H, W, device=scene.depths.device, dtype=scene.depths.dtype).reshape(1, -1, 2).expand(V, -1, -1)
    X_cam = backproject(uv, scene.depths.reshape(V, -1), torch.linalg.inv(scene.K))
    Rt = scene.R.transpose(-1, -2)
    X = transform(X_cam, Rt, -(Rt @ scene.t[..., None])[..., 0])  # [V, HW, 3] world
    valid = scene.depths.reshape(V, -1) > 0
    xyz = X[valid]
    normals = scene.normals.permute(0, 2, 3, 1).reshape(V, -1, 3)[valid]
    rgb = scene.images.permute(0, 2, 3, 1).reshape(V, -1, 3)[valid]
    if xyz.shape[0] > max_points:
        g = torch.Generator().manual_seed(seed)
        keep = torch.randperm(xyz.shape[0], generator=g)[:max_points].sort().values.to(xyz.device)
        xyz, normals, rgb = xyz[keep], normals[keep], rgb[keep]
    rgb8 = (rgb.clamp(0, 1) * 255).round().to(torch.uint8)
    return _np(xyz).astype(np.float32), _np(normals).astype(np.float32), _np(rgb8)


def _write_png(path: Path, image: torch.Tensor) -> None:
    data = _np((image.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0))
    with atomic_open(path, "wb") as f:
        PILImage.fromarray(data).save(f, format="PNG")


def write_colmap_scene(scene, out_dir: str | os.PathLike, max_gt_points: int = MAX_GT_POINTS, progress=None) -> Path:
    """Write ``scene`` under ``out_dir`` (created if needed; existing files are replaced).

    Args:
        scene: a :class:`ibmvs.data.synthetic.SynthScene`.
        out_dir: output folder.
        max_gt_points: size limit of ``gt/points.ply``.
        progress: optional callable ``progress(n)`` called after each view's files are written.
    Returns:
        ``Path(out_dir)``.
    """
    out = Path(out_dir)
    for sub in ("images", "sparse/0", "gt/depth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for v, name in enumerate(scene.names):
        _write_png(out / "images" / name, scene.images[v])
        depth = _np(scene.depths[v]).astype(np.float32)
        stem = Path(name).stem
        write_pfm(out / "gt" / "depth" / f"{stem}.pfm", depth)
        with atomic_open(out / "gt" / "depth" / f"{stem}.npy", "wb") as f:
            np.save(f, depth)
        if progress is not None:
            progress(1)
    write_model(sparse_model(scene), out / "sparse" / "0", ext=".bin")
    xyz, normals, rgb = gt_point_cloud(scene, max_gt_points, seed=scene.config.seed)
    write_point_cloud(out / "gt" / "points.ply", xyz, normals, rgb)
    info = dict(
        format_version=FORMAT_VERSION,
        generator="ibmvs.data.synthetic",
        config=asdict(scene.config),
        scale=scene.scale,
        names=list(scene.names),
        depth_ranges=_np(scene.depth_ranges).astype(float).tolist(),
        num_sparse_points=int(scene.sparse.xyz.shape[0]),
        num_gt_points=int(xyz.shape[0]),
        num_texture_images=num_textures(),
        depth="z-depth in world units, 0 = background (no surface, invalid)",
    )
    atomic_write_text(out / "gt" / "scene.json", json.dumps(info, indent=2) + "\n")
    return out
