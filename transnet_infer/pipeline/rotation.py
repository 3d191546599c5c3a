"""Rotation recovery from two confidence-weighted axes (GPV-Pose's construction) and helpers.

Stage 2 predicts the object's z and x axes in the camera frame, each with a confidence. They are
rarely orthogonal; both are turned toward each other's normal in the plane they span until the
angle between them is pi/2, each by a share of the correction proportional to the *other* axis'
confidence, so the more confident axis moves less. R's columns are then the object's x, y, z axes
(docs/SPEC.md §1.5), always a proper rotation.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError

# Axis vectors shorter than this are treated as "no direction"; axes whose perpendicular part is
# shorter than this (relative) are treated as parallel.
_TINY = 1e-12


def _dot(a, b):
    return np.sum(a * b, axis=-1, keepdims=True)


def _perpendicular(a):
    """A deterministic unit vector perpendicular to unit vector(s) a (any unit vector for a = 0).

    The coordinate axis least aligned with a, made orthogonal to it: its perpendicular part has
    length >= sqrt(2/3), so no cancellation.
    """
    axis = np.eye(3)[np.argmin(np.abs(a), axis=-1)]
    p = axis - _dot(axis, a) * a
    return p / np.linalg.norm(p, axis=-1, keepdims=True)


def _confidence(c, lead: tuple[int, ...], argument: str) -> np.ndarray:
    a = np.asarray(c, dtype=np.float64)
    # Network outputs come as (B, 1); accept them beside (B,) and scalars.
    if a.ndim == len(lead) + 1 and a.shape[-1] == 1:
        a = a[..., 0]
    try:
        a = np.broadcast_to(a, lead)
    except ValueError:
        raise InputError(argument, f"shape {np.shape(c)} does not fit the axes' shape {lead}") from None
    if not np.all(np.isfinite(a) & (a >= 0)):
        raise InputError(argument, "confidences must be finite and >= 0")
    return a[..., None]


def rotation_from_axes(z, x, c_z, c_x) -> np.ndarray:
    """Proper rotation from predicted z and x axes and their confidences.

    Both axes are normalised; with theta the angle between them, z turns by
    ``c_x / (c_x + c_z) * (theta - pi/2)`` and x by ``c_z / (c_x + c_z) * (theta - pi/2)`` in their
    common plane, in opposite senses, so that they end orthogonal. Then
    ``y = normalize(z x x)``, ``x = y x z`` and ``R = [x | y | z]`` (columns).

    Parameters
    ----------
    z, x : array_like, (..., 3)
        Predicted axes in the camera frame (any length).
    c_z, c_x : array_like, scalar, (...) or (..., 1)
        Confidences, finite and >= 0. Both 0 splits the correction equally; ``c_x = 0`` keeps z's
        direction exactly (axial categories), ``c_z = 0`` keeps x's.

    Returns
    -------
    numpy.ndarray, (..., 3, 3), float64
        Proper rotations; never NaN.

    Notes
    -----
    Degenerate inputs, all deterministic: x parallel or anti-parallel to z turns in the plane of
    z and the coordinate axis least aligned with z; a zero x (length < 1e-12) is replaced by that
    perpendicular, so z is kept; a zero z is replaced by the perpendicular of x, so x is kept.

    Raises
    ------
    InputError
        If shapes differ, values are not finite, a confidence is negative, or both z and x are
        zero for some element.
    """
    z = np.asarray(z, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    if z.ndim == 0 or z.shape[-1] != 3 or z.shape != x.shape:
        raise InputError("z, x", f"must both have shape (..., 3), got {z.shape} and {x.shape}")
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(x))):
        raise InputError("z, x", "contain NaN or inf")
    lead = z.shape[:-1]
    cz = _confidence(c_z, lead, "c_z")
    cx = _confidence(c_x, lead, "c_x")

    nz = np.linalg.norm(z, axis=-1, keepdims=True)
    nx = np.linalg.norm(x, axis=-1, keepdims=True)
    zero_z, zero_x = nz <= _TINY, nx <= _TINY
    both = (zero_z & zero_x)[..., 0]
    if np.any(both):
        raise InputError("z, x", f"both axes are zero at index {np.argwhere(both)[0].tolist()}")
    zh = z / np.where(zero_z, 1.0, nz)
    xh = x / np.where(zero_x, 1.0, nx)
    # Each fallback perpendicular is computed only when some element needs it (np.where keeps the others).
    if np.any(zero_z):
        zh = np.where(zero_z, _perpendicular(xh), zh)
    if np.any(zero_x):
        xh = np.where(zero_x, _perpendicular(zh), xh)

    # In-plane orthonormal basis (zh, e): e is x's part perpendicular to z. Gram-Schmidt twice, so
    # e stays orthogonal to z even when x is nearly parallel to it.
    cos_t = _dot(zh, xh)
    xp = xh - cos_t * zh
    xp = xp - _dot(xp, zh) * zh
    sin_t = np.linalg.norm(xp, axis=-1, keepdims=True)
    parallel = sin_t <= _TINY
    e = xp / np.where(parallel, 1.0, sin_t)
    if np.any(parallel):
        e = np.where(parallel, _perpendicular(zh), e)
    # atan2 is the clamped arccos of the construction, without its loss of precision near 0 and pi.
    theta = np.arctan2(sin_t, cos_t)
    delta = theta - np.pi / 2

    total = cz + cx
    has_conf = total > 0
    safe_total = np.where(has_conf, total, 1.0)
    w_z = np.where(has_conf, cx / safe_total, 0.5)
    w_x = np.where(has_conf, cz / safe_total, 0.5)
    # Angles measured from zh toward e: z goes to w_z * delta, x from theta to theta - w_x * delta.
    a_z = w_z * delta
    a_x = theta - w_x * delta
    z_new = np.cos(a_z) * zh + np.sin(a_z) * e
    x_new = np.cos(a_x) * zh + np.sin(a_x) * e

    # A z that does not move is returned as the normalised input, bit for bit.
    z_out = np.where(w_z == 0, zh, z_new / np.linalg.norm(z_new, axis=-1, keepdims=True))
    y_out = np.cross(z_out, x_new)
    y_out = y_out / np.linalg.norm(y_out, axis=-1, keepdims=True)
    x_out = np.cross(y_out, z_out)
    return np.stack([x_out, y_out, z_out], axis=-1)


def footprint_axis(points, z) -> np.ndarray | None:
    """The longer side of the smallest rectangle holding a point set seen along an axis.

    The points are projected onto the plane perpendicular to ``z``; of the rectangles that hold
    the projection, the one of least area has a side along an edge of its convex hull, so each
    hull edge's direction is tried. For a box standing on its base (z up) the result is its longer
    horizontal side, the x axis of docs/SPEC.md §1.4, also when only part of the box is seen (the
    rectangle spans the visible corners, where the spread of the points leans toward the part in
    view); its sign is not defined (x and -x are one pose of a two_fold object).

    Parameters
    ----------
    points : array_like, (n, 3)
        The instance's points (camera frame; any origin).
    z : array_like, (3,)
        The object's z axis (any length > 0).

    Returns
    -------
    numpy.ndarray, (3,), float64, or None
        A unit vector perpendicular to z, or None when the footprint has no longer side: fewer
        than 3 points, points on one line, or a square rectangle (sides equal within 1e-9).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    zh = np.asarray(z, dtype=np.float64)
    zh = zh / np.linalg.norm(zh)
    if len(p) < 3:
        return None
    a = _perpendicular(zh)
    b = np.cross(zh, a)
    q = np.stack([p @ a, p @ b], axis=1)
    q -= q.mean(axis=0)
    scale = np.abs(q).max()
    if scale <= _TINY:
        return None
    # OpenCV's hull on float32 copies scaled to O(1); the corners are then taken in float64.
    hull = q[cv2.convexHull((q / scale).astype(np.float32), returnPoints=False)[:, 0]]
    if len(hull) < 3:
        return None
    edges = np.roll(hull, -1, axis=0) - hull
    length = np.linalg.norm(edges, axis=1)
    keep = length > _TINY * scale
    u = edges[keep] / length[keep, None]
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    along, across = hull @ u.T, hull @ v.T
    extent_u = along.max(axis=0) - along.min(axis=0)
    extent_v = across.max(axis=0) - across.min(axis=0)
    best = int(np.argmin(extent_u * extent_v))
    eu, ev = extent_u[best], extent_v[best]
    if min(eu, ev) <= _TINY * scale or abs(eu - ev) <= 1e-9 * max(eu, ev):
        return None
    d = u[best] if eu > ev else v[best]
    x = d[0] * a + d[1] * b
    return x / np.linalg.norm(x)
