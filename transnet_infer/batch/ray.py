"""``predict --engine ray``: the batch CLI's frames estimated on a Ray cluster through Ray Data.

The driver (the process running ``predict``) lists the frames (keys, never pixels), resumes and
writes predictions.jsonl exactly as the local engine does (:func:`.predict.run_predict` and
output.py). Ray Data streams the keys through a pool of actors; each actor holds one Estimator
and runs the local engine's per-frame function, :func:`.predict.frame_record`, sending back
each frame's finished JSON line. A batch whose actor dies is redone on the restarted actor, and
the driver checks that the lines come back one per frame, in input order.

Ray is imported only here, and only when a run uses this engine (docs/SCALING.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import shutil
import signal
import tempfile
import threading
import time
import warnings
from collections.abc import Iterator, Sequence
from typing import Any

from ..errors import MissingDependencyError, ModelError, OutputError, TransNetError
from ..io.sources import InputSource
from .options import PredictOptions, RayOptions, SetupError, make_estimator, vis_path
from .output import dumps_line
from .records import frame_record

# Retries of a batch whose actor died (killed, out of memory, node lost). Finite, so that a
# frame that crashes its process every time ends the run instead of looping for ever.
TASK_RETRIES = 3
# How long a run stopped early waits for Ray Data's threads before closing the session.
SHUTDOWN_WAIT_S = 30.0


def local_cpus() -> int:
    """CPU cores this process may run on (the size of a local Ray runtime)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def plan_actors(cpus: int, actors: int | None, threads: int | None) -> tuple[int, int]:
    """Actors and onnxruntime threads per actor, so that actors x threads matches the cluster's CPUs.

    Parameters
    ----------
    cpus : int
        CPUs of the Ray cluster.
    actors, threads : int or None
        What the user asked for; None: derived from the other and ``cpus``. With neither,
        one single-threaded actor per CPU (frames are small: one thread each uses a core best).

    Returns
    -------
    (int, int)
        Actors, threads per actor. Each actor reserves ``threads`` CPUs from Ray.

    Raises
    ------
    SetupError
        The cluster has no CPU, or the actors would need more CPUs than it has (Ray would wait
        for them for ever).
    """
    if cpus < 1:
        raise SetupError("the Ray cluster has no CPU to run actors on")
    if threads is None:
        threads = max(1, cpus // actors) if actors is not None else 1
    if actors is None:
        actors = max(1, cpus // threads)
    if actors * threads > cpus:
        raise SetupError(f"--actors {actors} x --threads {threads} needs {actors * threads} CPUs; "
                         f"the Ray cluster has {cpus}")
    return actors, threads


def _import_ray():
    try:
        import ray
        import ray.data
    except ImportError as exc:
        raise SetupError(str(MissingDependencyError("ray", "ray", "--engine ray"))) from exc
    return ray


# The local runtime's environment (values the user has set win). The second variable is Ray's
# single-machine mode (its default on Windows and macOS): every Ray service binds to 127.0.0.1
# instead of the machine's address. Ray reads it when imported, so it is set before the import.
_LOCAL_RUNTIME_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


# Ray puts AF_UNIX sockets at <folder>/session_<time>_<pid>/sockets/plasma_store, which may not
# exceed 107 bytes: the runtime's folder must be short (pytest's tmp folders are not).
_MAX_RUNTIME_DIR_BYTES = 40


def runtime_dir() -> str:
    """A new folder for a local runtime's files: in the temporary folder, or in /tmp when that path is too long."""
    for parent in dict.fromkeys((tempfile.gettempdir(), "/tmp")):
        if os.path.isdir(parent):
            folder = tempfile.mkdtemp(prefix="transnet-ray-", dir=parent)
            if len(os.fsencode(folder)) <= _MAX_RUNTIME_DIR_BYTES:
                return folder
            os.rmdir(folder)
    raise SetupError(f"the temporary folder {tempfile.gettempdir()} is too long a path for Ray's sockets "
                     f"(at most {_MAX_RUNTIME_DIR_BYTES - 21} bytes): set TMPDIR to a shorter one")


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """Set the variables of ``values`` that are unset, for the duration of the block."""
    added = [name for name in values if name not in os.environ]
    os.environ.update({name: values[name] for name in added})
    try:
        yield
    finally:
        for name in added:
            os.environ.pop(name, None)


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored inside the block (children started there inherit it); main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def ray_session(opts: RayOptions) -> Iterator[Any]:
    """The ``ray`` module with a session open for the run: the caller's, a joined cluster, or a local runtime.

    A session this function opens is closed at the end: a joined cluster keeps running; a local
    runtime (``opts.num_cpus`` CPUs, no dashboard, no usage report, services on 127.0.0.1,
    its files in a temporary folder) is stopped and its folder removed.
    """
    if opts.ray_initialized:
        ray = _import_ray()
        if not ray.is_initialized():
            raise SetupError("ray_initialized=True, but this process has no Ray session (call ray.init first)")
        yield ray
        return
    if opts.address is not None:
        ray = _import_ray()
        if ray.is_initialized():
            raise SetupError("this process already holds a Ray session: pass ray_initialized=True to run in it")
        # A run's own session reports warnings only (Ray Data logs each execution at INFO).
        logging.getLogger("ray.data").setLevel(logging.WARNING)
        try:
            ray.init(address=opts.address, logging_level=logging.WARNING)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise SetupError(f"--address {opts.address}: cannot join the Ray cluster: {exc}") from exc
        try:
            yield ray
        finally:
            ray.shutdown()  # disconnects this driver; the cluster goes on
        return
    with _environment(_LOCAL_RUNTIME_ENV):
        ray = _import_ray()
        if ray.is_initialized():
            raise SetupError("this process already holds a Ray session: pass ray_initialized=True to run in it")
        logging.getLogger("ray.data").setLevel(logging.WARNING)
        temp_dir = runtime_dir()
        try:
            # address="local": a new runtime even where RAY_ADDRESS names a cluster. Its processes
            # start with SIGINT ignored: a terminal's Ctrl-C reaches the whole process group, and
            # the runtime must outlive it while the driver finishes the frames in flight.
            with _sigint_ignored():
                ray.init(address="local", num_cpus=opts.num_cpus or local_cpus(), include_dashboard=False,
                         _temp_dir=temp_dir, logging_level=logging.WARNING)
            try:
                yield ray
            finally:
                ray.shutdown()
        finally:
            shutil.rmtree(temp_dir, ignore_errors=True)


class FrameWorker:
    """The callable class of ``map_batches``: one per actor, holding one InputSource and one Estimator.

    A batch is ``{"frame": keys}``; the answer has per frame its JSON line (``line``) and
    ``fatal``: empty, or why the run must stop, as it stops locally (the models cannot be used,
    a --vis image cannot be written).
    """

    def __init__(self, opts: PredictOptions, threads: int):
        self._opts = opts
        self._fatal = ""
        try:
            self._source = InputSource(opts.input)
            self._estimator = make_estimator(opts, threads)
        except TransNetError as exc:
            self._fatal = str(exc)

    def _line(self, key: str) -> tuple[str, str]:
        if self._fatal:
            return "", self._fatal
        vis = vis_path(self._opts.out, key) if self._opts.vis else None
        try:
            return dumps_line(frame_record(self._source, self._estimator, key, vis)), ""
        except (ModelError, OutputError) as exc:
            return "", str(exc)

    def __call__(self, batch: dict[str, Any]) -> dict[str, Any]:
        import numpy as np

        keys = [str(key) for key in batch["frame"]]
        lines, fatal = zip(*(self._line(key) for key in keys), strict=True) if keys else ((), ())
        return {"frame": np.array(keys, dtype=object), "line": np.array(lines, dtype=object),
                "fatal": np.array(fatal, dtype=object)}


def _worker_options(opts: PredictOptions) -> PredictOptions:
    """The options the actors get: absolute paths (their working folder is not the driver's)."""
    return dataclasses.replace(opts, input=opts.input.resolve(), out=opts.out.resolve(),
                               models=opts.models.resolve() if opts.models is not None else None, ray=None)


def _join_threads_since(before: set[threading.Thread], timeout: float) -> None:
    """Wait (at most ``timeout`` s in all) for the threads started since ``before`` to end.

    Closing a Ray Data iterator early leaves its feeder thread shutting the executor down; if
    ``ray.shutdown()`` runs first, that thread's next call into the core worker makes Ray end
    the whole process with status 1 (seen after Ctrl-C with a local runtime).
    """
    deadline = time.monotonic() + timeout
    for thread in set(threading.enumerate()) - before:
        thread.join(max(0.0, deadline - time.monotonic()))


def ray_records(opts: PredictOptions, keys: Sequence[str], stop) -> Iterator[dict[str, Any]]:
    """The predictions.jsonl records of frames ``keys``, estimated on Ray, yielded in input order.

    Parameters
    ----------
    opts : PredictOptions
        The run; ``opts.ray`` says where and how (:class:`RayOptions`).
    keys : sequence of str
        The frames still to do, in input order.
    stop : object with a bool ``set``
        Checked after each frame: when set, no more records are yielded.

    Raises
    ------
    SetupError
        Ray is missing, the cluster cannot be reached or is too small, the models cannot be
        loaded or a --vis image written in an actor, or Ray gave up on a batch (its actor died
        more than TASK_RETRIES times).
    """
    if not keys:
        return
    ray_opts = opts.ray if opts.ray is not None else RayOptions()
    with ray_session(ray_opts) as ray:
        actors, threads = plan_actors(int(ray.cluster_resources().get("CPU", 0)), ray_opts.actors, opts.threads)
        actors = min(actors, math.ceil(len(keys) / ray_opts.batch_size))
        dataset = ray.data.from_items([{"frame": key} for key in keys])
        # In order, so that predictions.jsonl stays a prefix of the run at every moment, as locally.
        dataset.context.execution_options.preserve_order = True
        dataset.context.enable_progress_bars = False
        dataset.context.print_on_execution_start = False
        # predict draws its own progress bar; Ray Data's notice that its bars are off is noise.
        logging.getLogger("ray.data._internal.progress").setLevel(logging.ERROR)
        with warnings.catch_warnings():
            # Ray 2.61 names no parameter for actor restarts and task retries: ray_remote_args
            # (deprecated, removed in Ray 2.64: revisit with the pin) is its only way to bound them.
            warnings.simplefilter("ignore", ray.util.annotations.RayDeprecationWarning)
            dataset = dataset.map_batches(
                FrameWorker, fn_constructor_args=(_worker_options(opts), threads), batch_size=ray_opts.batch_size,
                batch_format="numpy", compute=ray.data.ActorPoolStrategy(size=actors), num_cpus=threads,
                max_restarts=-1, max_task_retries=TASK_RETRIES,
            )
        expected = iter(keys)
        threads_before = set(threading.enumerate())
        rows = iter(dataset.iter_rows())
        try:
            for row in rows:
                key = next(expected, None)
                if row["frame"] != key:
                    raise SetupError(f"Ray returned frame {row['frame']!r} where {key!r} was due")
                if row["fatal"]:
                    raise SetupError(row["fatal"])
                yield json.loads(row["line"])
                if stop.set:
                    return
        except ray.exceptions.RayError as exc:
            raise SetupError(f"the Ray run failed: {exc}") from exc
        finally:
            rows.close()  # a run stopped early (--fail-fast, Ctrl-C) stops its actors now, not when collected
            _join_threads_since(threads_before, SHUTDOWN_WAIT_S)
        missing = next(expected, None)
        if missing is not None:
            raise SetupError(f"Ray returned no line for frame {missing!r}")
