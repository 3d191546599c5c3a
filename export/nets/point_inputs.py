"""What of the generalized point cloud reaches the stage-2 net, inside the exported graph: the
feature sets (a variant zeroes the features it leaves out) and the per-instance normalisation,
both applied by ``MaskedStage2``, the module that is exported around the net.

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

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from export.nets.stage2 import Stage2Net
from transnet_infer.errors import InputError
from transnet_infer.pipeline.points import POINT_FEATURES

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


# ---------------------------------------------------------------- feature sets and the exported module

FEATURE_SETS: Mapping[str, tuple[str, ...]] = {
    "full": POINT_FEATURES,
    # The generalized point cloud without the estimated normals.
    "no_normals": ("r", "g", "b", "depth", "rx", "ry", "rz"),
    # Completed depth and rays only: the back-projected point cloud (depth * ray / ray_z), standing
    # in for an opaque-object method fed with completed depth.
    "depth_only": ("depth", "rx", "ry", "rz"),
}


def feature_mask(active: Sequence[str]) -> np.ndarray:
    """(10,) float32: 1 for the active point features (``POINT_FEATURES`` order), else 0."""
    unknown = sorted(set(active) - set(POINT_FEATURES))
    if unknown or not active:
        raise InputError("features", f"must be a non-empty subset of {POINT_FEATURES}, got {list(active)}")
    return np.array([f in active for f in POINT_FEATURES], np.float32)


# How the point features reach the transformer: as the graph receives them, or normalised per
# instance in the graph (export.nets.point_inputs).
INPUT_NORMS = ("none", "instance")


class MaskedStage2(nn.Module):
    """A stage-2 net whose inactive point features are zeroed, and with ``input_norm``
    "instance" normalised per instance: (points, xyz, category) -> the six stage-2 outputs.
    Exported as is, so the graph applies the same mask and normalisation."""

    def __init__(self, net: Stage2Net, active: Sequence[str], input_norm: str = "none"):
        super().__init__()
        if input_norm not in INPUT_NORMS:
            raise InputError("input_norm", f"must be one of {INPUT_NORMS}, got {input_norm!r}")
        expected = NORMALIZED_DIM if input_norm == "instance" else len(POINT_FEATURES)
        if net.config.get("point_dim", len(POINT_FEATURES)) != expected:
            raise InputError("input_norm", f"{input_norm!r} feeds the net {expected} features per point, the net "
                                           f"takes {net.config.get('point_dim', len(POINT_FEATURES))}")
        self.net = net
        self.active = tuple(f for f in POINT_FEATURES if f in active)
        self.input_norm = input_norm
        self.normalize = InstanceNormalizedInputs() if input_norm == "instance" else None
        self.register_buffer("feature_mask", torch.from_numpy(feature_mask(active)))

    def forward(self, points: torch.Tensor, xyz: torch.Tensor, category: torch.Tensor):
        points = points * self.feature_mask
        if self.normalize is not None:
            points = self.normalize(points, xyz)
        return self.net(points, xyz, category)


def masked_for_export(net: Stage2Net, active: Sequence[str], input_norm: str = "none") -> nn.Module:
    """The module to export: the net itself when every feature is active and the inputs are not
    normalised, else ``MaskedStage2``."""
    if tuple(active) == POINT_FEATURES and input_norm == "none":
        return net
    return MaskedStage2(net, active, input_norm).eval()
