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

import numpy as np

from ..errors import InputError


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
    """
    x = np.asarray(patches)
    if x.ndim == 3:
        x = x[None]
    m = np.asarray(mean, dtype=np.float32)
    s = np.asarray(std, dtype=np.float32)
    y = (x.astype(np.float32) / np.float32(255.0) - m) / s
    return np.ascontiguousarray(y.transpose(0, 3, 1, 2))


def valid_depth(depth, range_min: float, range_max: float) -> np.ndarray:
    """Pixels that survive the range filter: finite, > 0 and within [range_min, range_max].

    Compared in float64: NumPy would otherwise round the bounds to a float32 array's precision.
    """
    d = np.asarray(depth, dtype=np.float64)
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
    d = np.asarray(depth_patch, dtype=np.float64)
    single = d.ndim == 2
    if single:
        d = d[None]
    b = d.shape[0]
    valid = valid_depth(d, range_min, range_max)
    has_valid = valid.reshape(b, -1).any(axis=1)
    lo = np.where(valid, d, np.inf).reshape(b, -1).min(axis=1)
    hi = np.where(valid, d, -np.inf).reshape(b, -1).max(axis=1)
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
    out = np.where(valid, (d - lo_p[:, None, None]) * scale[:, None, None], 0.0).astype(np.float32)
    if single:
        return out[0], float(lo_p[0]), float(hi_p[0])
    return out, lo_p, hi_p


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
    x = np.asarray(normalised, dtype=np.float64)
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if lo.ndim == 1:
        lo = lo.reshape((-1,) + (1,) * (x.ndim - 1))
        hi = hi.reshape(lo.shape)
    return (lo + x * (hi - lo)).astype(np.float32)
