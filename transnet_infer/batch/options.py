"""The options of a batch run, its summary, and what every engine shares: the Estimator and the --vis path."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import TransNetError
from ..pipeline import DEFAULT_UPRIGHT_WITHIN
from .output import DEFAULT_BOP_DATASET, DEFAULT_BOP_METHOD

VIS_DIR = "vis"
DEFAULT_BATCH_SIZE = 4
ENGINES = ("local", "ray")


@dataclass(frozen=True)
class RayOptions:
    """Where and how ``predict`` runs on Ray.

    Attributes
    ----------
    address : str or None
        A running cluster to join: what ``ray start --head`` prints (``host:6379``), or
        ``"auto"`` for the cluster this node belongs to. None: start a local Ray runtime sized
        to this machine for the run and stop it at the end.
    actors : int or None
        Actors, each holding one Estimator. None: the cluster's CPUs divided by the onnxruntime
        threads per actor.
    batch_size : int
        Frames per Ray task: more amortises Ray's per-task cost, fewer balances the load
        better and loses less work when an actor dies.
    ray_initialized : bool
        The calling process already holds a Ray session (``ray.init`` was called): use it and
        leave it open.
    num_cpus : int or None
        CPUs of the local runtime (no ``address``); None: the cores this process may use.
    """

    address: str | None = None
    actors: int | None = None
    batch_size: int = DEFAULT_BATCH_SIZE
    ray_initialized: bool = False
    num_cpus: int | None = None


@dataclass(frozen=True)
class PredictOptions:
    """The options of one ``predict`` run (the command line, parsed)."""

    input: Path
    out: Path
    vis: bool = False
    bop: bool = False
    bop_method: str = DEFAULT_BOP_METHOD  # the BOP file is OUT/<bop_method>_<bop_dataset>-test.csv
    bop_dataset: str = DEFAULT_BOP_DATASET
    overwrite: bool = False
    fail_fast: bool = False
    models: Path | None = None
    providers: tuple[str, ...] | None = None
    threads: int | None = None
    num_points: int | None = None
    seed: int = 0
    upright_within: float | None = DEFAULT_UPRIGHT_WITHIN
    precision: str = "fp32"
    backend: str = "onnxruntime"
    workers: int = 1
    progress: bool = False
    ray: RayOptions | None = None  # None: the local engine; else Ray (batch/ray.py, docs/SCALING.md)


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
    # Skips of instances whose names map to no category, by reason (which names the name): a
    # misspelt or unknown category must not pass unseen in a run that exits 0.
    unknown_categories: dict[str, int] = field(default_factory=dict)
    tree_notes: int = 0  # symbolic links to folders left out of the input (loops, duplicates)

    def text(self) -> str:
        done_now = self.estimated + self.failed
        fps = done_now / self.seconds if self.seconds > 0 else 0.0
        lines = [
            f"{self.frames} frames: {self.estimated} estimated, {self.resumed} already done, {self.failed} failed"
            + (f", {self.frames - self.resumed - done_now} not run (interrupted)" if self.interrupted else ""),
            f"{self.instances} instances estimated, {self.skipped} skipped; {done_now} frames in "
            f"{self.seconds:.1f} s ({fps:.2f} frames/s)",
        ]
        if self.unknown_categories:
            lines.append(f"{sum(self.unknown_categories.values())} of the skipped instances have no category:")
            lines += [f"  skipped x{n}: {reason}" for reason, n in self.unknown_categories.items()]
        if self.tree_notes:
            lines.append(f"{self.tree_notes} symbolic link(s) to folders not followed (loops or duplicates, "
                         "see the warnings)")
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
                         seed=opts.seed, precision=opts.precision, backend=opts.backend,
                         upright_within=opts.upright_within)
    except TransNetError as exc:
        raise SetupError(str(exc)) from exc
