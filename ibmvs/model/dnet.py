"""D-Net: the binary decision network of one level (supplementary Table 1, layer by layer)."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ibmvs.model.layers import ConvLReLU, EpipolarCameras, EpipolarDeformConv, UpConvLReLU


class DNet(nn.Module):
    """Encoder-decoder over three internal resolutions (full, half, quarter of the level).

    Args:
        channels: ``F_l``, the feature channels of this level.
        prev_channels: ``4 F_{l-1}`` (channels of the previous level's ``Fo``), 0 for ``l = 0``.
        slope: leaky-ReLU slope.

    The layers that see only the reference (Conv1, Conv3, Conv6) are split off into
    :meth:`reference_terms` so that inference computes them once per view.
    """

    def __init__(self, channels: int, prev_channels: int, slope: float, taps: int = 25):
        super().__init__()
        f = channels
        self.channels, self.prev_channels = f, prev_channels
        # full resolution of the level
        self.conv1 = ConvLReLU(f, f, slope)
        self.dconv1 = EpipolarDeformConv(f, f, taps)
        self.conv2 = ConvLReLU(2 * f, 2 * f, slope)
        self.sc1 = ConvLReLU(2 * f, 2 * f, slope, stride=2)
        # half resolution
        self.conv3 = ConvLReLU(f, f, slope)
        self.dconv2 = EpipolarDeformConv(f, f, taps)
        self.conv4 = ConvLReLU(2 * f, 2 * f, slope)
        self.conv_pr = ConvLReLU(4 * f + prev_channels, 4 * f, slope) if prev_channels else None
        self.conv5 = ConvLReLU(4 * f, 4 * f, slope)
        self.sc2 = ConvLReLU(4 * f, 4 * f, slope, stride=2)
        # quarter resolution
        self.conv6 = ConvLReLU(f, f, slope)
        self.dconv3 = EpipolarDeformConv(f, f, taps)
        self.conv7 = ConvLReLU(2 * f, 2 * f, slope)
        self.conv8 = ConvLReLU(6 * f, 6 * f, slope)
        self.conv9 = ConvLReLU(6 * f, 6 * f, slope)
        self.conv10 = ConvLReLU(6 * f, 6 * f, slope)
        # decoder
        self.uconv1 = UpConvLReLU(6 * f, 6 * f, slope)
        self.conv11 = ConvLReLU(10 * f, 4 * f, slope)
        self.conv12 = ConvLReLU(4 * f, 4 * f, slope)
        self.uconv2 = UpConvLReLU(4 * f, 4 * f, slope)
        self.fo = ConvLReLU(6 * f, 4 * f, slope)
        self.mask = nn.Conv2d(4 * f, 1, 3, padding=1, bias=False)
        self.act = nn.LeakyReLU(slope)  # of the deformable convolutions

    def reference_terms(self, ref_pyramid: list[torch.Tensor]) -> list[torch.Tensor]:
        """Conv1, Conv3, Conv6 of the reference features ``[B, F, h/2^k, w/2^k]``, k = 0, 1, 2."""
        full, half, quarter = ref_pyramid
        return [self.conv1(full), self.conv3(half), self.conv6(quarter)]

    def forward(
        self,
        ref_terms: list[torch.Tensor],
        src_pyramid: list[torch.Tensor],
        inv_depth: list[torch.Tensor],
        cams: list[EpipolarCameras],
        prev_fo: torch.Tensor | None,
    ):
        """Decision mask for ``N`` (reference, source) pairs.

        Args:
            ref_terms: :meth:`reference_terms`, each ``[N, F, ...]`` (repeated per source).
            src_pyramid: source features ``[N, F, h/2^k, w/2^k]``, k = 0, 1, 2.
            inv_depth: the hypothesis ``[N, 1, h/2^k, w/2^k]``, k = 0, 1, 2.
            cams: cameras of the three grids.
            prev_fo: ``Fo_{l-1}`` ``[N, 4 F_{l-1}, h/2, w/2]``, or None at level 0.
        Returns:
            ``(B [N, 1, h, w] in [0, 1], Fo [N, 4F, h, w])``
        """
        c1, c3, c6 = ref_terms
        # Each intermediate is passed on as a temporary or dropped (del) once its last consumer
        # has it: without autograd that frees it at once, which lowers the peak of a
        # full-resolution pass; the skip connections conv2 and conv5 live until the decoder.
        conv2 = self.conv2(torch.cat([c1, self.act(self.dconv1(src_pyramid[0], inv_depth[0], cams[0]))], 1))
        sc1 = self.sc1(conv2)
        conv4 = self.conv4(torch.cat([c3, self.act(self.dconv2(src_pyramid[1], inv_depth[1], cams[1]))], 1))
        if self.conv_pr is None:
            conv5 = self.conv5(torch.cat([sc1, conv4], 1))
        else:
            conv5 = self.conv5(self.conv_pr(torch.cat([prev_fo, sc1, conv4], 1)))
        del sc1, conv4
        sc2 = self.sc2(conv5)
        conv7 = self.conv7(torch.cat([c6, self.act(self.dconv3(src_pyramid[2], inv_depth[2], cams[2]))], 1))
        conv10 = self.conv10(self.conv9(self.conv8(torch.cat([sc2, conv7], 1))))
        del sc2, conv7
        conv12 = self.conv12(self.conv11(torch.cat([conv5, self.uconv1(conv10)], 1)))
        del conv5, conv10
        x = torch.cat([conv2, self.uconv2(conv12)], 1)
        del conv2, conv12
        fo = self.fo(x)
        del x
        return torch.sigmoid(self.mask(fo)), fo


def downscale_pyramid(x: torch.Tensor, levels: int = 3) -> list[torch.Tensor]:
    """``[x, x/2, x/4, ...]`` by bilinear downscaling to half (= 2x2 averaging for even sizes)."""
    out = [x]
    for _ in range(levels - 1):
        out.append(F.avg_pool2d(out[-1], 2))
    return out
