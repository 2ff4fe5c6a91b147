"""Building blocks shared by D-Net and W-Net."""
from __future__ import annotations

from dataclasses import dataclass

import math

import torch
import torch.nn as nn
from torch.profiler import record_function

from ibmvs import ops
from ibmvs.geometry import inverse_3x3, scale_intrinsics


class ConvLReLU(nn.Sequential):
    """``k x k`` convolution (padding ``(k-1)/2``) followed by a leaky ReLU, as in the layer tables."""

    def __init__(self, cin: int, cout: int, slope: float, kernel: int = 3, stride: int = 1):
        super().__init__(nn.Conv2d(cin, cout, kernel, stride, padding=(kernel - 1) // 2), nn.LeakyReLU(slope, inplace=True))


class UpConvLReLU(nn.Sequential):
    """Transposed convolution, k=4 without bias, stride 2 (doubles the size), then a leaky ReLU."""

    def __init__(self, cin: int, cout: int, slope: float):
        super().__init__(nn.ConvTranspose2d(cin, cout, 4, 2, padding=1, bias=False), nn.LeakyReLU(slope, inplace=True))


def select_sources(x: torch.Tensor, B: int, S: int, s0: int, s1: int) -> torch.Tensor:
    """Rows ``b S + s`` for ``s0 <= s < s1`` of a reference-major ``[B*S, ...]`` tensor (a view for B = 1)."""
    if (s0, s1) == (0, S):
        return x
    return x.unflatten(0, (B, S))[:, s0:s1].flatten(0, 1)


@dataclass
class EpipolarCameras:
    """Per-pair cameras of the epipolar sampling at one pixel grid (``N`` = batch x sources).

    ``K_ref_inv [N, 3, 3]`` and ``K_src [N, 3, 3]`` describe the reference and source grids;
    ``R [N, 3, 3]``, ``t [N, 3]`` map reference-camera points to the source camera.
    """

    K_ref_inv: torch.Tensor
    K_src: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor

    @classmethod
    def at_scale(cls, K_ref, K_src, R, t, scale: float) -> "EpipolarCameras":
        """Cameras for both images resized by ``scale`` (exact under the corner convention)."""
        K_ref_s = scale_intrinsics(K_ref, scale)
        return cls(inverse_3x3(K_ref_s), scale_intrinsics(K_src, scale), R, t)

    def select(self, B: int, S: int, s0: int, s1: int) -> "EpipolarCameras":
        """The pairs of sources ``s0 <= s < s1`` (``N = B S`` pairs, reference-major)."""
        if (s0, s1) == (0, S):
            return self
        return EpipolarCameras(*(select_sources(x, B, S, s0, s1) for x in (self.K_ref_inv, self.K_src, self.R, self.t)))


class EpipolarDeformConv(nn.Module):
    """The paper's "2D def. conv., k=5": 25 taps on the epipolar line, one pixel apart.

    The hypothesis only places the samples; it is never a network input and gets no gradient.
    """

    def __init__(self, cin: int, cout: int, taps: int = 25):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(cout, cin, taps))
        self.bias = nn.Parameter(torch.empty(cout))
        bound = 1.0 / math.sqrt(cin * taps)
        nn.init.kaiming_uniform_(self.weight.view(cout, cin * taps), a=math.sqrt(5))
        nn.init.uniform_(self.bias, -bound, bound)

    @torch.compiler.disable  # an eager op inside compiled D-Nets (ibmvs.model.compile)
    def forward(self, src_feat: torch.Tensor, inv_depth: torch.Tensor, cams: EpipolarCameras) -> torch.Tensor:
        """``src_feat [N, C, Hs, Ws]``, ``inv_depth [N, 1, H, W]`` -> ``[N, Cout, H, W]``."""
        weight, bias = self.weight, self.bias
        if torch.is_autocast_enabled(src_feat.device.type):
            dtype = torch.get_autocast_dtype(src_feat.device.type)
            src_feat, weight, bias = src_feat.to(dtype), weight.to(dtype), bias.to(dtype)
        with record_function("ibmvs.sampling"):
            return ops.epipolar_deform_conv(src_feat, inv_depth, cams.K_ref_inv, cams.K_src, cams.R, cams.t, weight, bias)
