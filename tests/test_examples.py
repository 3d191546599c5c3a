"""The example scripts: run exactly as the README shows them on the bundled example, and on a
capture made from it."""

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from transnet_infer.io import ClearPoseDataset
from transnet_infer.io import images as imageio

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "synthetic_scene"


def _readme_examples() -> str:
    """The README's bash block that runs the example scripts."""
    blocks = re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    (block,) = [b for b in blocks if "examples/embed_estimator.py" in b]
    return block


def test_the_readme_runs_the_examples_on_the_bundled_example():
    block = _readme_examples()
    assert "examples/realsense_capture.py" in block
    # `python` is this interpreter, as in the environment the README's install made.
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    run = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    lines = run.stdout.splitlines()
    assert any(line.startswith("3 frames in") and line.endswith("0 failed") for line in lines)
    assert sum("test/scene_00000/000000 #" in line for line in lines) == 4
    estimate = json.loads(lines[-1])  # realsense_capture's predictions line
    assert [o["category"] for o in estimate["objects"]] == ["bowl", "bottle"]
    assert "Traceback" not in run.stderr


def test_embed_estimator_refuses_a_bad_folder_clearly(tmp_path, capsys):
    assert _script("embed_estimator").main([str(tmp_path / "nothing")]) == 2
    assert _script("embed_estimator").main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"error: {tmp_path / 'nothing'}: not a folder" in err
    assert f"error: {tmp_path}: no *-color.png in this folder or below it" in err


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
