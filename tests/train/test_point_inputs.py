"""Per-instance normalisation of the point cloud in the stage-2 graph (export/nets/py):
a float64 reference, the invariances it is for, and ONNX parity of a net exported with it."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the 'export' extra: pip install '.[export]'")
ort = pytest.importorskip("onnxruntime")

from stubnets import PassThroughStage1  # noqa: E402

from export.nets import PointformerNet  # noqa: E402
from export.nets.point_inputs import NORMALIZED_DIM, InstanceNormalizedInputs, MaskedStage2, masked_for_export  # noqa: E402
from export.to_onnx import export_models  # noqa: E402
from export.train import stage2 as s2  # noqa: E402
from transnet_infer.categories import CATEGORIES  # noqa: E402
from transnet_infer.errors import InputError  # noqa: E402


def _instance(b: int, n: int, seed: int, scale: float = 0.05):
    g = np.random.default_rng(seed)
    xyz = g.normal(size=(b, n, 3)) * scale * g.uniform(0.5, 2.0, size=(b, 1, 3))
    xyz -= xyz.mean(axis=1, keepdims=True)
    depth = 0.8 + xyz[..., 2:3]
    rays = np.concatenate([g.normal(0.02, 0.01, (b, n, 2)) + g.normal(size=(b, 1, 2)) * 0.2, np.ones((b, n, 1))], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    normals = g.normal(size=(b, n, 3))
    points = np.concatenate([g.uniform(size=(b, n, 3)), depth, normals, rays], axis=-1)
    return points, xyz


def _reference(points: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """The documented transform, in float64, one instance at a time."""
    out = []
    for p, c in zip(points, xyz, strict=True):
        s = max(np.sqrt(np.mean(np.sum(c**2, axis=1))), 1e-3)
        rays = p[:, 7:10]
        mean_ray = rays.mean(axis=0)
        spread = max(np.sqrt(np.mean(np.sum((rays - mean_ray) ** 2, axis=1))), 1e-6)
        n = len(p)
        out.append(np.concatenate([p[:, 0:3], c[:, 2:3] / s, p[:, 4:7], (rays - mean_ray) / spread, c / s,
                                   np.tile(mean_ray, (n, 1)), np.full((n, 1), np.log(s))], axis=1))
    return np.stack(out)


def _run(points, xyz) -> np.ndarray:
    with torch.no_grad():
        return InstanceNormalizedInputs()(torch.from_numpy(points).float(), torch.from_numpy(xyz).float()).numpy()


def test_matches_the_float64_reference():
    points, xyz = _instance(3, 64, seed=0)
    got = _run(points, xyz)
    assert got.shape == (3, 64, NORMALIZED_DIM)
    np.testing.assert_allclose(got, _reference(points, xyz), rtol=1e-4, atol=1e-4)


def test_shape_channels_do_not_depend_on_the_objects_size_or_distance():
    points, xyz = _instance(2, 50, seed=1)
    a = _run(points, xyz)
    bigger = points.copy()
    bigger[..., 3:4] = 1.7 + 2.5 * xyz[..., 2:3]  # the same shape 2.5 times larger, farther away
    b = _run(bigger, 2.5 * xyz)
    np.testing.assert_allclose(b[..., 3:4], a[..., 3:4], atol=1e-5)  # depth channel
    np.testing.assert_allclose(b[..., 10:13], a[..., 10:13], atol=1e-5)  # xyz / s
    np.testing.assert_allclose(b[..., 16], a[..., 16] + np.log(2.5), atol=1e-5)  # the scale is kept


def test_point_order_permutes_the_features_only():
    points, xyz = _instance(1, 40, seed=2)
    perm = np.random.default_rng(3).permutation(40)
    np.testing.assert_allclose(_run(points[:, perm], xyz[:, perm]), _run(points, xyz)[:, perm], atol=1e-6)


def test_a_single_point_or_masked_rays_give_finite_features():
    points, xyz = _instance(1, 1, seed=4)
    assert np.isfinite(_run(points, xyz - xyz)).all()
    points, xyz = _instance(1, 30, seed=5)
    points[..., 7:10] = 0.0  # a feature set without rays
    out = _run(points, xyz)
    assert np.isfinite(out).all() and np.all(out[..., 7:10] == 0.0)


def test_masked_stage2_checks_the_net_width():
    with pytest.raises(InputError, match="input_norm"):
        MaskedStage2(PointformerNet(dim=16, blocks=1, heads=2, global_dim=16, decoder_dim=16),
                        s2.FEATURE_SETS["full"], "instance")
    with pytest.raises(InputError, match="input_norm"):
        s2.Stage2Settings(input_norm="batch")
    model = s2.build_model(s2.Stage2Settings(net={"dim": 16, "blocks": 1, "heads": 2, "global_dim": 16,
                                                  "decoder_dim": 16}, input_norm="instance"))
    assert model.net.config["point_dim"] == NORMALIZED_DIM
    assert "point_dim" not in PointformerNet(dim=16, heads=2).config  # 10-feature configs unchanged


def test_exported_graph_normalises_like_torch(tmp_path):
    torch.manual_seed(0)
    net = PointformerNet(dim=16, blocks=1, heads=2, ffn_mult=2, global_dim=16, decoder_dim=16,
                         point_dim=NORMALIZED_DIM)
    module = masked_for_export(net, s2.FEATURE_SETS["full"], "instance")
    assert isinstance(module, MaskedStage2)
    sizes = {c.name: [0.1, 0.1, 0.1] for c in CATEGORIES}
    manifest = export_models(tmp_path, PassThroughStage1(), module, patch_size=32, num_points=32, mean_sizes=sizes,
                             provenance={"trained": False, "data_seed": None, "data": "test", "command": "pytest"})
    assert json.loads(manifest.read_text())["stage2"]["inputs"]["points"] == [-1, -1, 10]
    session = ort.InferenceSession(str(tmp_path / "stage2.onnx"), providers=["CPUExecutionProvider"])
    for b, n in ((1, 32), (4, 17)):  # the exported N and another, one batch and several
        points, xyz = _instance(b, n, seed=b + n)
        onehot = np.eye(len(CATEGORIES), dtype=np.float32)[np.arange(b) % len(CATEGORIES)]
        feeds = {"points": points.astype(np.float32), "xyz": xyz.astype(np.float32), "category": onehot}
        got = session.run(None, feeds)
        with torch.no_grad():
            want = module(*(torch.from_numpy(v) for v in feeds.values()))
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w.numpy(), rtol=1e-4, atol=1e-5)
