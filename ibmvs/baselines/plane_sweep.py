"""Classical plane-sweep stereo: the learning-free baseline of the accuracy benchmark.

Algorithm (one reference view, ``S`` source views):

1. ``N`` fronto-parallel planes of the reference camera, uniform in inverse depth over
   ``[1 / d_max, 1 / d_min]`` (the range the network searches).
2. For every plane depth ``d``, each reference pixel centre is back-projected to depth ``d``,
   moved into the source frame (``X_src = R X_ref + t``) and projected; the source's greyscale
   image is sampled there bilinearly (:mod:`ibmvs.geometry`; equivalent to warping by the plane
   homography).
3. Matching score: windowed normalised cross-correlation (``window x window`` box, reflect padding)
   between the reference and the warped source, in ``[-1, 1]``. A source pixel that falls outside
   the source image or behind its camera scores ``-1`` (worst).
4. Aggregation over sources: mean of the best ``k`` scores (default ``k = ceil(S / 2)``), which
   tolerates occlusion in the other sources.
5. Winner-take-all over the planes, then sub-plane refinement: a parabola through the aggregated
   scores of the best plane and its two neighbours gives the peak offset in plane units (clamped to
   ``[-0.5, 0.5]``; none at the first and last plane). Planes are uniform in inverse depth, so the
   refinement is linear in inverse depth.
6. A pixel whose best plane is seen by no source (all scores ``-1``) gets depth 0 ("no estimate").
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ibmvs.geometry import backproject, pixel_centers, project, to_grid_coords, transform

#: Luma weights of the RGB -> greyscale conversion (ITU-R BT.601).
GREY_WEIGHTS = (0.299, 0.587, 0.114)

#: Score of a source pixel that has no valid sample (outside the image or behind the camera).
INVALID_SCORE = -1.0


def to_grey(images: torch.Tensor) -> torch.Tensor:
    """``[..., 3, H, W]`` RGB -> ``[..., 1, H, W]`` luma."""
    w = torch.tensor(GREY_WEIGHTS, dtype=images.dtype, device=images.device).view(3, 1, 1)
    return (images * w).sum(dim=-3, keepdim=True)


def _box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    r = window // 2
    return F.avg_pool2d(F.pad(x, (r, r, r, r), mode="reflect"), window, stride=1)


def windowed_ncc(a: torch.Tensor, b: torch.Tensor, window: int = 7, eps: float = 1e-12) -> torch.Tensor:
    """Normalised cross-correlation of ``window x window`` patches around every pixel.

    ``ncc = cov(a, b) / sqrt(var(a) var(b) + eps)`` with box-filtered moments and reflect padding
    at the borders, so that an affine change ``b -> g b + o`` (``g > 0``) of either image leaves it
    unchanged (up to ``eps``).

    Args:
        a: ``[N, 1, H, W]``.
        b: ``[N, 1, H, W]`` (or broadcastable to ``a``'s batch).
        window: odd patch size.
        eps: regulariser of the denominator (textureless patches score near 0). It must stay
            far below the product of the variances: for images in [0, 1], low-contrast 7x7
            windows have variances of 1e-4 and less (products of 1e-8), which a larger eps
            would turn into a plain covariance.
    Returns:
        ``[N, 1, H, W]`` in ``[-1, 1]``.
    """
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd integer, got {window}")
    if a.dim() != 4 or b.dim() != 4 or a.shape[1] != 1 or b.shape[1] != 1:
        raise ValueError(f"expected [N, 1, H, W] inputs, got {tuple(a.shape)} and {tuple(b.shape)}")
    mu_a, mu_b = _box_mean(a, window), _box_mean(b, window)  # a's moments once, before broadcasting
    var_a = (_box_mean(a * a, window) - mu_a * mu_a).clamp_min(0)
    var_b = (_box_mean(b * b, window) - mu_b * mu_b).clamp_min(0)
    cov = _box_mean(a * b, window) - mu_a * mu_b
    return (cov / torch.sqrt(var_a * var_b + eps)).clamp(-1.0, 1.0)


def plane_depths(depth_min: float, depth_max: float, num_planes: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """``[N]`` plane depths, uniform in inverse depth from ``1/d_min`` (near) to ``1/d_max`` (far)."""
    inv = torch.linspace(1.0 / depth_min, 1.0 / depth_max, num_planes, dtype=torch.float64)
    return (1.0 / inv).to(dtype=dtype, device=device)


def _check_inputs(ref_image, src_images, K_ref, K_src, rel_R, rel_t, depth_min, depth_max, num_planes, window):
    if ref_image.dim() != 3 or ref_image.shape[0] != 3:
        raise ValueError(f"ref_image must be [3, H, W], got {tuple(ref_image.shape)}")
    if src_images.dim() != 4 or src_images.shape[1] != 3:
        raise ValueError(f"src_images must be [S, 3, H, W], got {tuple(src_images.shape)}")
    S = src_images.shape[0]
    for name, x, shape in (("K_ref", K_ref, (3, 3)), ("K_src", K_src, (S, 3, 3)), ("rel_R", rel_R, (S, 3, 3)),
                           ("rel_t", rel_t, (S, 3))):
        if tuple(x.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
    if not (0 < depth_min < depth_max) or not math.isfinite(depth_max):
        raise ValueError(f"need 0 < depth_min < depth_max < inf, got {depth_min}, {depth_max}")
    if num_planes < 2:
        raise ValueError(f"num_planes must be >= 2, got {num_planes}")
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd integer, got {window}")


def plane_sweep_scores(ref_image, src_images, K_ref, K_src, rel_R, rel_t, depth_min: float, depth_max: float,
                       num_planes: int = 256, window: int = 7, top_k: int | None = None,
                       planes_per_chunk: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Aggregated matching scores of every plane (steps 1-4 of the module docstring).

    Args: as :func:`plane_sweep_depth`.
    Returns:
        ``(scores [N, H, W], depths [N])``: the mean of the best ``top_k`` per-source NCC scores
        at each plane, and the plane depths (near to far).
    """
    _check_inputs(ref_image, src_images, K_ref, K_src, rel_R, rel_t, depth_min, depth_max, num_planes, window)
    device = ref_image.device
    S, _, Hs, Ws = src_images.shape
    H, W = ref_image.shape[-2:]
    k = max(1, math.ceil(S / 2)) if top_k is None else int(top_k)
    if not 1 <= k <= S:
        raise ValueError(f"top_k must be in [1, {S}], got {top_k}")
    if planes_per_chunk is None:  # keep the warped stack around 2^22 floats per source
        planes_per_chunk = max(1, min(num_planes, (1 << 22) // (H * W)))
    f32 = dict(dtype=torch.float32, device=device)
    ref = to_grey(ref_image.to(**f32))[None]  # [1, 1, H, W]
    src = to_grey(src_images.to(**f32))  # [S, 1, Hs, Ws]
    K_ref, K_src, rel_R, rel_t = (x.to(**f32) for x in (K_ref, K_src, rel_R, rel_t))
    depths = plane_depths(depth_min, depth_max, num_planes, **f32)
    rays = backproject(pixel_centers(H, W, **f32).reshape(1, H * W, 2), torch.ones(1, H * W, **f32),
                       torch.linalg.inv(K_ref)[None])  # [1, HW, 3], z = 1
    scores = torch.empty(num_planes, H, W, **f32)
    for p0 in range(0, num_planes, planes_per_chunk):
        d = depths[p0:p0 + planes_per_chunk]
        P = d.numel()
        X = rays * d.view(P, 1, 1)  # [P, HW, 3] points on the planes, reference frame
        Xs = transform(X.unsqueeze(1).expand(P, S, H * W, 3).reshape(P * S, H * W, 3),
                       rel_R.repeat(P, 1, 1), rel_t.repeat(P, 1))
        uv, z = project(Xs, K_src.repeat(P, 1, 1))  # [P*S, HW, 2], [P*S, HW]
        inside = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= Ws) & (uv[..., 1] >= 0) & (uv[..., 1] <= Hs)
        grid = to_grid_coords(uv, Hs, Ws).reshape(P * S, H, W, 2)
        warped = F.grid_sample(src.repeat(P, 1, 1, 1), grid, mode="bilinear", padding_mode="border",
                               align_corners=False)  # [P*S, 1, H, W]
        ncc = windowed_ncc(ref, warped, window).reshape(P, S, H, W)
        ncc = torch.where(inside.reshape(P, S, H, W), ncc, torch.full_like(ncc, INVALID_SCORE))
        best = ncc.topk(k, dim=1).values if k < S else ncc
        scores[p0:p0 + P] = best.mean(dim=1)
    return scores, depths


def plane_sweep_depth(ref_image: torch.Tensor, src_images: torch.Tensor, K_ref: torch.Tensor, K_src: torch.Tensor,
                      rel_R: torch.Tensor, rel_t: torch.Tensor, depth_min: float, depth_max: float,
                      num_planes: int = 256, window: int = 7, top_k: int | None = None, refine: bool = True,
                      planes_per_chunk: int | None = None) -> torch.Tensor:
    """Depth of the reference view by plane sweep + windowed NCC + winner-take-all.

    Args:
        ref_image: ``[3, H, W]`` RGB (any range; NCC is gain/offset invariant).
        src_images: ``[S, 3, Hs, Ws]`` RGB.
        K_ref: ``[3, 3]``; K_src: ``[S, 3, 3]`` (COLMAP pixel convention, :mod:`ibmvs.geometry`).
        rel_R: ``[S, 3, 3]``; rel_t: ``[S, 3]``: source-from-reference poses ``X_src = R X_ref + t``.
        depth_min, depth_max: the swept depth range (``0 < depth_min < depth_max``).
        num_planes: planes, uniform in inverse depth.
        window: odd NCC window size.
        top_k: sources averaged per plane (best scores); default ``ceil(S / 2)``.
        refine: parabola fit around the best plane (sub-plane accuracy in inverse depth).
        planes_per_chunk: planes warped at once (memory vs. speed); default automatic.
    Returns:
        ``[H, W]`` float32 z-depth on ``ref_image``'s device, 0 where no source sees the best plane.

    Example:
        >>> depth = plane_sweep_depth(ref, srcs, K, Ks, R, t, 1.0, 10.0, num_planes=128)  # doctest: +SKIP
    """
    scores, depths = plane_sweep_scores(ref_image, src_images, K_ref, K_src, rel_R, rel_t, depth_min, depth_max,
                                        num_planes, window, top_k, planes_per_chunk)
    N = scores.shape[0]
    best_score, best = scores.max(dim=0)  # [H, W]
    inv = 1.0 / depths.double()
    step = (inv[1] - inv[0]).item()  # negative: planes run near -> far
    offset = torch.zeros_like(best_score)
    if refine:
        lo = (best - 1).clamp(0, N - 1)
        hi = (best + 1).clamp(0, N - 1)
        s_lo = scores.gather(0, lo[None])[0]
        s_hi = scores.gather(0, hi[None])[0]
        curv = s_lo - 2 * best_score + s_hi  # <= 0 at a maximum
        interior = (best > 0) & (best < N - 1) & (curv < 0)
        delta = 0.5 * (s_lo - s_hi) / torch.where(interior, curv, torch.full_like(curv, -1.0))
        offset = torch.where(interior, delta.clamp(-0.5, 0.5), offset)
    inv_depth = inv.to(scores.device, torch.float32)[best] + offset * step
    depth = 1.0 / inv_depth
    return torch.where(best_score > INVALID_SCORE, depth, torch.zeros_like(depth))


__all__ = ["plane_sweep_depth", "plane_sweep_scores", "plane_depths", "windowed_ncc", "to_grey",
           "GREY_WEIGHTS", "INVALID_SCORE"]
