"""Sparse "structure-from-motion" points of a rendered scene: surface points seen in >= 2 views,
with noisy 2D observations (tracks) as a feature matcher would produce them."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ...geometry import backproject, pixel_centers, project, transform


@dataclass
class SparsePoints:
    """Points and their tracks; observations are stored flat, grouped by point."""

    xyz: torch.Tensor  # [N, 3] world points (exact surface points)
    rgb: torch.Tensor  # [N, 3] uint8 colour from the image the point was sampled in
    error: torch.Tensor  # [N] mean reprojection error (px) of the noisy observations
    track_point: torch.Tensor  # [M] long, point index of each observation
    track_view: torch.Tensor  # [M] long, view index
    track_uv: torch.Tensor  # [M, 2] observed pixel position (corner-origin convention)


def _sampling_weights(image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Textured, depth-continuous pixels are likelier keypoints: ``[H, W]`` weights (0 = never)."""
    grey = image.mean(0)
    gx = torch.zeros_like(grey)
    gy = torch.zeros_like(grey)
    gx[:, 1:-1] = grey[:, 2:] - grey[:, :-2]
    gy[1:-1] = grey[2:] - grey[:-2]
    w = (gx * gx + gy * gy).sqrt() + 1e-3
    # away from depth discontinuities: all 3x3 neighbours valid, small second differences
    pad = torch.nn.functional.pad(depth[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    H, W = depth.shape
    nb = torch.stack([pad[i : i + H, j : j + W] for i in range(3) for j in range(3)])  # [9, H, W]
    ddx = (nb[3] + nb[5] - 2 * depth).abs()
    ddy = (nb[1] + nb[7] - 2 * depth).abs()
    smooth = (nb > 0).all(0) & (ddx < 0.01 * depth) & (ddy < 0.01 * depth)
    return torch.where(smooth & (depth > 0), w, torch.zeros_like(w))


def sample_sparse_points(images, depths, K, R, t, per_view: int, pixel_noise: float, g_dev: torch.Generator,
                         rel_tol: float = 0.01) -> SparsePoints:
    """Sample surface points in every view and keep those visible in at least two views.

    A point is visible in view j when it projects inside the image, in front of the camera, and its
    depth lies within the range of view j's GT depths at the 2x2 pixel centres around its
    projection, widened by ``rel_tol`` (relative), all four being valid.

    Args:
        images: ``[V, 3, H, W]``; depths: ``[V, H, W]`` (0 invalid); K, R: ``[V, 3, 3]``; t: ``[V, 3]``.
        per_view: candidate points drawn per view (keypoint-like: more on textured pixels).
        pixel_noise: std (px) of the Gaussian noise added to each 2D observation.
        g_dev: generator on the device of the tensors.
    """
    V, _, H, W = images.shape
    dev, dt = depths.device, depths.dtype
    uv_grid = pixel_centers(H, W, device=dev, dtype=dt).reshape(-1, 2)
    K_inv = torch.linalg.inv(K)
    pts, cols = [], []
    for i in range(V):
        w = _sampling_weights(images[i], depths[i]).reshape(-1)
        n = min(per_view, int((w > 0).sum()))
        if n == 0:
            continue
        pix = torch.multinomial(w, n, replacement=False, generator=g_dev)
        X_cam = backproject(uv_grid[pix][None], depths[i].reshape(-1)[pix][None], K_inv[i : i + 1])
        X = transform(X_cam, R[i : i + 1].transpose(-1, -2), -(R[i].T @ t[i])[None])[0]  # world
        pts.append(X)
        cols.append(images[i].reshape(3, -1)[:, pix].T)
    if not pts:
        empty = torch.zeros(0, 3, device=dev, dtype=dt)
        e = torch.zeros(0, dtype=torch.long, device=dev)
        return SparsePoints(empty, torch.zeros(0, 3, dtype=torch.uint8, device=dev), empty[:, 0], e, e, empty[:, :2])
    X = torch.cat(pts)  # [N, 3]
    rgb = (torch.cat(cols).clamp(0, 1) * 255).round().to(torch.uint8)
    # project every point into every view
    X_cam = transform(X[None].expand(V, -1, -1), R, t)  # [V, N, 3]
    uv, z = project(X_cam, K)
    # the 2x2 pixel centres around each projection bracket the surface depth there
    x = uv[..., 0] - 0.5
    y = uv[..., 1] - 0.5
    inside = (z > 0) & (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    x0 = torch.floor(x).long().clamp(0, max(W - 2, 0))
    y0 = torch.floor(y).long().clamp(0, max(H - 2, 0))
    flat = depths.reshape(V, -1)
    nb = torch.stack([torch.gather(flat, 1, (y0 + dy).clamp(0, H - 1) * W + (x0 + dx).clamp(0, W - 1)) for dy in (0, 1) for dx in (0, 1)])
    lo, hi = nb.min(0).values, nb.max(0).values
    visible = inside & (lo > 0) & (z >= lo * (1 - rel_tol)) & (z <= hi * (1 + rel_tol))  # [V, N]
    keep = visible.sum(0) >= 2
    X, rgb, visible, uv = X[keep], rgb[keep], visible[:, keep], uv[:, keep]
    point_idx, view_idx = torch.nonzero(visible.T, as_tuple=True)  # grouped by point
    obs_exact = uv[view_idx, point_idx]
    noise = torch.randn(obs_exact.shape, generator=g_dev, device=dev, dtype=dt) * pixel_noise
    obs = obs_exact + noise
    err = torch.zeros(X.shape[0], device=dev, dtype=dt).index_add_(0, point_idx, noise.norm(dim=1))
    count = torch.zeros(X.shape[0], device=dev, dtype=dt).index_add_(0, point_idx, torch.ones_like(err[point_idx]))
    return SparsePoints(
        xyz=X, rgb=rgb, error=err / count.clamp_min(1),
        track_point=point_idx, track_view=view_idx, track_uv=obs,
    )
