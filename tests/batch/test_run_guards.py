"""What guards a predict run's output: file modes under the umask, the lock against a second
run into the same folder, and a quiet exit 130 on a Ctrl-C during start-up."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from builders import make_clearpose

from transnet_infer.batch.output import LOCK, OutputLock, atomic_write_bytes
from transnet_infer.cli import main
from transnet_infer.errors import OutputError


@pytest.fixture(scope="module")
def clearpose(tmp_path_factory) -> Path:
    return make_clearpose(tmp_path_factory.mktemp("guards") / "cp", frames_scene1=(0,), frames_scene2=(3,))


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture()
def umask():
    previous = os.umask(0o022)
    yield os.umask
    os.umask(previous)


@pytest.mark.parametrize(("mask", "expected"), [(0o022, 0o644), (0o077, 0o600)])
def test_every_output_file_follows_the_umask(clearpose, tmp_path, umask, mask, expected):
    umask(mask)
    out = tmp_path / "out"
    assert main(["predict", str(clearpose), "-o", str(out), "--vis", "--bop", "--no-progress"]) == 0
    files = [p for p in out.rglob("*") if p.is_file()]
    names = {p.name for p in files}
    assert {"predictions.jsonl", "transnet_clearpose-test.csv", "bop_scene_ids.json", LOCK, "000000.png"} <= names
    assert {p.relative_to(out).as_posix(): _mode(p) for p in files} == {
        p.relative_to(out).as_posix(): expected for p in files}


def test_a_rewritten_file_keeps_its_permissions(tmp_path, umask):
    target = tmp_path / "f.json"
    atomic_write_bytes(target, b"1")
    assert _mode(target) == 0o644
    target.chmod(0o640)
    atomic_write_bytes(target, b"2")
    assert _mode(target) == 0o640 and target.read_bytes() == b"2"


def test_a_second_run_into_a_folder_in_use_is_refused(clearpose, tmp_path, capsys):
    out = tmp_path / "out"
    # Another process holds the folder, as a running predict does; it is killed afterwards.
    code = ("import sys; from pathlib import Path; from transnet_infer.batch.output import OutputLock; "
            "lock = OutputLock(Path(sys.argv[1])); print('locked', flush=True); sys.stdin.read()")
    holder = subprocess.Popen([sys.executable, "-c", code, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert main(["predict", str(clearpose), "-o", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert f"error: {out}: in use by another predict run (pid {holder.pid}, lock {out / LOCK})" in err
        assert not (out / "predictions.jsonl").exists()
        with pytest.raises(OutputError, match="in use by another predict run"):
            OutputLock(out)
    finally:
        holder.kill()
        holder.wait()
    # The operating system dropped the dead holder's lock: the next run goes ahead.
    assert main(["predict", str(clearpose), "-o", str(out), "--no-progress"]) == 0
    # And a finished run let go of it: one more run (a resume) is not refused either.
    assert main(["predict", str(clearpose), "-o", str(out), "--no-progress"]) == 0


def test_two_predict_processes_into_one_folder(clearpose, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "transnet_infer.cli", "predict", str(clearpose), "-o", str(out), "--no-progress"]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # The second starts once the first holds the lock (its pid is in the lock file).
        while first.poll() is None and f"pid {first.pid}" not in ((out / LOCK).read_text() if (out / LOCK).exists()
                                                                    else ""):
            time.sleep(0.01)
        second = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    finally:
        first_out, first_err = first.communicate(timeout=300)
    assert first.returncode == 0, first_err
    if "in use by another predict run" in second.stderr:
        assert second.returncode == 2
    else:  # the first had already finished: the second resumed its complete output
        assert second.returncode == 0 and "2 already done" in second.stdout


def test_ctrl_c_during_start_up_exits_130_without_a_traceback(clearpose, tmp_path):
    # The command is held inside its first import of numpy (a finder that waits there), and the
    # signal goes only then: opencv and onnxruntime are still to come, whatever the machine's load.
    # (Watching -X importtime output raced: a loaded machine let the child finish first.)
    # A shell starts background jobs with SIGINT ignored, and Python keeps an inherited SIG_IGN:
    # the child gets the default disposition, as under a terminal, whatever ran these tests.
    code = (
        "import runpy, sys, time\n"
        "class Hold:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'numpy':\n"
        "            sys.meta_path.remove(self)\n"
        "            print('importing numpy', file=sys.stderr, flush=True)\n"
        "            time.sleep(120)\n"
        "        return None\n"
        "assert 'numpy' not in sys.modules\n"
        "sys.meta_path.insert(0, Hold())\n"
        "runpy.run_module('transnet_infer.cli', run_name='__main__', alter_sys=True)\n")
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "predict", str(clearpose), "-o", str(tmp_path / "out"), "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first = proc.stderr.readline()
    assert first.strip() == "importing numpy", first
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert err.strip() == "interrupted"
    assert not (tmp_path / "out" / "predictions.jsonl").exists()


def test_the_commands_bop_defaults_are_the_librarys():
    from transnet_infer.batch.output import DEFAULT_BOP_DATASET, DEFAULT_BOP_METHOD, bop_csv_name
    from transnet_infer.cli import build_parser

    args = build_parser().parse_args(["predict", "in", "-o", "out"])
    assert (args.bop_method, args.bop_dataset) == (DEFAULT_BOP_METHOD, DEFAULT_BOP_DATASET)
    assert bop_csv_name() == "transnet_clearpose-test.csv"
