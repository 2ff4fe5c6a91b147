"""The training loss of Sec. 4.1: masked binary cross-entropy on the decision masks, per level.

Ground truth at the three levels (quarter, half, full resolution). The network compares the
hypothesis at each level after 2x2 averaging of the full-resolution inverse depth
(:func:`ibmvs.model.dnet.downscale_pyramid`), so the ground truth is brought to each level the
same way, in inverse depth: a level pixel's GT inverse depth is the mean of ``1 / d_GT`` over its
block of full-resolution pixels, and the pixel is valid only when *every* pixel of the block has
a valid GT depth (``d_GT > 0`` and finite). Then (Eq. 1 of the paper)

    B_GT = 1  where  d_GT < h   (i.e. 1 / d_GT > H),  else 0,

and per level ``L_k = (1 / |V|) sum_V BCE(B, B_GT)`` over the valid pixels ``V`` of a sample, with
``BCE(b, y) = -(y log b + (1 - y) log(1 - b))`` on ``b`` clamped to ``[eps, 1 - eps]``. A tensor of
masks ``[B, S, h, w]`` contributes the *sum* over its ``S`` masks (stage 3 adds the fused mask as
one more), the mean over the batch, and ``L = sum_k lambda_k L_k``. A sample without any valid
pixel at a level contributes 0 there. Everything is computed in float32 (float64 stays float64).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ibmvs.model.dnet import downscale_pyramid

NUM_LEVELS = 3


@dataclass
class GroundTruth:
    """GT inverse depth and validity at the three levels: ``inv_depth[l], valid[l]`` are
    ``[B, 1, H / 2^(2-l), W / 2^(2-l)]`` (``valid`` boolean, ``inv_depth`` 0 where invalid)."""

    inv_depth: list[torch.Tensor]
    valid: list[torch.Tensor]


def ground_truth_pyramid(depth: torch.Tensor) -> GroundTruth:
    """GT inverse depth at quarter, half and full resolution (block means, all-valid blocks only).

    Args:
        depth: ``[B, H, W]`` or ``[B, 1, H, W]`` GT z-depth; ``<= 0`` or non-finite = invalid.
            ``H`` and ``W`` must be multiples of 4.
    Returns:
        :class:`GroundTruth` with levels ordered quarter, half, full.
    """
    if depth.dim() == 3:
        depth = depth.unsqueeze(1)
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be [B, H, W] or [B, 1, H, W], got {tuple(depth.shape)}")
    H, W = depth.shape[-2:]
    if H % 4 or W % 4:
        raise ValueError(f"depth size must be a multiple of 4, got {H}x{W}")
    dtype = torch.float64 if depth.dtype == torch.float64 else torch.float32
    d = depth.to(dtype)
    valid = torch.isfinite(d) & (d > 0)
    inv = torch.where(valid, 1.0 / torch.where(valid, d, torch.ones_like(d)), torch.zeros_like(d))
    inv_levels, valid_levels = [inv], [valid]
    for _ in range(NUM_LEVELS - 1):
        v = valid_levels[-1].to(dtype)
        all_valid = F.avg_pool2d(v, 2) > 1.0 - 1e-6  # every pixel of the 2x2 block is valid
        mean_inv = F.avg_pool2d(inv_levels[-1], 2)
        inv_levels.append(torch.where(all_valid, mean_inv, torch.zeros_like(mean_inv)))
        valid_levels.append(all_valid)
    return GroundTruth(inv_levels[::-1], valid_levels[::-1])


def mask_pyramid(mask: torch.Tensor) -> list[torch.Tensor]:
    """A full-resolution boolean mask ``[B, M, H, W]`` at quarter, half and full resolution, by the
    rule of :func:`ground_truth_pyramid`: a level pixel is True only when its whole block is."""
    levels = [mask.bool()]
    for _ in range(NUM_LEVELS - 1):
        levels.append(F.avg_pool2d(levels[-1].float(), 2) > 1.0 - 1e-6)
    return levels[::-1]


def gt_mask(gt_inv_depth: torch.Tensor, inv_depth: torch.Tensor) -> torch.Tensor:
    """Eq. 1: ``B_GT = 1`` where the GT is in front of the hypothesis (``1/d_GT > H``), else 0.

    Args:
        gt_inv_depth: ``[B, 1, h, w]`` GT inverse depth.
        inv_depth: ``[B, 1, h, w]`` hypothesis ``H`` at the same resolution.
    Returns:
        ``[B, 1, h, w]`` float mask.
    """
    return (gt_inv_depth > inv_depth.to(gt_inv_depth.dtype)).to(gt_inv_depth.dtype)


def masked_bce(masks: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Per-sample BCE averaged over the valid pixels and summed over the masks.

    Args:
        masks: ``[B, S, h, w]`` predicted soft decisions in ``[0, 1]``.
        target: ``[B, 1, h, w]`` (or ``[B, S, h, w]``) binary GT masks.
        valid: ``[B, 1, h, w]`` boolean validity, or ``[B, S, h, w]``: one per mask.
        eps: clamp of ``masks`` before the logarithms.
    Returns:
        ``[B]``: ``sum_s mean_{valid_s} BCE(masks[:, s], target)`` (a mask without valid pixels adds 0).
    """
    if masks.dim() != 4 or valid.dim() != 4 or valid.shape[0] != masks.shape[0] \
            or valid.shape[1] not in (1, masks.shape[1]) or valid.shape[-2:] != masks.shape[-2:]:
        raise ValueError(f"masks must be [B, S, h, w] and valid [B, 1 or S, h, w], got {tuple(masks.shape)}, "
                         f"{tuple(valid.shape)}")
    dtype = torch.float64 if masks.dtype == torch.float64 else torch.float32
    b = masks.to(dtype).clamp(eps, 1.0 - eps)
    y = target.to(dtype)
    bce = -(y * torch.log(b) + (1.0 - y) * torch.log1p(-b))  # [B, S, h, w]
    v = valid.to(dtype)
    count = v.flatten(2).sum(2)  # [B, 1 or S]
    per_mask = (bce * v).flatten(2).sum(2)  # [B, S]
    return (per_mask / count.clamp(min=1.0)).sum(1)


@dataclass
class LossTerms:
    """``total = sum_k lambda_k levels[k]`` (scalars, batch means)."""

    total: torch.Tensor
    levels: list[torch.Tensor]


def multilevel_loss(
    masks: list[torch.Tensor],
    inv_depth: torch.Tensor,
    gt: GroundTruth,
    level_weights=(0.25, 0.5, 1.0),
    eps: float = 1e-6,
    mask_valid: list[torch.Tensor] | None = None,
) -> LossTerms:
    """``L = sum_k lambda_k L_k`` for the masks of one decision (Eq. 4 of the paper).

    Args:
        masks: per level (quarter, half, full) ``[B, S, h_l, w_l]`` masks (``S`` masks are summed).
        inv_depth: ``[B, 1, H, W]`` the full-resolution hypothesis ``H`` the masks were computed
            for; it is brought to each level by 2x2 averaging, as inside the network.
        gt: :func:`ground_truth_pyramid` of the reference GT depth.
        level_weights: ``(lambda_0, lambda_1, lambda_2)``.
        eps: BCE clamp.
        mask_valid: per level ``[B, S, h_l, w_l]`` boolean, the pixels each mask is trained on
            besides the GT validity (e.g. :func:`mask_pyramid` of the sources' visibility); None: all.
    Returns:
        :class:`LossTerms` (batch means).
    """
    if len(masks) != NUM_LEVELS:
        raise ValueError(f"expected {NUM_LEVELS} levels of masks, got {len(masks)}")
    dtype = torch.float64 if inv_depth.dtype == torch.float64 else torch.float32
    hyp = downscale_pyramid(inv_depth.detach().to(dtype), NUM_LEVELS)[::-1]  # quarter, half, full
    levels = []
    for l in range(NUM_LEVELS):
        if masks[l].shape[-2:] != gt.valid[l].shape[-2:] or hyp[l].shape[-2:] != gt.valid[l].shape[-2:]:
            raise ValueError(
                f"level {l}: masks {tuple(masks[l].shape)}, hypothesis {tuple(hyp[l].shape)} and GT "
                f"{tuple(gt.valid[l].shape)} differ in size"
            )
        target = gt_mask(gt.inv_depth[l], hyp[l])
        valid = gt.valid[l] if mask_valid is None else gt.valid[l] & mask_valid[l]
        levels.append(masked_bce(masks[l], target, valid, eps).mean())
    total = sum(w * x for w, x in zip(level_weights, levels))
    return LossTerms(total, levels)
