"""The ClearPose frame metadata in .mat files (docs/SPEC.md §3.4): reading and checking it.

Fields are read by name through a small accessor that accepts every shape scipy.io gives a
MATLAB struct. scipy is imported only when a .mat file is read (the ``data`` extra).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DatasetError, InputError, MissingDependencyError
from ..inputs import check_intrinsics
from .walk import file_problem


def _scipy_io():
    try:
        import scipy.io
    except ImportError as exc:
        raise MissingDependencyError("scipy", "data", "reading ClearPose .mat files") from exc
    return scipy.io


def read_mat(path: Path, *, names_only: bool = False):
    """``scipy.io.loadmat`` (or, with ``names_only``, the variable names from ``whosmat``).

    Every failure becomes a DatasetError naming the file.
    """
    scipy_io = _scipy_io()
    problem = file_problem(path)
    if problem:
        raise DatasetError(path, problem)
    try:
        if names_only:
            return [name for name, _shape, _cls in scipy_io.whosmat(str(path))]
        return scipy_io.loadmat(str(path))
    except NotImplementedError as exc:
        raise DatasetError(path, "MATLAB v7.3 (HDF5) files are not supported; save as v7 or older") from exc
    except Exception as exc:  # scipy raises many types (ValueError, zlib.error, EOFError, ...) on bad files
        raise DatasetError(path, f"unreadable .mat file: {exc}") from exc


def _unwrap(value: object) -> object:
    """Strip the one-element arrays scipy.io wraps around MATLAB structs and cells."""
    while isinstance(value, np.ndarray) and value.size == 1 and (value.dtype == object or value.dtype.names):
        value = value.reshape(-1)[0]
    return value


def struct_field(record: object, name: str) -> object | None:
    """Field ``name`` of a MATLAB struct as scipy.io returns it, or None when absent.

    Accepts a dict (top-level variables of a per-frame file), a structured array or np.void
    (``struct_as_record=True``, squeezed or not) and scipy's ``mat_struct``
    (``struct_as_record=False``), each possibly inside one-element object arrays.
    """
    record = _unwrap(record)
    if isinstance(record, dict):
        value = record.get(name)
    elif isinstance(record, np.void) and record.dtype.names:
        value = record[name] if name in record.dtype.names else None
    elif hasattr(record, "_fieldnames"):
        value = getattr(record, name, None)
    else:
        raise TypeError(f"not a MATLAB struct but {type(record).__name__}")
    return None if value is None else _unwrap(value)


@dataclass(frozen=True)
class FrameMeta:
    """One frame's checked metadata: object ids, [R | t] per object (model origin), K, factor_depth."""

    object_ids: np.ndarray  # (n,) int64
    poses: np.ndarray  # (n, 3, 4) float64
    K: np.ndarray
    factor_depth: float


def parse_frame_meta(record: object, path: Path, prefix: str) -> FrameMeta:
    """Validate and normalise one frame's metadata fields; ``prefix`` qualifies field names."""

    def fail(field: str, problem: str) -> DatasetError:
        return DatasetError(path, problem, prefix + field)

    def numeric(*names: str, required: bool = True) -> tuple[str, np.ndarray | None]:
        """(the name found, its value as float64) of the first present field among ``names``."""
        for name in names:
            try:
                value = struct_field(record, name)
            except TypeError as exc:
                raise DatasetError(path, str(exc), prefix.rstrip(".") or None) from exc
            if value is not None:
                try:
                    return name, np.asarray(value, dtype=np.float64)
                except (TypeError, ValueError) as exc:
                    raise fail(name, f"not numeric ({type(value).__name__})") from exc
        if required:
            aliases = f" (nor its alias {', '.join(names[1:])})" if names[1:] else ""
            raise fail(names[0], "missing field" + aliases)
        return names[0], None

    _, ids = numeric("cls_indexes")
    if ids.ndim > 2 or (ids.ndim == 2 and ids.size and 1 not in ids.shape):
        raise fail("cls_indexes", f"expected n x 1 object ids, got shape {ids.shape}")
    ids = ids.reshape(-1)
    if not (np.isfinite(ids).all() and np.array_equal(ids, np.rint(ids))):
        raise fail("cls_indexes", f"object ids must be integers, got {ids.tolist()}")
    n = ids.size
    if len(set(ids.tolist())) != n:
        raise fail("cls_indexes", f"an object id appears twice: {ids.astype(np.int64).tolist()}")

    _, poses = numeric("poses")
    if n == 1 and poses.shape == (3, 4):
        poses = poses[:, :, None]
    if n == 0 and poses.size == 0:
        poses = np.zeros((3, 4, 0))
    if poses.shape != (3, 4, n):
        raise fail("poses", f"expected 3 x 4 x {n} (one [R | t] per object id), got shape {poses.shape}")
    if not np.isfinite(poses).all():
        raise fail("poses", "non-finite value")

    k_field, K = numeric("intrinsic_matrix", "camera_intrinsics")
    # The Estimator's own rule (docs/SPEC.md §1.2), so that a K means the same in every layout.
    try:
        K = check_intrinsics(K)
    except InputError as exc:
        raise fail(k_field, f"{exc.problem}: {K.tolist()}") from None

    _, factor = numeric("factor_depth")
    if factor.size != 1 or not np.isfinite(factor).all() or factor.item() <= 0:
        raise fail("factor_depth", f"expected one finite value > 0 (units per metre), got {factor.tolist()}")

    for name, width in (("center", 2), ("bbox", 4)):
        _, value = numeric(name, required=False)
        if value is not None and value.size != n * width:
            raise fail(name, f"expected {n} x {width} values, got shape {value.shape}")

    # K is copied: the record may be a cached scene's, and the Frame's K is the caller's to keep.
    return FrameMeta(ids.astype(np.int64), np.moveaxis(poses, 2, 0), K.copy(), float(factor.item()))
