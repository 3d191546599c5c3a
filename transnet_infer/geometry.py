"""Rotations, oriented boxes and projection: the one copy of each that the package uses.

Frames and conventions are those of docs/SPEC.md §1: OpenCV camera frame, metres, R maps object
to camera coordinates and its columns are the object's x, y, z axes.
"""

from __future__ import annotations

import numpy as np

# Signs of the 8 box corners in the object frame, x varying slowest: corner k has signs
# ((k >> 2) & 1, (k >> 1) & 1, k & 1) mapped 0 -> -, 1 -> +.
CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
CORNER_SIGNS.flags.writeable = False


def rot_z(angle) -> np.ndarray:
    """Rotation by ``angle`` (radians) about z, (3, 3); an array of angles gives (..., 3, 3)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    zero, one = np.zeros_like(a), np.ones_like(a)
    rows = [np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)]
    return np.stack(rows, -2)


def rotation_problem(R, tolerance: float) -> str | None:
    """Why a matrix is not a proper rotation within ``tolerance``, or None when it is one.

    Parameters
    ----------
    R : array_like
        The matrix to check.
    tolerance : float
        Largest allowed ``max |R^T R - I|`` and ``|det R - 1|``.

    Returns
    -------
    str or None
        A sentence fit to follow the name of the matrix in an error message.
    """
    r = np.asarray(R, dtype=np.float64)
    if r.shape != (3, 3) or not np.isfinite(r).all():
        return f"is not a finite 3 x 3 matrix (shape {r.shape})" if r.shape != (3, 3) else "holds NaN or inf"
    orthogonality = float(np.abs(r.T @ r - np.eye(3)).max())
    det = float(np.linalg.det(r))
    if orthogonality > tolerance or abs(det - 1.0) > tolerance:
        return (f"is not a proper rotation (max |R^T R - I| = {orthogonality:.2g}, det = {det:.6g}, "
                f"tolerance {tolerance:g})")
    return None


def box_corners(R: np.ndarray, t: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Corners of the oriented box of a pose and size, in the camera frame.

    Parameters
    ----------
    R : (3, 3) array
        Object-to-camera rotation.
    t : (3,) array
        Box centre in the camera frame, metres.
    size : (3,) array
        Full extents (sx, sy, sz), metres.

    Returns
    -------
    (8, 3) array
        Corner k is ``R @ (CORNER_SIGNS[k] * size / 2) + t``.
    """
    return (CORNER_SIGNS * (np.asarray(size, dtype=np.float64) / 2)) @ np.asarray(R).T + np.asarray(t)


def project(K, P) -> tuple[np.ndarray, np.ndarray]:
    """Perspective projection of camera-frame points.

    Parameters
    ----------
    K : (3, 3) array_like
        Intrinsics, already checked (``inputs.intrinsics``).
    P : array_like, shape S + (3,)
        Camera-frame points (metres).

    Returns
    -------
    u, v : numpy.ndarray, shape S, float64
        Pixel coordinates. Points with z <= 0 (not in front of the camera) give NaN.
    """
    p = np.asarray(P, dtype=np.float64)
    q = p @ np.asarray(K, dtype=np.float64).T
    z = q[..., 2]
    front = z > 0
    # Dividing by a safe 1 and then masking avoids division warnings for points behind the camera.
    safe = np.where(front, z, 1.0)
    return np.where(front, q[..., 0] / safe, np.nan), np.where(front, q[..., 1] / safe, np.nan)
