"""The handle net: the azimuth of an instance's x about its z, read from its upright silhouette.

Input: the mask as ``transnet_infer.pipeline.silhouette.upright_view`` gives it, (B, 1, S, S),
and the view vector (B, 2 + C): the sine of the elevation, the square's half-side in units of
``length_scale`` metres, then the one-hot of the instance's category among the C the net serves
(none when it serves one). Output: scores of ``bins`` equal azimuth bins (B, bins), the first
centred on the view's forward direction.
"""

from __future__ import annotations

import torch
from torch import nn

from transnet_infer.errors import InputError

SILHOUETTE_INPUTS = ("mask", "view")
SILHOUETTE_OUTPUTS = ("azimuth_logits",)
VIEW_NUMBERS = 2  # the view vector's entries before the category one-hot


def _block(c_in: int, c_out: int) -> nn.Sequential:
    """Two 3x3 convolutions, the first halving the resolution."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
    )


class SilhouetteNet(nn.Module):
    """A small CNN over the upright silhouette, the view's numbers joined before the classifier.

    Parameters
    ----------
    size : int
        Side S of the square view; a multiple of 16 (four halvings down to S / 16).
    bins : int
        Azimuth bins of the output.
    width : int
        Channels of the first block (doubled twice, then kept).
    categories : int
        Length of the category one-hot at the end of the view vector (0: one category, none).
    """

    def __init__(self, size: int = 64, bins: int = 72, width: int = 24, categories: int = 0):
        super().__init__()
        for name, value, low in (("size", size, 16), ("bins", bins, 4), ("width", width, 1),
                                 ("categories", categories, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputError(name, f"must be an integer >= {low}, got {value!r}")
        if size % 16:
            raise InputError("size", f"must be a multiple of 16, got {size}")
        self.config = {"size": size, "bins": bins, "width": width, "categories": categories}
        self.view_features = VIEW_NUMBERS + categories
        w = width
        self.features = nn.Sequential(_block(1, w), _block(w, 2 * w), _block(2 * w, 4 * w), _block(4 * w, 4 * w))
        flat = 4 * w * (size // 16) ** 2
        self.view = nn.Sequential(nn.Linear(self.view_features, 32), nn.ReLU(inplace=True))
        self.head = nn.Sequential(nn.Linear(flat + 32, 256), nn.ReLU(inplace=True), nn.Dropout(0.1),
                                  nn.Linear(256, bins))

    @classmethod
    def from_config(cls, config: dict) -> SilhouetteNet:
        return cls(**config)

    def forward(self, mask: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
        f = self.features(mask).flatten(1)
        return self.head(torch.cat([f, self.view(view)], dim=1))
