"""The resumable training loop shared by the three trainings, and its file helpers.

A training is a pure function of its settings: batch ``b`` of epoch ``e`` holds the items
``epoch_order(n, seed, e)[b * B:(b + 1) * B]`` and every augmentation draws from a generator
seeded by (seed, epoch, item). The loop state is therefore the step count plus the model,
optimiser and scheduler states (and, for completeness, the global RNG states), saved atomically
every ``checkpoint_every`` steps and at every epoch end; a run killed at any moment resumes from
its last checkpoint and repeats exactly the steps it had not saved.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from transnet_infer.errors import InputError, ModelError

STATE_FORMAT = "export.train.state/1"
# Arithmetic of the forward passes: fp32, or bf16 autocast (AMX tiles on recent x86 CPUs) with
# fp32 master weights, fp32 gradients and fp32 losses.
PRECISIONS = ("fp32", "bf16")
STATE_FILE = "state.pt"
LOG_FILE = "log.jsonl"
DONE_FILE = "done.json"


# ---------------------------------------------------------------- atomic files


def log(message: str) -> None:
    """A progress line of the training command, with the time of day."""
    print(f"[export.train {time.strftime('%H:%M:%S')}] {message}", flush=True)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to a temporary sibling, fsync it, and rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_json(path: str | os.PathLike, obj: object) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def atomic_torch_save(obj: object, path: str | os.PathLike) -> None:
    """``torch.save`` through a temporary sibling and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(obj, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def resume_records(path: str | os.PathLike, keep=None) -> dict[str, dict[str, Any]]:
    """The per-frame JSON lines of a resumable evaluation, by ``frame``, that ``keep(record)``
    accepts (default: all); the file is rewritten with them, so that a line cut by a kill (and
    what follows it) and the records not kept are gone, and their frames run again."""
    path = Path(path)
    done: dict[str, dict[str, Any]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                break
            if keep is None or keep(record):
                done[record["frame"]] = record
    atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in done.values()).encode())
    return done


def read_json(path: str | os.PathLike) -> Any:
    """Parsed JSON file; a ModelError naming the file when it is unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelError(path, f"cannot read JSON: {exc}") from exc


# ---------------------------------------------------------------- stopping in time


class StopFlag:
    """Context manager turning SIGTERM / SIGINT into a request to stop after the current step."""

    def __init__(self) -> None:
        self.requested = False
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopFlag:
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: no handler, the budget still applies
                pass
        return self

    def _handle(self, signum, frame) -> None:
        self.requested = True

    def __exit__(self, *exc) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


class Budget:
    """Wall-clock budget of one invocation (``--max-minutes``); None means unlimited."""

    def __init__(self, max_minutes: float | None):
        if max_minutes is not None and not (math.isfinite(max_minutes) and max_minutes > 0):
            raise InputError("max_minutes", f"must be a positive number of minutes, got {max_minutes!r}")
        self.deadline = None if max_minutes is None else time.monotonic() + 60.0 * max_minutes

    def left(self) -> float:
        """Seconds left (inf without a budget)."""
        return math.inf if self.deadline is None else self.deadline - time.monotonic()

    def allows(self, seconds: float) -> bool:
        """Whether ``seconds`` more work still fits."""
        return seconds <= self.left()


# ---------------------------------------------------------------- schedules and RNG


def step_decay(step: int, total: int, milestones: tuple[float, ...], gamma: float) -> float:
    """Multi-step decay: ``gamma ** (number of milestones passed)``, milestones as fractions of
    the total steps (TransCG's schedule, expressed independently of the epoch count)."""
    return gamma ** sum(step >= m * total for m in milestones)


def warmup_cosine(step: int, total: int, warmup: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine annealing to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The item order of one epoch: a permutation that depends on (seed, epoch) only."""
    return np.random.default_rng([seed, 0x0E0C, epoch]).permutation(n)


def rng_states() -> dict[str, Any]:
    """Global RNG states of torch, numpy and random, in a form ``torch.load(weights_only=True)`` reads."""
    # The loop itself draws only from explicit generators; the legacy global state is saved
    # because library code (or a user's hook) may draw from it.
    name, keys, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002
    return {
        "torch": torch.get_rng_state(),
        "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
        "python": [list(x) if isinstance(x, tuple) else x for x in random.getstate()],
    }


def set_rng_states(states: Mapping[str, Any]) -> None:
    """Restore what :func:`rng_states` returned."""
    torch.set_rng_state(states["torch"])
    name, keys, pos, has_gauss, gauss = states["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))  # noqa: NPY002
    version, internal, gauss_next = states["python"]
    random.setstate((version, tuple(internal), gauss_next))


# ---------------------------------------------------------------- the loss log


class LossLog:
    """JSON lines, one per training step, in ``<dir>/log.jsonl``.

    On resume the lines after the checkpointed step (steps that will run again) and a line cut
    by a kill are dropped, so every step appears once.
    """

    def __init__(self, path: Path, resume_step: int):
        self.path = Path(path)
        kept = []
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    break
                if record.get("step", math.inf) > resume_step:
                    break
                kept.append(line)
        atomic_write_bytes(self.path, "".join(f"{line}\n" for line in kept).encode())
        self._f = open(self.path, "a")

    def append(self, record: Mapping[str, Any]) -> None:
        self._f.write(json.dumps(record, sort_keys=True) + "\n")
        self._f.flush()

    def sync(self) -> None:
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def read_log(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of a loss log (a line cut by a kill is ignored)."""
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return out


# ---------------------------------------------------------------- the loop


@dataclass(frozen=True)
class LoopSpec:
    """What fixes a training's sequence of steps.

    Attributes
    ----------
    epochs, batch_size : int
        Steps per epoch are ``n_items // batch_size`` (the last partial batch is dropped, so
        BatchNorm never sees a tiny batch).
    seed : int
        Seed of the item order and of the augmentations.
    checkpoint_every : int
        Steps between checkpoints (epoch ends always checkpoint).
    fingerprint : mapping
        Every setting the steps depend on (hyperparameters, data, precision); a resume with
        another fingerprint is refused.
    precision : {"fp32", "bf16"}
        "bf16" runs the model's forward pass under CPU autocast to bfloat16 (matrix products
        and convolutions in bf16, reductions and normalisations in fp32, as autocast chooses)
        and hands the losses fp32 outputs.
    """

    epochs: int
    batch_size: int
    seed: int
    checkpoint_every: int
    fingerprint: Mapping[str, Any]
    precision: str = "fp32"

    def steps_per_epoch(self, n_items: int) -> int:
        return n_items // self.batch_size


@dataclass(frozen=True)
class LoopOutcome:
    """How an invocation of :func:`run_loop` ended."""

    finished: bool
    step: int
    total_steps: int
    seconds: float
    steps_run: int


Batch = Any
BatchFn = Callable[[int, np.ndarray], Batch]
LossFn = Callable[[torch.nn.Module, Batch], tuple[torch.Tensor, Mapping[str, torch.Tensor]]]


def _json_roundtrip(obj: Mapping[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(obj, sort_keys=True))


def _float32(out: Any) -> Any:
    """``out`` with every floating tensor in it (tensors, tuples, lists, dicts) as float32."""
    if isinstance(out, torch.Tensor):
        return out.float() if out.is_floating_point() else out
    if isinstance(out, (tuple, list)):
        return type(out)(_float32(o) for o in out)
    if isinstance(out, dict):
        return {k: _float32(v) for k, v in out.items()}
    return out


class Bf16Forward(torch.nn.Module):
    """The wrapped model with its forward pass under bf16 autocast and float32 outputs.

    The weights stay the wrapped model's own fp32 parameters (autocast casts copies per op), so
    the optimiser updates fp32 master weights; the outputs are cast back so that every loss,
    a sum of many small terms, is computed in fp32.
    """

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, *args, **kwargs):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = self.model(*args, **kwargs)
        return _float32(out)


def check_loop_args(spec: LoopSpec, n_items: int) -> None:
    for name in ("epochs", "batch_size", "checkpoint_every"):
        value = getattr(spec, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise InputError(name, f"must be a positive integer, got {value!r}")
    if spec.precision not in PRECISIONS:
        raise InputError("precision", f"must be one of {PRECISIONS}, got {spec.precision!r}")
    if n_items < spec.batch_size:
        raise InputError("batch_size", f"{spec.batch_size} exceeds the {n_items} training items")


def run_loop(
    out_dir: str | os.PathLike,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    n_items: int,
    make_batch: BatchFn,
    compute_loss: LossFn,
    spec: LoopSpec,
    budget: Budget,
    *,
    max_steps: int | None = None,
    stop: StopFlag | None = None,
    on_checkpoint: Callable[[int], None] | None = None,
) -> LoopOutcome:
    """Train, resuming from ``<out_dir>/state.pt`` when it exists, until done or out of time.

    Parameters
    ----------
    out_dir : path
        The training's folder: ``state.pt`` (checkpoint), ``log.jsonl`` (one line per step).
    model, optimizer, scheduler
        Freshly built; their states are replaced by the checkpoint's on resume. The scheduler
        is stepped once per step (per-step schedules).
    n_items : int
        Size of the training set.
    make_batch : callable (epoch, item indices) -> batch
        Must be a pure function of its arguments (that is what makes resuming exact).
    compute_loss : callable (model, batch) -> (total, terms)
    spec : LoopSpec
    budget : Budget
        The loop stops, after checkpointing, when the next step and a checkpoint would not fit.
    max_steps : int, optional
        Stop (with a checkpoint) after this many steps in this call.
    stop : StopFlag, optional
        Set by a signal: stop after the current step, with a checkpoint.
    on_checkpoint : callable (step) -> None, optional
        Called with the model holding the weights of a saved state at the regular checkpoint
        steps (multiples of ``checkpoint_every``, epoch ends, and step 0), not at an early stop's:
        a run stopped and resumed calls it at the same steps as one that never stopped. A kill
        can cut a call short; the resumed start calls it again for that step, so it must be
        idempotent.

    Returns
    -------
    LoopOutcome
    """
    check_loop_args(spec, n_items)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state_path = out_dir / STATE_FILE
    fingerprint = _json_roundtrip({**spec.fingerprint, "precision": spec.precision})
    forward = Bf16Forward(model) if spec.precision == "bf16" else model
    step = 0
    if state_path.exists():
        try:
            saved = torch.load(state_path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, EOFError) as exc:
            raise ModelError(state_path, f"cannot read training state: {exc}") from exc
        if saved.get("format") != STATE_FORMAT:
            raise ModelError(state_path, f"not a training state (format {saved.get('format')!r})")
        if saved["fingerprint"] != fingerprint:
            keys = sorted(k for k in saved["fingerprint"].keys() | fingerprint.keys()
                          if saved["fingerprint"].get(k) != fingerprint.get(k))
            raise InputError("resume", f"{state_path} was made with other settings ({', '.join(keys)}); "
                                       "rerun with the original settings or use another run folder")
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        set_rng_states(saved["rng"])
        step = int(saved["step"])

    per_epoch = spec.steps_per_epoch(n_items)
    total = spec.epochs * per_epoch
    log = LossLog(out_dir / LOG_FILE, step)

    def save() -> float:
        t = time.perf_counter()
        log.sync()
        atomic_torch_save(
            {"format": STATE_FORMAT, "fingerprint": fingerprint, "step": step, "model": model.state_dict(),
             "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "rng": rng_states()},
            state_path,
        )
        return time.perf_counter() - t

    def checkpoint() -> float:
        # Timed with the hook: the budget must leave room for both.
        t = time.perf_counter()
        save()
        if on_checkpoint is not None:
            on_checkpoint(step)
        return time.perf_counter() - t

    t_start = time.perf_counter()
    save_seconds, step_seconds, ran = 1.0, 0.0, 0
    if on_checkpoint is not None and (step % spec.checkpoint_every == 0 or step % per_epoch == 0):
        on_checkpoint(step)
    try:
        while step < total:
            if max_steps is not None and ran >= max_steps:
                break
            if (stop is not None and stop.requested) or not budget.allows(step_seconds + save_seconds):
                break
            t0 = time.perf_counter()
            epoch, b = divmod(step, per_epoch)
            items = epoch_order(n_items, spec.seed, epoch)[b * spec.batch_size:(b + 1) * spec.batch_size]
            batch = make_batch(epoch, items)
            model.train()
            loss, terms = compute_loss(forward, batch)
            if not torch.isfinite(loss):
                raise ModelError(out_dir, f"non-finite loss {loss.item()} at step {step} (terms "
                                          f"{ {k: float(v) for k, v in terms.items()} })")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            lr = optimizer.param_groups[0]["lr"]
            optimizer.step()
            scheduler.step()
            step += 1
            ran += 1
            dt = time.perf_counter() - t0
            step_seconds = max(dt, step_seconds * 0.9 + dt * 0.1) if ran > 1 else dt
            log.append({"step": step, "epoch": epoch, "loss": float(loss.detach()), "lr": lr, "seconds": dt,
                        **{k: float(v.detach()) for k, v in terms.items()}})
            if step % spec.checkpoint_every == 0 or step % per_epoch == 0:
                save_seconds = max(save_seconds, checkpoint())
        if ran and step % spec.checkpoint_every and step % per_epoch:
            save()
    finally:
        log.close()
    return LoopOutcome(step >= total, step, total, time.perf_counter() - t_start, ran)
