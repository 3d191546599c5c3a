"""Throughput and cost model of ``predict``: the local engine against the Ray engine at 1 and 2 actors.

    python benchmarks/scaling.py [--scenes 10] [--repeats 3] [--json results.json]

The input is the example scene (examples/synthetic_scene: 640 x 480 frames, 4 objects each)
repeated ``--scenes`` times as distinct scene folders of hard links to its files (copies where
the temporary folder is on another file system), so 3 x scenes frames of ClearPose size. (Links
to one scene folder would be read once: the readers walk each real folder once.) Every
configuration runs ``--repeats`` times; the medians are reported (the CPU is shared: see
docs/SCALING.md). Measured:

- wall time of the local engine (one process, and ``--workers 2``) over all frames;
- the Ray engine on a local runtime of 2 CPUs: wall time of runs over n_small and n_large
  frames at 1 and 2 actors (one onnxruntime thread each), fitted as overhead + frames x cost;
- the runtime's start and stop (``ray_session``), the session's first run (n_small frames,
  2 actors, before the timed runs) and ``import ray`` in a fresh process;
- bytes per frame: inputs read by a worker, the JSON line sent back to the driver, a --vis image;
- lines per second the driver's writer appends (one fsync each) in the temporary folder.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks.example_scenes import EXAMPLE, EXAMPLE_SCENE, example_root  # noqa: E402
from transnet_infer.batch import RayOptions, predict_dataset  # noqa: E402
from transnet_infer.batch.output import PredictionsFile  # noqa: E402
from transnet_infer.batch.ray import ray_session  # noqa: E402

RAY_CPUS = 2
BATCH_SIZE = 4


def timed(run: Callable[[], int]) -> float:
    start = time.perf_counter()
    status = run()
    elapsed = time.perf_counter() - start
    if status != 0:
        raise SystemExit(f"a benchmark run failed with exit status {status}")
    return elapsed


def local(input: Path, out: Path, workers: int) -> int:
    return predict_dataset(input, out, overwrite=True, threads=1, workers=workers, out_stream=io.StringIO(),
                           err_stream=io.StringIO())


def on_ray(input: Path, out: Path, actors: int) -> int:
    return predict_dataset(input, out, engine="ray", overwrite=True, threads=1, actors=actors, batch_size=BATCH_SIZE,
                           ray_initialized=True, out_stream=io.StringIO(), err_stream=io.StringIO())


def import_ray_seconds() -> float:
    code = "import time; t = time.perf_counter(); import ray, ray.data; print(time.perf_counter() - t)"
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)


def frame_bytes(out: Path, frames: int) -> dict[str, float]:
    """Bytes per frame: inputs a worker reads, the line it returns, a --vis image (from one local run)."""
    ids = sorted({p.name.split("-")[0] for p in EXAMPLE_SCENE.glob("*-color.png")})
    inputs = [sum((EXAMPLE_SCENE / f"{i}-{kind}.png").stat().st_size for kind in ("color", "depth", "label"))
              for i in ids]
    metadata_share = (EXAMPLE_SCENE / "metadata.mat").stat().st_size / len(ids)
    lines = (out / "predictions.jsonl").read_bytes().splitlines(keepends=True)
    assert len(lines) == frames
    vis_out = out.parent / "vis_probe"
    predict_dataset(EXAMPLE, vis_out, overwrite=True, vis=True, threads=1, out_stream=io.StringIO(),
                    err_stream=io.StringIO())
    vis = [p.stat().st_size for p in (vis_out / "vis").rglob("*.png")]
    return {"input_read": statistics.mean(inputs) + metadata_share, "line_returned": statistics.mean(map(len, lines)),
            "vis_written": statistics.mean(vis)}


def writer_lines_per_second(out: Path, line: dict, lines: int = 1000) -> float:
    """Lines per second the driver's writer (one fsync per line) appends in ``out``: its ceiling."""
    keys = [f"bench/writer/{i:06d}" for i in range(lines)]
    predictions = PredictionsFile.open(out, keys, overwrite=True)
    start = time.perf_counter()
    for key in keys:
        predictions.append({**line, "frame": key})
    elapsed = time.perf_counter() - start
    predictions.finish()
    return lines / elapsed


def median_timings(out: Path) -> dict[str, float]:
    records = [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]
    return {k: statistics.median(r["timings"][k] for r in records) for k in ("load", "stage1", "stage2", "total")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10, help="copies of the example scene (3 frames each)")
    parser.add_argument("--small-scenes", type=int, default=2, help="scenes of the small Ray run (the fit's 2nd point)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="transnet-scaling-") as tmp:
        tmp = Path(tmp)
        data = example_root(tmp / "data", args.scenes)
        small = example_root(tmp / "small", args.small_scenes)
        n_large, n_small = 3 * args.scenes, 3 * args.small_scenes
        samples: dict[str, list[float]] = {}

        def add(name: str, value: float) -> None:
            samples.setdefault(name, []).append(value)

        for _ in range(args.repeats):
            add("import_ray_s", import_ray_seconds())
            add("local_1proc_s", timed(lambda: local(data, tmp / "local1", 1)))
            add("local_2workers_s", timed(lambda: local(data, tmp / "local2", 2)))
            start = time.perf_counter()
            with ray_session(RayOptions(num_cpus=RAY_CPUS)):
                add("ray_start_s", time.perf_counter() - start)
                # The session's first run also pays one-time costs (Ray Data's imports, worker start).
                add("ray_first_run_s", timed(lambda: on_ray(small, tmp / "ray_small", 2)))
                for actors in (1, 2):
                    add(f"ray_{actors}actor_small_s", timed(lambda a=actors: on_ray(small, tmp / "ray_small", a)))
                    add(f"ray_{actors}actor_large_s", timed(lambda a=actors: on_ray(data, tmp / f"ray{a}", a)))
                stop = time.perf_counter()
            add("ray_stop_s", time.perf_counter() - stop)

        med = {name: statistics.median(values) for name, values in samples.items()}
        results: dict[str, object] = {
            "frames": n_large, "small_frames": n_small, "repeats": args.repeats, "ray_cpus": RAY_CPUS,
            "batch_size": BATCH_SIZE, "cores": len(os.sched_getaffinity(0)), "load_average": os.getloadavg(),
            "median_s": med, "samples_s": samples,
            "fps": {"local_1proc": n_large / med["local_1proc_s"], "local_2workers": n_large / med["local_2workers_s"],
                    **{f"ray_{a}actor": n_large / med[f"ray_{a}actor_large_s"] for a in (1, 2)}},
            "per_frame_timings_s": median_timings(tmp / "local1"),
            "bytes_per_frame": frame_bytes(tmp / "ray2", n_large),
            "writer_lines_per_s": writer_lines_per_second(
                tmp / "writer", json.loads((tmp / "ray2" / "predictions.jsonl").read_text().splitlines()[0])),
        }
        fit = {}
        for a in (1, 2):
            per_frame = (med[f"ray_{a}actor_large_s"] - med[f"ray_{a}actor_small_s"]) / (n_large - n_small)
            fit[f"{a}actor"] = {"run_overhead_s": med[f"ray_{a}actor_small_s"] - n_small * per_frame,
                                "s_per_frame": per_frame, "s_per_frame_per_core": per_frame * a}
        results["ray_fit"] = fit

    print(json.dumps(results, indent=1))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
