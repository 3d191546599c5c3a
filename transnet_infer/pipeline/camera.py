"""Pinhole camera geometry of SPEC section 1: intrinsics checks, pixel rays, (back-)projection.

Conventions: OpenCV camera frame (x right, y down, z forward), metres; pixel (u, v) = (column,
row) with integer coordinates at pixel centres, as in ``cv2.projectPoints``. Depth is z-depth.
Every function reads K; none assumes a particular camera. All arithmetic is float64.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError


def check_intrinsics(K, argument: str = "K") -> np.ndarray:
    """Validate a pinhole intrinsics matrix and return a float64 copy.

    Parameters
    ----------
    K : array_like, shape (3, 3)
        ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (a skew ``s`` is allowed).
    argument : str
        Name used in error messages.

    Returns
    -------
    numpy.ndarray, shape (3, 3), float64
        A copy of K.

    Raises
    ------
    InputError
        If K is not a finite numeric 3x3 matrix, fx or fy is not positive, the bottom row is not
        ``[0, 0, 1]``, or K is singular.
    """
    try:
        k = np.array(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(argument, f"must be a numeric 3x3 matrix ({exc})") from None
    if k.shape != (3, 3):
        raise InputError(argument, f"must have shape (3, 3), got {k.shape}")
    if not np.all(np.isfinite(k)):
        raise InputError(argument, "contains NaN or inf")
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise InputError(argument, f"fx and fy must be > 0, got fx={k[0, 0]}, fy={k[1, 1]}")
    if not np.array_equal(k[2], [0.0, 0.0, 1.0]):
        raise InputError(argument, f"bottom row must be [0, 0, 1], got {k[2].tolist()}")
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
    return k


def _broadcast(argument: str, *arrays):
    try:
        return np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in arrays))
    except ValueError as exc:
        raise InputError(argument, f"shapes do not broadcast: {exc}") from None


def _camera_directions(k: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """K^-1 [u, v, 1] for a checked K, shape u.shape + (3,); its z component is exactly 1."""
    fx, s, cx = k[0]
    fy, cy = k[1, 1], k[1, 2]
    k10 = k[1, 0]
    # Solve the 2x2 upper-left block directly (Cramer) instead of forming inv(K): this keeps the
    # z component exactly 1, so backproject returns exactly the given depth as z.
    du = u - cx
    dv = v - cy
    det = fx * fy - s * k10
    x = (fy * du - s * dv) / det
    y = (fx * dv - k10 * du) / det
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def pixel_rays(K, u, v) -> np.ndarray:
    """Unit ray directions of pixels, ``K^-1 [u, v, 1] / ||K^-1 [u, v, 1]||``.

    Parameters
    ----------
    K : array_like, shape (3, 3)
        Intrinsics.
    u, v : array_like
        Pixel columns and rows, of equal (or broadcastable) shape ``S``.

    Returns
    -------
    numpy.ndarray, shape S + (3,), float64
        Unit vectors in the camera frame (z > 0).
    """
    k = check_intrinsics(K)
    u, v = _broadcast("u, v", u, v)
    d = _camera_directions(k, u, v)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def backproject(K, u, v, z) -> np.ndarray:
    """Back-project pixels with z-depths: ``P = z * K^-1 [u, v, 1]``.

    Parameters
    ----------
    K : array_like, shape (3, 3)
        Intrinsics.
    u, v, z : array_like
        Pixel columns, rows and z-depths (metres), of broadcastable shapes (result shape ``S``).

    Returns
    -------
    numpy.ndarray, shape S + (3,), float64
        Camera-frame points; ``P[..., 2] == z`` exactly.
    """
    k = check_intrinsics(K)
    u, v, z = _broadcast("u, v, z", u, v, z)
    return _camera_directions(k, u, v) * z[..., None]
