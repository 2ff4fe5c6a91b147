"""Pure-PyTorch reference implementation of every op that the C++/CUDA extension provides.

These are the CPU fallback and the oracle that the compiled kernels are tested against; each
function here has a compiled twin of the same name in ``ibmvs.ops._ext``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ibmvs.geometry import EPIPOLAR_OFFSETS, epipolar_sample_points, to_grid_coords

#: Default clamp of the masks before taking logarithms in :func:`entropy`.
ENTROPY_EPS = 1e-6

# Largest sampled-feature buffer (elements) built at once; larger inputs loop over offsets.
_MAX_GATHER_ELEMENTS = 1 << 26


def epipolar_deform_conv(
    src_feat: torch.Tensor,
    inv_depth: torch.Tensor,
    K_ref_inv: torch.Tensor,
    K_src: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
) -> torch.Tensor:
    """Deformable 5x5 convolution whose 25 taps lie on the epipolar line (IB-MVS, Sec. 3.3).

    For every reference pixel ``p_r`` with inverse-depth hypothesis ``H``, the point at depth
    ``1/H`` is projected into the source view (``p``), the unit epipolar direction ``u`` there is
    taken (pointing towards increasing depth), and the source features are sampled bilinearly at
    ``p + k u`` for ``k = -12 ... 12`` (zero outside the image and where the point is behind the
    source camera). The samples are contracted with the weights like a convolution.

    Args:
        src_feat: ``[N, C, Hs, Ws]`` source features.
        inv_depth: ``[N, 1, H, W]`` reference inverse-depth hypothesis (no gradient flows to it).
        K_ref_inv: ``[N, 3, 3]`` inverse reference intrinsics at the ``[H, W]`` grid.
        K_src: ``[N, 3, 3]`` source intrinsics at the ``[Hs, Ws]`` grid.
        R, t: ``[N, 3, 3]``, ``[N, 3]`` source-from-reference pose.
        weight: ``[Cout, C, 25]``; tap ``k`` is offset ``k - 12``.
        bias: ``[Cout]`` or None.
    Returns:
        ``[N, Cout, H, W]``
    """
    N, C, Hs, Ws = src_feat.shape
    _, _, H, W = inv_depth.shape
    taps = weight.shape[-1]
    with torch.no_grad(), torch.autocast(src_feat.device.type, enabled=False):  # geometry in full precision
        geo_dtype = torch.float32 if inv_depth.dtype in (torch.float16, torch.bfloat16) else inv_depth.dtype
        points, in_front = epipolar_sample_points(
            inv_depth.detach().to(geo_dtype), K_ref_inv.to(geo_dtype), K_src.to(geo_dtype),
            R.to(geo_dtype), t.to(geo_dtype), EPIPOLAR_OFFSETS[:taps] if taps != 25 else EPIPOLAR_OFFSETS,
        )
        grid = to_grid_coords(points, Hs, Ws)  # [N, H, W, K, 2]
        # behind the camera: move the samples far outside so that zero padding applies
        grid = torch.where(in_front[..., None, None], grid, torch.full_like(grid, -4.0))
        # sampled at float32 positions even for half-precision features: a normalised coordinate in
        # bfloat16 (8 significant bits) is off by up to Ws / 256 pixels, more than a pixel from Ws = 256 on
        sample_dtype = torch.promote_types(src_feat.dtype, torch.float32)
        grid = grid.to(sample_dtype)
    feat = src_feat.to(sample_dtype)
    per_tap = N * C * H * W
    chunk = max(1, min(taps, _MAX_GATHER_ELEMENTS // max(per_tap, 1)))
    out = None
    for k0 in range(0, taps, chunk):
        k1 = min(taps, k0 + chunk)
        g = grid[:, :, :, k0:k1].reshape(N, H, W * (k1 - k0), 2)
        sampled = F.grid_sample(feat, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled = sampled.view(N, C, H, W, k1 - k0).to(src_feat.dtype)
        part = torch.einsum("nchwk,ock->nohw", sampled, weight[:, :, k0:k1].to(sampled.dtype))
        out = part if out is None else out + part
    if bias is not None:
        out = out + bias.to(out.dtype).view(1, -1, 1, 1)
    return out


def entropy(masks: torch.Tensor, eps: float = ENTROPY_EPS) -> torch.Tensor:
    """Pixelwise binary entropy ``E = -(B log B + (1 - B) log(1 - B))`` (IB-MVS, Sec. 3.4).

    ``B`` is clamped to ``[eps, 1 - eps]`` so that the value and its gradient stay finite. Half
    precision is evaluated in float32: in bfloat16 or float16 ``1 - eps`` rounds to 1, and a
    saturated mask (``sigmoid`` of a logit above about 6 in bfloat16) would give ``0 * log(0)``, a NaN
    that the W-Net passes on to the hypothesis.

    Args:
        masks: ``[...]`` soft decisions in ``[0, 1]``.
    Returns:
        ``[...]`` entropy in nats, in the dtype of ``masks``.
    """
    b = masks.to(torch.promote_types(masks.dtype, torch.float32)).clamp(eps, 1.0 - eps)
    return (-(b * torch.log(b) + (1.0 - b) * torch.log1p(-b))).to(masks.dtype)


def hypothesis_update(
    inv_depth: torch.Tensor,
    masks: torch.Tensor,
    weights_logit: torch.Tensor | None,
    step: torch.Tensor,
    fusion: str = "wnet",
    per_source: bool = True,
):
    """One IB-MVS hypothesis update with fusion over sources (Eq. 2 and 3 of the paper).

    ``H_s = H - step (2 B_s - 1)`` with ``step = R / 2^(t+1)`` (negative, because
    ``R = (D_max - D_min) / 2 < 0``), then ``H' = sum_s W_s H_s / sum_s W_s`` with
    ``W_s = exp(-w_s)`` (evaluated as a softmax over sources for stability), or the mean.

    Args:
        inv_depth: ``[B, 1, H, W]`` current hypothesis ``H^t``.
        masks: ``[B, S, H, W]`` decisions ``B_s^t``.
        weights_logit: ``[B, S, H, W]`` W-Net outputs ``w_s^t`` (ignored for ``fusion='mean'``).
        step: ``[B]`` step ``R / 2^(t+1)`` per view.
        fusion: ``'wnet'`` or ``'mean'``.
        per_source: return ``H_s^{t+1}`` too (else ``None`` in its place; the compiled kernel
            then skips writing it).
    Returns:
        ``(H^{t+1} [B, 1, H, W], H_s^{t+1} [B, S, H, W] or None)`` in float32 (or float64 for
        float64 input).
    """
    dtype = torch.float64 if inv_depth.dtype == torch.float64 else torch.float32
    h = inv_depth.to(dtype)
    hs = h - step.to(dtype).view(-1, 1, 1, 1) * (2.0 * masks.to(dtype) - 1.0)
    if fusion == "mean":
        fused = hs.mean(dim=1, keepdim=True)
    elif fusion == "wnet":
        w = torch.softmax(-weights_logit.to(dtype), dim=1)  # = exp(-w_s) / sum_s exp(-w_s)
        fused = (w * hs).sum(dim=1, keepdim=True)
    else:
        raise ValueError(f"unknown fusion mode {fusion!r} (expected 'wnet' or 'mean')")
    return fused, (hs if per_source else None)


def sampling_layout(src_feat: torch.Tensor) -> torch.Tensor:
    """The layout :func:`epipolar_deform_conv` reads best: any (``grid_sample`` takes either)."""
    return src_feat


def fuse_masks(masks: torch.Tensor, weights_logit: torch.Tensor | None, fusion: str = "wnet") -> torch.Tensor:
    """Fuse per-source masks with the W-Net weights (training stage 3): ``[B, S, H, W] -> [B, 1, H, W]``."""
    if fusion == "mean":
        return masks.mean(dim=1, keepdim=True)
    w = torch.softmax(-weights_logit.float(), dim=1).to(masks.dtype)
    return (w * masks).sum(dim=1, keepdim=True)
