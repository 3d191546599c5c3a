"""The export's two rewrites: decoders that apply the per-instance part once, and provenance
without machine paths (export/nets/pointformer.py, export/to_onnx.py)."""

from __future__ import annotations

import json
import re

import pytest

torch = pytest.importorskip("torch", reason="needs the 'export' extra: pip install '.[export]'")
pytest.importorskip("onnx", reason="needs the 'export' extra: pip install '.[export]'")


from export.nets import DepthNet, NormalNet, PointformerNet, Stage1Net  # noqa: E402
from export.to_onnx import export_models, portable_provenance  # noqa: E402
from transnet_infer.categories import CATEGORIES  # noqa: E402
from transnet_infer.models import ModelSet, default_model_dir  # noqa: E402

MACHINE_PATH = re.compile(rb"/(?:work|root|home|tmp|usr|opt|mnt|var|data|Users)/")


def concatenated_forward(net: PointformerNet, points, xyz, category):
    """Stage 2 as first written: every decoder's first layer on [feat, glob, category] (+ xyz) at every point."""
    feat = net.lift(points)
    for block in net.blocks:
        feat = block(feat)
    feat = net.norm(feat)
    glob = net.pool(feat).amax(dim=1)
    n = points.shape[1]
    dec_in = torch.cat([feat, glob.unsqueeze(1).expand(-1, n, -1), category.unsqueeze(1).expand(-1, n, -1)], dim=-1)

    def decode(dec, x):
        return dec.out(dec.mlp(x).amax(dim=1))

    def axis(raw):
        return torch.nn.functional.normalize(raw[:, :3], dim=1), torch.sigmoid(raw[:, 3:4])

    z, cz = axis(decode(net.z_dec, dec_in))
    x, cx = axis(decode(net.x_dec, dec_in))
    return decode(net.t_dec, torch.cat([dec_in, xyz], dim=-1)), z, cz, x, cx, decode(net.s_dec, dec_in)


@pytest.mark.parametrize(("batch", "n", "seed"), [(1, 13, 0), (3, 200, 1), (5, 512, 2)])
def test_decoders_in_two_parts_match_the_concatenated_form(batch, n, seed):
    torch.manual_seed(seed)
    net = PointformerNet().eval()
    points, xyz = torch.rand(batch, n, 10), 0.05 * torch.randn(batch, n, 3)
    category = torch.eye(6)[torch.randint(0, 6, (batch,))]
    with torch.no_grad():
        got, ref = net(points, xyz, category), concatenated_forward(net, points, xyz, category)
    for a, b in zip(got, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_provenance_paths_become_relative_to_the_run_folder():
    prov = {"data": "dataset /work/data/synth, training sets ['train']",
            "command": "python -m export.train all --run-dir /work/data/run3 --stage2-init=/work/data/run2/s2.pt",
            "nested": [{"init": "/work/data/run3/stage2/stage2.pt"}], "ratio": "1/2", "seed": 0}
    assert portable_provenance(prov, "/work/data/run3") == {
        "data": "dataset ../synth, training sets ['train']",
        "command": "python -m export.train all --run-dir . --stage2-init=../run2/s2.pt",
        "nested": [{"init": "stage2/stage2.pt"}], "ratio": "1/2", "seed": 0}


def test_an_export_ships_no_machine_path(tmp_path):
    torch.manual_seed(0)
    run = tmp_path / "run"
    # Narrow nets with every kind of module of the default ones (a block, a level of each U-Net):
    # it is the kinds of node that carry the exporter's annotations, not how many repeat.
    out = export_models(
        run / "models", Stage1Net(DepthNet(4, levels=1, embed=4), NormalNet(4, levels=1)),
        PointformerNet(dim=16, blocks=1, heads=2, global_dim=16, decoder_dim=16),
        patch_size=32, num_points=16, mean_sizes={c.name: [0.1, 0.1, 0.1] for c in CATEGORIES},
        provenance={"trained": False, "data_seed": None, "data": f"dataset {tmp_path / 'synth'}",
                    "command": f"python -m export.to_onnx --out {run / 'models'}"},
        run_dir=run,
    )
    folder = out.parent
    for f in folder.iterdir():
        assert not MACHINE_PATH.search(f.read_bytes()), f"{f.name} names a path of this machine"
    prov = json.loads(out.read_text())["provenance"]
    assert prov["data"] == "dataset ../synth" and prov["command"] == "python -m export.to_onnx --out models"
    ModelSet(folder)  # hashes, interface and metadata still agree


def test_the_shipped_models_name_no_machine_path():
    folder = default_model_dir()
    for f in sorted(folder.iterdir()):
        hit = MACHINE_PATH.search(f.read_bytes())
        assert hit is None, f"{f.name} holds {hit.group(0)!r}: an absolute path of the machine that made it"


def test_the_shipped_stage2_applies_the_instance_part_once():
    """Multiply-adds of the shipped stage 2 (N = 512): the first design's 732.2 M less, in each of
    the four decoders, the 262 per-instance channels times 128 outputs at every point but once;
    with the per-instance input normalisation the lift's first layer takes 17 inputs, not 10."""
    from benchmarks.speed import stage_macs
    from export.nets.point_inputs import NORMALIZED_DIM
    from transnet_infer.models import load_manifest

    n, per_instance, hidden = 512, 256 + 6, 128
    norm = load_manifest(default_model_dir()).provenance.get("training", {}).get("stage2", {}).get("input_norm")
    lift_inputs = NORMALIZED_DIM if norm == "instance" else 10
    assert stage_macs(default_model_dir())["stage2"] == (732_235_520 - 4 * (n - 1) * per_instance * hidden
                                                         + (lift_inputs - 10) * hidden * n)
