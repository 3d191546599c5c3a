"""Surface-normal network of stage 1: a U-Net on RGB only, unit normals out.

Also holds the building blocks the other networks share: ``conv_bn_relu``, ``double_conv`` and
``safe_normalize``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from transnet_infer.errors import InputError

NORMALIZE_EPS = 1e-6


def safe_normalize(x: torch.Tensor, dim: int, eps: float = NORMALIZE_EPS) -> torch.Tensor:
    """Scale vectors along ``dim`` to unit length, mapping the zero vector to zero.

    Parameters
    ----------
    x : torch.Tensor
        Vectors along axis ``dim``.
    dim : int
        The vector axis.
    eps : float
        Regulariser: ``x / sqrt(|x|^2 + eps^2)``. Unlike dividing by ``max(|x|, eps)`` the
        expression is smooth, so its gradient is finite at zero as well.

    Returns
    -------
    torch.Tensor
        Same shape as ``x``; unit vectors to about ``(eps / |x|)^2`` relative, 0 where ``x = 0``.
    """
    return x * torch.rsqrt((x * x).sum(dim=dim, keepdim=True) + eps * eps)


def conv_bn_relu(in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    """Convolution (no bias: BatchNorm has one), BatchNorm, ReLU; 'same' padding."""
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(out_ch),
        nn.ReLU(inplace=True),
    )


def check_positive_ints(**values: int) -> None:
    """Raise InputError naming the first argument that is not a positive integer."""
    for name, value in values.items():
        if value < 1:
            raise InputError(name, f"must be a positive integer, got {value}")


def double_conv(in_ch: int, out_ch: int) -> nn.Sequential:
    """Two 3x3 ``conv_bn_relu``, ``in_ch`` -> ``out_ch`` -> ``out_ch``."""
    return nn.Sequential(conv_bn_relu(in_ch, out_ch), conv_bn_relu(out_ch, out_ch))


class NormalNet(nn.Module):
    """U-Net from normalised RGB (B, 3, P, P) to unit normals (B, 3, P, P).

    Normals are in the camera frame and, by training, point toward the camera (docs/SPEC.md §1.6); the net
    sees no rays, so the orientation is learned from the ground truth, not enforced.

    Parameters
    ----------
    width : int
        Channels at full resolution; level k has ``width * 2**k``.
    levels : int
        Number of 2x downsamplings; P must be a multiple of ``2**levels``.
    """

    def __init__(self, width: int = 16, levels: int = 3):
        super().__init__()
        check_positive_ints(width=width, levels=levels)
        self.config = {"width": width, "levels": levels}
        self.size_multiple = 2**levels
        chans = [width * 2**k for k in range(levels + 1)]
        self.enc = nn.ModuleList(
            [double_conv(3, chans[0])] + [double_conv(chans[k], chans[k + 1]) for k in range(levels)]
        )
        self.up = nn.ModuleList(conv_bn_relu(chans[k + 1], chans[k], kernel=1) for k in range(levels))
        self.dec = nn.ModuleList(double_conv(2 * chans[k], chans[k]) for k in range(levels))
        self.head = nn.Conv2d(chans[0], 3, 1)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        skips = [self.enc[0](rgb)]
        for block in self.enc[1:]:
            skips.append(block(F.max_pool2d(skips[-1], 2)))
        x = skips.pop()
        for k in reversed(range(len(self.dec))):
            x = self.up[k](F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False))
            x = self.dec[k](torch.cat([x, skips[k]], dim=1))
        return safe_normalize(self.head(x), dim=1)
