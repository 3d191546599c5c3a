"""The example scripts run on a capture made from the bundled example scene."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from transnet_infer.io import ClearPoseDataset
from transnet_infer.io import images as imageio

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "synthetic_scene"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """The example's first frame saved as a camera would: colour, mm depth, K, one mask per instance."""
    folder = tmp_path_factory.mktemp("capture")
    ds = ClearPoseDataset(EXAMPLE)
    frame = ds.load(ds.refs()[0])
    imageio.write_color(folder / "000000-color.png", frame.rgb)
    imageio.write_depth(folder / "000000-depth.png", frame.depth, 0.001)
    imageio.write_label(folder / "000000-label.png", frame.label)
    instances = {str(i.object_id): i.category for i in frame.instances}
    (folder / "camera.json").write_text(json.dumps({"K": frame.K.tolist(), "depth_unit": 0.001,
                                                    "instances": instances}))
    masks = []
    for inst in frame.instances:
        path = folder / f"mask_{inst.object_id}.png"
        imageio.write_label(path, (frame.label == inst.object_id).astype(np.uint8))
        masks.append(f"{inst.category}={path}")
    (folder / "intrinsics.json").write_text(json.dumps({"fx": frame.K[0, 0], "fy": frame.K[1, 1],
                                                        "ppx": frame.K[0, 2], "ppy": frame.K[1, 2],
                                                        "depth_scale": 0.001}))
    return folder, frame, masks


def test_embed_estimator_loops_over_a_folder(capture, capsys):
    folder, frame, _ = capture
    assert _script("embed_estimator").main([str(folder), "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert out.count("centre (") == len(frame.instances)
    assert "1 frames in" in out and "0 failed" in out


def test_realsense_capture_gives_one_estimate_per_mask(capture, capsys, tmp_path):
    folder, frame, masks = capture
    args = ["--color", str(folder / "000000-color.png"), "--depth", str(folder / "000000-depth.png"),
            "--intrinsics", str(folder / "intrinsics.json"), "--vis", str(tmp_path / "vis.png")]
    for m in masks:
        args += ["--mask", m]
    assert _script("realsense_capture").main(args) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [o["category"] for o in line["objects"]] == [i.category for i in frame.instances]
    # The estimates land near the ground truth (the shipped models are trained; bound: 10 cm).
    for o, inst in zip(line["objects"], frame.instances, strict=True):
        assert np.linalg.norm(np.array(o["t"]) - inst.t) < 0.10
    assert imageio.read_color(tmp_path / "vis.png").shape == frame.rgb.shape


def test_realsense_capture_reports_a_bad_file(capture, capsys):
    folder, _, masks = capture
    args = ["--color", str(folder / "missing.png"), "--depth", str(folder / "000000-depth.png"),
            "--intrinsics", str(folder / "intrinsics.json"), "--mask", masks[0]]
    assert _script("realsense_capture").main(args) == 1
    assert "missing.png" in capsys.readouterr().err
