"""Stage 2: Pointformer embedding, Point Pooling, and the four pose/size decoders."""

from __future__ import annotations

import math

import torch
from torch import nn

from export.nets.normals import check_positive_ints, safe_normalize
from transnet_infer.categories import CATEGORIES
from transnet_infer.errors import InputError

STAGE2_INPUTS = ("points", "xyz", "category")
STAGE2_OUTPUTS = ("t_res", "z_axis", "z_conf", "x_axis", "x_conf", "s_res")
NUM_POINT_FEATURES = 10


def _mlp(dims: list[int]) -> nn.Sequential:
    """Per-point (shared, 1x1) MLP: Linear + ReLU after every layer."""
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class _SelfAttention(nn.Module):
    """Multi-head self-attention over all points, written as matmul + softmax so that it exports
    to plain ONNX MatMul/Softmax with dynamic B and N."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise InputError("heads", f"dim ({dim}) must be a multiple of heads ({heads})")
        self.heads = heads
        self.head_dim = dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # (B, N, 3 * dim) -> 3 x (B, heads, N, head_dim)
        q, k, v = self.qkv(x).unflatten(-1, (3, self.heads, self.head_dim)).permute(2, 0, 3, 1, 4)
        attn = torch.softmax(q @ k.transpose(-1, -2) * (1.0 / math.sqrt(self.head_dim)), dim=-1)
        return self.proj((attn @ v).transpose(1, 2).flatten(-2))


class _TransformerBlock(nn.Module):
    """Pre-norm transformer block: x + MHSA(LN(x)), then x + FFN(LN(x))."""

    def __init__(self, dim: int, heads: int, ffn_mult: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = _SelfAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_mult * dim), nn.GELU(), nn.Linear(ffn_mult * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.ffn(self.norm2(x))


class _PointDecoder(nn.Module):
    """Shared per-point MLP, max over points, then a linear output layer.

    Its input is, per point, [per-point feature, per-instance feature, extra] (the per-instance
    part: global feature and one-hot category, the same for every point; ``extra``: xyz for the
    translation decoder). The first layer is one Linear on that concatenation, but computed in two
    parts: the per-instance columns once per instance, added to the per-point product, which
    leaves out (global_dim + categories) / in_dim of the first layer's multiply-adds (262 of 390
    channels, 9.4 % of stage 2's) with the same weights and the same answer to float rounding.

    The max is taken over hidden features, not over the regressed values: a max of the answers
    themselves would bias every output upward.
    """

    def __init__(self, in_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.mlp = _mlp([in_dim, hidden, hidden])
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


class PointformerNet(nn.Module):
    """Stage 2: (points (B, N, 10), xyz (B, N, 3), category (B, C)) -> the six outputs of
    ``STAGE2_OUTPUTS`` (docs/ARCHITECTURE.md, "Stage 2 graph").

    Parameters
    ----------
    dim : int
        Width of the per-point features in the transformer.
    blocks : int
        Number of transformer blocks (L).
    heads : int
        Attention heads; ``dim`` must be a multiple.
    ffn_mult : int
        Hidden width of each block's feed-forward net, as a multiple of ``dim``.
    global_dim : int
        Width of the pooled global feature.
    decoder_dim : int
        Hidden width of each decoder.
    num_categories : int
        Length of the one-hot input; the category table of docs/SPEC.md §2.1 has 6.
    point_dim : int
        Features per point that reach the transformer: the graph's 10, or more when a wrapper
        derives features of its own from them first (``export.nets.point_inputs``).
    """

    def __init__(
        self,
        dim: int = 128,
        blocks: int = 4,
        heads: int = 4,
        ffn_mult: int = 2,
        global_dim: int = 256,
        decoder_dim: int = 128,
        num_categories: int = len(CATEGORIES),
        point_dim: int = NUM_POINT_FEATURES,
    ):
        super().__init__()
        check_positive_ints(
            dim=dim, blocks=blocks, heads=heads, ffn_mult=ffn_mult, global_dim=global_dim,
            decoder_dim=decoder_dim, num_categories=num_categories, point_dim=point_dim,
        )
        self.config = {
            "dim": dim, "blocks": blocks, "heads": heads, "ffn_mult": ffn_mult,
            "global_dim": global_dim, "decoder_dim": decoder_dim, "num_categories": num_categories,
        }
        # Recorded only when it differs, so that checkpoints of 10-feature nets keep their config.
        if point_dim != NUM_POINT_FEATURES:
            self.config["point_dim"] = point_dim
        self.num_categories = num_categories
        self.lift = nn.Sequential(nn.Linear(point_dim, dim), nn.GELU(), nn.Linear(dim, dim))
        self.blocks = nn.ModuleList(_TransformerBlock(dim, heads, ffn_mult) for _ in range(blocks))
        self.norm = nn.LayerNorm(dim)
        self.pool = _mlp([dim, global_dim, global_dim])
        dec_in = dim + global_dim + num_categories
        self.t_dec = _PointDecoder(dec_in + 3, decoder_dim, 3)
        self.z_dec = _PointDecoder(dec_in, decoder_dim, 4)
        self.x_dec = _PointDecoder(dec_in, decoder_dim, 4)
        self.s_dec = _PointDecoder(dec_in, decoder_dim, 3)

    @classmethod
    def from_config(cls, config: dict) -> PointformerNet:
        """Rebuild from ``.config`` (as stored in a checkpoint)."""
        return cls(**config)

    def forward(
        self, points: torch.Tensor, xyz: torch.Tensor, category: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        feat = self.lift(points)
        for block in self.blocks:
            feat = block(feat)
        feat = self.norm(feat)
        glob = self.pool(feat).amax(dim=1)
        # Each decoder's input per point is [feat, glob, category] (+ xyz for t): the per-instance
        # part [glob, category] enters once per instance (_PointDecoder).
        instance = torch.cat([glob, category], dim=-1)
        z_axis, z_conf = _axis_and_confidence(self.z_dec(feat, instance))
        x_axis, x_conf = _axis_and_confidence(self.x_dec(feat, instance))
        t_res = self.t_dec(feat, instance, xyz)
        return t_res, z_axis, z_conf, x_axis, x_conf, self.s_dec(feat, instance)
