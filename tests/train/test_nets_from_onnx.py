"""Torch nets rebuilt from a model folder's ONNX initializers answer as the graphs do (export/nets/from_onnx.py)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the torch nets need the [export] extra")

from export.nets import STAGE1_OUTPUTS, STAGE2_OUTPUTS, PointformerNet  # noqa: E402
from export.nets.from_onnx import _state, nets_from_onnx  # noqa: E402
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
    narrow = PointformerNet(dim=64)
    state = _state(narrow, default_model_dir() / "stage2.onnx")
    with pytest.raises(RuntimeError, match="size mismatch"):
        narrow.load_state_dict(state, strict=True)
