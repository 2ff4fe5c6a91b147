"""The fused point cloud: consistent pixels of every view, with normals, colours and visibility."""
from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Sequence
from typing import Optional, Tuple

import numpy as np
import torch

from ibmvs.fusion.config import FusionConfig
from ibmvs.fusion.consistency import consistency_views
from ibmvs.fusion.diagnostics import FusionDiagnostics
from ibmvs.fusion.normals import normals_from_depth
from ibmvs.geometry import backproject, camera_center, pixel_centers, transform


class Visibility(Sequence):
    """Per-point lists of view indices, stored flat (a list of millions of small arrays would cost
    seconds and ~100 bytes per point). Behaves as a read-only list of ``uint32`` arrays.

    Args:
        counts: ``[N]`` number of views of each point.
        indices: ``[sum(counts)]`` uint32 view indices, point after point.
    """

    def __init__(self, counts: np.ndarray, indices: np.ndarray):
        self.counts = np.asarray(counts, dtype=np.uint32)
        self.indices = np.asarray(indices, dtype=np.uint32)
        self.offsets = np.zeros(len(self.counts) + 1, dtype=np.int64)
        np.cumsum(self.counts, out=self.offsets[1:])
        if self.offsets[-1] != len(self.indices):
            raise ValueError(f"Visibility: counts sum to {self.offsets[-1]} but there are {len(self.indices)} indices")

    def __len__(self) -> int:
        return len(self.counts)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"visibility index {i} out of range for {len(self)} points")
        return self.indices[self.offsets[i] : self.offsets[i + 1]]

    def __iter__(self):
        return (self.indices[a:b] for a, b in zip(self.offsets[:-1], self.offsets[1:]))


@dataclass
class FusedCloud:
    """Points in a deterministic order: by reference view, then row-major pixel order.

    ``N`` points; the arrays live on the CPU.
    """

    #: ``[N, 3]`` float32 world coordinates (from the fused depths).
    xyz: np.ndarray
    #: ``[N, 3]`` float32 world-frame unit normals facing the reference camera (``R^T n``); zero
    #: where the reference depth map gives no normal (isolated pixels).
    normals: np.ndarray
    #: ``[N, 3]`` uint8 colour of the reference pixel.
    rgb: np.ndarray
    #: Per point, uint32 view indices: the reference view, then the agreeing source views in the
    #: order of its ``neighbours`` list (what ``fused.ply.vis`` stores). A list-like
    #: :class:`Visibility`; ``visibility_flat()`` gives the arrays for writing.
    visibility: Visibility
    #: ``[V, H, W]`` bool: kept pixels of each view.
    per_view_masks: np.ndarray
    #: ``[V, H, W]`` float32 fused depth of kept pixels, 0 elsewhere.
    fused_depths: np.ndarray
    #: ``[V]`` int64: number of points whose reference is each view (their order in the arrays).
    points_per_view: np.ndarray
    #: Counts summed over views, per-view counts in ``diagnostics.per_view``.
    diagnostics: FusionDiagnostics

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def visibility_flat(self) -> Tuple[np.ndarray, np.ndarray]:
        """``(counts [N] uint32, indices [sum(counts)] uint32)``: the visibility lists concatenated."""
        return self.visibility.counts, self.visibility.indices


def fuse_point_cloud(
    depths: torch.Tensor,
    Ks: torch.Tensor,
    Rs: torch.Tensor,
    ts: torch.Tensor,
    images: torch.Tensor,
    neighbours: Sequence[Sequence[int]],
    cfg: FusionConfig,
    confidences: Optional[torch.Tensor] = None,
) -> FusedCloud:
    """Filter every depth map by geometric consistency and fuse the kept pixels into one cloud.

    Each kept pixel gives one point: its fused depth (mean of its own and the agreeing views'
    reprojected depths, see :func:`~ibmvs.fusion.consistency.check_geometric_consistency`)
    back-projected through the pixel centre, in world coordinates ``R^T (X_cam - t)``; the normal
    of the reference depth map there (:func:`~ibmvs.fusion.normals.normals_from_depth`, computed
    from the unfiltered map) rotated to world; the reference pixel's colour. Computation runs on
    the device of ``depths`` one view at a time; the world transform is done in float64.

    Args:
        depths: ``[V, H, W]`` z-depth maps (``<= 0`` invalid).
        Ks: ``[V, 3, 3]`` intrinsics of the depth-map pixel grids.
        Rs: ``[V, 3, 3]``, ts: ``[V, 3]``: cam_from_world poses.
        images: ``[V, 3, H, W]`` RGB at depth-map resolution: float in ``[0, 1]`` (clamped) or
            uint8; any device.
        neighbours: per view, its source view indices.
        cfg: fusion settings.
        confidences: optional ``[V, H, W]`` used with ``cfg.confidence_threshold``.
    Returns:
        :class:`FusedCloud`.
    """
    if not torch.is_tensor(depths) or depths.dim() != 3:
        got = tuple(depths.shape) if torch.is_tensor(depths) else type(depths).__name__
        raise ValueError(f"fuse_point_cloud: depths must be a [V, H, W] tensor, got {got}")
    V, H, W = depths.shape
    images = torch.as_tensor(images)
    if tuple(images.shape) != (V, 3, H, W):
        raise ValueError(f"fuse_point_cloud: images must be [{V}, 3, {H}, {W}], got {tuple(images.shape)}")
    views = consistency_views(depths, Ks, Rs, ts, neighbours, cfg, confidences)
    K64 = torch.as_tensor(Ks).detach().to("cpu", torch.float64)
    R64 = torch.as_tensor(Rs).detach().to("cpu", torch.float64)
    t64 = torch.as_tensor(ts).detach().to("cpu", torch.float64)
    K_inv64 = torch.linalg.inv(K64)
    C64 = camera_center(R64, t64)  # [V, 3]
    uv_all = pixel_centers(H, W, dtype=torch.float64).reshape(H * W, 2)

    xyz, normals, rgb, vis_rows, vis_counts, masks, fused_maps, per_view, diags = [], [], [], [], [], [], [], [], []
    for r, view in enumerate(views):
        idx = torch.nonzero(view.mask.reshape(-1)).squeeze(1)  # ascending: row-major order
        X, n = _world_points(view.fused_depth, depths[r], idx, uv_all, K64[r], K_inv64[r], R64[r], C64[r],
                             cfg.edge_angle_deg)
        xyz.append(X)
        normals.append(n)
        rgb.append(_colours(images[r], idx))
        rows, counts = _visibility_rows(r, view.sources, view.agree, idx)
        vis_rows.append(rows)
        vis_counts.append(counts)

        masks.append(view.mask.cpu().numpy())
        fused_maps.append(view.fused_depth.detach().cpu().numpy().astype(np.float32))
        per_view.append(len(idx))
        diags.append(view.diagnostics)

    visibility = Visibility(np.concatenate(vis_counts), np.concatenate(vis_rows))
    return FusedCloud(
        xyz=np.concatenate(xyz).reshape(-1, 3),
        normals=np.concatenate(normals).reshape(-1, 3),
        rgb=np.concatenate(rgb).reshape(-1, 3),
        visibility=visibility,
        per_view_masks=np.stack(masks),
        fused_depths=np.stack(fused_maps),
        points_per_view=np.asarray(per_view, dtype=np.int64),
        diagnostics=FusionDiagnostics.total(diags),
    )


def _world_points(fused_depth, depth, idx, uv_all, K64, K_inv64, R64, C64,
                  edge_angle_deg: float) -> Tuple[np.ndarray, np.ndarray]:
    """World points and normals, ``[n, 3]`` float32 each, of the kept pixels ``idx`` (flat) of one view.

    ``fused_depth`` and ``depth`` (the unfiltered map the normals come from) are ``[H, W]``;
    ``uv_all`` ``[H * W, 2]`` pixel centres and the view's ``K64``, ``K_inv64``, ``R64`` ``[3, 3]``
    and camera centre ``C64`` ``[3]`` are float64 on the CPU, where the world transform is done.
    """
    d = fused_depth.reshape(-1)[idx].detach().to("cpu", torch.float64)
    # world point: X = R^T X_cam + C, X_cam = d K^-1 [u, v, 1]
    X_cam = backproject(uv_all[idx.cpu()].unsqueeze(0), d.unsqueeze(0), K_inv64.unsqueeze(0))
    X = transform(X_cam, R64.T.unsqueeze(0), C64.unsqueeze(0))[0]
    n_cam = normals_from_depth(_as_float(depth), K64, max_angle_deg=edge_angle_deg)
    n_cam = n_cam.reshape(-1, 3)[idx].detach().to("cpu", torch.float64)
    n_world = n_cam @ R64  # rows: (R^T n)^T = n^T R
    return X.numpy().astype(np.float32), n_world.numpy().astype(np.float32)


def _colours(image: torch.Tensor, idx: torch.Tensor) -> np.ndarray:
    """``[n, 3]`` uint8 colours of the pixels ``idx`` (flat) of ``image`` ``[3, H, W]`` (uint8 or float in [0, 1])."""
    img = image.reshape(3, -1)[:, idx.to(image.device)].T.detach().cpu()
    if img.dtype == torch.uint8:
        return img.numpy()
    return (img.double().clamp(0, 1) * 255).round().to(torch.uint8).numpy()


def _visibility_rows(r: int, sources: Sequence[int], agree: torch.Tensor, idx: torch.Tensor) -> Tuple[np.ndarray, np.ndarray]:
    """Visibility of the kept pixels ``idx`` of view ``r``: ``[r, agreeing sources...]`` in neighbour order.

    ``agree`` is ``[S, H, W]`` bool (source ``s`` agrees at the pixel). Returns the rows
    concatenated (uint32) and their lengths ``[n]``.
    """
    agree = agree.reshape(len(sources), -1)[:, idx].T.cpu().numpy()  # [n, S]
    table = np.empty((len(idx), 1 + len(sources)), dtype=np.uint32)
    table[:, 0] = r
    table[:, 1:] = np.asarray(sources, dtype=np.uint32)
    keep = np.concatenate([np.ones((len(idx), 1), dtype=bool), agree], 1)
    return table[keep], keep.sum(1)


def _as_float(d: torch.Tensor) -> torch.Tensor:
    return d if d.dtype in (torch.float32, torch.float64) else d.float()
