"""Tampered model folders are refused at Estimator(), with an error naming the file.

tests/test_models.py checks ModelSet; this checks the public entry point, and tampering that
keeps every hash right: the two graphs swapped (manifest hashes updated), metadata stripped or
edited (hash updated), a graph with another input shape, a symlinked folder entry. Nothing
outside the folder may be opened: the outside file is made unreadable garbage, so loading it
would fail differently.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

pytest.importorskip("onnx", reason="needs the 'export' extra: pip install '.[export]'")

import onnx  # noqa: E402
from backends import BACKENDS  # noqa: E402
from modelfolders import copy_models, edit_manifest  # noqa: E402

from transnet_infer import Estimator, ModelError  # noqa: E402
from transnet_infer.models import METADATA_MANIFEST_KEY, METADATA_STAGE_KEY, sha256_file  # noqa: E402


@pytest.fixture()
def models(tmp_path) -> Path:
    return copy_models(tmp_path / "models")


@pytest.fixture(params=BACKENDS)
def backend(request) -> str:
    """Every check holds on every backend: each compiles the bytes it hashed and checks what it compiled."""
    return request.param


def rehash(folder: Path) -> None:
    """Make the manifest's hashes match the graphs again: only the content checks are left."""
    def update(d):
        for stage in ("stage1", "stage2", "handle"):
            if stage in d:
                d[stage]["sha256"] = sha256_file(folder / d[stage]["file"])

    edit_manifest(folder, update)


def refused(folder: Path, file: str, match: str, backend: str) -> ModelError:
    with pytest.raises(ModelError, match=match) as info:
        Estimator(folder, backend=backend)
    assert Path(info.value.path).name == file, str(info.value)
    return info.value


def test_graphs_swapped_with_hashes_updated(backend, models):
    (models / "stage1.onnx").rename(models / "tmp.onnx")
    (models / "stage2.onnx").rename(models / "stage1.onnx")
    (models / "tmp.onnx").rename(models / "stage2.onnx")
    rehash(models)
    refused(models, "stage1.onnx", "inputs", backend)


def test_manifest_entries_swapped(backend, models):
    def swap(d):
        d["stage1"]["file"], d["stage2"]["file"] = d["stage2"]["file"], d["stage1"]["file"]
        d["stage1"]["sha256"], d["stage2"]["sha256"] = d["stage2"]["sha256"], d["stage1"]["sha256"]

    edit_manifest(models, swap)
    refused(models, "stage2.onnx", "inputs", backend)


def _rewrite_metadata(path: Path, change) -> None:
    model = onnx.load(str(path))
    props = {p.key: p.value for p in model.metadata_props}
    change(props)
    del model.metadata_props[:]
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda p: p.clear(), "metadata 'transnet_infer.stage'"),
        (lambda p: p.pop(METADATA_MANIFEST_KEY), "missing or not JSON"),
        (lambda p: p.update({METADATA_STAGE_KEY: "stage1"}), "expected 'stage2'"),
        (lambda p: p.update({METADATA_MANIFEST_KEY: json.dumps({**json.loads(p[METADATA_MANIFEST_KEY]),
                                                                 "patch_size": 64})}), "disagrees.*patch_size"),
    ],
    ids=["stripped", "no-manifest", "wrong-stage", "other-patch-size"],
)
def test_metadata_edited_with_hash_updated(backend, models, change, match):
    _rewrite_metadata(models / "stage2.onnx", change)
    rehash(models)
    refused(models, "stage2.onnx", match, backend)


def test_sha256_mismatch_and_truncation_name_the_graph(backend, models):
    path = models / "stage1.onnx"
    path.write_bytes(path.read_bytes()[:-1])
    refused(models, "stage1.onnx", "sha256", backend)
    rehash(models)
    refused(models, "stage1.onnx", "cannot load", backend)


@pytest.mark.parametrize("field", ["num_points", "point_features", "stage2", "format_version"])
def test_manifest_field_missing_at_estimator(backend, models, field):
    edit_manifest(models, lambda d: d.pop(field))
    refused(models, "manifest.json", f"'{field}' is missing", backend)


def test_point_features_reordered_everywhere(backend, models):
    """A manifest and graphs that agree on another feature order are refused by the runtime."""
    order = ["r", "g", "b", "depth", "rx", "ry", "rz", "nx", "ny", "nz"]
    edit_manifest(models, lambda d: d.update(point_features=order))
    for stage in ("stage1", "stage2", "handle"):
        _rewrite_metadata(models / f"{stage}.onnx", lambda p: p.update({METADATA_MANIFEST_KEY: json.dumps(
            {**json.loads(p[METADATA_MANIFEST_KEY]), "point_features": order})}))
    rehash(models)
    with pytest.raises(ModelError, match="point_features") as info:
        Estimator(models, backend=backend)
    assert Path(info.value.path).name == "models"


@pytest.mark.parametrize("kind", ["dotdot", "absolute", "symlink-file", "symlink-folder"])
def test_nothing_is_loaded_from_outside_the_folder(backend, models, tmp_path, kind):
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.copy(models / "stage1.onnx", outside / "x.onnx")
    if kind == "dotdot":
        name = "../outside/x.onnx"
    elif kind == "absolute":
        name = str(outside / "x.onnx")
    elif kind == "symlink-file":
        os.symlink(outside / "x.onnx", models / "link.onnx")
        name = "link.onnx"
    else:
        os.symlink(outside, models / "sub")
        name = "sub/x.onnx"
    edit_manifest(models, lambda d: d["stage1"].update(file=name))
    with pytest.raises(ModelError, match="outside the model folder|absolute path"):
        Estimator(models, backend=backend)


def test_graph_with_other_input_shape(backend, models):
    model = onnx.load(str(models / "stage1.onnx"))
    model.graph.input[0].type.tensor_type.shape.dim[2].dim_value = 64
    onnx.save(model, str(models / "stage1.onnx"))
    rehash(models)
    refused(models, "stage1.onnx", "has shape|cannot load", backend)
