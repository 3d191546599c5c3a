"""Pinhole camera geometry of docs/SPEC.md §1.1, §1.7: pixel rays and back-projection.

Conventions: OpenCV camera frame (x right, y down, z forward), metres; pixel (u, v) = (column,
row) with integer coordinates at pixel centres, as in ``cv2.projectPoints``. Depth is z-depth.
Every function reads K; none assumes a particular camera. All arithmetic is float64. K is one
that ``transnet_infer.inputs.check_intrinsics`` accepted (the Estimator and the dataset readers
check it there); it is not re-checked here.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError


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
        Intrinsics, checked (module docstring).
    u, v : array_like
        Pixel columns and rows, of equal (or broadcastable) shape ``S``.

    Returns
    -------
    numpy.ndarray, shape S + (3,), float64
        Unit vectors in the camera frame (z > 0).
    """
    k = np.asarray(K, dtype=np.float64)
    u, v = _broadcast("u, v", u, v)
    d = _camera_directions(k, u, v)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def backproject(K, u, v, z) -> np.ndarray:
    """Back-project pixels with z-depths: ``P = z * K^-1 [u, v, 1]``.

    Parameters
    ----------
    K : array_like, shape (3, 3)
        Intrinsics, checked (module docstring).
    u, v, z : array_like
        Pixel columns, rows and z-depths (metres), of broadcastable shapes (result shape ``S``).

    Returns
    -------
    numpy.ndarray, shape S + (3,), float64
        Camera-frame points; ``P[..., 2] == z`` exactly.
    """
    k = np.asarray(K, dtype=np.float64)
    u, v, z = _broadcast("u, v, z", u, v, z)
    return _camera_directions(k, u, v) * z[..., None]


def rays_and_points(K, u, v, z) -> tuple[np.ndarray, np.ndarray]:
    """``(pixel_rays(K, u, v), backproject(K, u, v, z))`` from one ``K^-1 [u, v, 1]``: the
    arguments and both results as those functions take and return them (bit for bit)."""
    k = np.asarray(K, dtype=np.float64)
    u, v, z = _broadcast("u, v, z", u, v, z)
    d = _camera_directions(k, u, v)
    return d / np.linalg.norm(d, axis=-1, keepdims=True), d * z[..., None]
