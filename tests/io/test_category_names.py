"""Category names in any case (`Bottle`), in the readers and the Estimator; unknown names are
skipped visibly: counted and named in predict's summary."""

from __future__ import annotations

import numpy as np
from test_folder_reader import K, write_frame, write_json

from transnet_infer import Estimator
from transnet_infer.categories import category_of_object
from transnet_infer.cli import main
from transnet_infer.io.folder import FolderDataset, parse_instances


def test_object_names_map_to_categories_in_any_case():
    assert category_of_object("Bottle").name == "bottle"
    assert category_of_object(" WATER_CUP_3 ").name == "water_cup"
    assert category_of_object("Wine_Cup").name == "wine_cup"
    assert category_of_object("Beaker_1") is None


def test_the_folder_reader_accepts_any_case(tmp_path):
    categories, skipped = parse_instances({"3": "Bottle", "7": "Water_Cup_2"}, tmp_path / "camera.json")
    assert categories == {3: "bottle", 7: "water_cup"} and skipped == []
    write_frame(tmp_path / "cap", "000000", 1)
    write_json(tmp_path / "cap" / "camera.json", {"K": K, "depth_unit": 0.001, "instances": {"3": "BOWL"}})
    ds = FolderDataset(tmp_path / "cap")
    assert ds.load(ds.refs()[0]).categories == {3: "bowl"}


def test_the_estimator_accepts_any_case():
    rng = np.random.default_rng(0)
    h, w = 60, 80
    rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), 0.8, np.float32)
    label = np.zeros((h, w), np.int32)
    label[20:40, 30:50] = 1
    r = Estimator().estimate(rgb, depth, np.array([[80.0, 0, 40], [0, 80, 30], [0, 0, 1]]), label, {1: "Bottle"})
    assert [e.category for e in r.instances] == ["bottle"]


def test_predict_names_the_unknown_categories_in_its_summary(tmp_path, capsys):
    cap = tmp_path / "cap"
    for i in range(2):
        write_frame(cap, f"00000{i}", i)
    write_json(cap / "camera.json", {"K": K, "depth_unit": 0.001, "instances": {"3": "Bottle", "7": "botle"}})
    assert main(["predict", str(cap), "-o", str(tmp_path / "out"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "2 instances estimated, 2 skipped" in out
    assert "2 of the skipped instances have no category:" in out
    assert "  skipped x2: name 'botle' maps to none of the categories" in out
