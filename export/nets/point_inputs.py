"""Per-instance normalisation of the generalized point cloud, inside the stage-2 graph.

The graph's inputs stay the runtime's (docs/SPEC.md §6: points (B, N, 10) in the manifest's
feature order, xyz (B, N, 3) centred on the points' mean); a stage 2 trained with this module
in front of its transformer exports it as part of the graph, so the runtime needs no change and
cannot drift from training.

Why: in metres and raw ray directions the shape of one instance spans a tiny range (a few
centimetres of depth, a few degrees of rays) beside large offsets shared by all its points, so
the shape that fixes the x axis is a small signal in the inputs. Per instance it is rescaled to
unit spread; the offsets and the scale that the normalisation removes are passed alongside, so
no information is lost (the size decoder needs the metric scale, the rotation the viewing
direction).
"""

from __future__ import annotations

import torch
from torch import nn

# Channels of the 10 input features (docs/SPEC.md §6: r g b depth nx ny nz rx ry rz).
_RGB, _NORMALS, _RAYS = slice(0, 3), slice(4, 7), slice(7, 10)
# Output: rgb 3, depth 1, normals 3, rays 3 (the input's order, depth and rays normalised), then
# xyz / s 3, the mean ray 3, log s 1.
NORMALIZED_DIM = 17
# Floors of the spreads: a one-point instance (or a masked-out channel) divides by these, not 0.
MIN_RADIUS_M = 1e-3
MIN_RAY_SPREAD = 1e-6


class InstanceNormalizedInputs(nn.Module):
    """(points (B, N, 10), xyz (B, N, 3)) -> (B, N, 17) per-instance normalised features.

    With s the RMS radius of the centred points (at least ``MIN_RADIUS_M``):

    - depth -> ``xyz_z / s``: the depth minus its mean over the instance, in units of s (xyz is
      centred on the mean, and its z is the depth);
    - rays -> ``(ray - mean ray) / spread``, spread the RMS length of the centred rays, one
      scalar per instance so that the aspect of the silhouette survives;
    - added: ``xyz / s``, the mean ray (the viewing direction), and ``log s`` (metres).

    RGB and normals pass unchanged.
    """

    def forward(self, points: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        radius = torch.sqrt((xyz * xyz).sum(dim=-1, keepdim=True).mean(dim=1, keepdim=True))
        radius = torch.clamp(radius, min=MIN_RADIUS_M)
        rays = points[..., _RAYS]
        mean_ray = rays.mean(dim=1, keepdim=True)
        centred = rays - mean_ray
        spread = torch.sqrt((centred * centred).sum(dim=-1, keepdim=True).mean(dim=1, keepdim=True))
        spread = torch.clamp(spread, min=MIN_RAY_SPREAD)
        n = points.shape[1]
        return torch.cat([
            points[..., _RGB], xyz[..., 2:3] / radius, points[..., _NORMALS], centred / spread,
            xyz / radius, mean_ray.expand(-1, n, -1), torch.log(radius).expand(-1, n, -1),
        ], dim=-1)
