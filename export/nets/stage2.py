"""Stage 2's graph interface and what its embeddings share: Point Pooling's MLP, the four
pose/size decoders and the forward pass around them.

A stage-2 net is a ``Stage2Net``: its embedding turns (points (B, N, F), xyz (B, N, 3)) into
per-point features (B, N, D) and one global feature per instance (B, G); the decoders, the same
for every embedding, turn those and the one-hot category into the six outputs of
``STAGE2_OUTPUTS`` (docs/ARCHITECTURE.md, "Stage 2 graph"). ``PointformerNet``
(export/nets/pointformer.py) and ``GCN3DNet`` (export/nets/gcn.py) are the two embeddings.
"""

from __future__ import annotations

import torch
from torch import nn

from export.nets.normals import safe_normalize

STAGE2_INPUTS = ("points", "xyz", "category")
STAGE2_OUTPUTS = ("t_res", "z_axis", "z_conf", "x_axis", "x_conf", "s_res")
NUM_POINT_FEATURES = 10


def mlp(dims: list[int]) -> nn.Sequential:
    """Per-point (shared, 1x1) MLP: Linear + ReLU after every layer."""
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class PointDecoder(nn.Module):
    """Shared per-point MLP, max over points, then a linear output layer.

    Its input is, per point, [per-point feature, per-instance feature, extra] (the per-instance
    part: global feature and one-hot category, the same for every point; ``extra``: xyz for the
    translation decoder). The first layer is one Linear on that concatenation, but computed in two
    parts: the per-instance columns once per instance, added to the per-point product, which
    leaves out (global_dim + categories) / in_dim of the first layer's multiply-adds (262 of 390
    channels, 9.4 % of the Pointformer stage 2's) with the same weights and the same answer to
    float rounding.

    The max is taken over hidden features, not over the regressed values: a max of the answers
    themselves would bias every output upward.
    """

    def __init__(self, in_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.mlp = mlp([in_dim, hidden, hidden])
        self.out = nn.Linear(hidden, out_dim)

    def forward(self, point: torch.Tensor, instance: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        first: nn.Linear = self.mlp[0]
        d, e = point.shape[-1], instance.shape[-1]
        w = first.weight
        h = point @ w[:, :d].T
        if extra is not None:
            h = h + extra @ w[:, d + e :].T
        # (B, hidden) once per instance, broadcast over the N points.
        h = h + (instance @ w[:, d : d + e].T + first.bias).unsqueeze(1)
        return self.out(self.mlp[1:](h).amax(dim=1))


def _axis_and_confidence(raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return safe_normalize(raw[:, :3], dim=1), torch.sigmoid(raw[:, 3:4])


class Stage2Net(nn.Module):
    """(points (B, N, F), xyz (B, N, 3), category (B, C)) -> the six outputs of ``STAGE2_OUTPUTS``.

    A subclass builds its embedding, then calls ``_add_decoders`` (in that order: the
    initialisation draws from torch's generator in the order the modules are made), and
    implements ``embed``. Its ``config`` holds its constructor arguments, plus ``embedding``
    (the key of ``export.nets.STAGE2_NETS``) for every embedding but the Pointformer, so that the
    checkpoints written before there was a choice still rebuild.
    """

    embedding: str

    def _add_decoders(self, point_dim: int, global_dim: int, decoder_dim: int, num_categories: int) -> None:
        """The four decoders on [per-point feature (point_dim), global feature, one-hot] (+ xyz for t)."""
        self.num_categories = num_categories
        dec_in = point_dim + global_dim + num_categories
        self.t_dec = PointDecoder(dec_in + 3, decoder_dim, 3)
        self.z_dec = PointDecoder(dec_in, decoder_dim, 4)
        self.x_dec = PointDecoder(dec_in, decoder_dim, 4)
        self.s_dec = PointDecoder(dec_in, decoder_dim, 3)

    @classmethod
    def from_config(cls, config: dict) -> Stage2Net:
        """Rebuild from ``.config`` (as stored in a checkpoint)."""
        return cls(**{k: v for k, v in config.items() if k != "embedding"})

    def embed(self, points: torch.Tensor, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(per-point features (B, N, point_dim), global feature (B, global_dim))."""
        raise NotImplementedError

    def forward(
        self, points: torch.Tensor, xyz: torch.Tensor, category: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        feat, glob = self.embed(points, xyz)
        # Each decoder's input per point is [feat, glob, category] (+ xyz for t): the per-instance
        # part [glob, category] enters once per instance (PointDecoder).
        instance = torch.cat([glob, category], dim=-1)
        z_axis, z_conf = _axis_and_confidence(self.z_dec(feat, instance))
        x_axis, x_conf = _axis_and_confidence(self.x_dec(feat, instance))
        t_res = self.t_dec(feat, instance, xyz)
        return t_res, z_axis, z_conf, x_axis, x_conf, self.s_dec(feat, instance)
