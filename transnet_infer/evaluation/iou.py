"""Exact 3D IoU of two oriented boxes (polyhedron clipping), with the symmetries of docs/SPEC.md §5."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from ..geometry import box_corners
from .pose_errors import AXIAL_STEPS, Box, check_symmetry

# Faces of a box as cycles of corner indices of results.CORNER_SIGNS (index = 4 ix + 2 iy + iz).
_BOX_FACES = ((0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5))


Point = tuple[float, float, float]


def _clip_polygon(poly: list[Point], dist: list[float], eps: float) -> list[Point]:
    """Sutherland-Hodgman: the part of a convex polygon where the signed distance is <= eps."""
    out: list[Point] = []
    for i in range(len(poly)):
        p, q = poly[i - 1], poly[i]
        dp, dq = dist[i - 1], dist[i]
        q_in = dq <= eps
        if (dp <= eps) != q_in:
            # dp - dq is at least |eps| away from 0 here, so the division is safe.
            s = dp / (dp - dq)
            out.append((p[0] + (q[0] - p[0]) * s, p[1] + (q[1] - p[1]) * s, p[2] + (q[2] - p[2]) * s))
        if q_in:
            out.append(q)
    return out


def _hull_2d(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the convex hull of 2D points in counter-clockwise order (monotone chain);
    duplicate and collinear points are dropped."""
    order = sorted(range(len(points)), key=lambda i: points[i])

    def chain(idx: Iterable[int]) -> list[int]:
        h: list[int] = []
        for i in idx:
            bx, by = points[i]
            while len(h) >= 2:
                ox, oy = points[h[-2]]
                ax, ay = points[h[-1]]
                if (ax - ox) * (by - oy) - (ay - oy) * (bx - ox) > 0.0:
                    break
                h.pop()
            h.append(i)
        return h

    lower, upper = chain(order), chain(reversed(order))
    return lower[:-1] + upper[:-1]


def _clip_polyhedron(
    faces: list[list[Point]], axis: int, sign: float, offset: float, eps: float
) -> list[list[Point]]:
    """Clip a convex polyhedron (list of convex faces) by the half-space sign * p[axis] <= offset.

    The new face on the plane is the 2D convex hull of every vertex that lies on the plane
    afterwards; faces already on the plane are replaced by it, so none is counted twice
    (this is what makes touching and coincident faces safe).
    """
    if max(sign * p[axis] for f in faces for p in f) <= offset + eps:
        return faces  # nothing to cut (and nothing gets a second face on the plane)
    kept: list[list[Point]] = []
    on_plane: list[Point] = []
    for face in faces:
        clipped = _clip_polygon(face, [sign * p[axis] - offset for p in face], eps)
        if len(clipped) < 3:
            continue
        on = [abs(sign * p[axis] - offset) <= eps for p in clipped]
        on_plane.extend(p for p, o in zip(clipped, on, strict=True) if o)
        if not all(on):
            kept.append(clipped)
    if len(on_plane) >= 3:
        u, v = (axis + 1) % 3, (axis + 2) % 3
        hull = _hull_2d([(p[u], p[v]) for p in on_plane])
        if len(hull) >= 3:
            kept.append([on_plane[i] for i in hull])
    return kept


def _polyhedron_volume(faces: list[list[Point]]) -> float:
    """Volume of a convex polyhedron: tetrahedra from the vertex centroid (inside) to face fans."""
    if len(faces) < 4:
        return 0.0
    pts = [p for f in faces for p in f]
    n = len(pts)
    cx, cy, cz = sum(p[0] for p in pts) / n, sum(p[1] for p in pts) / n, sum(p[2] for p in pts) / n
    vol = 0.0
    for f in faces:
        ax, ay, az = f[0][0] - cx, f[0][1] - cy, f[0][2] - cz
        for i in range(1, len(f) - 1):
            bx, by, bz = f[i][0] - cx, f[i][1] - cy, f[i][2] - cz
            qx, qy, qz = f[i + 1][0] - cx, f[i + 1][1] - cy, f[i + 1][2] - cz
            vol += abs(ax * (by * qz - bz * qy) - ay * (bx * qz - bz * qx) + az * (bx * qy - by * qx))
    return vol / 6.0


def intersection_volume(a: Box, b: Box) -> float:
    """Exact volume (m^3) of the intersection of two oriented boxes.

    Works in the frame of ``a`` (where ``a`` is axis-aligned and centred, which also keeps the
    coordinates small): the faces of ``b`` are clipped by the six half-spaces of ``a``
    (Sutherland-Hodgman per face, plus a cap face per plane), and the clipped convex
    polyhedron's volume is summed from tetrahedra.
    """
    half_a = a.size / 2.0
    R = a.R.T @ b.R
    t = a.R.T @ (b.t - a.t)
    half_b = b.size / 2.0
    # Bounding spheres apart: disjoint, no clipping needed.
    if np.linalg.norm(t) > np.linalg.norm(half_a) + np.linalg.norm(half_b):
        return 0.0
    corners = [tuple(c) for c in box_corners(R, t, b.size).tolist()]
    faces = [[corners[i] for i in f] for f in _BOX_FACES]
    # Tolerance of "on the plane": relative to the scene's scale, far below any real extent.
    eps = 1e-12 * float(half_a.max() + half_b.max() + np.linalg.norm(t))
    for axis in range(3):
        for sign in (1.0, -1.0):
            faces = _clip_polyhedron(faces, axis, sign, float(half_a[axis]), eps)
            if not faces:
                return 0.0
    return _polyhedron_volume(faces)


def box_iou(a: Box, b: Box) -> float:
    """Exact IoU of two oriented boxes; 0 when the union has no volume."""
    inter = intersection_volume(a, b)
    union = a.volume + b.volume - inter
    if union <= 0.0:
        return 0.0
    return float(min(1.0, max(0.0, inter / union)))


def iou_3d(gt: Box, pred: Box, symmetry: str = "none") -> float:
    """Exact 3D IoU of docs/SPEC.md §5.4: for axial categories the best over ``pred`` turned about its own z
    by k * 18 degrees, k = 0..19; otherwise the plain box IoU."""
    check_symmetry(symmetry)
    if symmetry != "axial":
        return box_iou(gt, pred)
    return max(box_iou(gt, pred.rotated_about_z(2.0 * math.pi * k / AXIAL_STEPS)) for k in range(AXIAL_STEPS))
