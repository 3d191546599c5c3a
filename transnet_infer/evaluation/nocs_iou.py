"""The NOCS-compatible (legacy) 3D IoU: the NOCS evaluation code's construction, re-implemented (docs/METRICS.md)."""

from __future__ import annotations

import math

import numpy as np

from ..geometry import rot_z
from .pose_errors import AXIAL_STEPS, Box, check_symmetry

# Corner sign table in the order of the NOCS code's box builder (y slowest, then x, then z; +
# before -). The legacy IoU pairs corner k of one box with corner k of the other, so only the
# pairing matters for its value; the order is kept so that np.prod multiplies in the same order.
_NOCS_SIGNS = np.array(
    [[sx, sy, sz] for sy in (1, -1) for sx in (1, -1) for sz in (1, -1)], dtype=np.float64
).T


def _nocs_camera_corners(box: Box, rot: np.ndarray | None = None) -> np.ndarray:
    """(3, 8) corners in the camera frame through a 4 x 4 [R | t] (times an object-frame
    rotation ``rot``), with homogeneous coordinates, as the legacy code does."""
    rt = np.eye(4)
    rt[:3, :3] = box.R
    rt[:3, 3] = box.t
    if rot is not None:
        rt = rt @ rot
    corners = _NOCS_SIGNS * (box.size[:, None] / 2.0)
    homo = rt @ np.vstack([corners, np.ones((1, 8), dtype=np.float32)])
    return homo[:3, :] / homo[3, :]


def _nocs_extents(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The legacy "box" of a (3, 8) corner array: max and min over axis 0.

    This is the bug of NOCS issue 47: the reduction runs over the coordinates (x, y, z) of each
    corner, giving one max and one min per corner (8-vectors), not per-axis extents. Swapping in
    ``axis=1`` here would give the camera-frame axis-aligned boxes instead.
    """
    return np.amax(corners, axis=0), np.amin(corners, axis=0)


def _nocs_asymmetric_iou(c1: np.ndarray, c2: np.ndarray) -> float:
    max1, min1 = _nocs_extents(c1)
    max2, min2 = _nocs_extents(c2)
    overlap_min = np.maximum(min1, min2)
    overlap_max = np.minimum(max1, max2)
    inter = 0.0 if np.amin(overlap_max - overlap_min) < 0 else float(np.prod(overlap_max - overlap_min))
    union = float(np.prod(max1 - min1) + np.prod(max2 - min2) - inter)
    # The legacy code divides unguarded; a zero union (degenerate boxes) is scored 0 here.
    return inter / union if union > 0.0 else 0.0


def _nocs_rot_z4(angle: float) -> np.ndarray:
    rot = np.eye(4)
    rot[:3, :3] = rot_z(angle)
    return rot


def iou_3d_nocs(gt: Box, pred: Box, symmetry: str = "none") -> float:
    """NOCS-compatible 3D IoU (legacy formula; for comparison with published tables only).

    Reproduces the NOCS / GPV-Pose evaluation's ``asymmetric_3d_iou``: camera-frame corners as a
    3 x 8 array, then max/min over the wrong axis (see :func:`_nocs_extents`), an "overlap" of
    the two resulting 8-dimensional intervals, and for axial categories the best over the
    prediction turned about its own symmetry axis (z here, y in NOCS) by 2 pi i / 20. It depends
    on where the camera is and is lenient about rotation and translation; never use it alone.
    """
    check_symmetry(symmetry)
    c_gt = _nocs_camera_corners(gt)
    if symmetry != "axial":
        return _nocs_asymmetric_iou(_nocs_camera_corners(pred), c_gt)
    best = 0.0
    for i in range(AXIAL_STEPS):
        c_pred = _nocs_camera_corners(pred, _nocs_rot_z4(2 * math.pi * i / float(AXIAL_STEPS)))
        best = max(best, _nocs_asymmetric_iou(c_pred, c_gt))
    return best
