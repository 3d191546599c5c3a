"""The checks of what callers hand the SDK, written once.

The Estimator checks its arguments here, at the boundary; the pipeline behind it (crop, points,
normalisation) trusts what it is given. Each check returns the value in the form the pipeline
uses (float32 metres, float64 K, bool masks) and raises :class:`InputError` naming the argument.
The dataset readers use :func:`check_intrinsics` too, so that a K means the same everywhere
(docs/SPEC.md §1.2).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from .errors import InputError

# The bottom row of K may differ from (0, 0, 1) by this much per entry (real data stores K as
# rounded floats); the checked K has it exactly (docs/SPEC.md §1.2).
K_BOTTOM_ROW_TOLERANCE = 1e-6
# A principal point more than this many image sizes outside the image is refused: no real lens
# puts it there, and it is the mark of a K of another image size or with swapped entries.
PRINCIPAL_POINT_MARGIN = 1.0
# Floating dtypes whose every value float64 holds exactly: cast straight to float32, they round as
# their float64 value does.
_FLOAT64_EXACT = (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64))
_FLOAT32_MAX = np.finfo(np.float32).max


def is_integer(value: Any) -> bool:
    """True for a Python or NumPy integer; False for a bool, which Python counts as one."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_number(value: Any) -> bool:
    """True for a Python or NumPy integer or float (bools excluded); NaN and inf included."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def check_int(value: Any, argument: str, minimum: int = 1, allow_none: bool = False) -> int | None:
    """``value`` as an int if it is an integer >= ``minimum`` (None passes with ``allow_none``)."""
    if value is None and allow_none:
        return None
    if not is_integer(value) or value < minimum:
        kind = "positive integer" if minimum == 1 else f"integer >= {minimum}"
        raise InputError(argument, f"must be a {kind}, got {value!r}")
    return int(value)


def check_angle(value: Any, argument: str) -> float | None:
    """An angle in degrees in [0, 90], or None; 0 and None both mean "off" (returned as None)."""
    if value is None:
        return None
    if not is_number(value) or not 0 <= float(value) <= 90:
        raise InputError(argument, f"must be an angle in degrees in [0, 90] (0 or None: off), got {value!r}")
    return float(value) or None


def check_positive(value: Any, argument: str, what: str = "number") -> float:
    """``value`` as a float if it is a finite number > 0."""
    if not is_number(value) or not np.isfinite(value) or value <= 0:
        raise InputError(argument, f"must be a positive {what}, got {value!r}")
    return float(value)


def check_rgb(rgb: Any) -> np.ndarray:
    """The colour image, (H, W, 3) uint8 in R, G, B order, C-contiguous."""
    if not isinstance(rgb, np.ndarray):
        raise InputError("rgb", f"must be a numpy array, got {type(rgb).__name__}")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise InputError("rgb", f"must have shape (H, W, 3), got {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise InputError("rgb", f"must be uint8 (0..255, R, G, B order), got dtype {rgb.dtype}")
    return np.ascontiguousarray(rgb)


def check_depth(depth: Any, shape: tuple[int, int], depth_unit: Any, name: str = "depth") -> np.ndarray:
    """Depth in metres, float32, 0 wherever the input is invalid; errors name the argument ``name``.

    Floating-point depth is metres (times ``depth_unit`` if given); integer depth is raw units
    and needs ``depth_unit``. A map without one valid pixel is refused.
    """
    if not isinstance(depth, np.ndarray):
        raise InputError(name, f"must be a numpy array, got {type(depth).__name__}")
    if depth.shape != shape:
        raise InputError(name, f"has shape {depth.shape}, the colour image is {shape}")
    if depth_unit is not None:
        check_positive(depth_unit, "depth_unit", "number of metres per unit")
    numeric = np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)
    if depth.dtype == np.bool_ or not numeric:
        raise InputError(name, f"must be a float (metres) or integer (raw units) array, got dtype {depth.dtype}")
    if np.issubdtype(depth.dtype, np.integer) and depth_unit is None:
        raise InputError(
            "depth_unit", f"is required for integer depth (dtype {depth.dtype}); e.g. 0.001 for millimetres"
        )
    metres = _metres(depth, depth_unit)
    # Valid: > 0 and finite (NaN fails both comparisons); everything else becomes +0.
    valid = metres > 0
    valid &= metres <= _FLOAT32_MAX
    metres[~valid] = 0.0
    if not valid.any():
        raise InputError(name, "has no valid pixel (all zero, NaN, inf or negative)")
    return metres


def _metres(depth: np.ndarray, depth_unit: float | None) -> np.ndarray:
    """``depth`` (times ``depth_unit``) as float32 metres: the float64 value rounded once to float32.

    Parameters
    ----------
    depth : numpy.ndarray
        Floating-point metres, or raw units of any numeric dtype when ``depth_unit`` is given.
    depth_unit : float or None
        Metres per raw unit, checked positive; None: the values are metres.

    Returns
    -------
    numpy.ndarray, float32, the shape of depth
        NaN, inf and signs are kept; a value beyond the float32 range becomes inf, one too small
        for it 0 (:func:`check_depth` then holds them all invalid).

    Notes
    -----
    Neither path holds a float64 copy of the frame (an 8K frame's depth is 265 MB in float64): a
    float that float64 holds exactly is cast straight to float32, which rounds it as the float64
    value would be; a product is computed in float64 inside the ufunc's buffer and rounded as it
    is written.
    """
    metres = np.empty(depth.shape, np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        if depth_unit is None and depth.dtype in _FLOAT64_EXACT:
            np.copyto(metres, depth, casting="same_kind")
        else:
            unit = 1.0 if depth_unit is None else float(depth_unit)
            np.multiply(depth, unit, out=metres, dtype=np.float64, casting="same_kind")
    return metres


def check_completed_depth(depth: Any, shape: tuple[int, int]) -> np.ndarray:
    """A given completed depth: float metres like :func:`check_depth`, no raw units."""
    if isinstance(depth, np.ndarray) and not np.issubdtype(depth.dtype, np.floating):
        raise InputError("completed_depth", f"must be float metres, got dtype {depth.dtype}")
    return check_depth(depth, shape, None, "completed_depth")


def check_normals(normals: Any, shape: tuple[int, int]) -> np.ndarray:
    """Normals (H, W, 3) float32; non-finite vectors become 0 (sampled nowhere)."""
    if not isinstance(normals, np.ndarray):
        raise InputError("normals", f"must be a numpy array, got {type(normals).__name__}")
    if normals.shape != (*shape, 3):
        raise InputError("normals", f"has shape {normals.shape}, expected {(*shape, 3)} for the colour image")
    if not np.issubdtype(normals.dtype, np.floating):
        raise InputError("normals", f"must be a float array of unit vectors, got dtype {normals.dtype}")
    n = normals.astype(np.float32)
    n[~np.isfinite(n).all(axis=-1)] = 0.0
    return n


def check_intrinsics(K: Any, argument: str = "K", image_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Validate a pinhole intrinsics matrix (docs/SPEC.md §1.2) and return a float64 copy.

    Parameters
    ----------
    K : array_like, shape (3, 3)
        ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (a skew ``s`` is allowed).
    argument : str
        Name used in error messages.
    image_shape : (H, W), optional
        The image K belongs to. Given, a principal point more than one image size outside the
        image (cx outside [-W, 2W] or cy outside [-H, 2H]) is refused.

    Returns
    -------
    numpy.ndarray, shape (3, 3), float64
        A copy of K, its bottom row exactly ``[0, 0, 1]``.

    Raises
    ------
    InputError
        If K is not a finite numeric 3 x 3 matrix (the message names the entries that are not
        finite), fx or fy is not positive, the bottom row is off ``[0, 0, 1]`` by more than
        :data:`K_BOTTOM_ROW_TOLERANCE`, K is singular, or the principal point lies far outside
        the image.
    """
    try:
        k = np.array(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(argument, f"must be a numeric 3x3 matrix ({exc})") from None
    if k.shape != (3, 3):
        raise InputError(argument, f"must have shape (3, 3), got {k.shape}")
    bad = np.argwhere(~np.isfinite(k))
    if bad.size:
        entries = ", ".join(f"K[{i}, {j}] = {k[i, j]}" for i, j in bad)
        raise InputError(argument, f"has non-finite entries (NaN or inf): {entries}")
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise InputError(argument, f"fx and fy must be > 0, got fx={k[0, 0]}, fy={k[1, 1]}")
    if np.abs(k[2] - (0.0, 0.0, 1.0)).max() > K_BOTTOM_ROW_TOLERANCE:
        raise InputError(
            argument, f"bottom row must be [0, 0, 1] (within {K_BOTTOM_ROW_TOLERANCE}), got {k[2].tolist()}"
        )
    k[2] = (0.0, 0.0, 1.0)
    # With bottom row [0, 0, 1], det = fx * fy - s * K[1, 0]; a non-zero K[1, 0] can cancel it.
    # Judged relative to fx * fy, and apart from it: fx * fy itself over- or underflows for
    # absurd focal lengths, and the rays divide by det.
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        relative = 1.0 - (k[0, 1] / k[0, 0]) * (k[1, 0] / k[1, 1])
        det = k[0, 0] * k[1, 1] * relative
    if not abs(relative) > 1e-12:
        raise InputError(argument, "is singular")
    if not (np.isfinite(det) and abs(det) >= np.finfo(np.float64).tiny):
        raise InputError(argument, f"determinant fx * fy - s * K[1, 0] = {det} is outside the float64 range")
    if image_shape is not None:
        h, w = image_shape
        cx, cy = k[0, 2], k[1, 2]
        m = PRINCIPAL_POINT_MARGIN
        if not (-m * w <= cx <= (1 + m) * w and -m * h <= cy <= (1 + m) * h):
            raise InputError(
                argument,
                f"principal point (cx, cy) = ({cx:g}, {cy:g}) lies more than one image size outside the "
                f"{w} x {h} image (cx must be in [{-m * w:g}, {(1 + m) * w:g}], cy in [{-m * h:g}, "
                f"{(1 + m) * h:g}]): is K that of another image size, or are entries swapped?",
            )
    return k


def check_score(scores: Any, key: Any, argument: str) -> float:
    """The detection score of instance ``key`` (1.0 when no scores are given)."""
    if scores is None:
        return 1.0
    try:
        s = scores[key]
    except (KeyError, IndexError):
        raise InputError(argument, "is missing") from None
    if not is_number(s) or not np.isfinite(s):
        raise InputError(argument, f"must be a finite number, got {s!r}")
    return float(s)


def check_category_key(key: Any, argument: str) -> str | int:
    """A category given by name or id, as the manifest looks it up."""
    if not (isinstance(key, str) or is_integer(key)):
        raise InputError(argument, f"must be a category name or id, got {key!r}")
    return key if isinstance(key, str) else int(key)


class Requested(NamedTuple):
    """One instance asked for: its key, its category as given, and its mask or why it has none."""

    key: int
    category: str | int
    score: float | None  # None for an empty mask: its score is not looked at
    mask: np.ndarray | None  # bool (H, W); None when empty
    empty: str | None  # the reason the mask is empty, or None


def check_masks(masks: Any, categories: Any, scores: Any, shape: tuple[int, int]) -> Iterator[Requested]:
    """The instances asked for, in input order, one at a time.

    ``masks`` is a label image (H, W) of integer ids with ``categories`` a mapping
    ``{id: category}``, or a stack (n, H, W) of boolean (or 0/1 integer) masks with a sequence
    of n categories (a single boolean (H, W) mask is a stack of one). ``category`` is the key
    as given (a name or an id, see :func:`check_category_key`). A generator, so that the
    caller can crop each full-size mask and drop it before the next is made.
    """
    if not isinstance(masks, np.ndarray):
        try:
            masks = np.asarray(masks)
        except (ValueError, TypeError) as e:
            raise InputError("masks", f"cannot be read as an array ({e})") from None
    if masks.ndim == 2 and masks.dtype == bool:
        masks = masks[None]
    if masks.ndim == 2:
        return _from_label(masks, categories, scores, shape)
    if masks.ndim == 3:
        return _from_stack(masks, categories, scores, shape)
    raise InputError("masks", f"must be a label image (H, W) or a mask stack (n, H, W), got shape {masks.shape}")


def _from_label(label: np.ndarray, categories: Any, scores: Any, shape: tuple[int, int]) -> Iterator[Requested]:
    if label.shape != shape:
        raise InputError("masks", f"label image has shape {label.shape}, the image is {shape}")
    if not np.issubdtype(label.dtype, np.integer):
        raise InputError("masks", f"label image must hold integer ids, got dtype {label.dtype}")
    if not isinstance(categories, Mapping):
        raise InputError("categories", "with a label image, categories must map instance id -> category")
    if scores is not None and not isinstance(scores, Mapping):
        raise InputError("scores", "with a label image, scores must map instance id -> score")
    return _label_instances(label, categories, scores)


def _label_instances(label: np.ndarray, categories: Mapping, scores: Any) -> Iterator[Requested]:
    for key, cat in categories.items():
        if not is_integer(key) or key <= 0:
            raise InputError("categories", f"instance ids must be positive integers, got {key!r}")
        category = check_category_key(cat, f"categories[{key}]")
        mask = label == key
        if not mask.any():
            yield Requested(int(key), category, None, None, "empty mask: the id is not in the label image")
            continue
        yield Requested(int(key), category, check_score(scores, key, f"scores[{key}]"), mask, None)


def _from_stack(stack: np.ndarray, categories: Any, scores: Any, shape: tuple[int, int]) -> Iterator[Requested]:
    if stack.shape[1:] != shape:
        raise InputError("masks", f"mask stack has shape {stack.shape}, the image is {shape}")
    if stack.dtype != bool and not np.issubdtype(stack.dtype, np.integer):
        raise InputError("masks", f"masks must be boolean (or 0/1 integers), got dtype {stack.dtype}")
    if isinstance(categories, (Mapping, str)) or not isinstance(categories, Sequence | np.ndarray):
        raise InputError("categories", "with a mask stack, categories must be a sequence, one per mask")
    if len(categories) != stack.shape[0]:
        raise InputError("categories", f"has {len(categories)} entries for {stack.shape[0]} masks")
    if scores is not None and (isinstance(scores, Mapping) or len(scores) != stack.shape[0]):
        raise InputError("scores", f"must be a sequence of {stack.shape[0]} scores")
    return _stack_instances(stack, categories, scores)


def _stack_instances(stack: np.ndarray, categories: Sequence, scores: Any) -> Iterator[Requested]:
    for i, cat in enumerate(categories):
        category = check_category_key(cat, f"categories[{i}]")
        mask = stack[i].astype(bool)
        if not mask.any():
            yield Requested(i, category, None, None, "empty mask")
            continue
        yield Requested(i, category, check_score(scores, i, f"scores[{i}]"), mask, None)
