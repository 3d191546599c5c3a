"""The generic folder reader (transnet_infer/io/folder.py) on folders written with tests/builders.py."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from builders import write_json, write_pngs

from transnet_infer.errors import DatasetError
from transnet_infer.io.folder import FolderDataset, parse_instances

H, W = 12, 16
K = [[20.0, 0.0, 7.5], [0.0, 21.0, 5.5], [0.0, 0.0, 1.0]]


def write_frame(folder: Path, frame_id: str, seed: int, ids=(3, 7)) -> dict:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    raw = rng.integers(1, 5000, (H, W)).astype(np.uint16)
    label = np.zeros((H, W), np.uint16)
    for j, i in enumerate(ids):
        label[2 + 4 * j : 5 + 4 * j, 2:9] = i
    write_pngs(folder, frame_id, {"color": rgb, "depth": raw, "label": label})
    return {"rgb": rgb, "raw": raw, "label": label}


@pytest.fixture()
def capture(tmp_path) -> tuple[Path, dict]:
    root = tmp_path / "capture"
    images = {
        "a/2": write_frame(root / "a", "2", 1),
        "a/10": write_frame(root / "a", "10", 2),
        "b/0": write_frame(root / "b", "0", 3),
    }
    write_json(root / "a" / "camera.json", {"K": K, "depth_unit": 0.00025, "instances": {"3": "water_cup", "7": 3}})
    write_json(root / "a" / "10-meta.json", {"depth_unit": 0.001, "instances": {"7": "beaker_2", "3": "wine_cup_4"}})
    write_json(root / "b" / "0-meta.json", {"K": K, "depth_unit": 0.001, "instances": {"7": "bottle"}})
    return root, images


def test_frames_are_found_in_natural_order_with_keys_relative_to_the_parent(capture):
    root, _ = capture
    keys = [ref.key for ref in FolderDataset(root).refs()]
    assert keys == ["capture/a/2", "capture/a/10", "capture/b/0"]
    assert [ref.key for ref in FolderDataset(root / "b").refs()] == ["b/0"]


def test_load_reads_images_units_and_categories(capture):
    root, images = capture
    ds = FolderDataset(root)
    first, second, third = (ds.load(ref) for ref in ds.refs())
    assert np.array_equal(first.rgb, images["a/2"]["rgb"])
    assert np.array_equal(first.label, images["a/2"]["label"])
    np.testing.assert_allclose(first.depth, images["a/2"]["raw"] * 0.00025, rtol=1e-6)
    assert first.depth.dtype == np.float32 and first.depth_unit == 0.00025
    assert first.categories == {3: "water_cup", 7: "container"}  # id 3 = container
    assert np.array_equal(first.K, np.array(K))
    # The frame's own file overrides depth_unit and instances field by field; K comes from camera.json.
    np.testing.assert_allclose(second.depth, images["a/10"]["raw"] * 0.001, rtol=1e-6)
    assert second.categories == {3: "wine_cup"}
    assert second.skipped == ((7, "beaker_2", "name 'beaker_2' maps to none of the categories"),)
    assert third.categories == {7: "bottle"}


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda r: (r / "b" / "0-depth.png").unlink(), "0-depth.png: missing file"),
        (lambda r: (r / "b" / "0-label.png").write_bytes(b"\x89PNG\r\n\x1a\n1234"), "truncated PNG"),
        (lambda r: cv2.imwrite(str(r / "b" / "0-depth.png"), np.ones((6, 8), np.uint16)), "differs from the colour"),
        (lambda r: write_json(r / "b" / "0-meta.json", {"K": K, "depth_unit": 0.001, "instances": {"9": "bottle"}}),
         "[9] of 0-meta.json have no pixel"),
        (lambda r: write_json(r / "b" / "0-meta.json", {"K": K, "instances": {"7": "bottle"}}),
         "field 'depth_unit' is in neither"),
        (lambda r: write_json(r / "b" / "0-meta.json", {"K": K, "depth_unit": 0, "instances": {}}), "[depth_unit]"),
        (lambda r: write_json(r / "b" / "0-meta.json", {"K": [[1, 0], [0, 1]], "depth_unit": 1e-3, "instances": {}}),
         "[K]: must have shape (3, 3), got (2, 2)"),
        (lambda r: write_json(r / "b" / "0-meta.json", {"K": [[500, 0, 320], [0, float("nan"), 240], [0, 0, 1]],
                                                         "depth_unit": 1e-3, "instances": {}}),
         "[K]: has non-finite entries (NaN or inf): K[1, 1] = nan"),
        (lambda r: (r / "b" / "0-meta.json").write_text("{"), "not valid JSON"),
    ],
)
def test_bad_frames_name_the_file_and_field(capture, edit, message):
    root, _ = capture
    edit(root)
    ds = FolderDataset(root)
    ref = ds.refs()[2]
    with pytest.raises(DatasetError) as err:
        ds.load(ref)
    assert message in str(err.value)
    ds.load(ds.refs()[0])  # other frames are unaffected


@pytest.mark.parametrize(
    ("instances", "message"),
    [
        ({"0": "bottle"}, "positive integers"),
        ({"x": "bottle"}, "positive integers"),
        ({"3": 9}, "category id 9"),
        ({"3": True}, "a category name or id"),
        ({"3": [1]}, "a category name or id"),
        (["bottle"], "expected an object"),
    ],
)
def test_bad_instance_maps_are_refused(instances, message):
    with pytest.raises(DatasetError, match=message):
        parse_instances(instances, Path("camera.json"))


def test_a_folder_without_frames_is_refused(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no \\*-color.png"):
        FolderDataset(tmp_path / "empty")
    with pytest.raises(DatasetError, match="not a folder"):
        FolderDataset(tmp_path / "missing")
