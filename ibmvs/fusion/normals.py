"""Surface normals from depth maps, in the camera frame (COLMAP's normal-map convention)."""
from __future__ import annotations

import math

import torch

from ibmvs.geometry import backproject, pixel_centers


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor, *, max_angle_deg: float = 80.0) -> torch.Tensor:
    """Camera-frame unit normals of the surface that a z-depth map describes.

    Every pixel is back-projected through its centre; the two tangents are differences of the
    back-projected neighbours along the row and along the column: central differences where both
    neighbours are usable, the one-sided difference where only one is (image borders, one side of
    a depth edge). A neighbour is usable when its depth is valid (finite, ``> 0``) and the depth
    step to it is not a discontinuity: ``|d_a - d_b| / min(d_a, d_b) <= tan(max_angle_deg) / f``
    (``f = fx`` along rows, ``fy`` along columns), i.e. the step does not imply a surface more
    oblique to the ray than ``max_angle_deg``. The normal is the normalised cross product of the
    tangents, oriented towards the camera (``n . X < 0`` for the pixel's point ``X``), which is
    the orientation of COLMAP's normal maps (camera frame, facing the viewer).

    Args:
        depth: ``[H, W]`` or ``[B, H, W]`` z-depth; values ``<= 0`` or non-finite are invalid.
        K: ``[3, 3]`` or ``[B, 3, 3]`` intrinsics of the depth map's pixel grid.
        max_angle_deg: discontinuity threshold, in ``(0, 90)``.
    Returns:
        ``[H, W, 3]`` or ``[B, H, W, 3]`` unit normals, same dtype and device as ``depth``; zero
        vectors where the pixel is invalid or has no usable neighbour along a row or a column.

    Example:
        >>> K = torch.tensor([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
        >>> n = normals_from_depth(torch.full((48, 64), 2.0), K)
        >>> n[24, 32]
        tensor([ 0.,  0., -1.])
    """
    if depth.dim() not in (2, 3):
        raise ValueError(f"normals_from_depth: depth must be [H, W] or [B, H, W], got {tuple(depth.shape)}")
    batched = depth.dim() == 3
    d = depth if batched else depth.unsqueeze(0)
    B, H, W = d.shape
    if K.shape[-2:] != (3, 3) or K.dim() not in (2, 3) or (K.dim() == 3 and K.shape[0] not in (1, B)):
        raise ValueError(f"normals_from_depth: K must be [3, 3] or [B, 3, 3] with B = {B}, got {tuple(K.shape)}")
    if not 0 < max_angle_deg < 90:
        raise ValueError(f"normals_from_depth: max_angle_deg must be in (0, 90), got {max_angle_deg}")
    dtype = d.dtype if d.dtype in (torch.float32, torch.float64) else torch.float32
    d = d.to(dtype)
    Kb = K.to(device=d.device, dtype=torch.float64).reshape(-1, 3, 3).expand(B, 3, 3)

    valid = torch.isfinite(d) & (d > 0)
    d = torch.where(valid, d, torch.zeros_like(d))
    uv = pixel_centers(H, W, device=d.device, dtype=dtype).reshape(1, H * W, 2).expand(B, -1, -1)
    X = backproject(uv, d.reshape(B, H * W), torch.linalg.inv(Kb).to(dtype)).reshape(B, H, W, 3)

    tan = math.tan(math.radians(max_angle_deg))
    step_x = (tan / Kb[:, 0, 0]).to(dtype).view(B, 1, 1)  # allowed relative depth step along a row
    step_y = (tan / Kb[:, 1, 1]).to(dtype).view(B, 1, 1)
    tx = _tangent(X, d, valid, step_x, dim=2)
    ty = _tangent(X, d, valid, step_y, dim=1)

    n = torch.cross(tx, ty, dim=-1)
    norm = n.norm(dim=-1, keepdim=True)
    ok = valid & (norm.squeeze(-1) > 0) & (tx.abs().sum(-1) > 0) & (ty.abs().sum(-1) > 0)
    n = n / norm.clamp_min(torch.finfo(dtype).tiny)
    facing = torch.where((n * X).sum(-1, keepdim=True) > 0, -1.0, 1.0).to(dtype)  # towards the camera
    n = torch.where(ok.unsqueeze(-1), n * facing, torch.zeros_like(n)) + 0.0  # + 0.0: no negative zeros
    return n if batched else n[0]


def _tangent(X: torch.Tensor, d: torch.Tensor, valid: torch.Tensor, max_step: torch.Tensor, dim: int) -> torch.Tensor:
    """Tangent along image axis ``dim`` (1: down the columns, 2: along the rows) of ``X [B, H, W, 3]``.

    Central difference where both neighbours are connected to the pixel, else the one-sided
    difference, else zero.
    """
    n = X.shape[dim]

    def shifted(t, offset):  # t[..., i + offset, ...] with zero padding outside
        out = torch.zeros_like(t)
        if n > abs(offset):
            if offset > 0:
                out.narrow(dim, 0, n - offset).copy_(t.narrow(dim, offset, n - offset))
            else:
                out.narrow(dim, -offset, n + offset).copy_(t.narrow(dim, 0, n + offset))
        return out

    def connected(offset):
        d_nb, v_nb = shifted(d, offset), shifted(valid, offset)
        lo = torch.minimum(d, d_nb)
        return valid & v_nb & ((d - d_nb).abs() <= max_step * lo)

    fwd, bwd = connected(1), connected(-1)
    X_f, X_b = shifted(X, 1), shifted(X, -1)
    t = torch.where((fwd & bwd).unsqueeze(-1), X_f - X_b,
                    torch.where(fwd.unsqueeze(-1), X_f - X,
                                torch.where(bwd.unsqueeze(-1), X - X_b, torch.zeros_like(X))))
    return t
