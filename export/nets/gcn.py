"""Stage 2 with a 3D-GCN embedding (Lin et al., CVPR 2020, "Convolution in the Cloud: Learning
Deformable Kernels in 3D Graph Convolution Networks"), written from the paper.

The graph joins each point to its k nearest neighbours in xyz. A 3D graph convolution kernel has
a centre and S support directions k_s, learnable and its own for every output channel; a point
n with features f_n and neighbours m gets, per output channel,

    out_n = <w_c, f_n> + sum_s max_m relu(cos(p_m - p_n, k_s)) <w_s, f_m>

so each support looks for the neighbour that best combines lying in its direction with a
strong response. Only directions enter, never distances: the kernel does not change when a
neighbourhood is shifted or scaled. Graph max pooling gives every point the channel-wise max over
itself and its nearest neighbours, then keeps a subset of the points.

The encoder follows GPV-Pose's use of 3D-GCN: convolutions at full resolution, pool, more at a
quarter of the points, pool, one more (``widths`` gives the levels); the per-point features are
every layer's output, those of the coarse levels carried back to each point from its nearest
coarse point, and the global feature is the max of the last layer over its points. The same
decoders as the Pointformer's turn them into the pose (export/nets/stage2.py).

Export: the k-NN is pairwise squared distances by MatMul, then TopK and Gather, with dynamic B
and N. The pooling keeps every ``pool_stride``-th point, a plain Slice: the stage-2 points arrive
in random order (``points.sample_indices`` draws them in random order, at training and at
inference), so the slice is a uniformly random subset, as the paper's random subsampling, but
deterministic, the same in torch and in the graph. Farthest-point sampling would spread the kept
points more evenly but is a sequential loop; random draws inside the graph would make inference
non-deterministic. What this costs: the net is not invariant to the order of the points (which
points survive a pooling depends on it), only to orders that keep the surviving positions.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from export.nets.normals import check_positive_ints
from export.nets.stage2 import NUM_POINT_FEATURES, Stage2Net
from transnet_infer.categories import CATEGORIES
from transnet_infer.errors import InputError


def knn(query: torch.Tensor, points: torch.Tensor, k: int, exclude_self: bool = False) -> torch.Tensor:
    """Indices of the k nearest ``points`` of every query point, nearest first.

    Squared distances come from one matrix product, ``|q|^2 - 2 q.p + |p|^2`` (MatMul, then
    TopK in the graph); the stage-2 xyz are centred on their mean, so the expansion loses no
    precision to a large common offset. Autocast is off for them: in bf16, with its 8-bit
    mantissa, neighbours a few per cent apart would tie or swap. Equal distances may come in
    either order.

    Parameters
    ----------
    query : (B, M, 3) tensor
    points : (B, N, 3) tensor
    k : int
        Neighbours per query point.
    exclude_self : bool
        ``query`` is ``points`` and a point ranks after all the others: it is its own neighbour
        only when k = N (a copy of it at the same place is an ordinary neighbour).

    Returns
    -------
    (B, M, k) int64 tensor
        Indices into the N points.

    Raises
    ------
    InputError
        If k > N; checked in eager mode, in the graph TopK fails instead.
    """
    n = points.shape[1]
    if not torch.compiler.is_exporting() and k > n:
        raise InputError("k", f"{k} neighbours asked among {n} points")
    with torch.autocast(query.device.type, enabled=False):
        dist = ((query * query).sum(-1, keepdim=True) - 2.0 * query @ points.transpose(1, 2)
                + (points * points).sum(-1).unsqueeze(1))
        if exclude_self:
            ids = torch.arange(n, device=points.device)
            dist = dist.masked_fill(ids.unsqueeze(1) == ids.unsqueeze(0), float("inf"))
        return dist.topk(k, dim=-1, largest=False).indices


def gather_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, N, C) features at (B, M, K) indices -> (B, M, K, C), as one Gather over B x N rows.

    ``index_select``, not indexing: its gradient is an ``index_add``, faster on the CPU than the
    accumulating ``index_put`` of indexing's gradient.
    """
    b, n, c = x.shape
    offset = (torch.arange(b, device=idx.device) * n).view(b, 1, 1)
    rows = torch.index_select(x.reshape(b * n, c), 0, (idx + offset).flatten())
    return rows.view(b, idx.shape[1], idx.shape[2], c)


# |v|^2 below this is a zero vector (a neighbour at the point's own place: a copy of it, or itself).
_MIN_SQUARED_NORM = 1e-12


def unit_vectors(v: torch.Tensor, dim: int) -> torch.Tensor:
    """``v / |v|`` along ``dim``, the zero vector kept 0.

    Not ``safe_normalize``'s ``v / sqrt(|v|^2 + eps^2)``: the ONNX exporter's optimiser takes an
    addition of 1e-12 for an ``x + 0`` (its tolerance is 1e-8) and drops it, which turns the zero
    direction toward a copy of a point (the sampler repeats pixels of small instances) into NaN
    in the graph. A floor under the squared norm survives the export.
    """
    return v * torch.rsqrt(torch.clamp((v * v).sum(dim=dim, keepdim=True), min=_MIN_SQUARED_NORM))


def neighbour_directions(xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, N, K, 3) unit vectors from each point to its neighbours (0 toward a copy of itself)."""
    return unit_vectors(gather_points(xyz, idx) - xyz.unsqueeze(2), dim=-1)


class GraphConv(nn.Module):
    """3D graph convolution (the formula in the module docstring): (B, N, in_dim) features, their
    (B, N, K, 3) neighbour directions and (B, N, K) neighbour indices -> (B, N, out_dim).

    The cosine is clamped at 0 so that a support takes evidence only from the neighbours on its
    side: without it, a neighbour opposite the support with a negative response would score like
    one along it with a positive response. No bias: a LayerNorm, with its own shift, follows every
    convolution in ``GCN3DNet``.
    """

    def __init__(self, in_dim: int, out_dim: int, supports: int):
        super().__init__()
        check_positive_ints(in_dim=in_dim, out_dim=out_dim, supports=supports)
        self.out_dim = out_dim
        self.centre = nn.Linear(in_dim, out_dim, bias=False)
        # Columns [support 1 (out_dim) | ... | support S].
        self.support = nn.Linear(in_dim, supports * out_dim, bias=False)
        # Normal draws: directions uniform on the sphere (only the direction of k_s matters).
        self.directions = nn.Parameter(torch.randn(3, supports * out_dim))

    def forward(self, x: torch.Tensor, directions: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        theta = torch.relu(directions @ unit_vectors(self.directions, dim=0))  # (B, N, K, S * out)
        # max over the neighbours (max, not amax: its gradient is one scatter, not a mask of ties)
        response = (theta * gather_points(self.support(x), idx)).max(dim=2).values
        return self.centre(x) + response.unflatten(-1, (-1, self.out_dim)).sum(dim=-2)  # sum over the supports


def graph_max_pool(x: torch.Tensor, idx: torch.Tensor, stride: int) -> torch.Tensor:
    """Channel-wise max of every point's features and its neighbours' (B, N, K indices), then every
    ``stride``-th point: (B, N, C) -> (B, ceil(N / stride), C)."""
    pooled = torch.maximum(x, gather_points(x, idx).max(dim=2).values)
    return pooled[:, ::stride]


class _ConvBlock(nn.Module):
    """GraphConv, LayerNorm, ReLU."""

    def __init__(self, in_dim: int, out_dim: int, supports: int):
        super().__init__()
        self.conv = GraphConv(in_dim, out_dim, supports)
        self.norm = nn.LayerNorm(out_dim)

    def forward(self, x: torch.Tensor, directions: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.norm(self.conv(x, directions, idx)))


class GCN3DNet(Stage2Net):
    """Stage 2 with the 3D-GCN embedding: (points (B, N, 10), xyz (B, N, 3), category (B, C)) ->
    the six outputs of ``STAGE2_OUTPUTS``, the same interface as ``PointformerNet``.

    The point features are the per-point signal; the neighbourhoods and directions come from xyz.

    Parameters
    ----------
    widths : sequence of sequences of int
        Output widths of the convolutions, one sequence per level; a graph max pooling comes
        between two levels. The per-point feature is their concatenation (sum of all widths), the
        global feature the last width.
    neighbours : int
        k of the convolutions' k-NN graph, rebuilt at every level; a level of k points or fewer
        (a small N) joins every point to all the others, and a lone point to itself (it has no
        direction, so its supports see nothing).
    supports : int
        Support directions per kernel (S).
    pool_neighbours : int
        Neighbours that a pooling takes the max over (besides the point itself): the nearest of
        the convolutions' ``neighbours``, so at most that many.
    pool_stride : int
        A pooling keeps every ``pool_stride``-th point.
    decoder_dim : int
        Hidden width of each decoder.
    num_categories : int
        Length of the one-hot input; the category table of docs/SPEC.md §2.1 has 6.
    point_dim : int
        Features per point: the graph's 10, or more when a wrapper derives features of its own
        from them first (``export.nets.point_inputs``).
    """

    embedding = "gcn"

    def __init__(
        self,
        widths: Sequence[Sequence[int]] = ((64, 64), (128, 128), (256,)),
        neighbours: int = 10,
        supports: int = 7,
        pool_neighbours: int = 4,
        pool_stride: int = 4,
        decoder_dim: int = 128,
        num_categories: int = len(CATEGORIES),
        point_dim: int = NUM_POINT_FEATURES,
    ):
        super().__init__()
        check_positive_ints(neighbours=neighbours, supports=supports, pool_neighbours=pool_neighbours,
                            pool_stride=pool_stride, decoder_dim=decoder_dim, num_categories=num_categories,
                            point_dim=point_dim)
        levels = [list(level) for level in widths]
        if not levels or not all(levels):
            raise InputError("widths", f"must be one or more non-empty levels of widths, got {widths!r}")
        check_positive_ints(**{f"widths[{i}][{j}]": w for i, level in enumerate(levels) for j, w in enumerate(level)})
        if pool_neighbours > neighbours:
            raise InputError("pool_neighbours", f"{pool_neighbours} exceeds neighbours ({neighbours})")
        self.config = {
            "embedding": self.embedding, "widths": levels, "neighbours": neighbours, "supports": supports,
            "pool_neighbours": pool_neighbours, "pool_stride": pool_stride, "decoder_dim": decoder_dim,
            "num_categories": num_categories, "point_dim": point_dim,
        }
        self.neighbours, self.pool_neighbours, self.pool_stride = neighbours, pool_neighbours, pool_stride
        self.levels = nn.ModuleList()
        in_dim = point_dim
        for level in levels:
            blocks = nn.ModuleList()
            for width in level:
                blocks.append(_ConvBlock(in_dim, width, supports))
                in_dim = width
            self.levels.append(blocks)
        self._add_decoders(sum(map(sum, levels)), levels[-1][-1], decoder_dim, num_categories)

    def embed(self, points: torch.Tensor, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x, pos, feats = points, xyz, []
        nearest = None  # of every point of the full cloud, its nearest point of the current level
        for i, level in enumerate(self.levels):
            # k = min(neighbours, N - 1), at least 1: never an empty neighbourhood (a max over none
            # is -inf). sym_min / sym_max: in the graph N is symbolic and k becomes Min / Max of it.
            k = torch.sym_min(self.neighbours, torch.sym_max(pos.shape[1] - 1, 1))
            idx = knn(pos, pos, k, exclude_self=True)
            directions = neighbour_directions(pos, idx)
            for block in level:
                x = block(x, directions, idx)
                feats.append(x if nearest is None else gather_points(x, nearest).squeeze(2))
            if i + 1 < len(self.levels):
                # The pooling neighbourhood: the nearest few of this level's graph (TopK sorts them).
                x = graph_max_pool(x, idx[..., : self.pool_neighbours], self.pool_stride)
                pos = pos[:, :: self.pool_stride]
                nearest = knn(xyz, pos, 1)
        return torch.cat(feats, dim=-1), x.amax(dim=1)
