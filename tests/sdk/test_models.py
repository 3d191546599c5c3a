"""Model folders: a manifest or graph that does not match is refused, naming the file."""

from pathlib import Path

import pytest
from modelfolders import copy_models, edit_manifest

from transnet_infer.errors import ModelError
from transnet_infer.models import ModelSet, load_manifest, sha256_file


@pytest.fixture()
def model_copy(tmp_path) -> Path:
    return copy_models(tmp_path / "models")


def test_bundled_models_load_and_match_their_manifest():
    ms = ModelSet()
    m = ms.manifest
    assert ms.providers[0] == "CPUExecutionProvider"
    for stage in (m.stage1, m.stage2):
        assert sha256_file(ms.model_dir / stage.file) == stage.sha256
    assert [c.name for c in m.categories] == ["bottle", "bowl", "container", "tableware", "water_cup", "wine_cup"]
    assert all(min(c.mean_size) > 0 for c in m.categories)
    assert m.stage1.inputs["rgb"][-2:] == (m.patch_size, m.patch_size)
    assert m.stage2.inputs["points"][-1] == len(m.point_features) == 10


def test_hash_mismatch_is_refused(model_copy):
    path = model_copy / "stage2.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ModelError, match="stage2.onnx.*sha256"):
        ModelSet(model_copy)


def test_truncated_graph_with_matching_hash_is_refused(model_copy):
    path = model_copy / "stage1.onnx"
    path.write_bytes(path.read_bytes()[:1000])
    edit_manifest(model_copy, lambda d: d["stage1"].update(sha256=sha256_file(path)))
    with pytest.raises(ModelError, match="stage1.onnx.*cannot load"):
        ModelSet(model_copy)


@pytest.mark.parametrize("field", ["patch_size", "categories", "depth_norm", "stage1", "provenance", "rgb_std"])
def test_missing_field_is_named(model_copy, field):
    edit_manifest(model_copy, lambda d: d.pop(field))
    with pytest.raises(ModelError, match=f"manifest.json.*'{field}' is missing"):
        load_manifest(model_copy)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(patch_size="128"), "patch_size"),
        (lambda d: d.update(format_version=99), "format_version"),
        (lambda d: d["depth_norm"].update(margin=float("nan")), "depth_norm.margin"),
        (lambda d: d["depth_norm"].update(range_max=d["depth_norm"]["range_min"]), "range_max must exceed"),
        (lambda d: d["depth_norm"].update(range_min=-0.1), "depth_norm.range_min"),
        (lambda d: d["depth_norm"].update(min_span=0.0), "depth_norm.min_span"),
        (lambda d: d.update(rgb_std=[0.2, 0.0, 0.2]), "rgb_std"),
        (lambda d: d.update(rgb_mean=[0.5, 0.5]), "rgb_mean"),
        (lambda d: d.update(crop_scale=0.0), "crop_scale"),
        (lambda d: d.update(min_crop_px=-1), "min_crop_px"),
        (lambda d: d["categories"][0].update(symmetry="none"), "SPEC category table"),
        (lambda d: d["categories"][2].update(mean_size=[0.1, -0.1, 0.1]), r"categories\[2\].mean_size"),
        (lambda d: d["stage1"].update(sha256="abc"), "stage1.sha256"),
        (lambda d: d["categories"][2].update(x_axis="pca"), r"categories\[2\].x_axis"),
        (lambda d: d["categories"][0].update(x_axis="footprint"), r"categories\[0\].x_axis.*only for a category"),
        (lambda d: d["categories"][1].update(rest_weight=1.5), r"categories\[1\].rest_weight.*\[0, 1\]"),
        (lambda d: d["categories"][1].update(rest_weight=float("nan")), r"categories\[1\].rest_weight"),
        (lambda d: d["categories"][1].update(rest_weight="0.5"), r"categories\[1\].rest_weight"),
        (lambda d: d["categories"][1].update(rest_weight=True), r"categories\[1\].rest_weight"),
    ],
)
def test_wrong_field_is_named(model_copy, edit, message):
    edit_manifest(model_copy, edit)
    with pytest.raises(ModelError, match=message):
        load_manifest(model_copy)


def test_x_axis_source_is_read_and_defaults_to_the_network(model_copy):
    by_name = {c.name: c.x_axis for c in load_manifest(model_copy).categories}
    assert by_name == {"bottle": "network", "bowl": "network", "container": "footprint", "tableware": "network",
                       "water_cup": "network", "wine_cup": "network"}
    # A folder written before the field existed: every x from the network.
    edit_manifest(model_copy, lambda d: [c.pop("x_axis") for c in d["categories"]])
    assert {c.x_axis for c in load_manifest(model_copy).categories} == {"network"}


def test_rest_weight_is_read_and_defaults_to_half_way(model_copy):
    by_name = {c.name: c.rest_weight for c in load_manifest(model_copy).categories}
    assert by_name == {"bottle": 0.0, "bowl": 0.5, "container": 0.5, "tableware": 0.5, "water_cup": 0.5,
                       "wine_cup": 0.5}
    # A folder written before the field existed: every category half way (docs/SPEC.md §2.7).
    edit_manifest(model_copy, lambda d: [c.pop("rest_weight") for c in d["categories"]])
    assert {c.rest_weight for c in load_manifest(model_copy).categories} == {0.5}


def test_bad_json_is_refused(model_copy):
    (model_copy / "manifest.json").write_text("{not json")
    with pytest.raises(ModelError, match="manifest.json.*not valid JSON"):
        load_manifest(model_copy)


def test_missing_folder_is_refused(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        ModelSet(tmp_path / "nowhere")


def test_graph_names_must_match_manifest(model_copy):
    def rename(d):
        d["stage2"]["inputs"]["pts"] = d["stage2"]["inputs"].pop("points")

    edit_manifest(model_copy, rename)
    with pytest.raises(ModelError, match="stage2.onnx.*inputs"):
        ModelSet(model_copy)


def test_graph_shapes_must_match_manifest(model_copy):
    edit_manifest(model_copy, lambda d: d["stage1"]["inputs"].update(rgb=[-1, 3, 64, 64]))
    with pytest.raises(ModelError, match="stage1.onnx.*'rgb' has shape"):
        ModelSet(model_copy)


def test_metadata_must_agree_with_manifest(model_copy):
    edit_manifest(model_copy, lambda d: d.update(num_points=d["num_points"] + 1))
    with pytest.raises(ModelError, match="stage1.onnx.*metadata disagrees.*num_points"):
        ModelSet(model_copy)


def test_unknown_provider_is_refused():
    with pytest.raises(ModelError, match="not available"):
        ModelSet(providers=["NoSuchExecutionProvider"])
