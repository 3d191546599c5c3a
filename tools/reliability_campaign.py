"""The reliability campaign of docs/RELIABILITY.md: the CI robustness tests with the full counts.

    python tools/reliability_campaign.py            # everything (about 15 minutes on 2 busy cores)
    python tools/reliability_campaign.py --only kills

Runs, and prints a Markdown table of what was tried and what held:
- the property tests of tests/sdk/test_estimator.py and tests/io/test_robustness_readers.py
  with ``--examples`` generated inputs per property (CI: 25);
- tests/sdk/test_concurrency.py with ``--repeats`` estimates per thread (CI: 3);
- the SIGKILL campaign of tests/batch/test_faults.py with ``--kills`` random kills (CI: 5), plus a kill
  in the middle of each kind of write, at several points of the run.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "tests" / "batch"))


def pytest_run(files: list[str], env: dict[str, str]) -> tuple[str, float]:
    """Run pytest on files with extra environment; ('N passed' or the failure summary, seconds)."""
    t0 = time.monotonic()
    command = [sys.executable, "-m", "pytest", "-o", "addopts=", "-q", "-p", "no:warnings", "-p", "no:cacheprovider"]
    run = subprocess.run([*command, *files],
                         cwd=REPO, env={**os.environ, **env}, capture_output=True, text=True)
    tail = run.stdout.strip().splitlines()[-1] if run.stdout.strip() else run.stderr[-300:]
    summary = re.sub(r"\s+in\s+[\d.]+s.*$", "", tail)
    return summary if run.returncode == 0 else f"FAILED: {summary}", time.monotonic() - t0


def kills(n: int, seed: int) -> list[str]:
    import test_faults as tf

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        data, baseline = tf.make_baseline(base, max(8, 2 * n))
        startup, per_frame = tf.timing(data, baseline)
        t0 = time.monotonic()
        report = tf.kill_campaign(data, base / "random", baseline, n, seed=seed, startup=startup, per_frame=per_frame)
        frames = len((baseline / "predictions.jsonl").read_text().splitlines())
        rows.append(f"| SIGKILL at random moments, re-run after each ({frames} frames, --vis) | "
                    f"{report['kills']} kills, "
                    f"{report['landed']} while running; lines on disk at the kills: {report['lines_at_kill']} | "
                    f"held: final file = uninterrupted run, every PNG decodes | {time.monotonic() - t0:.0f} s |")
        faults = [f"{kind}:{k}" for kind in ("line", "png", "rename") for k in (1, 4, 8)]
        t0 = time.monotonic()
        for fault in faults:
            tf.injected_kill(data, base / fault.replace(":", "_"), baseline, fault)
        rows.append(f"| SIGKILL inside a write (half a line; half a PNG; PNG written, not renamed), at frames "
                    f"1, 4, 8 | {len(faults)} kills | held: resume gives the uninterrupted run | "
                    f"{time.monotonic() - t0:.0f} s |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=200, help="generated inputs per property (default 200)")
    parser.add_argument("--repeats", type=int, default=50, help="estimates per thread (default 50)")
    parser.add_argument("--kills", type=int, default=20, help="random SIGKILLs (default 20)")
    parser.add_argument("--seed", type=int, default=20, help="seed of the kill moments")
    parser.add_argument("--only", choices=["properties", "threads", "kills"], help="run one part only")
    args = parser.parse_args()
    print("| what | tried | outcome | time |")
    print("|---|---|---|---|")
    if args.only in (None, "properties"):
        for files in (["tests/sdk/test_estimator.py"], ["tests/io/test_robustness_readers.py"]):
            summary, seconds = pytest_run(files, {"TRANSNET_ROBUSTNESS_EXAMPLES": str(args.examples)})
            print(f"| {files[0]} | {args.examples} generated inputs per property | {summary} | {seconds:.0f} s |",
                  flush=True)
    if args.only in (None, "threads"):
        summary, seconds = pytest_run(["tests/sdk/test_concurrency.py"], {"TRANSNET_THREAD_REPEATS": str(args.repeats)})
        print(f"| tests/sdk/test_concurrency.py | 8 threads x {args.repeats} estimates, one Estimator | {summary} | "
              f"{seconds:.0f} s |", flush=True)
    if args.only in (None, "kills"):
        for row in kills(args.kills, args.seed):
            print(row, flush=True)


if __name__ == "__main__":
    main()
