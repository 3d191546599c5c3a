"""Stage-1 input normalisation (docs/ARCHITECTURE.md, "Stage 1 graph" and "Depth normalisation").

RGB: ``(rgb / 255 - mean) / std`` per channel, laid out (B, 3, P, P).
Depth, per patch: a range filter turns out-of-range and non-finite values into holes (0); the
valid depths are mapped affinely so that ``lo' = lo - margin * span`` goes to 0 and
``hi' = hi + margin * span`` to 1, where ``span = max(hi - lo, min_span)``. Valid depths thus land
in ``[margin / (1 + 2 margin), 1 - margin / (1 + 2 margin)]`` and holes stay exactly 0.

The constants come from a manifest checked when it was loaded, the patches from the crop of
checked images: neither is re-checked here, except what the manifest does not rule out.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError

_FLOAT32_MAX = np.finfo(np.float32).max
_FLOAT32_SMALLEST = np.nextafter(np.float32(0), np.float32(1))  # the smallest float32 > 0


def rgb_table(mean, std) -> np.ndarray:
    """``(v / 255 - mean) / std`` for every channel and uint8 value v, in float32.

    Parameters
    ----------
    mean, std : sequence of 3 floats
        Per-channel constants on the [0, 1] scale (manifest ``rgb_mean``, ``rgb_std``).

    Returns
    -------
    numpy.ndarray, (3, 256), float32
        Row c, column v: the normalised value of v in channel c, computed with the float32
        operations of the formula, so that looking it up gives the formula's bits.
    """
    m = np.asarray(mean, dtype=np.float32)[:, None]
    s = np.asarray(std, dtype=np.float32)[:, None]
    return (np.arange(256, dtype=np.float32)[None, :] / np.float32(255.0) - m) / s


def normalize_rgb(patches, mean, std) -> np.ndarray:
    """Normalise uint8 RGB patches for stage 1.

    Parameters
    ----------
    patches : array_like, (P, P, 3) or (B, P, P, 3), uint8
        Channel order R, G, B.
    mean, std : sequence of 3 floats
        Per-channel constants on the [0, 1] scale (manifest ``rgb_mean``, ``rgb_std``).

    Returns
    -------
    numpy.ndarray, (B, 3, P, P), float32
        ``(rgb / 255 - mean) / std``; B = 1 for a single patch.

    Raises
    ------
    InputError
        For patches that are not uint8 (the lookup covers the 256 values of a byte only).
    """
    x = np.asarray(patches)
    if x.dtype != np.uint8:
        raise InputError("rgb", f"patches must be uint8, got dtype {x.dtype}")
    if x.ndim == 3:
        x = x[None]
    # An output value depends only on its byte and channel, so each channel plane is looked up in
    # the table of the formula (rgb_table): one pass instead of a float32 conversion, two of
    # arithmetic and a transpose of the float32 result. The bytes are laid out (B, 3, P, P) first,
    # a quarter of the float32 traffic.
    planes = np.ascontiguousarray(x.transpose(0, 3, 1, 2))
    table = rgb_table(mean, std)
    out = np.empty(planes.shape, np.float32)
    for b, c in np.ndindex(planes.shape[:2]):
        out[b, c] = cv2.LUT(planes[b, c], table[c])
    return out


def float32_range(range_min: float, range_max: float) -> tuple[np.float32, np.float32]:
    """The float32 bounds that select the same float32 depths as the float64 range filter.

    Parameters
    ----------
    range_min, range_max : float
        Manifest ``depth_norm`` range (metres).

    Returns
    -------
    lo, hi : numpy.float32
        For every float32 d: ``lo <= d <= hi`` exactly when d is finite, ``d > 0`` and
        ``range_min <= d <= range_max`` (compared as real numbers). lo is range_min rounded up
        to a float32 (at least the smallest positive one), hi range_max rounded down (at most
        the largest finite one); a float32 array compared with a float bound would instead round
        the bound to nearest, which can let in a depth just outside the range.
    """
    with np.errstate(over="ignore"):
        lo, hi = np.float32(range_min), np.float32(range_max)
    # The comparisons in float64: a float32 against a Python float would compare in float32.
    if float(lo) < range_min:
        lo = np.nextafter(lo, np.float32(np.inf))
    if float(hi) > range_max:
        hi = np.nextafter(hi, np.float32(-np.inf))
    return max(lo, _FLOAT32_SMALLEST), min(hi, _FLOAT32_MAX)


def valid_depth(depth, range_min: float, range_max: float) -> np.ndarray:
    """Pixels that survive the range filter: finite, > 0 and within [range_min, range_max].

    float32 depth is compared in float32 against the bounds of :func:`float32_range` (the same
    answer as in float64, without converting the array); any other depth in float64.
    """
    d = np.asarray(depth)
    if d.dtype == np.float32:
        lo, hi = float32_range(range_min, range_max)
        return (d >= lo) & (d <= hi)
    d = d.astype(np.float64, copy=False)
    return np.isfinite(d) & (d > 0) & (d >= range_min) & (d <= range_max)


def median_valid_depth(depth, range_min: float, range_max: float) -> float | None:
    """The fallback of :func:`normalize_depth`: the median of a frame's depths in the range.

    Parameters
    ----------
    depth : array_like
        The frame's depth in metres (any shape).
    range_min, range_max : float
        Manifest ``depth_norm`` range (metres).

    Returns
    -------
    float or None
        Median of the depths that pass :func:`valid_depth`; None when none does.
    """
    d = np.asarray(depth)
    valid = d[valid_depth(d, range_min, range_max)]
    return float(np.median(valid)) if valid.size else None


def normalize_depth(depth_patch, range_min, range_max, margin, min_span, fallback=None):
    """Normalise raw depth patches for stage 1.

    Parameters
    ----------
    depth_patch : array_like, (P, P) or (B, P, P)
        Raw depth in metres; 0, NaN, inf, negative and out-of-range values are holes.
    range_min, range_max, margin, min_span : float
        Manifest ``depth_norm`` constants (metres, metres, fraction > 0, metres > 0).
    fallback : float or array_like (B,), optional
        Depth (m) used as lo and hi for a patch without any valid pixel (the frame's median valid
        depth). None: such a patch is an error.

    Returns
    -------
    normalised : numpy.ndarray, float32, same shape as depth_patch
        ``(d - lo') / (hi' - lo')`` on valid pixels, exactly 0 on holes.
    lo, hi : float (single patch) or numpy.ndarray (B,) float64
        ``lo'`` and ``hi'``, the constants that :func:`denormalize_depth` needs.

    Raises
    ------
    InputError
        For a margin of 0, or a patch without valid depth and no fallback.
    """
    # A manifest may say margin = 0 (docs/SPEC.md §6.2), but it would map the nearest valid depth
    # to exactly 0, indistinguishable from a hole.
    if not (np.isfinite(margin) and margin > 0):
        raise InputError("depth_norm", f"margin must be finite and > 0, got {margin}")
    d = np.asarray(depth_patch)
    # float32 stays float32 (valid_depth compares it exactly, the extremes are its own values).
    d = np.ascontiguousarray(d, dtype=np.float32 if d.dtype == np.float32 else np.float64)
    single = d.ndim == 2
    if single:
        d = d[None]
    b = d.shape[0]
    valid = valid_depth(d, range_min, range_max)
    has_valid = valid.reshape(b, -1).any(axis=1)
    lo, hi = _masked_extremes(d, valid)
    if not np.all(has_valid):
        missing = np.flatnonzero(~has_valid)
        if fallback is None:
            where = "the patch" if single else f"patches {missing.tolist()}"
            raise InputError("depth", f"{where} has no valid depth in [{range_min}, {range_max}] m")
        f = np.broadcast_to(np.asarray(fallback, dtype=np.float64), (b,))
        lo = np.where(has_valid, lo, f)
        hi = np.where(has_valid, hi, f)
    span = np.maximum(hi - lo, min_span)
    lo_p = lo - margin * span
    hi_p = hi + margin * span
    scale = 1.0 / (hi_p - lo_p)
    # (d - lo') * scale in float64 (a float32 d is widened inside the subtraction, exactly), rounded
    # once to float32 as it is written; then kept on valid pixels only. Holes may hold any value
    # (one that overflows float32 here, NaN): theirs are dropped.
    values = np.empty(d.shape, np.float32)
    with np.errstate(over="ignore"):
        np.multiply(d - lo_p[:, None, None], scale[:, None, None], out=values, casting="same_kind")
    out = _where_valid(values, valid)
    if single:
        return out[0], float(lo_p[0]), float(hi_p[0])
    return out, lo_p, hi_p


def _where_valid(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``values`` where ``valid``, +0 elsewhere: a new float32 array of their (B, P, P) shape.

    OpenCV's masked copy is vectorised; NumPy's masked assignment branches on every pixel, which
    costs ten times as much on scattered holes.
    """
    out = np.zeros(values.shape, np.float32)
    if out.size:  # OpenCV refuses an empty image
        rows = (-1, values.shape[-1])
        out = cv2.copyTo(values.reshape(rows), valid.reshape(rows).view(np.uint8), out.reshape(rows))
    return out.reshape(values.shape)


def _masked_extremes(d: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per patch, the smallest and largest depth where ``valid``, as float64 (B,) arrays.

    ``d`` is (B, P, P), C-contiguous float32 or float64. A patch without a valid pixel gets
    (inf, -inf). OpenCV reads the mask in the same pass as the values (NumPy would first write
    a copy with the holes replaced).
    """
    lo = np.full(len(d), np.inf)
    hi = np.full(len(d), -np.inf)
    for i, (patch, ok) in enumerate(zip(d, valid.view(np.uint8), strict=True)):
        if ok.any():
            lo[i], hi[i] = cv2.minMaxLoc(patch, ok)[:2]
    return lo, hi


def denormalize_depth(normalised, lo, hi) -> np.ndarray:
    """Undo :func:`normalize_depth` on every pixel: ``d = lo' + out * (hi' - lo')``.

    Parameters
    ----------
    normalised : array_like, (P, P) with scalar lo, hi, or (B, ...) with lo, hi of shape (B,)
        Network output in normalised units (it has no holes, so every pixel is converted).
    lo, hi : float or array_like (B,)
        ``lo'`` and ``hi'`` as returned by :func:`normalize_depth`.

    Returns
    -------
    numpy.ndarray, float32, same shape
        Depth in metres.
    """
    x = np.asarray(normalised)
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if lo.ndim == 1:
        lo = lo.reshape((-1,) + (1,) * (x.ndim - 1))
        hi = hi.reshape(lo.shape)
    # In float64 (x widened inside the product, exactly), rounded once to float32 as it is written.
    out = np.empty(np.broadcast_shapes(x.shape, lo.shape), np.float32)
    np.add(lo, np.multiply(x, hi - lo, dtype=np.float64), out=out, casting="same_kind")
    return out
