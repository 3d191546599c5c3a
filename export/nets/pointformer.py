"""Stage 2 with the Pointformer embedding and Point Pooling (the decoders: export/nets/stage2.py)."""

from __future__ import annotations

import math

import torch
from torch import nn

from export.nets.normals import check_positive_ints
from export.nets.stage2 import NUM_POINT_FEATURES, Stage2Net, mlp
from transnet_infer.categories import CATEGORIES
from transnet_infer.errors import InputError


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


class PointformerNet(Stage2Net):
    """Stage 2 with the Pointformer embedding: (points (B, N, 10), xyz (B, N, 3), category (B, C))
    -> the six outputs of ``STAGE2_OUTPUTS`` (docs/ARCHITECTURE.md, "Stage 2 graph").

    Every point attends to every other (no positional encoding: the net is invariant to the order
    of the points); Point Pooling (per-point MLP, max over points) gives the global feature.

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

    embedding = "pointformer"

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
        self.lift = nn.Sequential(nn.Linear(point_dim, dim), nn.GELU(), nn.Linear(dim, dim))
        self.blocks = nn.ModuleList(_TransformerBlock(dim, heads, ffn_mult) for _ in range(blocks))
        self.norm = nn.LayerNorm(dim)
        self.pool = mlp([dim, global_dim, global_dim])
        self._add_decoders(dim, global_dim, decoder_dim, num_categories)

    def embed(self, points: torch.Tensor, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feat = self.lift(points)
        for block in self.blocks:
            feat = block(feat)
        feat = self.norm(feat)
        return feat, self.pool(feat).amax(dim=1)
