"""W-Net: fusion-weight network of one level (supplementary Table 2, layer by layer)."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ibmvs.model.layers import ConvLReLU


class WNet(nn.Module):
    """Predicts ``w_s`` (the weight is ``W_s = exp(-w_s)``) from the entropy ``E_s`` of a mask.

    Args:
        channels: ``F_l``.
        prev_channels: ``F_{l-1}`` for ``l > 0`` (its ``Fo`` has ``F_{l-1} / 2`` channels), else None.

    Note: Table 2 lists the input of ``Fo`` as ``2 F_l`` channels although Conv3 outputs ``F_l``;
    we follow the data flow (``F_l -> F_l / 2``).
    """

    def __init__(self, channels: int, prev_channels: int | None, slope: float):
        super().__init__()
        f = channels
        self.has_prev = prev_channels is not None
        if self.has_prev:
            self.conv0 = ConvLReLU(1, f, slope)
            self.conv_pr = ConvLReLU(prev_channels // 2, f, slope)
            self.conv1 = ConvLReLU(2 * f, 2 * f, slope)
        else:
            self.conv1 = ConvLReLU(1, 2 * f, slope)
        self.conv2 = ConvLReLU(2 * f, 2 * f, slope)
        self.conv3 = ConvLReLU(2 * f, f, slope)
        self.fo = ConvLReLU(f, f // 2, slope)
        self.out = nn.Conv2d(f // 2, 1, 3, padding=1, bias=False)

    def forward(self, entropy: torch.Tensor, prev_fo: torch.Tensor | None):
        """``entropy [N, 1, h, w]``, ``prev_fo [N, F_{l-1}/2, h/2, w/2]`` -> ``(w [N, 1, h, w], Fo [N, F/2, h, w])``."""
        if self.has_prev:
            up = F.interpolate(prev_fo, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = self.conv1(torch.cat([self.conv0(entropy), self.conv_pr(up)], 1))
        else:
            x = self.conv1(entropy)
        fo = self.fo(self.conv3(self.conv2(x)))
        return self.out(fo), fo
