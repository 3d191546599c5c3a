"""``predict --engine ray``: the same predictions.jsonl (and vis, BOP) as the local engine, on a local Ray runtime.

One Ray runtime of 2 CPUs serves the module (started by the engine's own ``ray_session``, as the
command starts it); runs use it through ``ray_initialized=True``, except the command-line test,
which joins it with ``--address`` from a subprocess. The local engine's output is the reference.
"""

from __future__ import annotations

import importlib.util
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import pytest

# Skipped without Ray; under CI the skip is a failure (tests/conftest.py). Not importorskip: Ray
# reads its environment when imported, and the engine sets it (loopback only) before importing.
if importlib.util.find_spec("ray") is None:
    pytest.skip("needs the 'ray' extra: pip install '.[ray]'", allow_module_level=True)

from builders import make_clearpose
from test_cli import load_jsonl, without_timings

from transnet_infer.batch import RayOptions, predict_dataset
from transnet_infer.batch.options import SetupError
from transnet_infer.batch.ray import plan_actors, ray_session, runtime_dir
from transnet_infer.cli import main

# Ray Data's own use of its deprecated settings when it copies a DataContext: not ours to fix.
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:ray.data.context")

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "synthetic_scene"
EXAMPLE_KEYS = ["test/scene_00000/000000", "test/scene_00000/000001", "test/scene_00000/000002"]
WORKER_TITLE = b"ray::MapWorker(MapBatches(FrameWorker))"


@pytest.fixture(scope="module")
def ray_runtime():
    with ray_session(RayOptions(num_cpus=2)) as ray:
        yield ray


def local_run(input: Path, out: Path, err_stream=None, **options) -> int:
    """The reference: the local engine, one process, one onnxruntime thread (as the Ray actors here)."""
    return predict_dataset(input, out, threads=1, out_stream=io.StringIO(), err_stream=err_stream or io.StringIO(),
                           **options)


def ray_run(input: Path, out: Path, stdout=None, err_stream=None, **options) -> int:
    options = {"threads": 1, "actors": 2, "batch_size": 1, **options}
    return predict_dataset(input, out, engine="ray", ray_initialized=True, out_stream=stdout or io.StringIO(),
                           err_stream=err_stream or io.StringIO(), **options)


@pytest.fixture(scope="module")
def example_local(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("example_local")
    assert local_run(EXAMPLE, out, vis=True, bop=True) == 0
    return out


@pytest.fixture(scope="module")
def many_frames(tmp_path_factory) -> tuple[Path, list[dict]]:
    """A generated ClearPose root of 14 frames (enough to interrupt a run) and its local lines, without timings."""
    folder = tmp_path_factory.mktemp("many")
    root = make_clearpose(folder / "data", frames_scene1=tuple(range(12)), frames_scene2=(12, 13))
    assert local_run(root, folder / "local") == 0
    return root, without_timings(load_jsonl(folder / "local" / "predictions.jsonl"))


def bop_rows_without_time(path: Path) -> list[list[str]]:
    return [line.split(",")[:-1] for line in path.read_text().splitlines()]


def _parent(pid: int) -> int:
    return int((Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[1])


def map_workers() -> set[int]:
    """Pids of this engine's live Ray Data actors in this process's runtime.

    An actor's process title names the callable class; its parent is the raylet that this
    process started (so other people's Ray runs on the machine are not counted).
    """
    pids = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if (entry / "cmdline").read_bytes().startswith(WORKER_TITLE) and \
                        _parent(_parent(int(entry.name))) == os.getpid():
                    pids.add(int(entry.name))
            except (OSError, ValueError, IndexError):
                continue
    return pids


# ---------------------------------------------------------------- without Ray running


def test_the_runtime_and_the_local_cli_never_import_ray(tmp_path):
    code = (
        "import sys, io\n"
        "import transnet_infer, transnet_infer.batch.ray\n"
        "from transnet_infer.cli import main\n"
        f"assert main(['predict', {str(EXAMPLE)!r}, '-o', {str(tmp_path / 'out')!r}, '--threads', '1']) == 0\n"
        "print('RAY', sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.')))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert run.returncode == 0, run.stderr
    assert "RAY []" in run.stdout


@pytest.mark.parametrize(("cpus", "actors", "threads", "expected"), [
    (16, None, None, (16, 1)),   # one single-threaded actor per CPU
    (16, 4, None, (4, 4)),       # the CPUs shared out among the actors
    (16, None, 3, (5, 3)),       # as many actors as fit
    (16, 3, 5, (3, 5)),
    (2, 5, None, None),          # 5 actors x 1 thread > 2 CPUs
    (4, 2, 3, None),
    (0, None, None, None),
])
def test_plan_actors_fills_the_cpus_without_overbooking(cpus, actors, threads, expected):
    if expected is None:
        with pytest.raises(SetupError, match="CPU"):
            plan_actors(cpus, actors, threads)
    else:
        assert plan_actors(cpus, actors, threads) == expected


def test_ray_only_options_need_the_ray_engine(capsys):
    usages = (["--actors", "2"], ["--address", "auto"], ["--batch-size", "3"], ["--engine", "ray", "--workers", "2"])
    for argv in usages:
        with pytest.raises(SystemExit) as e:
            main(["predict", str(EXAMPLE), "-o", "unused", *argv])
        assert e.value.code == 2
        assert argv[0] in capsys.readouterr().err


def test_runtime_dir_is_short_enough_for_ray_sockets(monkeypatch, tmp_path):
    long_parent = tmp_path / ("x" * 60)
    long_parent.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(long_parent))
    folder = Path(runtime_dir())
    try:
        assert folder.is_dir() and folder.parent == Path("/tmp") and len(str(folder)) <= 40
        assert list(long_parent.iterdir()) == []  # the first try, too long, was removed
    finally:
        folder.rmdir()


# ---------------------------------------------------------------- on the module's Ray runtime


def test_the_local_runtime_is_bound_to_loopback(ray_runtime):
    nodes = [node for node in ray_runtime.nodes() if node["Alive"]]
    assert [node["NodeManagerAddress"] for node in nodes] == ["127.0.0.1"]
    assert ray_runtime.cluster_resources()["CPU"] == 2


def test_example_scene_same_output_as_local(ray_runtime, example_local, tmp_path):
    out = tmp_path / "out"
    assert ray_run(EXAMPLE, out, vis=True, bop=True) == 0
    ray_lines = load_jsonl(out / "predictions.jsonl")
    assert [r["frame"] for r in ray_lines] == EXAMPLE_KEYS
    assert without_timings(ray_lines) == without_timings(load_jsonl(example_local / "predictions.jsonl"))
    assert all(r["timings"]["total"] > 0 for r in ray_lines)
    for key in EXAMPLE_KEYS:
        ours = cv2.imread(str(out / "vis" / f"{key}.png"))
        assert ours is not None and (ours == cv2.imread(str(example_local / "vis" / f"{key}.png"))).all()
    assert bop_rows_without_time(out / "transnet_clearpose-test.csv") == bop_rows_without_time(
        example_local / "transnet_clearpose-test.csv")


def test_corrupt_frames_give_the_same_error_lines(ray_runtime, tmp_path):
    root = make_clearpose(tmp_path / "data", frames_scene1=(0, 1, 2, 5), frames_scene2=(3, 4))
    scene1 = root / "set1" / "scene1"
    (scene1 / "000001-color.png").write_bytes((scene1 / "000001-color.png").read_bytes()[:300])  # truncated
    (scene1 / "000002-depth.png").unlink()  # missing
    (scene1 / "000005-label.png").write_bytes(b"not a png")  # unreadable
    assert local_run(root, tmp_path / "local") == 1
    stdout = io.StringIO()
    assert ray_run(root, tmp_path / "ray", stdout=stdout) == 1
    local_lines = load_jsonl(tmp_path / "local" / "predictions.jsonl")
    ray_lines = load_jsonl(tmp_path / "ray" / "predictions.jsonl")
    assert without_timings(ray_lines) == without_timings(local_lines)
    failed = [r["frame"] for r in ray_lines if "error" in r]
    assert failed == ["set1/scene1/000001", "set1/scene1/000002", "set1/scene1/000005"]
    assert all(r["objects"] == [] and r["error_type"] == "DatasetError" for r in ray_lines if "error" in r)
    assert "6 frames: 3 estimated, 0 already done, 3 failed" in stdout.getvalue()


def test_resume_runs_only_the_frames_not_done(ray_runtime, example_local, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    first = (example_local / "predictions.jsonl").read_text().splitlines(keepends=True)[0]
    (out / "predictions.jsonl").write_text(first + '{"frame": "test/scene_00000/0000')  # + a torn last line
    stdout = io.StringIO()
    assert ray_run(EXAMPLE, out, stdout=stdout) == 0
    assert "3 frames: 2 estimated, 1 already done, 0 failed" in stdout.getvalue()
    lines = load_jsonl(out / "predictions.jsonl")
    assert lines[0] == json.loads(first)  # kept as it was, timings included
    assert without_timings(lines) == without_timings(load_jsonl(example_local / "predictions.jsonl"))
    stdout = io.StringIO()
    assert ray_run(EXAMPLE, out, stdout=stdout) == 0
    assert "0 estimated, 3 already done" in stdout.getvalue()


def test_unusable_models_stop_the_run_with_exit_2(ray_runtime, tmp_path):
    err = io.StringIO()
    status = predict_dataset(EXAMPLE, tmp_path / "out", engine="ray", models=tmp_path / "no_models",
                             ray_initialized=True, actors=1, out_stream=io.StringIO(), err_stream=err)
    assert status == 2
    assert "no_models" in err.getvalue()
    assert (tmp_path / "out" / "predictions.jsonl").read_text() == ""


def test_an_unwritable_vis_image_stops_the_run_as_locally(ray_runtime, tmp_path):
    errors = {}
    for engine, run in (("local", local_run), ("ray", ray_run)):
        out = tmp_path / engine
        out.mkdir()
        (out / "vis").write_text("a file where the vis folder goes")
        err = io.StringIO()
        assert run(EXAMPLE, out, vis=True, err_stream=err) == 2
        assert (out / "predictions.jsonl").read_text() == ""
        errors[engine] = err.getvalue().replace(str(out), "OUT")
    assert "OUT/vis/test/scene_00000/000000.png: cannot write" in errors["local"]
    assert errors["ray"] == errors["local"]


def test_a_killed_actor_is_restarted_and_its_frames_redone(ray_runtime, many_frames, tmp_path):
    root, local_lines = many_frames
    deadline = time.monotonic() + 30
    while map_workers() and time.monotonic() < deadline:  # the actors of earlier runs are going away
        time.sleep(0.05)
    out = tmp_path / "ray"
    result: dict[str, int] = {}
    run = threading.Thread(target=lambda: result.setdefault("status", ray_run(root, out)))
    run.start()
    predictions = out / "predictions.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not predictions.exists() or predictions.read_text().count("\n") < 2):
        time.sleep(0.02)
    before = map_workers()
    assert len(before) == 2 and run.is_alive(), "the run was not caught mid-run"
    victim = min(before)
    os.kill(victim, signal.SIGKILL)
    done_at_kill = predictions.read_text().count("\n")
    seen = set(before)
    while run.is_alive():
        seen |= map_workers()
        time.sleep(0.02)
    run.join()
    assert done_at_kill < len(local_lines), "the run ended before the kill"
    assert result["status"] == 0
    assert victim not in map_workers()
    assert seen - before, "no actor was started in place of the killed one"
    assert without_timings(load_jsonl(predictions)) == local_lines


def test_command_line_joins_a_running_cluster(ray_runtime, example_local, tmp_path):
    address = ray_runtime.get_runtime_context().gcs_address
    out = tmp_path / "out"
    command = [sys.executable, "-m", "transnet_infer.cli", "predict", str(EXAMPLE), "-o", str(out), "--engine", "ray",
               "--address", address, "--actors", "1", "--threads", "1", "--bop"]
    run = subprocess.run(command, capture_output=True, text=True, timeout=180, cwd=REPO,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert run.returncode == 0, run.stderr
    assert "3 frames: 3 estimated" in run.stdout
    assert without_timings(load_jsonl(out / "predictions.jsonl")) == without_timings(
        load_jsonl(example_local / "predictions.jsonl"))
    assert bop_rows_without_time(out / "transnet_clearpose-test.csv") == bop_rows_without_time(
        example_local / "transnet_clearpose-test.csv")


def test_command_line_local_runtime_ctrl_c_then_resume(ray_runtime, many_frames, tmp_path):
    """Without --address the command starts (and removes) its own runtime; Ctrl-C keeps a valid prefix."""
    root, local_lines = many_frames
    temp = Path(tempfile.mkdtemp(prefix="trt", dir="/tmp"))  # short: Ray's socket paths are limited
    out = tmp_path / "out"
    command = [sys.executable, "-m", "transnet_infer.cli", "predict", str(root), "-o", str(out), "--engine", "ray",
               "--threads", "1", "--batch-size", "1"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO), "TMPDIR": str(temp)}, start_new_session=True)
    predictions = out / "predictions.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not predictions.exists() or predictions.read_text().count("\n") < 2):
        time.sleep(0.02)
    # A terminal's Ctrl-C: SIGINT to the whole process group (the driver and the runtime it started).
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "not run (interrupted)" in stdout
    records = load_jsonl(predictions)
    assert 2 <= len(records) < 14
    assert [r["frame"] for r in records] == [f"set1/scene1/{i:06d}" for i in range(len(records))]
    assert not list(temp.glob("transnet-ray-*"))  # the runtime's folder is gone
    shutil.rmtree(temp)
    assert ray_run(root, out) == 0
    assert without_timings(load_jsonl(predictions)) == local_lines
