"""The 3D-GCN stage-2 embedding (export/nets/gcn.py): k-NN, graph convolution, graph max pooling
and the whole embedding against float64 brute-force references; its invariances; ONNX parity
with dynamic B and N; the stage-2 training with ``embedding="gcn"``. The recipe's ``--embedding
gcn`` is tested with the other variants in tests/train/test_train.py."""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the 'export' extra: pip install '.[export]'")
pytest.importorskip("onnx", reason="needs the 'export' extra: pip install '.[export]'")

import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
from stubnets import PassThroughStage1  # noqa: E402

from export.nets import (  # noqa: E402
    STAGE2_OUTPUTS,
    DepthNet,
    GCN3DNet,
    NormalNet,
    PointformerNet,
    Stage1Net,
    stage2_from_config,
)
from export.nets.gcn import GraphConv, gather_points, graph_max_pool, knn, neighbour_directions  # noqa: E402
from export.nets.point_inputs import MaskedStage2  # noqa: E402
from export.to_onnx import export_models, load_checkpoint, save_checkpoint  # noqa: E402
from export.train import stage2 as s2  # noqa: E402
from transnet_infer.categories import CATEGORIES  # noqa: E402
from transnet_infer.errors import InputError, ModelError  # noqa: E402

# Narrow enough for brute-force loops: 3 levels, k = 4, strides of 2. The coarsest level has
# ceil(N / 4) points: 5 <= N <= 16 leaves it fewer than k + 1, N <= 4 a single point.
NARROW = {"widths": [[8, 8], [16, 16], [24]], "neighbours": 4, "supports": 3, "pool_neighbours": 2,
          "pool_stride": 2, "decoder_dim": 16}
RTOL, ATOL = 1e-4, 1e-5  # as tests/train/test_export.py
MEAN_SIZES = {c.name: [0.05 + 0.01 * c.id, 0.06, 0.1 + 0.02 * c.id] for c in CATEGORIES}
PROVENANCE = {"trained": False, "data_seed": None, "data": "none (test)", "command": "pytest"}


def _narrow(seed: int = 0, **kw) -> GCN3DNet:
    torch.manual_seed(seed)
    return GCN3DNet(**{**NARROW, **kw}).eval()


def _inputs(b: int, n: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    ids = torch.randint(0, len(CATEGORIES), (b,), generator=g)
    return torch.rand(b, n, 10, generator=g), 0.05 * torch.randn(b, n, 3, generator=g), torch.eye(6)[ids]


# ---------------------------------------------------------------- float64 references


def _knn_reference(query: np.ndarray, points: np.ndarray, exclude_self: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per query: all indices by ascending float64 distance (stable; with ``exclude_self`` the point
    itself last), and the distances."""
    d = ((query[:, :, None, :] - points[:, None, :, :]) ** 2).sum(-1)
    if exclude_self:
        d[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = np.inf
    order = np.argsort(d, axis=-1, kind="stable")
    return order, np.take_along_axis(d, order, axis=-1)


def _unit(v: np.ndarray, axis: int) -> np.ndarray:
    """v / |v|, the zero vector 0 (|v|^2 floored at 1e-12)."""
    return v / np.sqrt(np.maximum((v * v).sum(axis=axis, keepdims=True), 1e-12))


def _conv_reference(conv: GraphConv, x: np.ndarray, xyz: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """out[n, o] = W_c[o].x_n + sum_s max_m relu(cos(p_m - p_n, k_so)) W_so.x_m, one point at a time."""
    wc = conv.centre.weight.detach().double().numpy()
    ws = conv.support.weight.detach().double().numpy()
    k = _unit(conv.directions.detach().double().numpy(), axis=0)
    out_dim, supports = wc.shape[0], ws.shape[0] // wc.shape[0]
    out = np.zeros(x.shape[:2] + (out_dim,))
    for b in range(x.shape[0]):
        for n in range(x.shape[1]):
            out[b, n] = wc @ x[b, n]
            d = _unit(xyz[b, idx[b, n]] - xyz[b, n], axis=1)
            for s in range(supports):
                cols = slice(s * out_dim, (s + 1) * out_dim)
                cos = np.maximum(d @ k[:, cols], 0.0)  # (K, out)
                out[b, n] += (cos * (x[b, idx[b, n]] @ ws[cols].T)).max(axis=0)
    return out


def _pool_reference(x: np.ndarray, idx: np.ndarray, stride: int) -> np.ndarray:
    keep = range(0, x.shape[1], stride)
    return np.stack([np.stack([np.max(x[b, [n, *idx[b, n]]], axis=0) for n in keep]) for b in range(x.shape[0])])


def _layer_norm(x: np.ndarray, norm: torch.nn.LayerNorm) -> np.ndarray:
    mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + norm.eps) * norm.weight.detach().double().numpy() + \
        norm.bias.detach().double().numpy()


def _embed_reference(net: GCN3DNet, points: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The documented encoder composed from the references above, in float64."""
    cfg = net.config
    x, pos, nearest, feats = points, xyz, None, []
    for i, level in enumerate(net.levels):
        idx = _knn_reference(pos, pos, exclude_self=True)[0][..., : min(cfg["neighbours"], max(pos.shape[1] - 1, 1))]
        for block in level:
            x = np.maximum(_layer_norm(_conv_reference(block.conv, x, pos, idx), block.norm), 0.0)
            feats.append(x if nearest is None else np.take_along_axis(x, nearest[..., None], axis=1))
        if i + 1 < len(net.levels):
            x = _pool_reference(x, idx[..., : cfg["pool_neighbours"]], cfg["pool_stride"])
            pos = pos[:, :: cfg["pool_stride"]]
            nearest = _knn_reference(xyz, pos, exclude_self=False)[0][..., 0]
    return np.concatenate(feats, axis=-1), x.max(axis=1)


# ---------------------------------------------------------------- k-NN


@pytest.mark.parametrize(("b", "n", "k", "exclude_self"), [(1, 5, 4, True), (3, 40, 7, True), (2, 200, 10, True),
                                                           (2, 6, 6, True), (2, 30, 30, False)])
def test_knn_matches_the_float64_brute_force(b, n, k, exclude_self):
    xyz = np.random.default_rng(n).normal(scale=0.05, size=(b, n, 3))
    got = knn(torch.from_numpy(xyz).float(), torch.from_numpy(xyz).float(), k, exclude_self).numpy()
    assert got.shape == (b, n, k) and got.dtype == np.int64
    np.testing.assert_array_equal(got, _knn_reference(xyz, xyz, exclude_self)[0][..., :k])


def test_knn_between_two_clouds_and_under_bf16_autocast():
    rng = np.random.default_rng(1)
    query, points = rng.normal(scale=0.05, size=(2, 60, 3)), rng.normal(scale=0.05, size=(2, 15, 3))
    q, p = torch.from_numpy(query).float(), torch.from_numpy(points).float()
    want = _knn_reference(query, points, exclude_self=False)[0][..., :3]
    np.testing.assert_array_equal(knn(q, p, 3).numpy(), want)
    # In bf16 the distances of neighbours a few per cent apart would tie or swap: they stay float32.
    with torch.autocast("cpu", dtype=torch.bfloat16):
        np.testing.assert_array_equal(knn(q, p, 3).numpy(), want)


def test_knn_ties_take_any_of_the_equally_near_points_and_copies_count():
    # A 4 x 4 x 2 integer grid: every distance is exact in float32 and most come in ties.
    grid = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(2), indexing="ij"), -1).reshape(1, -1, 3)
    pts = np.concatenate([grid, grid[:, :3]], axis=1).astype(np.float64)  # points 32-34 copy points 0-2
    n, k = pts.shape[1], 6
    got = knn(torch.from_numpy(pts).float(), torch.from_numpy(pts).float(), k, exclude_self=True).numpy()[0]
    _, ref_dist = _knn_reference(pts, pts, exclude_self=True)
    for i in range(n):
        assert i not in got[i] and len(set(got[i])) == k
        d = ((pts[0, got[i]] - pts[0, i]) ** 2).sum(-1)
        np.testing.assert_array_equal(d, ref_dist[0, i, :k])  # the k smallest distances, nearest first
        closer = np.flatnonzero(((pts[0] - pts[0, i]) ** 2).sum(-1) < d[-1])
        assert set(closer) - {i} <= set(got[i])  # every strictly nearer point is in
    assert got[0, 0] == 32 and got[32, 0] == 0  # a copy at the same place is the nearest neighbour


def test_knn_refuses_more_neighbours_than_points():
    xyz = torch.randn(2, 8, 3)
    every = knn(xyz, xyz, 8, exclude_self=True)
    np.testing.assert_array_equal(every[:, :, -1].numpy(), np.tile(np.arange(8), (2, 1)))  # itself last
    assert knn(xyz, xyz, 8).shape == (2, 8, 8)
    for exclude_self in (False, True):
        with pytest.raises(InputError, match="9 neighbours asked among 8 points"):
            knn(xyz, xyz, 9, exclude_self)


# ---------------------------------------------------------------- the layers


def test_gather_points_and_neighbour_directions():
    rng = np.random.default_rng(2)
    x, idx = rng.normal(size=(3, 10, 4)), rng.integers(0, 10, size=(3, 6, 2))
    got = gather_points(torch.from_numpy(x), torch.from_numpy(idx)).numpy()
    np.testing.assert_array_equal(got, np.stack([x[b][idx[b]] for b in range(3)]))
    xyz, idx = rng.normal(size=(3, 10, 3)), rng.integers(0, 10, size=(3, 10, 2))
    idx[0, 0, 0] = 0  # a point as its own neighbour: no direction
    d = neighbour_directions(torch.from_numpy(xyz), torch.from_numpy(idx)).numpy()
    np.testing.assert_array_equal(d[0, 0, 0], 0.0)
    for b, n, m in [(0, 0, 1), (1, 3, 0), (2, 5, 1)]:
        v = xyz[b, idx[b, n, m]] - xyz[b, n]
        np.testing.assert_allclose(d[b, n, m], v / np.linalg.norm(v), rtol=1e-12)


def test_graph_conv_matches_the_brute_force_formula():
    torch.manual_seed(3)
    conv = GraphConv(5, 6, supports=3).double()
    rng = np.random.default_rng(3)
    x, xyz = rng.normal(size=(2, 25, 5)), rng.normal(scale=0.05, size=(2, 25, 3))
    idx = _knn_reference(xyz, xyz, exclude_self=True)[0][..., :4]
    t_xyz, t_idx = torch.from_numpy(xyz), torch.from_numpy(idx)
    with torch.no_grad():
        got = conv(torch.from_numpy(x), neighbour_directions(t_xyz, t_idx), t_idx).numpy()
    np.testing.assert_allclose(got, _conv_reference(conv, x, xyz, idx), rtol=1e-10, atol=1e-12)


def test_graph_conv_is_equivariant_to_any_order_of_the_points():
    torch.manual_seed(4)
    conv = GraphConv(5, 6, supports=2)
    x, xyz = torch.randn(2, 30, 5), 0.05 * torch.randn(2, 30, 3)
    perm = torch.randperm(30, generator=torch.Generator().manual_seed(4))

    def run(x, xyz):
        idx = knn(xyz, xyz, 5, exclude_self=True)
        return conv(x, neighbour_directions(xyz, idx), idx)

    with torch.no_grad():
        torch.testing.assert_close(run(x[:, perm], xyz[:, perm]), run(x, xyz)[:, perm], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("n", "stride"), [(20, 4), (21, 4), (9, 2)])
def test_graph_max_pool_matches_a_loop(n, stride):
    rng = np.random.default_rng(n)
    x, xyz = rng.normal(size=(2, n, 7)), rng.normal(size=(2, n, 3))
    idx = _knn_reference(xyz, xyz, exclude_self=True)[0][..., :3]
    got = graph_max_pool(torch.from_numpy(x), torch.from_numpy(idx), stride).numpy()
    assert got.shape == (2, -(-n // stride), 7)
    np.testing.assert_array_equal(got, _pool_reference(x, idx, stride))


# ---------------------------------------------------------------- the net


@pytest.mark.parametrize(("b", "n"), [(1, 1), (2, 3), (1, 5), (2, 9), (2, 40), (5, 97)])
def test_embedding_matches_the_composed_reference(b, n):
    """Down to a lone point at the coarsest level (N <= 4), its own neighbour."""
    net = _narrow(seed=b).double()
    points, xyz, _ = (t.double() for t in _inputs(b, n, seed=n))
    with torch.no_grad():
        feat, glob = net.embed(points, xyz)
    want_feat, want_glob = _embed_reference(net, points.numpy(), xyz.numpy())
    assert feat.shape == (b, n, 8 + 8 + 16 + 16 + 24) and glob.shape == (b, 24)
    np.testing.assert_allclose(feat.numpy(), want_feat, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(glob.numpy(), want_glob, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize(("b", "n"), [(1, 1), (2, 16), (3, 512), (2, 700)])
def test_default_net_outputs(b, n):
    torch.manual_seed(0)
    net = GCN3DNet().eval()
    with torch.no_grad():
        out = net(*_inputs(b, n, seed=n))
    assert [tuple(o.shape) for o in out] == [(b, 3), (b, 3), (b, 1), (b, 3), (b, 1), (b, 3)]
    np.testing.assert_allclose(out[1].norm(dim=1).numpy(), 1.0, atol=1e-5)
    np.testing.assert_allclose(out[3].norm(dim=1).numpy(), 1.0, atol=1e-5)
    assert ((out[2] > 0) & (out[2] < 1)).all() and ((out[4] > 0) & (out[4] < 1)).all()


def test_invariant_to_orders_that_keep_the_pooled_positions():
    """Poolings keep the points at multiples of the stride: any order of the others leaves the
    outputs unchanged (another order may not: it changes which points survive)."""
    net = _narrow()
    points, xyz, cat = _inputs(2, 40, seed=5)
    rest = torch.tensor([i for i in range(40) if i % NARROW["pool_stride"]])
    perm = torch.arange(40)
    perm[rest] = rest[torch.randperm(len(rest), generator=torch.Generator().manual_seed(5))]
    assert not torch.equal(perm, torch.arange(40))
    with torch.no_grad():
        a, b = net(points, xyz, cat), net(points[:, perm], xyz[:, perm], cat)
    for name, x, y in zip(STAGE2_OUTPUTS, a, b, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6, msg=name)


def test_embedding_ignores_the_scale_and_position_of_the_cloud():
    """Directions only: neighbourhoods and cosines do not change when xyz is scaled or shifted."""
    net = _narrow()
    points, xyz, _ = _inputs(2, 50, seed=6)
    with torch.no_grad():
        a = net.embed(points, xyz)
        b = net.embed(points, 2.5 * xyz + torch.tensor([0.01, -0.02, 0.03]))
        c = net.embed(points.flip(-1), xyz)  # and it does use the point features
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)
    assert (a[1] - c[1]).abs().max() > 1e-3


def test_config_rebuilds_the_net_and_checkpoints_round_trip(tmp_path):
    net = _narrow(seed=7)
    assert net.config["embedding"] == "gcn"
    json.dumps(net.config)  # a checkpoint's config is plain JSON
    again = stage2_from_config(net.config)
    assert isinstance(again, GCN3DNet) and again.config == net.config
    assert list(again.state_dict()) == list(net.state_dict())
    pointformer = {"dim": 16, "blocks": 1, "heads": 2, "ffn_mult": 2, "global_dim": 16, "decoder_dim": 16,
                   "num_categories": 6}
    assert isinstance(stage2_from_config(pointformer), PointformerNet)  # no key: every older checkpoint
    with pytest.raises(InputError, match="embedding"):
        stage2_from_config({**NARROW, "embedding": "pointnet"})
    save_checkpoint(tmp_path / "s2.pt", net, "stage2", {"data": "test"})
    loaded, _ = load_checkpoint(tmp_path / "s2.pt", "stage2")
    inputs = _inputs(2, 30, seed=7)
    with torch.no_grad():
        for x, y in zip(loaded.eval()(*inputs), net(*inputs), strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=0)
    ckpt = torch.load(tmp_path / "s2.pt", weights_only=True)
    ckpt["config"]["embedding"] = "pointnet"
    torch.save(ckpt, tmp_path / "bad.pt")
    with pytest.raises(ModelError, match="does not rebuild"):
        load_checkpoint(tmp_path / "bad.pt", "stage2")


@pytest.mark.parametrize(("change", "match"), [({"widths": []}, "widths"), ({"widths": [[8], []]}, "widths"),
                                               ({"widths": [[8, 0]]}, "widths"), ({"pool_neighbours": 5}, "exceeds"),
                                               ({"supports": 0}, "supports")])
def test_bad_settings_are_refused(change, match):
    with pytest.raises(InputError, match=match):
        GCN3DNet(**{**NARROW, **change})


# ---------------------------------------------------------------- ONNX


def _stage1() -> Stage1Net:
    """The smallest stage 1 (one level): quick to export, and the runtime runs it."""
    torch.manual_seed(0)
    return Stage1Net(DepthNet(4, levels=1, embed=4), NormalNet(4, levels=1)).eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The narrow net, and the default one behind the depth-only mask (the GPV-Pose-style baseline).
    The runtime runs the narrow folder whole (test_the_runtime_runs_a_gcn_folder_unchanged); the
    baseline folder's stage 1 is never run, so a stand-in saves its export."""
    nets = {"narrow": (_stage1(), _narrow(seed=8), 48),
            "baseline": (PassThroughStage1(), MaskedStage2(GCN3DNet(), s2.FEATURE_SETS["depth_only"]).eval(), 512)}
    out = {}
    for name, (stage1, net, n) in nets.items():
        folder = tmp_path_factory.mktemp(name) / "models"
        export_models(folder, stage1, net, patch_size=32, num_points=n, mean_sizes=MEAN_SIZES,
                      provenance={**PROVENANCE, "stage2_embedding": "gcn"})
        out[name] = (folder / "stage2.onnx", net)
    return out


def _run_both(path, net, inputs):
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(list(STAGE2_OUTPUTS), dict(zip(("points", "xyz", "category"), (t.numpy() for t in inputs),
                                                     strict=True)))
    with torch.no_grad():
        return got, net(*inputs)


@pytest.mark.parametrize(("name", "b", "n"), [("narrow", 1, 1), ("narrow", 2, 3), ("narrow", 2, 11), ("narrow", 5, 48),
                                              ("narrow", 3, 13 * 17), ("narrow", 2, 500), ("baseline", 1, 512),
                                              ("baseline", 4, 300), ("baseline", 2, 16)])
def test_onnx_parity_with_dynamic_batch_and_points(exported, name, b, n):
    path, net = exported[name]
    got, want = _run_both(path, net, _inputs(b, n, seed=b + n))
    for out_name, g, w in zip(STAGE2_OUTPUTS, got, want, strict=True):
        assert g.shape == tuple(w.shape), out_name
        np.testing.assert_allclose(g, w.numpy(), rtol=RTOL, atol=ATOL, err_msg=out_name)


def test_onnx_parity_with_repeated_points(exported):
    """An instance with fewer sampleable pixels than N repeats some (points.sample_indices): a point
    and its copy are neighbours at distance 0, with no direction between them."""
    for name, n in (("narrow", 40), ("baseline", 512)):
        path, net = exported[name]
        points, xyz, cat = _inputs(2, n, seed=n)
        copies = torch.randint(0, n // 3, (n - n // 3,), generator=torch.Generator().manual_seed(n))
        points[:, n // 3 :], xyz[:, n // 3 :] = points[:, copies], xyz[:, copies]
        got, want = _run_both(path, net, (points, xyz, cat))
        for out_name, g, w in zip(STAGE2_OUTPUTS, got, want, strict=True):
            assert np.isfinite(g).all(), out_name
            np.testing.assert_allclose(g, w.numpy(), rtol=RTOL, atol=ATOL, err_msg=out_name)


def test_onnx_graph_is_matmul_topk_gather(exported):
    path, _ = exported["narrow"]
    ops = collections.Counter(node.op_type for node in onnx.load(str(path)).graph.node)
    assert ops["TopK"] == 5 and ops["MatMul"] >= 5 and ops["Gather"] >= 5  # 3 graphs + 2 nearest-point maps
    assert not {"Loop", "Scan", "If", "NonZero", "ScatterND", "ScatterElements", "RandomUniform"} & set(ops)


def test_the_runtime_runs_a_gcn_folder_unchanged(exported):
    from transnet_infer.estimator import Estimator

    folder = exported["narrow"][0].parent
    rng = np.random.default_rng(9)
    rgb = rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8)
    depth = (0.8 + 0.01 * rng.standard_normal((60, 80))).astype(np.float32)
    label = np.zeros((60, 80), np.int32)
    label[10:30, 10:25], label[35:55, 40:70] = 1, 2
    K = np.array([[90.0, 0, 40], [0, 90.0, 30], [0, 0, 1]])
    frame = Estimator(folder, threads=1).estimate(rgb, depth, K, label, {1: "bottle", 2: "bowl"})
    assert [i.object_id for i in frame.instances] == [1, 2] and not frame.skipped
    for i in frame.instances:
        assert np.isfinite(i.t).all() and np.isfinite(i.size).all()
        np.testing.assert_allclose(i.R.T @ i.R, np.eye(3), atol=1e-5)
    # The weights of a 3D-GCN folder are not read back into a Pointformer.
    from export.nets.from_onnx import nets_from_onnx

    with pytest.raises(ModelError, match="'gcn' net"):
        nets_from_onnx(folder)


# ---------------------------------------------------------------- training


class _RandomClouds:
    """Seeded stage-2 batches without a rendered set (``PointCloudDataset``'s interface): random
    clouds, one-hot categories and rotations; a batch is a pure function of (epoch, items)."""

    mean_sizes = {c.name: (0.1, 0.1, 0.2) for c in CATEGORIES}

    def __init__(self, n_items: int, num_points: int):
        self.n_items, self.num_points = n_items, num_points

    def __len__(self) -> int:
        return self.n_items

    def batch(self, epoch, items):
        g = np.random.default_rng([epoch, *map(int, items)])
        b = len(items)
        cat = g.integers(1, len(CATEGORIES) + 1, size=b)
        R = np.linalg.qr(g.normal(size=(b, 3, 3)))[0]
        targets = s2.Targets(0.01 * g.normal(size=(b, 3)), R[:, :, 2], R[:, :, 0], 0.01 * g.normal(size=(b, 3)), cat)
        inputs = (torch.from_numpy(g.uniform(size=(b, self.num_points, 10)).astype(np.float32)),
                  torch.from_numpy(0.05 * g.normal(size=(b, self.num_points, 3)).astype(np.float32)),
                  torch.eye(len(CATEGORIES))[cat - 1])
        return inputs, targets


def _gcn_settings(**kw) -> s2.Stage2Settings:
    return s2.Stage2Settings(**{"epochs": 3, "batch_size": 4, "lr": 1e-3, "num_points": 24, "embedding": "gcn",
                                "net": NARROW, "checkpoint_every": 2, **kw})


def test_gcn_stage2_trains_resumes_exactly_and_records_the_embedding(tmp_path):
    from export.train.loop import Budget, read_log

    ds, settings = _RandomClouds(8, 24), _gcn_settings()  # 2 steps an epoch, 6 in all
    args = (ds, settings, Budget(None), {"test": 1}, {"data": "random"})
    assert s2.train_stage2(tmp_path / "a", *args).finished
    assert not s2.train_stage2(tmp_path / "b", *args, max_steps=3).finished
    assert s2.train_stage2(tmp_path / "b", *args).finished
    a, b = read_log(tmp_path / "a" / "log.jsonl"), read_log(tmp_path / "b" / "log.jsonl")
    assert [r["step"] for r in b] == list(range(1, 7))
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    net, provenance = load_checkpoint(tmp_path / "a" / s2.CHECKPOINT_FILE, "stage2")
    assert isinstance(net, GCN3DNet) and net.config["widths"] == NARROW["widths"]
    assert provenance["embedding"] == "gcn" and provenance["settings"]["embedding"] == "gcn"
    # The Pointformer's settings leave the key out: fingerprints of runs begun before it still match.
    assert "embedding" not in s2.Stage2Settings().to_dict()
    # Fine-tuning takes a 3D-GCN checkpoint, not a Pointformer's, nor one of other widths.
    init = str(tmp_path / "a" / s2.CHECKPOINT_FILE)
    tuned = s2.build_model(_gcn_settings(init=init))
    for k, v in net.state_dict().items():
        assert torch.equal(tuned.net.state_dict()[k], v)
    pointformer = s2.Stage2Settings(net={"dim": 16, "blocks": 1, "heads": 2, "global_dim": 16, "decoder_dim": 16},
                                    init=init)
    for bad in (pointformer, _gcn_settings(init=init, net={**NARROW, "supports": 2})):
        with pytest.raises(InputError, match="init"):
            s2.build_model(bad)


def test_gcn_settings_build_the_variants():
    model = s2.build_model(_gcn_settings(input_norm="instance", features="depth_only"))
    assert isinstance(model.net, GCN3DNet) and model.net.config["point_dim"] == 17
    with torch.no_grad():
        out = model(*_inputs(2, 24, seed=10))
    assert all(torch.isfinite(o).all() for o in out)
    with pytest.raises(InputError, match="stage2_net"):  # a Pointformer's widths given to the 3D-GCN
        s2.build_model(_gcn_settings(net={"dim": 64}))
    with pytest.raises(InputError, match="embedding"):
        _gcn_settings(embedding="pointnet")
    assert s2.variant_suffix("depth_only", "estimated", "gcn") == "_gcn_depth_only"
    assert s2.variant_suffix("no_normals", "ground_truth", "gcn") == "_gcn_no_normals_gt"
    assert s2.variant_suffix("full", "estimated") == "" and s2.variant_suffix("full", "ground_truth") == "_gt"


def test_report_configurations_of_the_gcn_folders():
    from export.train.report import CONFIGS, GPV_POSE_STYLE, TABLE2

    assert GPV_POSE_STYLE.folder == "models_gcn_depth_only" and GPV_POSE_STYLE.name == "gcn-depth_only:EST/EST"
    assert TABLE2["gcn", "GT"].folder == "models_gcn_no_normals_gt" and TABLE2["gcn", "GT"].name == \
        "gcn-no_normals-gt:GT/EST"
    assert TABLE2["pointformer", "GT"].folder == "models_no_normals_gt"
    assert TABLE2["pointformer", "EST"].folder == "models_no_normals"
    assert all(c in CONFIGS for c in (GPV_POSE_STYLE, *TABLE2.values()))
    assert len({c.name for c in CONFIGS}) == len(CONFIGS)
