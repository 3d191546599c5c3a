"""Static int8 stage 1 (export/quantize.py): calibration inputs, accuracy against fp32, manifest entry.

A narrow stage-1 net is exported to a temporary folder and calibrated on patches of the example
scene (examples/synthetic_scene, 640 x 480, 4 objects per frame).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs the 'export' extra: pip install '.[export]'")
pytest.importorskip("onnx", reason="needs the 'export' extra: pip install '.[export]'")

import onnx  # noqa: E402
import torch  # noqa: E402

from export.nets import DepthNet, NormalNet, PointformerNet, Stage1Net  # noqa: E402
from export.quantize import INT8_FILE, add_int8_graph, calibration_feeds, output_head_nodes, stage1_metrics  # noqa: E402
from export.to_onnx import export_models  # noqa: E402
from transnet_infer.categories import CATEGORIES  # noqa: E402
from transnet_infer.cli import main as cli_main  # noqa: E402
from transnet_infer.errors import InputError, ModelError  # noqa: E402
from transnet_infer.estimator import Estimator  # noqa: E402
from transnet_infer.io import ClearPoseDataset  # noqa: E402
from transnet_infer.models import INT8_ENTRY, ModelSet, load_manifest, sha256_file  # noqa: E402
from transnet_infer.pipeline import crop, normalize  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "synthetic_scene"
P, N = 32, 32
PATCHES = 8
SEED = 0
MEAN_SIZES = {c.name: [0.05 + 0.01 * c.id, 0.06, 0.1 + 0.02 * c.id] for c in CATEGORIES}
PROVENANCE = {"trained": False, "data_seed": None, "data": "none (test)", "command": "pytest"}
# Loose bounds for an 8-bit net calibrated on 8 patches (measured: 0.02 mm mean, 0.13 mm max, 1.8 degrees):
# mean depth error under 1 mm and any pixel under 5 mm; mean normal angle under 5 degrees.
DEPTH_MEAN_M, DEPTH_MAX_M, ANGLE_MEAN_DEG = 0.001, 0.005, 5.0


def _narrow_nets() -> tuple[Stage1Net, PointformerNet]:
    torch.manual_seed(0)
    stage1 = Stage1Net(DepthNet(4, levels=2, embed=4), NormalNet(4, levels=2))
    # Trained-like BatchNorm statistics, so that the folded convolutions have varied channel scales
    # (what per-channel weight quantisation is for).
    gen = torch.Generator().manual_seed(0)
    for m in stage1.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(0.1 * torch.randn(m.num_features, generator=gen))
            m.running_var.copy_(0.2 + 2.0 * torch.rand(m.num_features, generator=gen))
    stage2 = PointformerNet(dim=16, blocks=1, heads=2, ffn_mult=1, global_dim=16, decoder_dim=16)
    return stage1.eval(), stage2.eval()


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> tuple[Path, Path]:
    """(fp32-only folder, the same folder with the int8 graph added)."""
    base = tmp_path_factory.mktemp("quant")
    fp32 = base / "fp32"
    export_models(fp32, *_narrow_nets(), patch_size=P, num_points=N, mean_sizes=MEAN_SIZES, provenance=PROVENANCE)
    int8 = base / "int8"
    shutil.copytree(fp32, int8)
    feeds = calibration_feeds(EXAMPLE, int8, PATCHES, seed=SEED, threads=1)
    add_int8_graph(int8, feeds, {"data": str(EXAMPLE), "patches": PATCHES, "command": "pytest"})
    return fp32, int8


def _first_frame_patches(model_dir: Path):
    """Stage-1 inputs of the first frame calibration visits, made with crop/normalize directly."""
    m = load_manifest(model_dir)
    dataset = ClearPoseDataset(EXAMPLE, load_true=False)
    refs = dataset.refs()
    frame = dataset.load(refs[np.random.default_rng(SEED).permutation(len(refs))[0]])
    rgbs, depths = [], []
    for inst in frame.instances:
        mask = frame.label == inst.object_id
        box = crop.box_from_mask(mask, m.crop_scale, m.min_crop_px, m.patch_size)
        rgb, depth, _ = crop.crop_instance(frame.rgb, frame.depth, mask, box)
        rgbs.append(rgb)
        depths.append(depth)
    dn = m.depth_norm
    d, lo, hi = normalize.normalize_depth(np.stack(depths), dn.range_min, dn.range_max, dn.margin, dn.min_span)
    return normalize.normalize_rgb(np.stack(rgbs), m.rgb_mean, m.rgb_std), d[:, None], lo, hi


def test_calibration_patches_are_the_runtime_inputs(folders):
    _, int8 = folders
    rgb, depth, _, _ = _first_frame_patches(int8)
    feeds = calibration_feeds(EXAMPLE, int8, len(rgb), seed=SEED, threads=1)
    assert feeds["rgb"].shape == (len(rgb), 3, P, P) and feeds["depth"].shape == (len(rgb), 1, P, P)
    np.testing.assert_allclose(feeds["rgb"], rgb, rtol=0, atol=1e-6)
    np.testing.assert_allclose(feeds["depth"], depth, rtol=0, atol=1e-6)


def test_too_few_instances_are_refused(folders):
    fp32, _ = folders
    with pytest.raises(Exception, match="patches"):
        calibration_feeds(EXAMPLE, fp32, 10_000, threads=1)


def test_int8_graph_is_per_channel_qdq_with_float_heads(folders):
    _, int8 = folders
    model = onnx.load(str(int8 / INT8_FILE))
    inits = {t.name: t for t in model.graph.initializer}
    convs = [n for n in model.graph.node if n.op_type == "Conv"]
    producer = {o: n for n in model.graph.node for o in n.output}
    heads = set(output_head_nodes(model))
    assert len(heads) == 2  # the depth head and the normals head
    for conv in convs:
        w = producer.get(conv.input[1])
        if conv.name in heads:
            assert w is None or w.op_type != "DequantizeLinear", conv.name
            continue
        assert w is not None and w.op_type == "DequantizeLinear", conv.name
        q, scale = inits[w.input[0]], inits[w.input[1]]
        out_channels = q.dims[0]
        assert q.data_type == onnx.TensorProto.INT8
        assert list(scale.dims) == [out_channels], conv.name  # one scale per output channel


def test_int8_outputs_are_close_to_fp32(folders):
    _, int8 = folders
    rgb, depth, lo, hi = _first_frame_patches(int8)
    feeds = {"rgb": rgb, "depth": depth}
    out32 = ModelSet(int8, threads=1).run("stage1", feeds, 16)
    out8 = ModelSet(int8, threads=1, precision="int8").run("stage1", feeds, 16)
    d32 = normalize.denormalize_depth(out32["depth_out"][:, 0], lo, hi)
    d8 = normalize.denormalize_depth(out8["depth_out"][:, 0], lo, hi)
    err = np.abs(d8.astype(np.float64) - d32)
    assert err.mean() < DEPTH_MEAN_M and err.max() < DEPTH_MAX_M, (err.mean(), err.max())
    assert not np.array_equal(out8["depth_out"], out32["depth_out"])  # it really is another graph
    cos = np.clip(np.sum(out8["normals"].astype(np.float64) * out32["normals"], axis=1), -1, 1)
    assert np.degrees(np.arccos(cos)).mean() < ANGLE_MEAN_DEG


def test_estimator_runs_int8_and_fp32_stays_default(folders):
    fp32, int8 = folders
    dataset = ClearPoseDataset(EXAMPLE, load_true=False)
    frame = dataset.load(dataset.refs()[0])
    categories = {i.object_id: i.category for i in frame.instances}
    args = (frame.rgb, frame.depth, frame.K, frame.label, categories)
    default = Estimator(int8, threads=1)
    quantised = Estimator(int8, threads=1, precision="int8")
    assert default.precision == "fp32" and quantised.precision == "int8"
    a, b = default.estimate(*args), quantised.estimate(*args)
    # The default of a folder with an int8 graph answers exactly as the fp32-only folder does.
    ref = Estimator(fp32, threads=1).estimate(*args)
    assert [(e.R.tolist(), e.t.tolist()) for e in a.instances] == [(e.R.tolist(), e.t.tolist()) for e in ref.instances]
    assert [e.object_id for e in b.instances] == list(categories)
    for e in b.instances:
        assert np.all(np.isfinite(e.t)) and np.allclose(e.R @ e.R.T, np.eye(3), atol=1e-6)


def test_manifest_entry_verifies(folders):
    fp32, int8 = folders
    raw = json.loads((int8 / "manifest.json").read_text())
    entry = raw[INT8_ENTRY]
    assert entry["sha256"] == sha256_file(int8 / INT8_FILE)
    assert entry["inputs"] == raw["stage1"]["inputs"] and entry["outputs"] == raw["stage1"]["outputs"]
    meta = {p.key: p.value for p in onnx.load(str(int8 / INT8_FILE)).metadata_props}
    assert meta["transnet_infer.stage"] == INT8_ENTRY and meta["transnet_infer.precision"] == "int8"
    assert json.loads(meta["transnet_infer.manifest"]) == load_manifest(fp32).facts()
    # The fp32 entries are untouched.
    old = json.loads((fp32 / "manifest.json").read_text())
    assert {k: v for k, v in raw.items() if k != INT8_ENTRY} == old


def test_tampered_int8_graph_is_refused_but_fp32_still_loads(folders, tmp_path):
    _, int8 = folders
    copy = tmp_path / "models"
    shutil.copytree(int8, copy)
    data = bytearray((copy / INT8_FILE).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / INT8_FILE).write_bytes(bytes(data))
    with pytest.raises(ModelError, match="stage1_int8.onnx.*sha256"):
        ModelSet(copy, precision="int8")
    assert ModelSet(copy).precision == "fp32"


def test_int8_without_graph_or_bad_precision_is_refused(folders):
    fp32, _ = folders
    with pytest.raises(ModelError, match="precision 'int8' needs a 'stage1_int8' graph entry"):
        Estimator(fp32, precision="int8")
    with pytest.raises(InputError, match="precision: must be one of"):
        ModelSet(fp32, precision="fp16")


def test_int8_entry_with_another_interface_is_refused(folders, tmp_path):
    _, int8 = folders
    copy = tmp_path / "models"
    shutil.copytree(int8, copy)
    raw = json.loads((copy / "manifest.json").read_text())
    raw[INT8_ENTRY]["inputs"]["rgb"] = [-1, 3, P * 2, P * 2]
    (copy / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(ModelError, match="'stage1_int8' must have the inputs and outputs of 'stage1'"):
        load_manifest(copy)


def test_stage1_metrics_compare_the_two_graphs(folders):
    _, int8 = folders
    rows = {p: stage1_metrics(int8, EXAMPLE, p, threads=1) for p in ("fp32", "int8")}
    assert rows["fp32"]["patches"] == rows["int8"]["patches"] == 12  # 3 frames x 4 objects
    assert rows["fp32"]["depth"]["n_pixels"] > 0
    assert abs(rows["int8"]["depth"]["mae_m"] - rows["fp32"]["depth"]["mae_m"]) < DEPTH_MEAN_M


def test_predict_command_takes_precision(folders, tmp_path):
    fp32, int8 = folders
    common = ["--threads", "1", "--no-progress"]
    assert cli_main(["predict", str(EXAMPLE), "-o", str(tmp_path / "a"), "--models", str(int8), "--precision", "int8",
                     *common]) == 0
    lines = [json.loads(line) for line in (tmp_path / "a" / "predictions.jsonl").read_text().splitlines()]
    assert len(lines) == 3 and all(len(line["objects"]) == 4 for line in lines)
    # No int8 graph: a setup error before any frame runs.
    assert cli_main(["predict", str(EXAMPLE), "-o", str(tmp_path / "b"), "--models", str(fp32), "--precision", "int8",
                     *common]) == 2


def test_info_lists_the_int8_graph(folders, capsys):
    _, int8 = folders
    assert cli_main(["info", "--json", "--models", str(int8)]) == 0
    files = json.loads(capsys.readouterr().out)["files"]
    entries = {f.get("entry"): f for f in files}
    assert set(entries) == {None, "stage1", "stage2", "stage1_int8"}
    assert entries["stage1_int8"]["sha256"] == entries["stage1_int8"]["expected"]
