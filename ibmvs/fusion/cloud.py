"""The fused point cloud: consistent pixels of every view, with normals, colours and visibility."""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch

from ibmvs.fusion.config import FusionConfig
from ibmvs.fusion.consistency import consistency_views
from ibmvs.fusion.diagnostics import FusionDiagnostics
from ibmvs.fusion.normals import normals_from_depth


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
    #: order of its ``neighbours`` list (what ``fused.ply.vis`` stores).
    visibility: List[np.ndarray]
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
        counts = np.fromiter((len(v) for v in self.visibility), dtype=np.uint32, count=len(self.visibility))
        indices = np.concatenate(self.visibility).astype(np.uint32) if self.visibility else np.zeros(0, np.uint32)
        return counts, indices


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
    V, H, W = depths.shape if torch.is_tensor(depths) and depths.dim() == 3 else (None, None, None)
    if V is None:
        raise ValueError(f"fuse_point_cloud: depths must be a [V, H, W] tensor, got {getattr(depths, 'shape', type(depths))}")
    images = torch.as_tensor(images)
    if tuple(images.shape) != (V, 3, H, W):
        raise ValueError(f"fuse_point_cloud: images must be [{V}, 3, {H}, {W}], got {tuple(images.shape)}")
    views = consistency_views(depths, Ks, Rs, ts, neighbours, cfg, confidences)
    K64 = torch.as_tensor(Ks).detach().to("cpu", torch.float64)
    R64 = torch.as_tensor(Rs).detach().to("cpu", torch.float64)
    t64 = torch.as_tensor(ts).detach().to("cpu", torch.float64)
    uv_all = np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5, indexing="xy"), -1).reshape(-1, 2)

    xyz, normals, rgb, vis_rows, vis_counts, masks, fused_maps, per_view, diags = [], [], [], [], [], [], [], [], []
    for r, view in enumerate(views):
        mask = view.mask.reshape(-1)
        idx = torch.nonzero(mask).squeeze(1)  # ascending: row-major order
        d = view.fused_depth.reshape(-1)[idx].detach().to("cpu", torch.float64).numpy()
        # world point: X = R^T (d K^-1 [u, v, 1] - t)
        rays = np.concatenate([uv_all[idx.cpu().numpy()], np.ones((len(idx), 1))], 1) @ np.linalg.inv(K64[r].numpy()).T
        X_cam = rays * d[:, None]
        xyz.append(((X_cam - t64[r].numpy()) @ R64[r].numpy()).astype(np.float32))

        n_cam = normals_from_depth(_as_float(depths[r]), K64[r], max_angle_deg=cfg.edge_angle_deg)
        n_cam = n_cam.reshape(-1, 3)[idx].detach().to("cpu", torch.float64).numpy()
        normals.append((n_cam @ R64[r].numpy()).astype(np.float32))  # rows: (R^T n)^T = n^T R

        img = images[r].reshape(3, -1)[:, idx.to(images.device)].T.detach().cpu()
        if img.dtype == torch.uint8:
            rgb.append(img.numpy())
        else:
            rgb.append((img.double().clamp(0, 1) * 255).round().to(torch.uint8).numpy())

        # visibility rows: [r, agreeing sources...] in neighbour order
        agree = view.agree.reshape(len(view.sources), -1)[:, idx].T.cpu().numpy()  # [n, S]
        table = np.empty((len(idx), 1 + len(view.sources)), dtype=np.uint32)
        table[:, 0] = r
        table[:, 1:] = np.asarray(view.sources, dtype=np.uint32)
        keep = np.concatenate([np.ones((len(idx), 1), dtype=bool), agree], 1)
        vis_rows.append(table[keep])
        vis_counts.append(keep.sum(1))

        masks.append(view.mask.cpu().numpy())
        fused_maps.append(view.fused_depth.detach().cpu().numpy().astype(np.float32))
        per_view.append(len(idx))
        diags.append(view.diagnostics)

    counts = np.concatenate(vis_counts) if vis_counts else np.zeros(0, np.int64)
    flat = np.concatenate(vis_rows) if vis_rows else np.zeros(0, np.uint32)
    visibility = np.split(flat, np.cumsum(counts)[:-1]) if len(counts) else []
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


def _as_float(d: torch.Tensor) -> torch.Tensor:
    return d if d.dtype in (torch.float32, torch.float64) else d.float()
