"""ONNX export: parity with torch, manifest and metadata, atomic writes, CLI; net properties."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs the 'export' extra: pip install '.[export]'")
pytest.importorskip("onnx", reason="needs the 'export' extra: pip install '.[export]'")

import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402
from stubnets import PassThroughStage1  # noqa: E402

from export.nets import (  # noqa: E402
    STAGE1_INPUTS,
    STAGE1_OUTPUTS,
    STAGE2_INPUTS,
    STAGE2_OUTPUTS,
    DepthNet,
    NormalNet,
    PointformerNet,
    Stage1Net,
    safe_normalize,
)
from export.to_onnx import export_models, main, save_checkpoint  # noqa: E402
from transnet_infer.categories import CATEGORIES  # noqa: E402
from transnet_infer.errors import InputError  # noqa: E402

P, N = 32, 48
# Outputs are O(1) (unit vectors, normalised depths): 1e-4 relative, plus 1e-5 absolute for
# components near zero, where a relative bound means nothing in float32.
RTOL, ATOL = 1e-4, 1e-5
MEAN_SIZES = {c.name: [0.05 + 0.01 * c.id, 0.06, 0.1 + 0.02 * c.id] for c in CATEGORIES}
NAMES = {"stage1": (STAGE1_INPUTS, STAGE1_OUTPUTS), "stage2": (STAGE2_INPUTS, STAGE2_OUTPUTS)}
PROVENANCE = {"trained": False, "data_seed": None, "data": "none (test)", "command": "pytest"}


def _narrow_nets(seed: int = 0) -> tuple[Stage1Net, PointformerNet]:
    torch.manual_seed(seed)
    stage1 = Stage1Net(DepthNet(4, levels=2, embed=4), NormalNet(4, levels=2))
    stage2 = PointformerNet(dim=16, blocks=2, heads=2, ffn_mult=2, global_dim=24, decoder_dim=16)
    # Non-trivial BatchNorm statistics, so that folding them into the graph is exercised.
    gen = torch.Generator().manual_seed(seed)
    for m in stage1.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(0.1 * torch.randn(m.num_features, generator=gen))
            m.running_var.copy_(0.5 + torch.rand(m.num_features, generator=gen))
            m.weight.data.copy_(1.0 + 0.2 * torch.randn(m.num_features, generator=gen))
    return stage1.eval(), stage2.eval()


def _small_stage2(seed: int) -> PointformerNet:
    """The smallest Pointformer, for tests where the stage-2 graph only has to carry the weights it
    was given: with one block, not two, it exports in about half the time of the narrow one."""
    torch.manual_seed(seed)
    return PointformerNet(dim=16, blocks=1, heads=2, ffn_mult=1, global_dim=16, decoder_dim=16).eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "models"
    stage1, stage2 = _narrow_nets()
    manifest = export_models(out, stage1, stage2, patch_size=P, num_points=N, mean_sizes=MEAN_SIZES,
                             provenance=PROVENANCE)
    return out, json.loads(manifest.read_text()), stage1, stage2


def _stage1_inputs(b: int, seed: int) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    depth = torch.rand(b, 1, P, P, generator=gen)
    depth[torch.rand(b, 1, P, P, generator=gen) < 0.3] = 0.0  # holes
    return torch.randn(b, 3, P, P, generator=gen), depth


def _stage2_inputs(b: int, n: int, seed: int) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    ids = torch.randint(0, len(CATEGORIES), (b,), generator=gen)
    return torch.rand(b, n, 10, generator=gen), 0.05 * torch.randn(b, n, 3, generator=gen), torch.eye(6)[ids]


def _session(path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _compare(path, module, inputs):
    in_names, out_names = NAMES[path.stem]
    session = _session(path)
    got = session.run(list(out_names), {k: v.numpy() for k, v in zip(in_names, inputs, strict=True)})
    with torch.no_grad():
        want = module(*inputs)
    for name, g, w in zip(out_names, got, want, strict=True):
        assert g.shape == tuple(w.shape), name
        np.testing.assert_allclose(g, w.numpy(), rtol=RTOL, atol=ATOL, err_msg=name)


@pytest.mark.parametrize("batch", [1, 5])
def test_stage1_parity(exported, batch):
    out, _, stage1, _ = exported
    _compare(out / "stage1.onnx", stage1, _stage1_inputs(batch, seed=batch))


@pytest.mark.parametrize(("batch", "n"), [(1, N), (5, N), (5, 13), (2, 200)])
def test_stage2_parity(exported, batch, n):
    out, _, _, stage2 = exported
    _compare(out / "stage2.onnx", stage2, _stage2_inputs(batch, n, seed=n + batch))


def test_manifest_hashes_shapes_and_metadata(exported):
    out, manifest, _, _ = exported
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "stage1.onnx", "stage2.onnx"]
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # temp dir removed
    assert manifest["patch_size"] == P and manifest["num_points"] == N and manifest["format_version"] == 1
    assert [(c["id"], c["name"], c["symmetry"]) for c in manifest["categories"]] == [
        (c.id, c.name, c.symmetry) for c in CATEGORIES
    ]
    assert manifest["categories"][2]["mean_size"] == MEAN_SIZES["container"]
    # The default sources of the x axis: the container's footprint, the network for the rest.
    assert {c["name"]: c["x_axis"] for c in manifest["categories"]} == {
        c.name: "footprint" if c.name == "container" else "network" for c in CATEGORIES}
    # The default rest weights: the bottle's centre is not moved toward its plane, the others half way.
    assert {c["name"]: c["rest_weight"] for c in manifest["categories"]} == {
        c.name: 0.0 if c.name == "bottle" else 0.5 for c in CATEGORIES}
    assert manifest["provenance"]["torch_version"] == torch.__version__.split("+")[0]
    facts = {k: v for k, v in manifest.items() if k not in ("stage1", "stage2")}
    for stage, names in NAMES.items():
        entry = manifest[stage]
        path = out / entry["file"]
        assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"]
        model = onnx.load(str(path))
        assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
        props = {p.key: p.value for p in model.metadata_props}
        assert props["transnet_infer.stage"] == stage
        assert json.loads(props["transnet_infer.manifest"]) == facts
        assert tuple(entry["inputs"]) == names[0] and tuple(entry["outputs"]) == names[1]
        assert [i.name for i in model.graph.input] == list(names[0])
    assert manifest["stage1"]["inputs"]["rgb"] == [-1, 3, P, P]
    assert manifest["stage2"]["inputs"]["points"] == [-1, -1, 10]
    assert manifest["stage2"]["outputs"]["z_conf"] == [-1, 1]


class _Broken(torch.nn.Module):
    def forward(self, points, xyz, category):
        raise RuntimeError("broken on purpose")


def test_failed_export_leaves_the_folder_as_it_was(exported, tmp_path):
    out = tmp_path / "models"
    out.mkdir()
    (out / "manifest.json").write_text("old")
    # Stage 1 exports (its graph is in the temporary folder) before stage 2 fails.
    with pytest.raises(Exception, match="broken on purpose"):
        export_models(out, PassThroughStage1(), _Broken(), patch_size=P, num_points=N, mean_sizes=MEAN_SIZES,
                      provenance=PROVENANCE)
    assert [p.name for p in out.iterdir()] == ["manifest.json"]
    assert (out / "manifest.json").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["models"]


@pytest.mark.parametrize(("change", "match"), [
    ({"mean_sizes": {k: v for k, v in MEAN_SIZES.items() if k != "bowl"}}, r"no mean size .*\['bowl'\]"),
    ({"mean_sizes": {**MEAN_SIZES, "wine_cup": [0.1, -0.1, 0.2]}}, "wine_cup"),
    ({"mean_sizes": {**MEAN_SIZES, "beaker": [0.1, 0.1, 0.1]}}, "unknown categories"),
    ({"patch_size": 30}, "patch_size"),
    ({"provenance": {"trained": False}}, "provenance"),
    ({"depth_norm": {"range_min": 1.0, "range_max": 0.5, "margin": 0.1, "min_span": 0.2}}, "range_min"),
    ({"x_axes": {"bottle": "footprint"}}, r"x_axes\['bottle'\].*only for a category with an x axis"),
    ({"x_axes": {"container": "pca"}}, r"x_axes\['container'\]"),
    ({"x_axes": {"beaker": "network"}}, "x_axes.*unknown categories"),
    ({"rest_weights": {"bowl": -0.1}}, r"rest_weights\['bowl'\].*\[0, 1\]"),
    ({"rest_weights": {"bowl": "half"}}, r"rest_weights\['bowl'\]"),
    ({"rest_weights": {"beaker": 0.5}}, "rest_weights.*unknown categories"),
])
def test_bad_arguments_are_refused_before_writing(tmp_path, change, match):
    stage1, stage2 = _narrow_nets()
    kwargs = {"patch_size": P, "num_points": N, "mean_sizes": MEAN_SIZES, "provenance": PROVENANCE, **change}
    with pytest.raises(InputError, match=match):
        export_models(tmp_path / "models", stage1, stage2, **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_cli_exports_checkpoints_and_records_provenance(tmp_path):
    # The checkpoints must rebuild as a Stage1Net and a PointformerNet: the smallest of each export fastest.
    stage2 = _small_stage2(seed=3)
    stage1 = Stage1Net(DepthNet(4, levels=1, embed=4), NormalNet(4, levels=1))  # drawn after that seed
    train = {"data_seed": 7, "data": "synthetic v1", "command": "python -m export.train"}
    save_checkpoint(tmp_path / "s1.pt", stage1, "stage1", train)
    save_checkpoint(tmp_path / "s2.pt", stage2, "stage2", train)
    (tmp_path / "sizes.json").write_text(json.dumps(MEAN_SIZES))
    argv = ["--out", str(tmp_path / "models"), "--patch-size", str(P), "--num-points", "64",
            "--checkpoint-stage1", str(tmp_path / "s1.pt"), "--checkpoint-stage2", str(tmp_path / "s2.pt"),
            "--mean-sizes", str(tmp_path / "sizes.json"), "--run-dir", str(tmp_path)]
    assert main(argv) == 0
    manifest = json.loads((tmp_path / "models" / "manifest.json").read_text())
    prov = manifest["provenance"]
    assert prov["trained"] is True and prov["data_seed"] == 7 and "synthetic v1" in prov["data"]
    # The command as given, its paths relative to the run folder: the manifest ships without them.
    assert prov["command"] == ("python -m export.to_onnx --out models --patch-size 32 --num-points 64 "
                               "--checkpoint-stage1 s1.pt --checkpoint-stage2 s2.pt "
                               "--mean-sizes sizes.json --run-dir .")
    assert manifest["num_points"] == 64
    # The graph carries the checkpoint's weights, not fresh ones.
    _compare(tmp_path / "models" / "stage2.onnx", stage2, _stage2_inputs(3, 64, seed=1))


def test_reexport_keeps_the_training_commit_and_writes_rest_weights(exported, tmp_path, monkeypatch):
    import export.nets.from_onnx
    import export.to_onnx

    src = exported[0]
    # The weights a folder's graphs rebuild to are tests/train/test_nets_from_onnx.py's subject;
    # here the re-export is handed nets that are quick to export, and writes their weights.
    stage2 = _small_stage2(seed=4)
    monkeypatch.setattr(export.nets.from_onnx, "nets_from_onnx", lambda folder: (PassThroughStage1(), stage2))
    monkeypatch.setattr(export.to_onnx, "_git_commit", lambda: "b" * 40)
    first = tmp_path / "m1"
    assert main(["--from-models", str(src), "--out", str(first), "--rest-weights", '{"bowl": 0.25}']) == 0
    monkeypatch.setattr(export.to_onnx, "_git_commit", lambda: "c" * 40)
    assert main(["--from-models", str(first), "--out", str(tmp_path / "m2")]) == 0
    original = json.loads((src / "manifest.json").read_text())["provenance"]["git_commit"]
    m1, m2 = (json.loads((tmp_path / d / "manifest.json").read_text()) for d in ("m1", "m2"))
    # The commit that exported the trained weights survives any number of re-exports.
    assert m1["provenance"]["trained_export_commit"] == m2["provenance"]["trained_export_commit"] == original
    assert (m1["provenance"]["git_commit"], m2["provenance"]["git_commit"]) == ("b" * 40, "c" * 40)
    assert {c["name"]: c["rest_weight"] for c in m1["categories"]}["bowl"] == 0.25
    assert {c["name"]: c["rest_weight"] for c in m2["categories"]}["bowl"] == 0.5  # not given: the default
    _compare(tmp_path / "m2" / "stage2.onnx", stage2, _stage2_inputs(2, N, seed=4))


def test_cli_refuses_incomplete_mean_sizes(tmp_path, capsys):
    (tmp_path / "sizes.json").write_text(json.dumps({"bottle": [0.1, 0.1, 0.2]}))
    assert main(["--out", str(tmp_path / "models"), "--mean-sizes", str(tmp_path / "sizes.json")]) == 1
    assert "no mean size for categories" in capsys.readouterr().err
    assert not (tmp_path / "models").exists()


# ---- properties of the nets themselves -----------------------------------------------------


def test_safe_normalize_is_unit_and_zero_safe():
    x = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]], requires_grad=True)
    y = safe_normalize(x, dim=1)
    y.sum().backward()
    want = [[0.6, 0.8, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    np.testing.assert_allclose(y.detach().numpy(), want, atol=1e-6)
    assert torch.isfinite(x.grad).all()


def test_stage1_outputs_unit_normals():
    stage1, _ = _narrow_nets()
    with torch.no_grad():
        depth, normals = stage1(*_stage1_inputs(3, seed=0))
    assert depth.shape == (3, 1, P, P) and normals.shape == (3, 3, P, P)
    np.testing.assert_allclose(normals.norm(dim=1).numpy(), 1.0, atol=1e-5)


def test_depth_net_uses_the_depth_input():
    stage1, _ = _narrow_nets()
    rgb, depth = _stage1_inputs(1, seed=0)
    with torch.no_grad():
        a = stage1.depth_net(rgb, depth)
        b = stage1.depth_net(rgb, depth * 0.5)
    assert (a - b).abs().max() > 1e-4


def test_stage2_is_invariant_to_point_order():
    _, stage2 = _narrow_nets()
    points, xyz, cat = _stage2_inputs(2, 40, seed=0)
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a = stage2(points, xyz, cat)
        b = stage2(points[:, perm], xyz[:, perm], cat)
    for name, x, y in zip(STAGE2_OUTPUTS, a, b, strict=True):
        np.testing.assert_allclose(x.numpy(), y.numpy(), rtol=1e-5, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(a[1].norm(dim=1).numpy(), 1.0, atol=1e-5)
    assert ((a[2] > 0) & (a[2] < 1)).all()


def test_stage2_sees_the_category():
    _, stage2 = _narrow_nets()
    points, xyz, _ = _stage2_inputs(1, 40, seed=0)
    with torch.no_grad():
        a = stage2(points, xyz, torch.eye(6)[[0]])
        b = stage2(points, xyz, torch.eye(6)[[3]])
    assert (a[5] - b[5]).abs().max() > 1e-5


# onnxruntime's CPU kernels block channels by 16 (AVX-512; 8 with AVX2). A convolution with more
# input channels than a block runs blocked only if they are a multiple of it, and a concatenation
# only if every part is (docs/PERFORMANCE.md). The first stage-1 design broke this and ran at a third
# of the machine's matrix-product rate; the current one runs at 84 %.
NCHWC_BLOCK = 16


def test_shipped_stage1_keeps_every_channel_count_blocked():
    from onnx import shape_inference

    from transnet_infer.models import default_model_dir, load_manifest

    folder = default_model_dir()
    model = shape_inference.infer_shapes(onnx.load(str(folder / load_manifest(folder).stage1.file)))
    weights = {t.name: list(t.dims) for t in model.graph.initializer}
    channels = {v.name: v.type.tensor_type.shape.dim[1].dim_value
                for v in [*model.graph.value_info, *model.graph.input] if len(v.type.tensor_type.shape.dim) == 4}
    convs = [weights[n.input[1]][1] for n in model.graph.node if n.op_type == "Conv"]
    assert len(convs) > 30 and max(convs) > NCHWC_BLOCK
    assert all(c < NCHWC_BLOCK or c % NCHWC_BLOCK == 0 for c in convs), sorted(set(convs))
    concats = [[channels[i] for i in n.input] for n in model.graph.node if n.op_type == "Concat"]
    wide = [parts for parts in concats if sum(parts) >= NCHWC_BLOCK]
    assert wide and all(c > 0 and c % NCHWC_BLOCK == 0 for parts in wide for c in parts), wide
