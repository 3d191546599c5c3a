"""Crash-safe output of ``predict``: atomic files, the append-only predictions file, resume, BOP CSV.

Guarantees (docs/CLI.md): every file other than predictions.jsonl is written to a temporary
file in the same folder, fsynced and renamed over its target, so it is either absent, the old
version or the complete new one. predictions.jsonl is appended one complete line at a time with
a flush and fsync after each; a process killed mid-write can leave at most one partial last
line, which :meth:`PredictionsFile.open` detects and drops. A write that fails (disk full,
read-only folder) raises :class:`OutputError` naming the file; an append that fails is cut back
to the last complete line first, so the file stays valid.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import stat
import string
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError, InputError, OutputError

PREDICTIONS = "predictions.jsonl"
BOP_SCENE_IDS = "bop_scene_ids.json"
BOP_SPLIT = "test"
DEFAULT_BOP_METHOD = "transnet"
DEFAULT_BOP_DATASET = "clearpose"
LOCK = ".lock"
BOP_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


def _fsync_dir(folder: Path) -> None:
    """Make a rename inside ``folder`` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _cannot_write(path: Path, exc: OSError) -> OutputError:
    return OutputError(path, f"cannot write: {exc.strerror or exc}")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a fsynced temporary file renamed over it.

    Raises
    ------
    OutputError
        The folder cannot be made or written (read-only, a file in the way, disk full); the
        target is left as it was.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _create_temporary(path)
    except OSError as exc:
        raise _cannot_write(path, exc) from exc
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise _cannot_write(path, exc) from exc
        raise
    _fsync_dir(path.parent)


# The temporary names atomic_write_bytes makes: .<file>.<8 random characters>.tmp.
_TEMPORARY = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")
_RANDOM_CHARACTERS = string.ascii_letters + string.digits + "_"


def _create_temporary(path: Path) -> tuple[int, str]:
    """A new, empty temporary file beside ``path``: (descriptor, name).

    Created with mode 0o666 so that the umask applies as it does to a plain ``open``
    (tempfile.mkstemp's 0o600 would make every output private). When ``path`` exists, the
    temporary takes its permissions, as overwriting it in place would keep them.
    """
    while True:
        suffix = "".join(secrets.choice(_RANDOM_CHARACTERS) for _ in range(8))
        tmp = str(path.parent / f".{path.name}.{suffix}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        except FileExistsError:
            continue
        break
    try:
        os.chmod(tmp, stat.S_IMODE(path.stat().st_mode))
    except FileNotFoundError:
        pass
    except OSError:
        os.close(fd)
        Path(tmp).unlink(missing_ok=True)
        raise
    return fd, tmp


def remove_stale_temporaries(out_dir: Path) -> int:
    """Delete the temporary files that a killed run left under ``out_dir``; returns how many.

    Only names of the form atomic_write_bytes makes are touched. A run holds its output
    folder's :class:`OutputLock`, so no other writer can be holding one of them.
    """
    removed = 0
    for folder, _, files in os.walk(out_dir):
        for name in files:
            if _TEMPORARY.match(name):
                Path(folder, name).unlink(missing_ok=True)
                removed += 1
    return removed


class OutputLock:
    """The output folder of one ``predict`` run, locked against a second run: ``OUT/.lock``.

    An exclusive ``flock`` on the file, taken without waiting. The operating system releases
    it when the process ends, however it ends, so a killed run leaves no stale lock behind. The
    file holds the holder's pid, for the message of the run that is refused. Where ``fcntl``
    does not exist (Windows) no lock is taken (docs/CLI.md).

    Raises
    ------
    OutputError
        The folder cannot be made or the lock file written, or another run holds the lock.
    """

    def __init__(self, out_dir: Path):
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(out_dir, f"cannot make the output folder: {exc.strerror or exc}") from exc
        path = out_dir / LOCK
        try:
            self._file = open(path, "a+", encoding="utf-8")  # noqa: SIM115 (closed by release)
        except OSError as exc:
            raise _cannot_write(path, exc) from exc
        try:
            import fcntl
        except ImportError:
            return
        try:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            self._file.seek(0)
            holder = self._file.read().strip() or "a process"
            self._file.close()
            raise OutputError(out_dir, f"in use by another predict run ({holder}, lock {path}); wait until it "
                                       "ends or give another output folder") from exc
        self._file.seek(0)
        self._file.truncate()
        self._file.write(f"pid {os.getpid()}\n")
        self._file.flush()

    def release(self) -> None:
        """Let the next run in (closing the file drops the lock)."""
        self._file.close()


def atomic_write_png(path: Path, rgb) -> None:
    """Encode an (H, W, 3) uint8 RGB image as PNG and write it atomically."""
    import cv2

    ok, buffer = cv2.imencode(".png", rgb[:, :, ::-1])
    if not ok:
        raise DatasetError(path, "PNG encoding failed")
    atomic_write_bytes(path, buffer.tobytes())


def dumps_line(record: Mapping[str, Any]) -> str:
    """One JSON line (no NaN: JSON has none; a NaN reaching here is a bug)."""
    return json.dumps(record, allow_nan=False, separators=(", ", ": ")) + "\n"


def read_lines(path: Path) -> tuple[list[dict[str, Any]], int]:
    """The complete, valid JSON lines of a predictions file and the byte length they span.

    A last line without its newline, or one that is not a JSON object with a ``frame``, is the
    trace of an interrupted write: reading stops there. A bad line before the end is not
    something this program writes, so it is an error.
    """
    data = path.read_bytes()
    records: list[dict[str, Any]] = []
    pos = 0
    while pos < len(data):
        end = data.find(b"\n", pos)
        if end < 0:
            break
        try:
            record = json.loads(data[pos:end])
        except (UnicodeDecodeError, json.JSONDecodeError):
            record = None
        if not isinstance(record, dict) or not isinstance(record.get("frame"), str):
            if data.find(b"\n", end + 1) >= 0:
                raise DatasetError(path, "is not a predictions file of this program (use --overwrite)",
                                   f"line {len(records) + 1}")
            break
        records.append(record)
        pos = end + 1
    return records, pos


class PredictionsFile:
    """The append-only ``predictions.jsonl`` of a run, with resume.

    Use :meth:`open`; then :meth:`append` each finished frame (in input order) and
    :meth:`finish` at the end, which restores input order when a resume re-ran frames that lay
    between finished ones.
    """

    def __init__(self, path: Path, order: Mapping[str, int], kept: dict[str, dict[str, Any]]):
        self.path = path
        self._order = order
        self._records = kept
        try:
            # Unbuffered: a failed append leaves nothing queued that a later flush could write.
            self._file = open(path, "ab", buffering=0)  # noqa: SIM115 (closed by finish)
        except OSError as exc:
            raise _cannot_write(path, exc) from exc

    @classmethod
    def open(
        cls, out_dir: Path, keys: Sequence[str], *, overwrite: bool, is_done=lambda record: "error" not in record
    ) -> PredictionsFile:
        """Open (or start) the predictions file of ``out_dir`` for frames ``keys``, in this order.

        Parameters
        ----------
        out_dir : Path
            The output folder (created if needed).
        keys : sequence of str
            Frame keys of the input, in input order.
        overwrite : bool
            Start from an empty file.
        is_done : callable
            Whether an existing line counts as finished; lines that do not (failed frames by
            default) are dropped and their frames run again.

        Raises
        ------
        InputError
            The file holds frames that are not in the input (another input's predictions).
        OutputError
            ``out_dir`` cannot be made or written (a file in the way, read-only, disk full).
        """
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(out_dir, f"cannot make the output folder: {exc.strerror or exc}") from exc
        remove_stale_temporaries(out_dir)
        path = out_dir / PREDICTIONS
        order = {key: i for i, key in enumerate(keys)}
        kept: dict[str, dict[str, Any]] = {}
        if path.exists() and not overwrite:
            try:
                records, _ = read_lines(path)
            except OSError as exc:
                raise OutputError(path, f"cannot read: {exc.strerror or exc}") from exc
            foreign = [r["frame"] for r in records if r["frame"] not in order]
            if foreign:
                raise InputError(
                    "-o", f"{path} holds predictions of frames not in this input (first: {foreign[0]!r}); "
                    "give another output folder or --overwrite"
                )
            kept = {r["frame"]: r for r in records if is_done(r)}
        # Start from exactly the kept lines, in input order: drops a partial last line and failed frames.
        atomic_write_bytes(path, "".join(dumps_line(r) for r in sorted(kept.values(), key=lambda r: order[r["frame"]]))
                           .encode("utf-8"))
        return cls(path, order, kept)

    @property
    def done(self) -> frozenset[str]:
        """Keys of the frames whose lines the file holds."""
        return frozenset(self._records)

    def append(self, record: Mapping[str, Any]) -> None:
        """Append one frame's line durably (fsync).

        Raises
        ------
        OutputError
            The line cannot be written (disk full, say). Whatever part of it reached the file is
            cut off again first, so the file still ends with a complete line.
        """
        key = record["frame"]
        if key not in self._order:
            raise InputError("record", f"frame {key!r} is not in the input")
        data = dumps_line(record).encode("utf-8")
        fd = self._file.fileno()
        start = None
        try:
            start = os.fstat(fd).st_size
            view = memoryview(data)
            while view:
                view = view[self._file.write(view) :]
            os.fsync(fd)
        except OSError as exc:
            try:
                if start is not None:
                    os.ftruncate(fd, start)
            except OSError:
                pass  # the next run drops a partial last line anyway
            raise OutputError(self.path, f"cannot append frame {key!r}: {exc.strerror or exc}") from exc
        self._records[key] = dict(record)

    def records(self) -> list[dict[str, Any]]:
        """Every line, in input order."""
        return sorted(self._records.values(), key=lambda r: self._order[r["frame"]])

    def finish(self) -> list[dict[str, Any]]:
        """Close the file, rewriting it in input order if appends left it out of order; its lines."""
        self._file.close()
        ordered = self.records()
        on_disk, _ = read_lines(self.path)
        if [r["frame"] for r in on_disk] != [r["frame"] for r in ordered]:
            atomic_write_bytes(self.path, "".join(dumps_line(r) for r in ordered).encode("utf-8"))
        return ordered


# ---------------------------------------------------------------- BOP results CSV


def bop_csv_name(method: str = DEFAULT_BOP_METHOD, dataset: str = DEFAULT_BOP_DATASET) -> str:
    """``METHOD_DATASET-SPLIT.csv``, the name the BOP toolkit's evaluation parses (split ``test``).

    Raises
    ------
    InputError
        METHOD is empty or holds ``_``, DATASET is empty or holds ``_`` or ``-`` (either would
        make the name ambiguous to that parser), or either holds a blank or a path separator.
    """
    for argument, value, forbidden in (("--bop-method", method, "_"), ("--bop-dataset", dataset, "_-")):
        if not isinstance(value, str) or not value:
            raise InputError(argument, f"expected a non-empty name, got {value!r}")
        bad = sorted({c for c in value if c in forbidden or c in "/\\" or c.isspace()})
        if bad:
            raise InputError(argument, f"{value!r} may not hold {' or '.join(repr(c) for c in bad)}: the file is "
                                       "named METHOD_DATASET-SPLIT.csv and BOP's tools split the name there")
    return f"{method}_{dataset}-{BOP_SPLIT}.csv"


def bop_scene_ids(scene_keys: Iterable[str]) -> dict[str, int]:
    """BOP ``scene_id`` of each scene key (``"<set>/<scene>"``), given in input order.

    When every scene folder name is all digits and no two scenes share one, the id is that
    number (BOP's own layout, ``000048`` -> 48). Otherwise scenes are numbered 1, 2, ... in
    input order (ClearPose's ``set1/scene1`` and ``set2/scene1`` would collide on their digits).
    """
    keys = list(dict.fromkeys(scene_keys))
    names = [key.rsplit("/", 1)[-1] for key in keys]
    if names and all(n.isdigit() for n in names) and len({int(n) for n in names}) == len(names):
        return {key: int(name) for key, name in zip(keys, names, strict=True)}
    return {key: i + 1 for i, key in enumerate(keys)}


def bop_image_ids(frame_ids: Sequence[str]) -> dict[str, int]:
    """BOP ``im_id`` of the frames of one scene (given in input order).

    All-digit frame ids that are distinct as numbers give their number (``000012`` -> 12);
    otherwise frames are numbered 0, 1, ... in input order.
    """
    if all(f.isdigit() for f in frame_ids) and len({int(f) for f in frame_ids}) == len(frame_ids):
        return {f: int(f) for f in frame_ids}
    return {f: i for i, f in enumerate(frame_ids)}


def _number(x: float) -> str:
    return format(float(x), ".9g")


def bop_csv(
    records: Sequence[Mapping[str, Any]], model_box_centre: Callable[[int], Any] | None = None
) -> tuple[str, dict[str, int]]:
    """The BOP results CSV of prediction lines, and the scene id mapping used.

    Rows: ``scene_id,im_id,obj_id,score,R,t,time`` with R row-major (9 numbers) and t in
    millimetres (3 numbers), space-separated; time is the frame's estimation time in seconds
    (``timings.total``), or -1 when the line has none. Failed frames give no rows.

    BOP's t is the model origin, ours the box centre (docs/SPEC.md §1.5). ``model_box_centre``
    gives c, the centre of an object's mesh box in model coordinates, per object id (or None
    where no mesh is known); t is then written as ``t_box - R c``. Without it, or where it
    gives None, t stays the box centre.
    """
    scenes: dict[str, list[str]] = {}
    for r in records:
        scene, frame_id = r["frame"].rsplit("/", 1) if "/" in r["frame"] else ("", r["frame"])
        scenes.setdefault(scene, []).append(frame_id)
    scene_ids = bop_scene_ids(scenes)
    image_ids = {scene: bop_image_ids(frames) for scene, frames in scenes.items()}
    rows = [BOP_HEADER]
    for r in records:
        scene, frame_id = r["frame"].rsplit("/", 1) if "/" in r["frame"] else ("", r["frame"])
        time_s = r.get("timings", {}).get("total", -1)
        for obj in r.get("objects", ()):
            t_m = np.asarray(obj["t"], dtype=np.float64)
            centre = model_box_centre(obj["object_id"]) if model_box_centre is not None else None
            if centre is not None:
                t_m = t_m - np.asarray(obj["R"], dtype=np.float64) @ np.asarray(centre, dtype=np.float64)
            R = " ".join(_number(x) for row in obj["R"] for x in row)
            t = " ".join(_number(1000.0 * x) for x in t_m)
            rows.append(
                f"{scene_ids[scene]},{image_ids[scene][frame_id]},{obj['object_id']},{_number(obj['score'])},"
                f"{R},{t},{_number(time_s)}"
            )
    return "\n".join(rows) + "\n", scene_ids
