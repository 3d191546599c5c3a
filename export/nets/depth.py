"""Depth-completion network of stage 1, after TransCG's DFNet.

An encoder-decoder on RGB + normalised raw depth. At every scale the raw depth, pooled to that
scale, is brought in again, so fine decoder layers see the measured depth directly instead of
only what survived the bottleneck. With the default widths every feature map has a multiple of
16 channels (the pooled depth enters through a 1x1 embedding to ``embed`` channels, not as 2 raw
channels), so onnxruntime runs every convolution and concatenation in its blocked layout
(docs/MODELS.md, docs/PERFORMANCE.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from export.nets.normals import check_positive_ints, conv_bn_relu, double_conv

_VALID_EPS = 1e-6


def depth_pyramid(depth: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """Hole-aware depth pyramid: per scale, the mean of the valid depths in each cell and the
    fraction of valid pixels.

    Parameters
    ----------
    depth : torch.Tensor
        (B, 1, P, P) normalised depth, 0 = hole.
    levels : int
        Scales 0..levels (scale k has cells of 2**k x 2**k pixels).

    Returns
    -------
    list of torch.Tensor
        ``levels + 1`` tensors (B, 2, P / 2**k, P / 2**k): [mean valid depth (0 where the cell
        has none), valid fraction]. A plain average would drag depths toward 0 next to holes.
    """
    valid = (depth > 0).to(depth.dtype)
    out = [torch.cat([depth, valid], dim=1)]
    for k in range(1, levels + 1):
        d_avg = F.avg_pool2d(depth, 2**k)
        v_frac = F.avg_pool2d(valid, 2**k)
        out.append(torch.cat([d_avg / (v_frac + _VALID_EPS), v_frac], dim=1))
    return out


class DepthNet(nn.Module):
    """Depth completion: (rgb (B, 3, P, P), depth (B, 1, P, P)) -> completed depth (B, 1, P, P).

    Input and output depth are normalised per patch (docs/ARCHITECTURE.md); the output is
    linear (no squashing), so completed depths may leave the input's range.

    Parameters
    ----------
    width : int
        Channels at full resolution; level k has ``width * 2**k``.
    levels : int
        Number of 2x downsamplings; P must be a multiple of ``2**levels``.
    embed : int
        Channels of the embedded depth pyramid at every scale.
    """

    def __init__(self, width: int = 16, levels: int = 3, embed: int = 16):
        super().__init__()
        check_positive_ints(width=width, levels=levels, embed=embed)
        self.config = {"width": width, "levels": levels, "embed": embed}
        self.levels = levels
        self.size_multiple = 2**levels
        chans = [width * 2**k for k in range(levels + 1)]
        # depth_pyramid's (mean valid depth, valid fraction) at each scale, to ``embed`` channels.
        self.embed = nn.ModuleList(conv_bn_relu(2, embed, kernel=1) for _ in range(levels + 1))
        self.stem = conv_bn_relu(4, chans[0])
        self.enc = nn.ModuleList(conv_bn_relu(chans[k], chans[k]) for k in range(levels))
        self.down = nn.ModuleList(conv_bn_relu(chans[k], chans[k + 1], stride=2) for k in range(levels))
        self.bottleneck = double_conv(chans[levels] + embed, chans[levels])
        self.up = nn.ModuleList(conv_bn_relu(chans[k + 1], chans[k], kernel=1) for k in range(levels))
        self.dec = nn.ModuleList(double_conv(2 * chans[k] + embed, chans[k]) for k in range(levels))
        self.head = nn.Sequential(conv_bn_relu(chans[0], chans[0]), nn.Conv2d(chans[0], 1, 1))

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        pyramid = [embed(level) for embed, level in zip(self.embed, depth_pyramid(depth, self.levels), strict=True)]
        x = self.stem(torch.cat([rgb, depth], dim=1))
        skips = []
        for enc, down in zip(self.enc, self.down, strict=True):
            x = enc(x)
            skips.append(x)
            x = down(x)
        x = self.bottleneck(torch.cat([x, pyramid[self.levels]], dim=1))
        for k in reversed(range(self.levels)):
            x = self.up[k](F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False))
            x = self.dec[k](torch.cat([x, skips[k], pyramid[k]], dim=1))
        return self.head(x)
