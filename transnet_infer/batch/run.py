"""A batch run over a dataset or folder, on either engine: resume, the ordered writer, the summary.

:func:`predict_dataset` is the Python API of ``transnet-infer predict``; the command is a thin
layer over :func:`run_predict`. See docs/CLI.md for resume, atomicity, error lines and exit codes.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

from ..errors import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
    InputError,
    ModelError,
    OutputError,
    TransNetError,
)
from ..inputs import is_integer
from ..io.sources import InputSource
from ..pipeline import DEFAULT_UPRIGHT_WITHIN
from .local import parallel_records, serial_records
from .options import DEFAULT_BATCH_SIZE, ENGINES, PredictOptions, RayOptions, SetupError, Summary, vis_path
from .output import (
    BOP_SCENE_IDS,
    DEFAULT_BOP_DATASET,
    DEFAULT_BOP_METHOD,
    OutputLock,
    PredictionsFile,
    atomic_write_bytes,
    bop_csv,
    bop_csv_name,
)
from .progress import Progress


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


def run_predict(opts: PredictOptions, out_stream=None, err_stream=None) -> int:
    """Run ``predict``; returns the exit status (0, 1 when a frame failed, 2 on setup errors, 130).

    The output folder is locked for the run (:class:`OutputLock`): a second run into it is
    refused with exit status 2 instead of duplicating the work.
    """
    out_stream = out_stream or sys.stdout
    err_stream = err_stream or sys.stderr
    start = time.perf_counter()
    try:
        bop_name = bop_csv_name(opts.bop_method, opts.bop_dataset)
        source = InputSource(opts.input)
        lock = OutputLock(opts.out)
    except TransNetError as exc:
        print(f"error: {exc}", file=err_stream)
        return EXIT_USAGE
    try:
        return _run_locked(opts, source, bop_name, start, out_stream, err_stream)
    finally:
        lock.release()


def _run_locked(opts: PredictOptions, source: InputSource, bop_name: str, start: float, out_stream,
                err_stream) -> int:
    """The run itself, with OUT locked."""
    keys = source.keys()
    try:

        def done(record: dict) -> bool:
            return "error" not in record and (not opts.vis or vis_path(opts.out, record["frame"]).is_file())

        predictions = PredictionsFile.open(opts.out, keys, overwrite=opts.overwrite, is_done=done)
    except TransNetError as exc:
        print(f"error: {exc}", file=err_stream)
        return EXIT_USAGE
    for note in source.tree_notes:
        print(f"warning: {note}", file=err_stream)

    summary = Summary(frames=len(keys), resumed=len(predictions.done), tree_notes=len(source.tree_notes))
    todo = [k for k in keys if k not in predictions.done]
    progress = Progress(len(keys), summary.resumed, opts.progress)
    status = EXIT_OK
    with _StopFlag() as stop:
        if opts.ray is not None:
            from .ray import ray_records

            records = ray_records(opts, todo, stop)
        else:
            records = (parallel_records(opts, todo, stop) if opts.workers > 1
                       else serial_records(opts, source, todo, stop))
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
                    for skip in record["skipped"]:
                        if skip["category"] is None:
                            reason = skip["reason"]
                            summary.unknown_categories[reason] = summary.unknown_categories.get(reason, 0) + 1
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
            text, scene_ids = bop_csv(lines, source.model_box_centre)
            atomic_write_bytes(opts.out / bop_name, text.encode("utf-8"))
            atomic_write_bytes(opts.out / BOP_SCENE_IDS, (json.dumps(scene_ids, indent=1) + "\n").encode("utf-8"))
    except TransNetError as exc:  # an output that cannot be written, or a mesh that cannot be read for --bop
        print(f"error: {exc}", file=err_stream)
        return EXIT_USAGE
    summary.seconds = time.perf_counter() - start
    print(summary.text(), file=out_stream)
    print(f"wrote {predictions.path}", file=out_stream)
    if opts.bop:
        where = ("the model origin (from the meshes)" if source.layout == "clearpose"
                 else "the box centre (no meshes in a generic folder)")
        print(f"wrote {opts.out / bop_name} (t: {where})", file=out_stream)
    if summary.failed:
        status = EXIT_FAILED
    if summary.interrupted:
        status = EXIT_INTERRUPTED
    return status


def predict_dataset(
    input: str | Path,
    out: str | Path,
    *,
    engine: str = "local",
    vis: bool = False,
    bop: bool = False,
    bop_method: str = DEFAULT_BOP_METHOD,
    bop_dataset: str = DEFAULT_BOP_DATASET,
    overwrite: bool = False,
    fail_fast: bool = False,
    models: str | Path | None = None,
    providers: tuple[str, ...] | None = None,
    threads: int | None = None,
    num_points: int | None = None,
    seed: int = 0,
    upright_within: float | None = DEFAULT_UPRIGHT_WITHIN,
    precision: str = "fp32",
    backend: str = "onnxruntime",
    workers: int = 1,
    actors: int | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    address: str | None = None,
    ray_initialized: bool = False,
    num_cpus: int | None = None,
    progress: bool = False,
    out_stream=None,
    err_stream=None,
) -> int:
    """``transnet-infer predict INPUT -o OUT`` from Python, on either engine.

    Same outputs, resume and guarantees as the command (docs/CLI.md, docs/SCALING.md).
    ``engine="local"`` runs the frames in this process, or in ``workers`` processes.
    ``engine="ray"`` runs them on Ray: with ``ray_initialized=True`` in the Ray session this
    process already holds (left open); otherwise it joins ``address`` or starts a local runtime
    of ``num_cpus`` CPUs (default: this machine's cores) for the run. ``actors``,
    ``batch_size``, ``address``, ``ray_initialized`` and ``num_cpus`` are Ray's alone.
    The summary goes to ``out_stream`` (default stdout), each failed frame to ``err_stream``.

    Returns
    -------
    int
        The command's exit status: 0, 1 (some frame failed), 2 (setup error), 130 (interrupted).

    Raises
    ------
    InputError
        An option out of range, or one that the chosen engine does not take; the message names it.
    """
    bop_csv_name(bop_method, bop_dataset)
    if engine not in ENGINES:
        raise InputError("engine", f"must be one of {ENGINES}, got {engine!r}")
    for name, value in (("workers", workers), ("batch_size", batch_size), ("actors", actors)):
        if value is not None and (not is_integer(value) or value < 1):
            raise InputError(name, f"expected a positive integer, got {value!r}")
    ray_only = {"actors": actors is not None, "batch_size": batch_size != DEFAULT_BATCH_SIZE,
                "address": address is not None, "ray_initialized": ray_initialized, "num_cpus": num_cpus is not None}
    if engine == "local" and any(ray_only.values()):
        raise InputError(next(k for k, v in ray_only.items() if v), "is an option of engine='ray' only")
    if engine == "ray" and workers != 1:
        raise InputError("workers", "is the local engine's; with engine='ray' use actors")
    ray = (RayOptions(address=address, actors=actors, batch_size=batch_size, ray_initialized=ray_initialized,
                      num_cpus=num_cpus) if engine == "ray" else None)
    opts = PredictOptions(
        input=Path(input), out=Path(out), vis=vis, bop=bop, bop_method=bop_method, bop_dataset=bop_dataset,
        overwrite=overwrite, fail_fast=fail_fast,
        models=Path(models) if models is not None else None, providers=providers, threads=threads,
        num_points=num_points, seed=seed, upright_within=upright_within, precision=precision, backend=backend,
        workers=workers, progress=progress,
        ray=ray,
    )
    return run_predict(opts, out_stream=out_stream or sys.stdout, err_stream=err_stream or sys.stderr)
