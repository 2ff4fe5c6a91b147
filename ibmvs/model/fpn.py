"""Feature pyramid (CasMVSNet-style FPN with instance normalisation instead of batch norm)."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class ConvIN(nn.Sequential):
    """Convolution (no bias) -> instance norm (affine) -> ReLU."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1):
        super().__init__(
            nn.Conv2d(cin, cout, kernel, stride, padding=kernel // 2, bias=False),
            nn.InstanceNorm2d(cout, affine=True),
            nn.ReLU(inplace=True),
        )


class FeaturePyramid(nn.Module):
    """Three-stage encoder with a top-down pathway.

    Input ``[N, 3, H, W]`` (RGB in [0, 1], ``H, W`` multiples of 4); output features at quarter,
    half and full resolution with ``out_channels = (F_0, F_1, F_2)`` channels, e.g. (32, 16, 8).
    Each image is standardised per channel first, which removes exposure and gain differences.
    """

    def __init__(self, out_channels=(32, 16, 8), base: int = 8):
        super().__init__()
        c0, c1, c2 = base, 2 * base, 4 * base
        self.stage0 = nn.Sequential(ConvIN(3, c0), ConvIN(c0, c0))  # full
        self.stage1 = nn.Sequential(ConvIN(c0, c1, 5, 2), ConvIN(c1, c1), ConvIN(c1, c1))  # half
        self.stage2 = nn.Sequential(ConvIN(c1, c2, 5, 2), ConvIN(c2, c2), ConvIN(c2, c2))  # quarter
        self.lateral1 = nn.Conv2d(c1, c2, 1)
        self.lateral0 = nn.Conv2d(c0, c2, 1)
        self.out_quarter = nn.Conv2d(c2, out_channels[0], 1, bias=False)
        self.out_half = nn.Conv2d(c2, out_channels[1], 3, padding=1, bias=False)
        self.out_full = nn.Conv2d(c2, out_channels[2], 3, padding=1, bias=False)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        mean = images.mean(dim=(2, 3), keepdim=True)
        std = images.std(dim=(2, 3), keepdim=True).clamp_min(1e-3)
        x = (images - mean) / std
        f0 = self.stage0(x)
        f1 = self.stage1(f0)
        f2 = self.stage2(f1)
        # lateral + upsampled, added in place into the lateral term: one full-size buffer fewer at
        # the peak (the FPN's full-resolution stage is the largest allocation of a view's encoding)
        p1 = self.lateral1(f1).add_(F.interpolate(f2, scale_factor=2.0, mode="bilinear", align_corners=False))
        del f1
        p0 = self.lateral0(f0).add_(F.interpolate(p1, scale_factor=2.0, mode="bilinear", align_corners=False))
        del f0
        return [self.out_quarter(f2), self.out_half(p1), self.out_full(p0)]
