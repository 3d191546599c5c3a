"""Depth-completion network of stage 1, after TransCG's DFNet.

An encoder-decoder of dense blocks (BatchNorm, ReLU) on RGB + normalised raw depth. At every
decoder scale the raw depth, pooled to that scale, is concatenated again, so fine decoder layers
see the measured depth directly instead of only what survived the bottleneck.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from export.nets.normals import check_positive_ints, conv_bn_relu

_VALID_EPS = 1e-6


class _DenseBlock(nn.Module):
    """``layers`` 3x3 convolutions, each seeing the concatenation of all earlier outputs;
    a 1x1 convolution fuses everything to ``out_ch``."""

    def __init__(self, in_ch: int, out_ch: int, growth: int, layers: int):
        super().__init__()
        self.layers = nn.ModuleList(conv_bn_relu(in_ch + k * growth, growth) for k in range(layers))
        self.fuse = conv_bn_relu(in_ch + layers * growth, out_ch, kernel=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = [x]
        for layer in self.layers:
            feats.append(layer(torch.cat(feats, dim=1)))
        return self.fuse(torch.cat(feats, dim=1))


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
    dense_layers : int
        Convolutions per dense block; each adds ``width * 2**k / 2`` channels at level k.
    """

    def __init__(self, width: int = 8, levels: int = 4, dense_layers: int = 3):
        super().__init__()
        check_positive_ints(width=width, levels=levels, dense_layers=dense_layers)
        self.config = {"width": width, "levels": levels, "dense_layers": dense_layers}
        self.levels = levels
        self.size_multiple = 2**levels
        chans = [width * 2**k for k in range(levels + 1)]

        def dense(in_ch: int, k: int) -> _DenseBlock:
            return _DenseBlock(in_ch, chans[k], max(chans[k] // 2, 1), dense_layers)

        self.stem = conv_bn_relu(4, chans[0])
        self.enc = nn.ModuleList(dense(chans[k], k) for k in range(levels))
        self.down = nn.ModuleList(conv_bn_relu(chans[k], chans[k + 1], stride=2) for k in range(levels))
        # +2: the pooled depth and valid fraction of depth_pyramid, at every scale below.
        self.bottleneck = dense(chans[levels] + 2, levels)
        self.up = nn.ModuleList(conv_bn_relu(chans[k + 1], chans[k], kernel=1) for k in range(levels))
        self.dec = nn.ModuleList(dense(2 * chans[k] + 2, k) for k in range(levels))
        self.head = nn.Sequential(conv_bn_relu(chans[0], chans[0]), nn.Conv2d(chans[0], 1, 1))

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        pyramid = depth_pyramid(depth, self.levels)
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
