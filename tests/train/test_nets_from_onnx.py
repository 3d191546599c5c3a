"""Torch nets rebuilt from a model folder's ONNX initializers answer as the graphs do (export/nets/from_onnx.py)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the torch nets need the [export] extra")

from export.nets import STAGE1_OUTPUTS, STAGE2_OUTPUTS, DepthNet, NormalNet, PointformerNet, Stage1Net  # noqa: E402
from export.nets.from_onnx import _state, nets_from_onnx, stage1_from_onnx  # noqa: E402
from export.nets.point_inputs import FEATURE_SETS, NORMALIZED_DIM, MaskedStage2  # noqa: E402
from export.to_onnx import export_models  # noqa: E402
from transnet_infer.categories import CATEGORIES  # noqa: E402
from transnet_infer.models import ModelSet, default_model_dir  # noqa: E402


@pytest.fixture(scope="module")
def shipped():
    return nets_from_onnx(default_model_dir()), ModelSet(threads=1)


@pytest.mark.parametrize("batch", [1, 4])
def test_stage1_matches_onnxruntime(shipped, batch):
    (stage1, _), ms = shipped
    rng = np.random.default_rng(batch)
    rgb = rng.standard_normal((batch, 3, 128, 128)).astype(np.float32)
    depth = rng.uniform(0.1, 0.9, (batch, 1, 128, 128)).astype(np.float32)
    depth[:, :, 40:70] = 0.0  # holes, as the runtime feeds them
    ref = ms.run("stage1", {"rgb": rgb, "depth": depth}, 16)
    with torch.no_grad():
        got = stage1(torch.from_numpy(rgb), torch.from_numpy(depth))
    for name, out in zip(STAGE1_OUTPUTS, got, strict=True):
        np.testing.assert_allclose(out.numpy(), ref[name], rtol=1e-4, atol=1e-5, err_msg=name)


@pytest.mark.parametrize(("batch", "n"), [(1, 48), (5, 512)])
def test_stage2_matches_onnxruntime(shipped, batch, n):
    (_, stage2), ms = shipped
    rng = np.random.default_rng(n)
    feeds = {"points": rng.uniform(0, 1, (batch, n, 10)).astype(np.float32),
             "xyz": rng.normal(0, 0.05, (batch, n, 3)).astype(np.float32),
             "category": np.eye(6, dtype=np.float32)[rng.integers(0, 6, batch)]}
    ref = ms.run("stage2", feeds, 16)
    with torch.no_grad():
        got = stage2(*(torch.from_numpy(feeds[k]) for k in ("points", "xyz", "category")))
    for name, out in zip(STAGE2_OUTPUTS, got, strict=True):
        np.testing.assert_allclose(out.numpy(), ref[name], rtol=1e-4, atol=1e-5, err_msg=name)


def test_a_graph_of_other_widths_is_refused():
    narrow = Stage1Net(DepthNet(width=8), NormalNet())
    state = _state(narrow, default_model_dir() / "stage1.onnx")
    with pytest.raises(RuntimeError, match="size mismatch"):
        narrow.load_state_dict(state, strict=True)


def test_a_masked_normalised_stage2_is_rebuilt_as_exported(tmp_path):
    torch.manual_seed(2)
    masked = MaskedStage2(PointformerNet(point_dim=NORMALIZED_DIM), FEATURE_SETS["no_normals"], "instance").eval()
    stage1 = Stage1Net(DepthNet(), NormalNet()).eval()
    # As after training: no two norms alike and no zero shift (the exporter shares equal
    # constants and drops an Add of zeros).
    with torch.no_grad():
        for param in [*masked.parameters(), *stage1.parameters()]:
            param.add_(0.01 * torch.randn_like(param))
    folder = tmp_path / "models"
    export_models(folder, stage1, masked, patch_size=32, num_points=64,
                  mean_sizes={c.name: [0.1, 0.1, 0.1] for c in CATEGORIES},
                  provenance={"trained": False, "data_seed": None, "data": "random", "command": "test",
                              "active_point_features": list(FEATURE_SETS["no_normals"]),
                              "training": {"stage2": {"input_norm": "instance"}}},
                  run_dir=tmp_path)
    rebuilt1, stage2 = nets_from_onnx(folder)
    assert isinstance(stage2, MaskedStage2) and stage2.input_norm == "instance"
    rng = np.random.default_rng(4)
    feeds = {"points": rng.random((3, 40, 10), dtype=np.float32),
             "xyz": (0.05 * rng.standard_normal((3, 40, 3))).astype(np.float32),
             "category": np.eye(6, dtype=np.float32)[[0, 2, 5]]}
    ref = ModelSet(folder, threads=1).run("stage2", feeds, 40)
    with torch.no_grad():
        got = stage2(*(torch.from_numpy(feeds[k]) for k in ("points", "xyz", "category")))
    for name, out in zip(STAGE2_OUTPUTS, got, strict=True):
        np.testing.assert_allclose(out.numpy(), ref[name], rtol=1e-4, atol=1e-5, err_msg=name)
    for a, b in zip(rebuilt1.state_dict().values(), stage1_from_onnx(folder).state_dict().values(), strict=True):
        assert torch.equal(a, b)

