"""Symbolic links in an input tree: each real folder is read once; loops and aliases are noted.

Both readers (generic folder and ClearPose layout) and `predict` on top of them.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from test_datasets import EXPECTED_KEYS, make_dataset
from test_folder_reader import K, write_frame, write_json

from transnet_infer.io.clearpose import ClearPoseDataset
from transnet_infer.io.folder import FolderDataset
from transnet_infer.io.sources import InputSource


@pytest.fixture()
def capture(tmp_path):
    root = tmp_path / "in"
    for run in ("run1", "run2"):
        write_frame(root / run, "000000", 1)
        write_json(root / run / "camera.json", {"K": K, "depth_unit": 0.001, "instances": {"3": "water_cup"}})
    return root


def test_loops_are_not_followed_and_are_noted(capture):
    os.symlink("..", capture / "run1" / "loop")
    os.symlink(".", capture / "self")
    os.symlink("..", capture / "up")
    ds = FolderDataset(capture)
    assert [r.key for r in ds.refs()] == ["in/run1/000000", "in/run2/000000"]
    assert len(ds.tree_notes) == 3 and all("a loop; not followed" in n for n in ds.tree_notes)
    assert any(n.startswith(f"{capture / 'run1' / 'loop'}: symbolic link to {capture.resolve()}")
               for n in ds.tree_notes)


def test_an_alias_folder_does_not_double_frames(capture):
    os.symlink("run1", capture / "latest")
    ds = FolderDataset(capture)
    # The real folder keeps its name, whatever the alias's place in the natural order.
    assert [r.key for r in ds.refs()] == ["in/run1/000000", "in/run2/000000"]
    (note,) = ds.tree_notes
    assert f"{capture / 'latest'}: symbolic link to {(capture / 'run1').resolve()} already read as" in note
    assert "read twice; not followed" in note


def test_a_link_to_a_folder_outside_the_input_is_followed_once(capture, tmp_path):
    outside = tmp_path / "disk2" / "cap"
    write_frame(outside, "000005", 2)
    write_json(outside / "camera.json", {"K": K, "depth_unit": 0.001, "instances": {"3": "bowl"}})
    os.symlink(outside, capture / "ext")
    os.symlink(outside, capture / "ext_again")
    ds = FolderDataset(capture)
    assert [r.key for r in ds.refs()] == ["in/run1/000000", "in/run2/000000", "in/ext/000005"]
    assert len(ds.tree_notes) == 1 and "ext_again" in ds.tree_notes[0]


def test_a_folder_of_self_and_parent_links_is_walked_at_once(capture):
    # Before, `self -> .` and `up -> ..` kept predict walking for minutes; give it 60 s in all.
    os.symlink(".", capture / "run1" / "self")
    os.symlink("..", capture / "run1" / "up")
    code = f"from transnet_infer.io.sources import InputSource; print(len(InputSource({str(capture)!r}).keys()))"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.stdout.strip() == "2", run.stderr


def test_clearpose_alias_set_and_scene_are_read_once(tmp_path):
    root = tmp_path / "clearpose"
    make_dataset(root)
    os.symlink("set2", root / "latest")  # an alias set
    os.symlink("scene2", root / "set2" / "scene2_copy")  # an alias scene
    os.symlink("..", root / "set10" / "loop")  # a loop inside a set
    ds = ClearPoseDataset(root, load_true=False)
    assert [r.key for r in ds.refs()] == EXPECTED_KEYS
    notes = ds.tree_notes
    assert len(notes) == 3
    assert any(n.startswith(f"{root.resolve() / 'latest'}: symbolic link to") and "read twice" in n for n in notes)
    assert any("scene2_copy" in n and "read twice" in n for n in notes)
    assert any("loop" in n and "a loop; not followed" in n for n in notes)
    assert InputSource(root).tree_notes == notes


def test_predict_warns_about_the_links_it_left_out(capture, tmp_path, capsys):
    os.symlink("run1", capture / "latest")
    from transnet_infer.cli import main

    assert main(["predict", str(capture), "-o", str(tmp_path / "out"), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert f"warning: {capture / 'latest'}: symbolic link to" in captured.err
    assert "1 symbolic link(s) to folders not followed" in captured.out
    assert "2 frames: 2 estimated" in captured.out
