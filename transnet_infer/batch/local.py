"""The local engine: frames in this process, or in ``workers`` processes each with its own Estimator.

Both yield the frames' records in input order, so that the writer appends each line as soon as
every earlier frame's line is written.
"""

from __future__ import annotations

import collections
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import TransNetError
from ..io.sources import InputSource
from .options import PredictOptions, SetupError, default_threads, make_estimator, vis_path
from .records import frame_record

# Frames submitted ahead of the writer per worker: keeps workers busy while bounding memory.
_AHEAD_PER_WORKER = 2

_worker: dict[str, Any] = {}


def _init_worker(opts: PredictOptions, threads: int | None) -> None:
    # Ctrl-C is the parent's business: it lets the frames in flight finish, then stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        _worker["source"] = InputSource(opts.input)
        _worker["estimator"] = make_estimator(opts, threads)
    except TransNetError as exc:
        _worker["error"] = str(exc)


def _work(key: str, vis: Path | None) -> dict[str, Any]:
    if "error" in _worker:
        raise SetupError(_worker["error"])
    return frame_record(_worker["source"], _worker["estimator"], key, vis)


def serial_records(opts: PredictOptions, source, keys: list[str], stop) -> Iterator[dict[str, Any]]:
    if not keys:
        return
    estimator = make_estimator(opts, opts.threads)
    for key in keys:
        if stop.set:
            return
        yield frame_record(source, estimator, key, vis_path(opts.out, key) if opts.vis else None)


def parallel_records(opts: PredictOptions, keys: list[str], stop) -> Iterator[dict[str, Any]]:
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
