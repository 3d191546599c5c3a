"""``predict`` under faults: SIGKILL at random moments and in the middle of writes, read-only and
full output folders, an output path that is a file.

The kill campaign re-runs ``python -m transnet_infer.cli predict`` after every kill; the final
predictions.jsonl must have exactly one valid line per frame, in input order, equal (timings
aside) to an uninterrupted run, and every --vis image must decode to the uninterrupted run's
pixels. Between kills, what is on disk must already be valid: complete lines in input order
(plus at most one partial last line) and only decodable images under their final names.

Read-only and full folders are real where this process may mount (tests run as root, so chmod
stops nothing): a tmpfs remounted read-only, and a 200 KiB tmpfs. Elsewhere they are simulated by
making the writer raise OSError(EROFS / ENOSPC). ``TRANSNET_FAULT_KILLS`` sets the number of
random kills (tools/reliability_campaign.py runs 20).
"""

from __future__ import annotations

import errno
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from builders import write_json, write_pngs

from transnet_infer.batch import output as output_module
from transnet_infer.batch.output import read_lines
from transnet_infer.cli import main

REPO = Path(__file__).resolve().parents[2]
KILLS = int(os.environ.get("TRANSNET_FAULT_KILLS", "5"))
H, W = 60, 80
K = [[80.0, 0.0, 39.5], [0.0, 80.0, 29.5], [0.0, 0.0, 1.0]]

# A launcher for the CLI that kills itself in the middle of its n-th write of a kind (FAULT=kind:n):
# "line" writes half of a predictions line, "png" half of an image's temporary file, "rename" a
# whole temporary file without renaming it. It patches the writer, not the run: the frames, the
# models and every other byte written are the real CLI's.
LAUNCHER = r"""
import os, signal, sys
from transnet_infer.batch import output
from transnet_infer.cli import main
kind, n = os.environ["FAULT"].split(":")
count = [0]

def due():
    count[0] += 1
    return count[0] == int(n)

def die():
    os.kill(os.getpid(), signal.SIGKILL)

append = output.PredictionsFile.append
def half_line(self, record):
    if kind == "line" and due():
        data = output.dumps_line(record).encode()
        self._file.write(data[: len(data) // 2])
        die()
    append(self, record)
output.PredictionsFile.append = half_line

atomic = output.atomic_write_bytes
def half_file(path, data):
    if kind in ("png", "rename") and str(path).endswith(".png") and due():
        part = data if kind == "rename" else data[: len(data) // 2]
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path.parent / f".{path.name}.killed.tmp", "wb") as f:
            f.write(part)
        die()
    atomic(path, data)
output.atomic_write_bytes = half_file
sys.exit(main(sys.argv[1:]))
"""


def make_folder(root: Path, frames: int) -> Path:
    """A generic folder of small frames, two instances each (a bowl and a bottle)."""
    root.mkdir(parents=True)
    v, u = np.mgrid[:H, :W]
    for f in range(frames):
        rng = np.random.default_rng(f)
        label = np.zeros((H, W), np.uint8)
        label[(u - 25 - f % 7) ** 2 + (v - 30) ** 2 < 12**2] = 1
        label[10:45, 50 + f % 5 : 65 + f % 5] = 2
        depth = np.where(label > 0, 700 + 5 * f, 900).astype(np.uint16)
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        write_pngs(root, f"{f:06d}", {"color": rgb, "depth": depth, "label": label})
    write_json(root / "camera.json", {"K": K, "depth_unit": 0.001, "instances": {"1": "bowl", "2": "bottle"}})
    return root


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "transnet_infer.cli", *args]


def predict_args(data: Path, out: Path) -> list[str]:
    return ["predict", str(data), "-o", str(out), "--vis", "--threads", "1", "--no-progress"]


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def without_timings(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "timings"} for r in records]


def assert_valid_partial(out: Path, keys: list[str]) -> int:
    """What a killed run left is valid: a prefix of complete lines in input order, decodable images.

    Returns the number of complete lines. Lines of a resumed run keep input order as well, because
    the file is rewritten in order at every start.
    """
    path = out / "predictions.jsonl"
    if not path.exists():
        return 0
    records, length = read_lines(path)
    assert b"\n" not in path.read_bytes()[length:], "more than one partial line at the end"
    frames = [r["frame"] for r in records]
    assert frames == sorted(frames, key=keys.index) and len(set(frames)) == len(frames)
    for png in (out / "vis").rglob("*.png") if (out / "vis").exists() else ():
        assert cv2.imread(str(png)) is not None, f"{png} is under its final name but does not decode"
    return len(records)


def assert_equal_to_baseline(out: Path, baseline: Path, keys: list[str]) -> None:
    text = (out / "predictions.jsonl").read_text()
    assert text.endswith("\n")
    records = [json.loads(line) for line in text.splitlines()]
    assert [r["frame"] for r in records] == keys, "not exactly one line per frame in input order"
    assert without_timings(records) == without_timings(
        [json.loads(line) for line in (baseline / "predictions.jsonl").read_text().splitlines()])
    for key in keys:
        got = cv2.imread(str(out / "vis" / f"{key}.png"))
        assert got is not None and np.array_equal(got, cv2.imread(str(baseline / "vis" / f"{key}.png")))


def timing(data: Path, baseline: Path) -> tuple[float, float]:
    """(start-up seconds, seconds per frame) of ``predict``: a run with nothing left to do, and a full one."""
    frames = len((baseline / "predictions.jsonl").read_text().splitlines())
    t0 = time.monotonic()
    subprocess.run(cli(*predict_args(data, baseline)), env=env(), capture_output=True, check=True, timeout=300)
    startup = time.monotonic() - t0
    return startup, max(baseline_seconds(baseline) - startup, 0.0) / frames


def baseline_seconds(baseline: Path) -> float:
    return float((baseline / "wall_seconds").read_text())


def kill_campaign(data: Path, out: Path, baseline: Path, kills: int, seed: int, startup: float,
                  per_frame: float) -> dict:
    """SIGKILL ``predict`` at ``kills`` random moments, re-running after each; then let it finish.

    A quarter of the kills fall uniformly in the start-up (imports, model loading, the rewrite of
    the file); the others uniformly in [0, 2 * per_frame] after the run's first new line, that is
    among frames, their images and their lines, whatever the machine's load. Returns counts for
    the report: kills that landed while the process ran, lines on disk at each kill.
    """
    rng = random.Random(seed)
    keys = [json.loads(line)["frame"] for line in (baseline / "predictions.jsonl").read_text().splitlines()]
    landed, lines = 0, []
    for _ in range(kills):
        proc = subprocess.Popen(cli(*predict_args(data, out)), env=env(), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        if rng.random() < 0.25:
            time.sleep(rng.uniform(0.0, startup))
        else:
            _wait_for_new_line(out / "predictions.jsonl", proc)
            time.sleep(rng.uniform(0.0, 2 * per_frame))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            landed += 1
        proc.wait()
        lines.append(assert_valid_partial(out, keys))
    final = subprocess.run(cli(*predict_args(data, out)), env=env(), capture_output=True, text=True, timeout=300)
    assert final.returncode == 0, final.stderr
    assert_equal_to_baseline(out, baseline, keys)
    return {"kills": kills, "landed": landed, "lines_at_kill": lines}


def _wait_for_new_line(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    """Until the file has one complete line more than when the process started (or it ended)."""
    start = path.read_bytes().count(b"\n") if path.exists() else 0
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        # The run first rewrites the file with the lines it keeps, so count only what it adds.
        if path.exists() and path.read_bytes().count(b"\n") > start:
            return
        time.sleep(0.005)


def injected_kill(data: Path, out: Path, baseline: Path, fault: str) -> None:
    """Kill the CLI inside a write (FAULT), check what it left, resume, compare with the baseline."""
    keys = [json.loads(line)["frame"] for line in (baseline / "predictions.jsonl").read_text().splitlines()]
    run = subprocess.run([sys.executable, "-c", LAUNCHER, *predict_args(data, out)], env={**env(), "FAULT": fault},
                         capture_output=True, timeout=300)
    assert run.returncode == -signal.SIGKILL, run.stderr
    assert_valid_partial(out, keys)
    final = subprocess.run(cli(*predict_args(data, out)), env=env(), capture_output=True, text=True, timeout=300)
    assert final.returncode == 0, final.stderr
    assert_equal_to_baseline(out, baseline, keys)


def make_baseline(base: Path, frames: int) -> tuple[Path, Path]:
    """A folder of ``frames`` frames and one uninterrupted subprocess run over it (wall time saved)."""
    data = make_folder(base / "data", frames)
    baseline = base / "baseline"
    t0 = time.monotonic()
    run = subprocess.run(cli(*predict_args(data, baseline)), env=env(), capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    (baseline / "wall_seconds").write_text(str(time.monotonic() - t0))
    return data, baseline


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, Path]:
    return make_baseline(tmp_path_factory.mktemp("faults"), max(8, 2 * KILLS))


def test_random_kills_then_resume_equal_an_uninterrupted_run(dataset, tmp_path):
    data, baseline = dataset
    startup, per_frame = timing(data, baseline)
    report = kill_campaign(data, tmp_path / "out", baseline, KILLS, seed=1, startup=startup, per_frame=per_frame)
    assert report["landed"] >= KILLS // 2, report


@pytest.mark.parametrize("fault", ["line:3", "png:2", "rename:5", "line:1"])
def test_kill_in_the_middle_of_a_write(dataset, tmp_path, fault):
    data, baseline = dataset
    injected_kill(data, tmp_path / "out", baseline, fault)


# ---------------------------------------------------------------- output folders that refuse writes


def _try_mount(target: Path, options: str) -> bool:
    target.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(target)],
                          capture_output=True).returncode == 0


@pytest.fixture()
def mounted(tmp_path):
    """mount(options) -> Path of a fresh tmpfs, or None where mounting is not allowed; unmounted after."""
    mounts: list[Path] = []

    def mount(options: str) -> Path | None:
        target = tmp_path / f"mnt{len(mounts)}"
        if not _try_mount(target, options):
            return None
        mounts.append(target)
        return target

    yield mount
    for target in reversed(mounts):
        subprocess.run(["umount", "-l", str(target)], capture_output=True)


def _raise_oserror(code: int):
    def fail(*args, **kwargs):
        raise OSError(code, os.strerror(code))

    return fail


def _small_args(data: Path, out: Path) -> list[str]:
    return ["predict", str(data), "-o", str(out), "--threads", "1", "--no-progress"]


def test_output_path_that_is_a_file(dataset, tmp_path, capsys):
    data, _ = dataset
    blocker = tmp_path / "out"
    blocker.write_text("not a folder")
    assert main(_small_args(data, blocker)) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and str(blocker) in err and "Traceback" not in err
    assert blocker.read_text() == "not a folder"


def test_read_only_output_folder(dataset, tmp_path, mounted, monkeypatch, capsys):
    """A run that finished 3 frames, then the folder turns read-only: one clear error, the file intact."""
    data, _ = dataset
    some = tmp_path / "some"
    some.mkdir()
    for f in range(3):
        for part in ("color", "depth", "label"):
            (some / f"{f:06d}-{part}.png").write_bytes((data / f"{f:06d}-{part}.png").read_bytes())
    (some / "camera.json").write_text((data / "camera.json").read_text())
    out = mounted("size=20m")
    out = out if out is not None else tmp_path / "out"
    assert main(["predict", str(some), "-o", str(out), "--threads", "1"]) == 0
    before = (out / "predictions.jsonl").read_bytes()
    capsys.readouterr()
    if out.is_mount():
        assert subprocess.run(["mount", "-o", "remount,ro", str(out)]).returncode == 0
    else:  # simulated: every temporary file refuses to be made
        monkeypatch.setattr(output_module, "_create_temporary", _raise_oserror(errno.EROFS))
    # Even a resume with nothing to do rewrites the file at its start, so each run fails at once.
    for args in ([], ["--overwrite"], ["--vis"], ["--bop"]):
        assert main(["predict", str(some), "-o", str(out), "--threads", "1", *args]) == 2
        err = capsys.readouterr().err
        assert err.count("error:") == 1 and "Read-only file system" in err, err
    assert (out / "predictions.jsonl").read_bytes() == before
    assert len(read_lines(out / "predictions.jsonl")[0]) == 3


def test_full_disk(dataset, tmp_path, mounted, monkeypatch, capsys):
    """The disk fills mid-run: one clear error, exit 2, complete lines before it, every image decodable."""
    data, baseline = dataset
    out = mounted("size=200k")
    if out is None:  # simulated: the fourth append finds the disk full
        out = tmp_path / "out"
        real = output_module.PredictionsFile.append
        calls = []

        def append(self, record):
            calls.append(1)
            if len(calls) == 4:
                os.write(self._file.fileno(), b'{"frame": "half')  # what a short write leaves
                raise output_module.OutputError(self.path, "cannot append: No space left on device")
            real(self, record)

        monkeypatch.setattr(output_module.PredictionsFile, "append", append)
    else:
        (out / "filler").write_bytes(b"\0" * 120_000)  # so that the disk fills after a few frames
    status = main(["predict", str(data), "-o", str(out), "--vis", "--threads", "1"])
    err = capsys.readouterr().err
    assert status == 2, err
    assert err.count("error:") == 1 and "No space left on device" in err and "Traceback" not in err
    keys = [json.loads(line)["frame"] for line in (baseline / "predictions.jsonl").read_text().splitlines()]
    n = assert_valid_partial(out, keys)
    assert n < len(keys)
    text = (out / "predictions.jsonl").read_bytes()
    assert text == b"" or text.endswith(b"\n"), "a failed append left a partial line"
