"""The stage-1 graph: depth completion and normal estimation in one module (one ONNX call)."""

from __future__ import annotations

import torch
from torch import nn

from export.nets.depth import DepthNet
from export.nets.normals import NormalNet

STAGE1_INPUTS = ("rgb", "depth")
STAGE1_OUTPUTS = ("depth_out", "normals")


class Stage1Net(nn.Module):
    """(rgb (B, 3, P, P), depth (B, 1, P, P)) -> (depth_out (B, 1, P, P), normals (B, 3, P, P)).

    Inputs and outputs as in docs/ARCHITECTURE.md, "Stage 1 graph".

    Parameters
    ----------
    depth_net : DepthNet
        Sees RGB and depth.
    normal_net : NormalNet
        Sees RGB only.
    """

    def __init__(self, depth_net: DepthNet, normal_net: NormalNet):
        super().__init__()
        self.depth_net = depth_net
        self.normal_net = normal_net
        self.config = {"depth": dict(depth_net.config), "normals": dict(normal_net.config)}
        # Both nets must divide the patch evenly; the larger power of two covers both.
        self.size_multiple = max(depth_net.size_multiple, normal_net.size_multiple)

    @classmethod
    def from_config(cls, config: dict) -> Stage1Net:
        """Rebuild from ``.config`` (as stored in a checkpoint)."""
        return cls(DepthNet(**config["depth"]), NormalNet(**config["normals"]))

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.depth_net(rgb, depth), self.normal_net(rgb)
