"""The ``transnet-infer`` command end to end, in-process through ``main(argv)`` and in subprocesses.

The test datasets come from tests/builders.py: a ClearPose-layout root (two scenes, one with
metadata.mat and one with per-frame -meta.mat) and a generic folder.
"""

from __future__ import annotations

import csv
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from builders import MESH_BOXES, OBJECTS, H, W, make_clearpose, make_folder, pose, rot_z

from transnet_infer import __version__
from transnet_infer.batch.output import read_lines
from transnet_infer.cli import main
from transnet_infer.estimator import Estimator

REPO = Path(__file__).resolve().parents[2]

# Run the CLI on the models shipped with the package.
MODEL_ARGS: list[str] = []


@pytest.fixture(scope="module")
def baseline(clearpose, tmp_path_factory) -> Path:
    """One uninterrupted single-process run over the ClearPose dataset, with --vis and --bop."""
    out = tmp_path_factory.mktemp("baseline")
    assert main(["predict", str(clearpose), "-o", str(out), "--vis", "--bop", "--threads", "1", *MODEL_ARGS]) == 0
    return out


def load_jsonl(path: Path) -> list[dict]:
    text = path.read_text()
    assert text.endswith("\n")
    return [json.loads(line) for line in text.splitlines()]


def without_timings(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "timings"} for r in records]


KEYS = ["set1/scene1/000000", "set1/scene1/000001", "set1/scene1/000002", "set1/scene2/000003", "set1/scene2/000004"]


# ---------------------------------------------------------------- predict


def test_one_line_per_frame_in_input_order_with_spec_fields(baseline):
    records = load_jsonl(baseline / "predictions.jsonl")
    assert [r["frame"] for r in records] == KEYS
    for r in records:
        assert "error" not in r
        assert [o["object_id"] for o in r["objects"]] == [1, 2]  # cls_indexes order; the beaker is skipped
        assert [o["category"] for o in r["objects"]] == ["water_cup", "bottle"]
        assert r["skipped"] == [{"object_id": 3, "category": None, "reason": "name 'beaker_1' maps to none of the "
                                                                            "categories"}]
        assert r["timings"]["total"] > 0
        for o in r["objects"]:
            R = np.array(o["R"])
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(R), 1.0, atol=1e-6)
            assert len(o["t"]) == 3 and len(o["size"]) == 3 and all(s > 0 for s in o["size"])
            assert 0.3 < o["t"][2] < 1.5  # metres, in front of the camera
            assert o["score"] == 1.0


def test_vis_images_mirror_the_input_tree(baseline, clearpose):
    for key in KEYS:
        image = cv2.imread(str(baseline / "vis" / f"{key}.png"))
        assert image is not None and image.shape == (H, W, 3)
        original = cv2.imread(str(clearpose / f"{key}-color.png"))
        assert np.count_nonzero(np.any(image != original, axis=2)) > 50  # boxes were drawn
    assert not list((baseline / "vis").rglob("*.tmp"))


def test_bop_csv_matches_the_jsonl(baseline):
    # Named as BOP's evaluation parses it, METHOD_DATASET-SPLIT.csv, with the default names.
    with open(baseline / "transnet_clearpose-test.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    records = load_jsonl(baseline / "predictions.jsonl")
    assert list(rows[0]) == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    assert len(rows) == sum(len(r["objects"]) for r in records)
    # scene names are not numbers: scenes are numbered 1, 2 in input order; frame ids are numbers.
    assert json.loads((baseline / "bop_scene_ids.json").read_text()) == {"set1/scene1": 1, "set1/scene2": 2}
    expected = [((1 if "scene1" in r["frame"] else 2), int(r["frame"][-6:]), o) for r in records for o in r["objects"]]
    for row, (scene_id, im_id, obj) in zip(rows, expected, strict=True):
        assert (int(row["scene_id"]), int(row["im_id"]), int(row["obj_id"])) == (scene_id, im_id, obj["object_id"])
        assert np.allclose(np.array(row["R"].split(), float).reshape(3, 3), obj["R"], atol=1e-8)
        # t is the model origin: the box centre less R times the mesh box's centre (mm).
        low, high = (np.asarray(b) for b in MESH_BOXES[OBJECTS[obj["object_id"]]])
        origin = np.array(obj["t"]) - np.array(obj["R"]) @ ((low + high) / 2)
        assert np.allclose(np.array(row["t"].split(), float), 1000.0 * origin, atol=1e-5)
        assert float(row["time"]) > 0


def test_bop_t_of_the_ground_truth_is_the_annotated_model_origin(clearpose):
    from transnet_infer.batch.output import bop_csv
    from transnet_infer.io.sources import InputSource

    text, _ = bop_csv(truth_lines(), InputSource(clearpose).model_box_centre)
    rows = list(csv.DictReader(text.splitlines()))
    expected = [pose(object_id, f)[1] for f in range(5) for object_id in (1, 2)]
    assert len(rows) == len(expected)
    for row, t in zip(rows, expected, strict=True):
        assert np.allclose(np.array(row["t"].split(), float), 1000.0 * t, atol=1e-6)


@pytest.mark.parametrize(("args", "message"), [
    (["--bop-method", "my_method"], "--bop-method: 'my_method' may not hold '_'"),
    (["--bop-dataset", "clear-pose"], "--bop-dataset: 'clear-pose' may not hold '-'"),
    (["--bop-dataset", ""], "--bop-dataset: expected a non-empty name"),
    (["--bop-method", "a/b"], "--bop-method: 'a/b' may not hold '/'"),
])
def test_bad_bop_names_are_refused(clearpose, tmp_path, capsys, args, message):
    assert main(["predict", str(clearpose), "-o", str(tmp_path / "out"), "--bop", *args]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_bop_names_are_options(clearpose, baseline, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(baseline, out)
    assert main(["predict", str(clearpose), "-o", str(out), "--bop", "--bop-method", "mine-v2", "--bop-dataset",
                 "cp", *MODEL_ARGS]) == 0
    assert (out / "mine-v2_cp-test.csv").read_text() == (baseline / "transnet_clearpose-test.csv").read_text()


def test_resume_skips_finished_frames(clearpose, baseline, tmp_path, monkeypatch):
    out = tmp_path / "out"
    calls: list[int] = []
    original = Estimator.estimate

    def counting(self, *args, **kwargs):
        calls.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Estimator, "estimate", counting)
    scene1 = str(clearpose / "set1" / "scene1")
    # First only scene1's frames... then the whole dataset resumes from them.
    assert main(["predict", scene1, "-o", str(out), "--threads", "1", *MODEL_ARGS]) == 0
    assert len(calls) == 3
    assert main(["predict", str(clearpose), "-o", str(out), "--threads", "1", *MODEL_ARGS]) == 0
    assert len(calls) == 5
    assert main(["predict", str(clearpose), "-o", str(out), "--threads", "1", *MODEL_ARGS]) == 0
    assert len(calls) == 5
    assert without_timings(load_jsonl(out / "predictions.jsonl")) == without_timings(
        load_jsonl(baseline / "predictions.jsonl"))
    assert main(["predict", str(clearpose), "-o", str(out), "--overwrite", "--threads", "1", *MODEL_ARGS]) == 0
    assert len(calls) == 10


def test_a_killed_runs_temporaries_are_removed_and_nothing_else(clearpose, tmp_path):
    out = tmp_path / "out"
    (out / "vis" / "set1").mkdir(parents=True)
    stale = [out / ".predictions.jsonl.a1b2c3d4.tmp", out / "vis" / "set1" / ".000001.png.zz_99x0y.tmp"]
    kept = [out / "notes.tmp", out / "vis" / ".hidden.tmp"]
    for p in stale + kept:
        p.write_bytes(b"x")
    assert main(["predict", str(clearpose / "set1" / "scene1"), "-o", str(out), "--threads", "1", *MODEL_ARGS]) == 0
    assert not any(p.exists() for p in stale)
    assert all(p.exists() for p in kept)


def test_output_of_another_input_is_refused(clearpose, tmp_path, capsys):
    out = tmp_path / "out"
    (out).mkdir()
    (out / "predictions.jsonl").write_text(json.dumps({"frame": "other/scene/000000", "objects": []}) + "\n")
    assert main(["predict", str(clearpose), "-o", str(out), *MODEL_ARGS]) == 2
    assert "not in this input" in capsys.readouterr().err


def test_bad_frames_give_error_lines_and_the_run_goes_on(tmp_path, capsys):
    root = make_clearpose(tmp_path / "data", frames_scene1=(0, 1, 2, 5), frames_scene2=(3, 4))
    scene1 = root / "set1" / "scene1"
    (scene1 / "000001-color.png").write_bytes((scene1 / "000001-color.png").read_bytes()[:300])  # corrupt
    (scene1 / "000002-depth.png").unlink()  # missing
    small = cv2.resize(cv2.imread(str(scene1 / "000005-label.png"), cv2.IMREAD_UNCHANGED), (80, 60),
                       interpolation=cv2.INTER_NEAREST)
    assert cv2.imwrite(str(scene1 / "000005-label.png"), small)  # size mismatch
    out = tmp_path / "out"
    assert main(["predict", str(root), "-o", str(out), "--threads", "1", *MODEL_ARGS]) == 1
    records = load_jsonl(out / "predictions.jsonl")
    by_key = {r["frame"]: r for r in records}
    assert [r["frame"] for r in records] == [*KEYS[:3], "set1/scene1/000005", *KEYS[3:]]
    assert "truncated PNG" in by_key["set1/scene1/000001"]["error"]
    assert "000002-depth.png" in by_key["set1/scene1/000002"]["error"]
    assert "missing" in by_key["set1/scene1/000002"]["error"]
    assert "differs from the colour image" in by_key["set1/scene1/000005"]["error"]
    for key, r in by_key.items():
        failed = key in ("set1/scene1/000001", "set1/scene1/000002", "set1/scene1/000005")
        assert ("error" in r) == failed and (r["objects"] == []) == failed
    captured = capsys.readouterr()
    assert "6 frames: 3 estimated, 0 already done, 3 failed" in captured.out

    # --fail-fast stops at the first failure, after writing its line.
    out2 = tmp_path / "out2"
    assert main(["predict", str(root), "-o", str(out2), "--fail-fast", "--threads", "1", *MODEL_ARGS]) == 1
    assert [r["frame"] for r in load_jsonl(out2 / "predictions.jsonl")] == KEYS[:2]


def test_generic_folder_predict(tmp_path):
    folder = make_folder(tmp_path / "capture")
    out = tmp_path / "out"
    assert main(["predict", str(folder), "-o", str(out), "--bop", "--threads", "1", *MODEL_ARGS]) == 0
    records = load_jsonl(out / "predictions.jsonl")
    assert [r["frame"] for r in records] == ["capture/000000", "capture/000001", "capture/000002"]
    assert [(o["object_id"], o["category"]) for o in records[0]["objects"]] == [(1, "water_cup"), (2, "bottle")]
    assert records[0]["skipped"][0]["object_id"] == 3
    # Frame 1's own meta file replaces the instances: only id 2, category id 1 = bottle.
    assert [(o["object_id"], o["category"]) for o in records[1]["objects"]] == [(2, "bottle")]
    rows = (out / "transnet_clearpose-test.csv").read_text().splitlines()
    assert rows[1].startswith("1,0,1,")  # scene "capture" -> 1; frame 000000 -> 0
    # No meshes in a generic folder: t stays the box centre, and the run says so.
    t = np.array(rows[1].split(",")[5].split(), float)
    assert np.allclose(t, 1000.0 * np.array(records[0]["objects"][0]["t"]), atol=1e-5)


def test_workers_give_the_same_predictions(clearpose, baseline, tmp_path):
    out = tmp_path / "out"
    assert main(["predict", str(clearpose), "-o", str(out), "--workers", "2", "--threads", "1", "--vis",
                 *MODEL_ARGS]) == 0
    assert without_timings(load_jsonl(out / "predictions.jsonl")) == without_timings(
        load_jsonl(baseline / "predictions.jsonl"))
    for key in KEYS:
        assert np.array_equal(cv2.imread(str(out / "vis" / f"{key}.png")),
                              cv2.imread(str(baseline / "vis" / f"{key}.png")))


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "transnet_infer.cli", *args]


def test_killed_run_leaves_valid_output_and_resumes_to_the_same_file(tmp_path, baseline):
    # Enough frames that the run is still going when it is killed.
    root = make_clearpose(tmp_path / "data", frames_scene1=tuple(range(12)), frames_scene2=(12, 13))
    out = tmp_path / "out"
    proc = subprocess.Popen(_cli("predict", str(root), "-o", str(out), "--threads", "1", "--vis", *MODEL_ARGS),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    predictions = out / "predictions.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not predictions.exists() or predictions.read_text().count("\n") < 3):
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    records, length = read_lines(predictions)
    assert 3 <= len(records) < 14, "the run was not killed mid-run"
    assert [r["frame"] for r in records] == [f"set1/scene1/{i:06d}" for i in range(len(records))]
    for png in (out / "vis").rglob("*.png"):  # no half-written image under its final name
        assert cv2.imread(str(png)) is not None, png
    assert main(["predict", str(root), "-o", str(out), "--threads", "1", "--vis", *MODEL_ARGS]) == 0
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]  # a kill's temporaries are cleaned up
    fresh = tmp_path / "fresh"
    assert main(["predict", str(root), "-o", str(fresh), "--threads", "1", *MODEL_ARGS]) == 0
    assert without_timings(load_jsonl(predictions)) == without_timings(load_jsonl(fresh / "predictions.jsonl"))


def test_ctrl_c_finishes_the_frame_in_flight_and_exits_130(tmp_path):
    root = make_clearpose(tmp_path / "data", frames_scene1=tuple(range(12)), frames_scene2=(12, 13))
    out = tmp_path / "out"
    proc = subprocess.Popen(_cli("predict", str(root), "-o", str(out), "--threads", "1", *MODEL_ARGS),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    predictions = out / "predictions.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not predictions.exists() or predictions.read_text().count("\n") < 2):
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "not run (interrupted)" in stdout
    records = load_jsonl(predictions)
    assert 2 <= len(records) < 14
    assert all("error" not in r for r in records)


# ---------------------------------------------------------------- --help, --version


def test_help_and_version_import_nothing_heavy():
    code = (
        "import sys\n"
        "from transnet_infer.cli import main\n"
        "for argv in (['--help'], ['--version'], ['predict', '--help'], ['eval', '--help'], ['info', '--help'],"
        " ['check', '--help']):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit as e:\n"
        "        assert e.code == 0, (argv, e.code)\n"
        "heavy = ('cv2', 'onnxruntime', 'numpy', 'scipy', 'matplotlib', 'tqdm')\n"
        "print('HEAVY', sorted(m for m in heavy if m in sys.modules))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert "HEAVY []" in run.stdout
    assert f"transnet-infer {__version__}" in run.stdout
    for command in ("predict", "eval", "info", "check"):
        assert command in run.stdout


def test_bad_arguments_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["predict", "somewhere", "-o", "out", "--workers", "0"])
    assert e.value.code == 2
    assert "--workers" in capsys.readouterr().err


def test_missing_input_is_a_setup_error(tmp_path, capsys):
    assert main(["predict", str(tmp_path / "nowhere"), "-o", str(tmp_path / "out")]) == 2
    assert "nowhere" in capsys.readouterr().err


# ---------------------------------------------------------------- eval, info, check


def truth_lines(frames=(0, 1, 2, 3, 4)) -> list[dict]:
    """Prediction lines equal to the ground truth, computed here from the poses and mesh boxes."""
    lines = []
    for f, key in zip(frames, KEYS, strict=True):
        objects = []
        for object_id, category in ((1, "water_cup"), (2, "bottle")):
            R, t = pose(object_id, f)
            low, high = (np.asarray(b) for b in MESH_BOXES[OBJECTS[object_id]])
            objects.append({"object_id": object_id, "category": category, "R": R.tolist(),
                            "t": (t + R @ ((low + high) / 2)).tolist(), "size": (high - low).tolist(), "score": 1.0})
        lines.append({"frame": key, "objects": objects})
    return lines


def write_jsonl(path: Path, lines: list[dict]) -> Path:
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return path


def eval_json(clearpose: Path, pred: Path, tmp_path: Path) -> dict:
    out = tmp_path / "report.json"
    assert main(["eval", str(clearpose), "--pred", str(pred), "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_eval_of_the_ground_truth_is_perfect(clearpose, tmp_path, capsys):
    report = eval_json(clearpose, write_jsonl(tmp_path / "p.jsonl", truth_lines()), tmp_path)
    assert report["counts"] == {"bottle": 5, "water_cup": 5}
    assert all(v == 100.0 for v in report["mean"].values())
    out = capsys.readouterr().out
    assert "| mean" in out and "Per axis" in out and "AUROC z_conf" in out


def test_eval_of_a_known_perturbation(clearpose, tmp_path):
    lines = truth_lines()
    for line in lines:
        cup, bottle = line["objects"]
        cup["t"][0] += 0.03  # 3 cm off: fails 2cm, passes 5cm
        R = np.array(bottle["R"])  # turned about its own (symmetry) axis: no error for an axial bottle
        bottle["R"] = (R @ rot_z(1.0)).tolist()
    del lines[4]["objects"][1]  # one bottle without a prediction: a failure
    lines[3] = {"frame": lines[3]["frame"], "objects": [], "error": "x"}  # a failed frame: two failures
    report = eval_json(clearpose, write_jsonl(tmp_path / "p.jsonl", lines), tmp_path)
    cup, bottle = report["per_category"]["water_cup"], report["per_category"]["bottle"]
    assert cup["2cm"] == 0.0 and cup["5cm"] == 80.0 and cup["5deg"] == 80.0 and cup["5deg2cm"] == 0.0
    assert bottle["5deg2cm"] == 60.0 and bottle["3D75"] == 60.0
    assert report["mean"]["5cm"] == pytest.approx(70.0)
    assert report["failed_frames"] == [KEYS[3]]
    # Per axis: the bottle's turn about its own z moves no axis it has; matched instances only.
    axes = report["axes"]["per_category"]
    assert axes["bottle"]["n"] == 3 and axes["water_cup"]["n"] == 4
    assert axes["bottle"]["z_median_deg"] == pytest.approx(0.0, abs=1e-3) and axes["bottle"]["x_median_deg"] is None


def test_eval_plots_and_json_to_stdout(clearpose, tmp_path, capsys):
    pred = write_jsonl(tmp_path / "p.jsonl", truth_lines())
    assert main(["eval", str(clearpose), "--pred", str(pred), "--json", "-", "--plots", str(tmp_path / "plots")]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["mean"]["10deg10cm"] == 100.0
    for png in ("accuracy_rotation", "accuracy_translation", "accuracy_iou", "accuracy_iou_nocs"):
        image = cv2.imread(str(tmp_path / "plots" / f"{png}.png"))
        assert image is not None and image.shape[0] > 100


def test_eval_refuses_a_generic_folder(tmp_path, capsys):
    folder = make_folder(tmp_path / "capture")
    assert main(["eval", str(folder), "--pred", str(write_jsonl(tmp_path / "p.jsonl", []))]) == 2
    assert "ClearPose" in capsys.readouterr().err


def test_eval_refuses_the_predictions_of_another_input(clearpose, tmp_path, capsys):
    lines = truth_lines()
    lines.insert(2, {"frame": "set9/scene9/000007", "objects": []})
    lines.append({"frame": "set9/scene9/000008", "objects": []})
    pred = write_jsonl(tmp_path / "p.jsonl", lines)
    assert main(["eval", str(clearpose), "--pred", str(pred)]) == 2
    captured = capsys.readouterr()
    assert f"error: --pred: {pred} holds predictions of frames not in {clearpose} (first: 'set9/scene9/000007')" \
        in captured.err
    assert captured.out == ""


def test_eval_reports_average_precision_beside_the_percentages(clearpose, tmp_path, capsys):
    from transnet_infer.evaluation import METRIC_KEYS

    lines = truth_lines()
    lines[0]["objects"][0]["t"][0] += 0.03  # the first cup fails 2cm
    lines[0]["objects"][0]["score"] = 0.5  # and is ranked last among the cups
    report = eval_json(clearpose, write_jsonl(tmp_path / "p.jsonl", lines), tmp_path)
    assert set(report["ap"]) == {"per_category", "mean"}
    assert list(report["ap"]["mean"]) == list(METRIC_KEYS) == report["metrics"]
    assert set(report["ap"]["per_category"]) == {"bottle", "water_cup"}
    cup_ap = report["ap"]["per_category"]["water_cup"]
    # 2cm: four hits first (precision 1 up to recall 0.8), then the miss: AP 80 %, as the percentage.
    assert report["per_category"]["water_cup"]["2cm"] == 80.0 and cup_ap["2cm"] == pytest.approx(80.0)
    assert cup_ap["5cm"] == pytest.approx(100.0) and report["ap"]["mean"]["5cm"] == pytest.approx(100.0)
    # With the miss ranked first, precision is below 1 at every recall: the envelope gives each
    # recall step of 0.2 the best precision at or after it, 4/5: AP 64 % < the percentage.
    lines[0]["objects"][0]["score"] = 2.0
    report = eval_json(clearpose, write_jsonl(tmp_path / "p.jsonl", lines), tmp_path)
    assert report["ap"]["per_category"]["water_cup"]["2cm"] == pytest.approx(100.0 * 4 * 0.2 * 4 / 5)
    text = capsys.readouterr().out
    assert "NOCS-style average precision (percent) of the predictions ranked by score" in text
    assert "| AP " in text and "3D50_nocs" in text


def test_info_lists_versions_hashes_and_providers(capsys):
    assert main(["info", "--json", *MODEL_ARGS]) == 0
    info = json.loads(capsys.readouterr().out)
    # openvino: the installed version of the optional backend, or "not installed".
    assert set(info["versions"]) == {"transnet-infer", "python", "numpy", "opencv", "onnxruntime", "openvino"}
    assert [f["file"] for f in info["files"]][0] == "manifest.json"
    assert all(f["sha256"] == f["expected"] for f in info["files"][1:])
    assert info["providers"]["active"] == ["CPUExecutionProvider"]
    assert len(info["manifest"]["categories"]) == 6


def test_info_reports_a_broken_model_folder(tmp_path, capsys):
    assert main(["info", "--models", str(tmp_path)]) == 1
    assert "problem:" in capsys.readouterr().out


def test_check_verifies_against_the_ground_truth(clearpose, capsys, monkeypatch):
    from transnet_infer.cli import check

    # With bounds no model could miss, the check passes and prints the measured errors...
    monkeypatch.setattr(check, "MAX_TRANSLATION_CM", 1e9)
    monkeypatch.setattr(check, "MAX_MEDIAN_ROTATION_DEG", 180.0)
    assert main(["check", "--example", str(clearpose), *MODEL_ARGS]) == 0
    out = capsys.readouterr().out
    assert "check passed" in out and out.count("water_cup") >= 5
    # ... and with a bound no model can meet, it fails and says why.
    monkeypatch.setattr(check, "MAX_TRANSLATION_CM", 0.0)
    assert main(["check", "--example", str(clearpose), *MODEL_ARGS]) == 1
    assert "FAIL: set1/scene1/000000 #1: translation error" in capsys.readouterr().out


def test_check_verify_catches_bad_rotations_and_missing_estimates():
    from transnet_infer.cli.check import verify

    lines = truth_lines()
    truth = [{"frame": line["frame"], **o} for line in lines for o in line["objects"]]
    rows, problems = verify(lines, truth)
    assert problems == [] and len(rows) == 10 and max(r["translation_cm"] for r in rows) < 1e-9
    lines[0]["objects"][0]["R"] = (-np.array(lines[0]["objects"][0]["R"])).tolist()  # det -1
    del lines[1]["objects"][1]
    _, problems = verify(lines, truth)
    assert any("not a proper rotation" in p for p in problems)
    assert any(p.startswith(f"{KEYS[1]} #2 (bottle): no estimate") for p in problems)


def test_check_finds_the_bundled_example_and_fails_clearly_without_it(tmp_path, monkeypatch):
    from transnet_infer.cli import check
    from transnet_infer.errors import DatasetError

    assert (check.bundled_example() / "objects.csv").is_file()
    # A package without its example (neither the installed package nor a checkout folder).
    monkeypatch.setattr(check, "EXAMPLE_PACKAGE", "transnet_infer.no_such_example")
    monkeypatch.setattr(check, "__file__", str(tmp_path / "site" / "transnet_infer" / "cli" / "check.py"))
    with pytest.raises(DatasetError, match="no bundled example scene .* give --example DIR"):
        check.bundled_example()


def test_upright_within_reaches_the_estimator_and_is_checked(clearpose, baseline, tmp_path, capsys):
    """--upright-within 0 runs without the support plane: the answers of Estimator(upright_within=None)."""
    from transnet_infer.io.sources import InputSource

    out = tmp_path / "off"
    args = ["predict", str(clearpose), "-o", str(out), "--threads", "1", "--upright-within", "0", *MODEL_ARGS]
    assert main(args) == 0
    source = InputSource(clearpose)
    got = load_jsonl(out / "predictions.jsonl")[0]
    frame = source.load(got["frame"])
    want = Estimator(threads=1, upright_within=None).estimate(frame.rgb, frame.depth, frame.K, frame.label,
                                                              frame.categories)
    for w, g in zip(want.instances, got["objects"], strict=True):
        np.testing.assert_allclose(w.R, g["R"], atol=1e-12)
    with pytest.raises(SystemExit) as exc:
        main(["predict", str(clearpose), "-o", str(tmp_path / "bad"), "--upright-within", "95"])
    assert exc.value.code == 2
    assert "--upright-within: expected degrees in [0, 90], got 95.0" in capsys.readouterr().err
