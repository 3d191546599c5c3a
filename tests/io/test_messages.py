"""Messages that name what is really wrong: both places a field was looked for, and a folder
where a file should be."""

from __future__ import annotations

import pytest
from test_datasets import make_dataset
from test_folder_reader import K, write_frame, write_json

from transnet_infer.errors import DatasetError
from transnet_infer.io.clearpose import ClearPoseDataset, read_objects_csv
from transnet_infer.io.folder import FolderDataset


def _load_first(folder):
    ds = FolderDataset(folder)
    return ds.load(ds.refs()[0])


def test_a_missing_camera_json_names_both_places_looked_in(tmp_path):
    write_frame(tmp_path / "cap", "000000", 1)
    with pytest.raises(DatasetError) as err:
        _load_first(tmp_path / "cap")
    assert str(err.value) == (f"{tmp_path / 'cap'} [K]: field 'K' is in neither camera.json nor 000000-meta.json "
                              "of this folder (neither file exists)")
    write_json(tmp_path / "cap" / "camera.json", {"depth_unit": 0.001, "instances": {}})
    with pytest.raises(DatasetError, match=r"in neither camera.json nor 000000-meta.json of this folder "
                                           r"\(camera.json exists without it\)"):
        _load_first(tmp_path / "cap")


def test_a_folder_where_a_frame_file_should_be_is_named_as_such(tmp_path):
    write_frame(tmp_path / "cap", "000000", 1)
    write_json(tmp_path / "cap" / "camera.json", {"K": K, "depth_unit": 0.001, "instances": {"3": "bowl"}})
    (tmp_path / "cap" / "000000-depth.png").unlink()
    (tmp_path / "cap" / "000000-depth.png").mkdir()
    with pytest.raises(DatasetError, match=r"000000-depth.png: is a directory, not a file"):
        _load_first(tmp_path / "cap")
    (tmp_path / "cap" / "000000-meta.json").mkdir()
    with pytest.raises(DatasetError, match=r"000000-meta.json: is a directory, not a JSON file"):
        _load_first(tmp_path / "cap")


def test_a_folder_in_place_of_a_clearpose_file(tmp_path):
    root = tmp_path / "cp"
    make_dataset(root)
    scene = root / "set10" / "scene1"
    (scene / "000000-color.png").unlink()
    (scene / "000000-color.png").mkdir()
    ds = ClearPoseDataset(scene, load_true=False)
    with pytest.raises(DatasetError, match=r"000000-color.png: is a directory, not a file"):
        ds.load(ds.refs()[0])
    (tmp_path / "objects.csv").mkdir()
    with pytest.raises(DatasetError, match=r"objects.csv: is a directory, not a file"):
        read_objects_csv(tmp_path / "objects.csv")
