"""``transnet-infer predict``: estimate every frame of an input folder into predictions.jsonl.

Frames run in input order, one process or ``workers`` processes (each with its own
Estimator); an ordered writer appends each frame's line as soon as every earlier frame's line
is written, so the file is always a prefix of the run in input order. See docs/CLI.md for
resume, atomicity, error lines and exit codes.
"""

from __future__ import annotations

import collections
import os
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ModelError, OutputError, TransNetError
from .output import BOP_CSV, BOP_SCENE_IDS, PredictionsFile, atomic_write_bytes, atomic_write_png, bop_csv
from .progress import Progress

if TYPE_CHECKING:
    from .ray_engine import RayOptions

VIS_DIR = "vis"
EXIT_OK, EXIT_FRAMES_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
# Frames submitted ahead of the writer per worker: keeps workers busy while bounding memory.
_AHEAD_PER_WORKER = 2


@dataclass(frozen=True)
class PredictOptions:
    """The options of one ``predict`` run (the command line, parsed)."""

    input: Path
    out: Path
    vis: bool = False
    bop: bool = False
    overwrite: bool = False
    fail_fast: bool = False
    models: Path | None = None
    providers: tuple[str, ...] | None = None
    threads: int | None = None
    num_points: int | None = None
    seed: int = 0
    precision: str = "fp32"
    workers: int = 1
    progress: bool = False
    ray: RayOptions | None = None  # None: the local engine; else Ray (ray_engine.py, docs/SCALING.md)


@dataclass
class Summary:
    """Counts of a run, printed at its end."""

    frames: int = 0
    resumed: int = 0
    estimated: int = 0
    failed: int = 0
    instances: int = 0
    skipped: int = 0
    interrupted: bool = False
    seconds: float = 0.0
    failures: list[tuple[str, str]] = field(default_factory=list)

    def text(self) -> str:
        done_now = self.estimated + self.failed
        fps = done_now / self.seconds if self.seconds > 0 else 0.0
        lines = [
            f"{self.frames} frames: {self.estimated} estimated, {self.resumed} already done, {self.failed} failed"
            + (f", {self.frames - self.resumed - done_now} not run (interrupted)" if self.interrupted else ""),
            f"{self.instances} instances estimated, {self.skipped} skipped; {done_now} frames in "
            f"{self.seconds:.1f} s ({fps:.2f} frames/s)",
        ]
        lines += [f"  failed: {key}: {message}" for key, message in self.failures]
        return "\n".join(lines)


def default_threads(workers: int) -> int | None:
    """onnxruntime threads per worker: the cores shared out among the workers (None: ort's default)."""
    if workers <= 1:
        return None
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    return max(1, cores // workers)


def vis_path(out: Path, key: str) -> Path:
    """OUT/vis/<frame key>.png: the input tree mirrored."""
    return out / VIS_DIR / f"{key}.png"


class SetupError(TransNetError):
    """The run cannot start (the models cannot be loaded, say); unlike a frame's error, it stops the run.

    It carries only a message, so that it crosses a process boundary intact.
    """


def make_estimator(opts: PredictOptions, threads: int | None):
    """The Estimator of a run; SetupError with the reason when it cannot be built."""
    from ..estimator import Estimator

    try:
        return Estimator(opts.models, providers=opts.providers, threads=threads, num_points=opts.num_points,
                         seed=opts.seed, precision=opts.precision)
    except TransNetError as exc:
        raise SetupError(str(exc)) from exc


def frame_record(source, estimator, key: str, vis: Path | None) -> dict[str, Any]:
    """The predictions.jsonl line of one frame; a failed frame gives an ``error`` line.

    ModelError and OutputError (the vis image cannot be written) are not a frame's fault and
    propagate: they stop the run.
    """
    t0 = time.perf_counter()
    try:
        frame = source.load(key)
        load_s = time.perf_counter() - t0
        result = estimator.estimate(frame.rgb, frame.depth, frame.K, frame.label, frame.categories)
        if vis is not None:
            from ..draw import draw_estimates

            atomic_write_png(vis, draw_estimates(frame.rgb, frame.K, result.instances))
    except (ModelError, OutputError):
        raise
    except (TransNetError, OSError) as exc:
        return {"frame": key, "objects": [], "error": str(exc), "error_type": type(exc).__name__}
    record = result.to_dict(frame=key)
    record["skipped"] = [*frame.skipped, *record["skipped"]]
    record["timings"] = {"load": load_s, **result.timings}
    return record


# ---------------------------------------------------------------- worker processes

_worker: dict[str, Any] = {}


def _init_worker(opts: PredictOptions, threads: int | None) -> None:
    # Ctrl-C is the parent's business: it lets the frames in flight finish, then stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from .sources import InputSource

    try:
        _worker["source"] = InputSource(opts.input)
        _worker["estimator"] = make_estimator(opts, threads)
    except TransNetError as exc:
        _worker["error"] = str(exc)


def _work(key: str, vis: Path | None) -> dict[str, Any]:
    if "error" in _worker:
        raise SetupError(_worker["error"])
    return frame_record(_worker["source"], _worker["estimator"], key, vis)


# ---------------------------------------------------------------- the run


class _StopFlag:
    """Set by the first Ctrl-C; a second one interrupts at once."""

    def __init__(self) -> None:
        self.set = False
        self._previous = None

    def __enter__(self) -> _StopFlag:
        try:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not the main thread: Ctrl-C keeps its default behaviour
            self._previous = None
        return self

    def _handle(self, signum, frame) -> None:
        if self.set:
            raise KeyboardInterrupt
        self.set = True
        sys.stderr.write("\ninterrupted: finishing the frame(s) in flight (Ctrl-C again to abort)\n")

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _serial(opts: PredictOptions, source, keys: list[str], stop: _StopFlag) -> Iterator[dict[str, Any]]:
    if not keys:
        return
    estimator = make_estimator(opts, opts.threads)
    for key in keys:
        if stop.set:
            return
        yield frame_record(source, estimator, key, vis_path(opts.out, key) if opts.vis else None)


def _parallel(opts: PredictOptions, keys: list[str], stop: _StopFlag) -> Iterator[dict[str, Any]]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    threads = opts.threads if opts.threads is not None else default_threads(opts.workers)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(opts.workers, mp_context=context, initializer=_init_worker,
                             initargs=(opts, threads)) as pool:
        pending: collections.deque = collections.deque()
        todo = iter(keys)
        try:
            while True:
                while not stop.set and len(pending) < _AHEAD_PER_WORKER * opts.workers:
                    key = next(todo, None)
                    if key is None:
                        break
                    pending.append(pool.submit(_work, key, vis_path(opts.out, key) if opts.vis else None))
                if not pending:
                    return
                if stop.set:
                    # Frames not started are dropped; those already running finish and are written.
                    pending = collections.deque(f for f in pending if not f.cancel())
                    if not pending:
                        return
                yield pending.popleft().result()
        finally:
            for f in pending:
                f.cancel()


def run_predict(opts: PredictOptions, out_stream=None, err_stream=None) -> int:
    """Run ``predict``; returns the exit status (0, 1 when a frame failed, 2 on setup errors, 130)."""
    from .sources import InputSource

    out_stream = out_stream or sys.stdout
    err_stream = err_stream or sys.stderr
    start = time.perf_counter()
    try:
        source = InputSource(opts.input)
        keys = source.keys()

        def done(record: dict) -> bool:
            return "error" not in record and (not opts.vis or vis_path(opts.out, record["frame"]).is_file())

        predictions = PredictionsFile.open(opts.out, keys, overwrite=opts.overwrite, is_done=done)
    except TransNetError as exc:
        print(f"error: {exc}", file=err_stream)
        return EXIT_USAGE

    summary = Summary(frames=len(keys), resumed=len(predictions.done))
    todo = [k for k in keys if k not in predictions.done]
    progress = Progress(len(keys), summary.resumed, opts.progress)
    status = EXIT_OK
    with _StopFlag() as stop:
        if opts.ray is not None:
            from .ray_engine import ray_records

            records = ray_records(opts, todo, stop)
        else:
            records = _parallel(opts, todo, stop) if opts.workers > 1 else _serial(opts, source, todo, stop)
        try:
            for record in records:
                predictions.append(record)
                failed = "error" in record
                progress.update(failed)
                if failed:
                    summary.failed += 1
                    summary.failures.append((record["frame"], record["error"]))
                    print(f"error: {record['frame']}: {record['error']}", file=err_stream)
                    if opts.fail_fast:
                        stop.set = True
                        break
                else:
                    summary.estimated += 1
                    summary.instances += len(record["objects"])
                    summary.skipped += len(record["skipped"])
        except (ModelError, SetupError, OutputError) as exc:
            progress.close()
            try:
                predictions.finish()
            except OutputError:
                pass  # the first failure is the one reported; the file keeps its complete lines
            print(f"error: {exc}", file=err_stream)
            return EXIT_USAGE
        except KeyboardInterrupt:
            stop.set = True
        finally:
            records.close()
        summary.interrupted = stop.set and not (opts.fail_fast and summary.failed)
    progress.close()
    try:
        lines = predictions.finish()
        if opts.bop:
            text, scene_ids = bop_csv(lines)
            atomic_write_bytes(opts.out / BOP_CSV, text.encode("utf-8"))
            import json

            atomic_write_bytes(opts.out / BOP_SCENE_IDS, (json.dumps(scene_ids, indent=1) + "\n").encode("utf-8"))
    except OutputError as exc:
        print(f"error: {exc}", file=err_stream)
        return EXIT_USAGE
    summary.seconds = time.perf_counter() - start
    print(summary.text(), file=out_stream)
    print(f"wrote {predictions.path}", file=out_stream)
    if summary.failed:
        status = EXIT_FRAMES_FAILED
    if summary.interrupted:
        status = EXIT_INTERRUPTED
    return status
