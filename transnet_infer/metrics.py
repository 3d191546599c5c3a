"""Evaluation metrics of SPEC section 5: pose errors, 3D IoU, the pose report, depth and normals.

Only numpy. See docs/METRICS.md for the definitions, the threshold conventions and the legacy
(NOCS-compatible) IoU.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .categories import BY_NAME, SYMMETRIES
from .errors import InputError
from .results import box_corners

# ----------------------------------------------------------------------------------------------
# Boxes and rotations
# ----------------------------------------------------------------------------------------------

# Orthonormality tolerance of a rotation given to the metrics (float32 poses pass easily).
_ROTATION_TOL = 1e-3

# Rotation steps of the prediction about its own z axis for axial categories (SPEC 5): k * 18 deg.
AXIAL_STEPS = 20


@dataclass(frozen=True)
class Box:
    """An oriented box: pose (object to camera) and full extents, all float64, read-only.

    Build it with :meth:`Box.make`, which validates.
    """

    R: np.ndarray
    t: np.ndarray
    size: np.ndarray

    @classmethod
    def make(cls, R: Any, t: Any, size: Any, name: str = "box") -> Box:
        """Validated box; ``name`` prefixes the argument named in errors (``"pred.R"``)."""
        R = _array(R, (3, 3), f"{name}.R")
        t = _array(t, (3,), f"{name}.t")
        size = _array(size, (3,), f"{name}.size")
        if np.abs(R.T @ R - np.eye(3)).max() > _ROTATION_TOL or np.linalg.det(R) < 0:
            raise InputError(f"{name}.R", "is not a rotation matrix (R^T R != I or det < 0)")
        if (size < 0).any():
            raise InputError(f"{name}.size", f"extents must be >= 0, got {size.tolist()}")
        return cls(R, t, size)

    @property
    def volume(self) -> float:
        return float(np.prod(self.size))

    def rotated_about_z(self, angle: float) -> Box:
        """The same box turned by ``angle`` radians about its own z axis (R Rz(angle))."""
        R = self.R @ rot_z(angle)
        R.setflags(write=False)
        return Box(R, self.t, self.size)


def _array(a: Any, shape: tuple[int, ...], argument: str) -> np.ndarray:
    try:
        arr = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(argument, f"is not numeric ({exc})") from None
    if arr.shape != shape:
        raise InputError(argument, f"expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError(argument, "holds NaN or inf")
    arr.setflags(write=False)
    return arr


def rot_x(angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about x."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def symmetry_of(category: str) -> str:
    """The symmetry (``none``, ``axial``, ``two_fold``) of a category name, from categories.py."""
    info = BY_NAME.get(category)
    if info is None:
        raise InputError("category", f"unknown category {category!r}; known: {sorted(BY_NAME)}")
    return info.symmetry


def _check_symmetry(symmetry: str) -> None:
    if symmetry not in SYMMETRIES:
        raise InputError("symmetry", f"must be one of {SYMMETRIES}, got {symmetry!r}")


def _geodesic_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    cos = (np.trace(R1.T @ R2) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, float(cos)))))


def rotation_error_deg(R1: Any, R2: Any, symmetry: str = "none") -> float:
    """Rotation error in degrees, by symmetry (SPEC 5).

    Parameters
    ----------
    R1, R2 : (3, 3) array_like
        Rotations (object to camera).
    symmetry : {"none", "axial", "two_fold"}
        none: geodesic angle arccos((tr(R1^T R2) - 1) / 2); axial: angle between the z axes
        (third columns); two_fold: the smaller of the errors against R2 and R2 Rz(pi).

    Returns
    -------
    float
        Degrees in [0, 180]; every arccos argument is clamped to [-1, 1].
    """
    _check_symmetry(symmetry)
    R1 = _array(R1, (3, 3), "R1")
    R2 = _array(R2, (3, 3), "R2")
    if symmetry == "axial":
        z1, z2 = R1[:, 2], R2[:, 2]
        cos = float(z1 @ z2) / (float(np.linalg.norm(z1)) * float(np.linalg.norm(z2)))
        return math.degrees(math.acos(min(1.0, max(-1.0, cos))))
    err = _geodesic_deg(R1, R2)
    if symmetry == "two_fold":
        err = min(err, _geodesic_deg(R1, R2 @ rot_z(math.pi)))
    return err


def translation_error_cm(t1: Any, t2: Any) -> float:
    """Euclidean distance of two translations given in metres, in centimetres."""
    t1 = _array(t1, (3,), "t1")
    t2 = _array(t2, (3,), "t2")
    return float(np.linalg.norm(t1 - t2)) * 100.0


# ----------------------------------------------------------------------------------------------
# Exact 3D IoU of oriented boxes
# ----------------------------------------------------------------------------------------------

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
    """Exact 3D IoU of SPEC 5: for axial categories the best over ``pred`` turned about its own z
    by k * 18 degrees, k = 0..19; otherwise the plain box IoU."""
    _check_symmetry(symmetry)
    if symmetry != "axial":
        return box_iou(gt, pred)
    return max(box_iou(gt, pred.rotated_about_z(2.0 * math.pi * k / AXIAL_STEPS)) for k in range(AXIAL_STEPS))


# ----------------------------------------------------------------------------------------------
# NOCS-compatible (legacy) 3D IoU
# ----------------------------------------------------------------------------------------------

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
    _check_symmetry(symmetry)
    c_gt = _nocs_camera_corners(gt)
    if symmetry != "axial":
        return _nocs_asymmetric_iou(_nocs_camera_corners(pred), c_gt)
    best = 0.0
    for i in range(AXIAL_STEPS):
        c_pred = _nocs_camera_corners(pred, _nocs_rot_z4(2 * math.pi * i / float(AXIAL_STEPS)))
        best = max(best, _nocs_asymmetric_iou(c_pred, c_gt))
    return best


# ----------------------------------------------------------------------------------------------
# Pose report
# ----------------------------------------------------------------------------------------------

# (key, max rotation deg or None, max translation cm or None, min exact IoU or None,
#  min NOCS IoU or None). Pose thresholds pass with <= and IoU thresholds with >=, as NOCS does.
_THRESHOLDS: tuple[tuple[str, float | None, float | None, float | None, float | None], ...] = (
    ("3D25", None, None, 0.25, None),
    ("3D50", None, None, 0.50, None),
    ("3D75", None, None, 0.75, None),
    ("3D25_nocs", None, None, None, 0.25),
    ("3D50_nocs", None, None, None, 0.50),
    ("3D75_nocs", None, None, None, 0.75),
    ("5deg2cm", 5.0, 2.0, None, None),
    ("5deg5cm", 5.0, 5.0, None, None),
    ("10deg5cm", 10.0, 5.0, None, None),
    ("10deg10cm", 10.0, 10.0, None, None),
    ("5deg", 5.0, None, None, None),
    ("10deg", 10.0, None, None, None),
    ("2cm", None, 2.0, None, None),
    ("5cm", None, 5.0, None, None),
    ("10cm", None, 10.0, None, None),
)

METRIC_KEYS: tuple[str, ...] = tuple(k for k, *_ in _THRESHOLDS)



def _grid(stop: float, num: int) -> np.ndarray:
    g = np.linspace(0.0, stop, num)
    g.setflags(write=False)
    return g


# Threshold grids of the accuracy curves: 1 deg, 0.25 cm and 0.01 steps.
ROTATION_CURVE_DEG = _grid(60.0, 61)
TRANSLATION_CURVE_CM = _grid(15.0, 61)
IOU_CURVE = _grid(1.0, 101)
_CURVE_GRIDS = {"rotation": ROTATION_CURVE_DEG, "translation": TRANSLATION_CURVE_CM, "iou": IOU_CURVE,
                "iou_nocs": IOU_CURVE}


@dataclass(frozen=True)
class PoseRecord:
    """One instance's pose and size: a ground-truth or a predicted one (SPEC 4 fields).

    ``frame`` is the frame key (``"<set>/<scene>/<frame id>"``), ``object_id`` the instance's
    label value; (frame, object_id) matches a prediction to its ground truth.
    """

    frame: str
    object_id: int
    category: str
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray

    @classmethod
    def make(cls, frame: str, object_id: int, category: str, R: Any, t: Any, size: Any) -> PoseRecord:
        """Validated record with read-only float64 arrays."""
        box = Box.make(R, t, size, name=f"{frame}#{object_id}")
        return cls(str(frame), int(object_id), str(category), box.R, box.t, box.size)

    @property
    def box(self) -> Box:
        return Box(self.R, self.t, self.size)


@dataclass(frozen=True)
class InstanceErrors:
    """Errors of one ground-truth instance; NaN errors when it has no (usable) prediction."""

    frame: str
    object_id: int
    category: str
    matched: bool
    rotation_deg: float
    translation_cm: float
    iou: float
    iou_nocs: float

    def to_dict(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class AccuracyCurves:
    """Fraction (0..1) of ground-truth instances within each threshold, for plotting.

    Rotation and translation: error <= threshold; IoU: IoU >= threshold. Unmatched instances
    are failures at every threshold. ``per_category[c]`` and ``mean`` map "rotation",
    "translation", "iou", "iou_nocs" to arrays aligned with the threshold arrays.
    """

    rotation_deg: np.ndarray
    translation_cm: np.ndarray
    iou: np.ndarray
    per_category: Mapping[str, Mapping[str, np.ndarray]]
    mean: Mapping[str, np.ndarray]

    def to_dict(self) -> dict[str, Any]:
        return {
            "thresholds": {
                "rotation_deg": self.rotation_deg.tolist(),
                "translation_cm": self.translation_cm.tolist(),
                "iou": self.iou.tolist(),
            },
            "per_category": {c: {k: v.tolist() for k, v in d.items()} for c, d in self.per_category.items()},
            "mean": {k: v.tolist() for k, v in self.mean.items()},
        }


@dataclass(frozen=True)
class PoseReport:
    """The pose report of SPEC 5.

    Attributes
    ----------
    per_category : mapping category -> (mapping metric key -> percent)
        Categories with at least one ground-truth instance, in the order of categories.py.
    mean : mapping metric key -> percent
        Mean over those categories.
    counts : mapping category -> int
        Ground-truth instances per category.
    matched : mapping category -> int
        Ground-truth instances that had a prediction of the same category.
    unmatched_predictions : int
        Predictions whose (frame, object_id) is in no ground truth (ignored).
    category_mismatches : int
        Predictions whose category differs from their ground truth's (scored as failures).
    instances : tuple of InstanceErrors
        Per ground-truth instance, in input order.
    curves : AccuracyCurves
    """

    per_category: Mapping[str, Mapping[str, float]]
    mean: Mapping[str, float]
    counts: Mapping[str, int]
    matched: Mapping[str, int]
    unmatched_predictions: int
    category_mismatches: int
    instances: tuple[InstanceErrors, ...] = field(repr=False)
    curves: AccuracyCurves = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "metrics": list(METRIC_KEYS),
            "per_category": {c: dict(d) for c, d in self.per_category.items()},
            "mean": dict(self.mean),
            "counts": dict(self.counts),
            "matched": dict(self.matched),
            "unmatched_predictions": self.unmatched_predictions,
            "category_mismatches": self.category_mismatches,
            "instances": [i.to_dict() for i in self.instances],
            "curves": self.curves.to_dict(),
        }


_RECORD_FIELDS = ("frame", "object_id", "category", "R", "t", "size")


def _as_record(rec: PoseRecord | Mapping[str, Any], argument: str) -> PoseRecord:
    if isinstance(rec, PoseRecord):
        return rec
    if not isinstance(rec, Mapping):
        raise InputError(argument, f"expected a PoseRecord or a mapping, got {type(rec).__name__}")
    missing = [k for k in _RECORD_FIELDS if k not in rec]
    if missing:
        raise InputError(argument, f"missing field(s) {missing}")
    return PoseRecord.make(*(rec[k] for k in _RECORD_FIELDS))


def records_from_predictions(lines: Iterable[Mapping[str, Any]]) -> list[PoseRecord]:
    """PoseRecords of parsed ``predictions.jsonl`` lines (SPEC 4); failed frames give none."""
    out: list[PoseRecord] = []
    for n, line in enumerate(lines):
        if "frame" not in line:
            raise InputError(f"predictions[{n}]", "has no 'frame' field")
        for j, obj in enumerate(line.get("objects", ())):
            missing = [k for k in _RECORD_FIELDS[1:] if k not in obj]
            if missing:
                raise InputError(f"predictions[{n}].objects[{j}]", f"missing field(s) {missing}")
            out.append(PoseRecord.make(line["frame"], *(obj[k] for k in _RECORD_FIELDS[1:])))
    return out


def instance_errors(gt: PoseRecord, pred: PoseRecord | None) -> InstanceErrors:
    """Errors of one ground-truth instance against its prediction (None or another category:
    unmatched, NaN errors)."""
    symmetry = symmetry_of(gt.category)
    if pred is None or pred.category != gt.category:
        nan = math.nan
        return InstanceErrors(gt.frame, gt.object_id, gt.category, False, nan, nan, nan, nan)
    return InstanceErrors(
        gt.frame,
        gt.object_id,
        gt.category,
        True,
        rotation_error_deg(gt.R, pred.R, symmetry),
        translation_error_cm(gt.t, pred.t),
        iou_3d(gt.box, pred.box, symmetry),
        iou_3d_nocs(gt.box, pred.box, symmetry),
    )


def _passes(errs: list[InstanceErrors]) -> dict[str, np.ndarray]:
    # NaN compares False, so unmatched instances fail every threshold.
    rot = np.array([e.rotation_deg for e in errs])
    tra = np.array([e.translation_cm for e in errs])
    iou = np.array([e.iou for e in errs])
    iou_n = np.array([e.iou_nocs for e in errs])
    out = {}
    for key, r_max, t_max, iou_min, nocs_min in _THRESHOLDS:
        ok = np.ones(len(errs), dtype=bool)
        if r_max is not None:
            ok &= rot <= r_max
        if t_max is not None:
            ok &= tra <= t_max
        if iou_min is not None:
            ok &= iou >= iou_min
        if nocs_min is not None:
            ok &= iou_n >= nocs_min
        out[key] = ok
    return out


def _curves(errs: list[InstanceErrors]) -> dict[str, np.ndarray]:
    rot = np.array([e.rotation_deg for e in errs])
    tra = np.array([e.translation_cm for e in errs])
    iou = np.array([e.iou for e in errs])
    iou_n = np.array([e.iou_nocs for e in errs])
    return {
        "rotation": (rot[None, :] <= _CURVE_GRIDS["rotation"][:, None]).mean(axis=1),
        "translation": (tra[None, :] <= _CURVE_GRIDS["translation"][:, None]).mean(axis=1),
        "iou": (iou[None, :] >= _CURVE_GRIDS["iou"][:, None]).mean(axis=1),
        "iou_nocs": (iou_n[None, :] >= _CURVE_GRIDS["iou_nocs"][:, None]).mean(axis=1),
    }


def evaluate_poses(
    ground_truth: Iterable[PoseRecord | Mapping[str, Any]],
    predictions: Iterable[PoseRecord | Mapping[str, Any]],
) -> PoseReport:
    """The pose report of SPEC 5.

    Parameters
    ----------
    ground_truth, predictions : iterables of PoseRecord or mappings
        Mappings need the fields frame, object_id, category, R, t, size. Predictions match
        ground truth by (frame, object_id); at most one record per key on each side.

    Returns
    -------
    PoseReport
        Percent of ground-truth instances passing each threshold of ``METRIC_KEYS``, per
        category and averaged over the categories that have ground truth. A ground-truth
        instance without a prediction of its category counts as a failure.
    """
    gts: dict[tuple[str, int], PoseRecord] = {}
    for n, g in enumerate(ground_truth):
        rec = _as_record(g, f"ground_truth[{n}]")
        if rec.category not in BY_NAME:
            raise InputError(f"ground_truth[{n}].category",
                             f"unknown category {rec.category!r}; known: {sorted(BY_NAME)}")
        key = (rec.frame, rec.object_id)
        if key in gts:
            raise InputError(f"ground_truth[{n}]", f"duplicate instance frame={key[0]!r} object_id={key[1]}")
        gts[key] = rec
    preds: dict[tuple[str, int], PoseRecord] = {}
    for n, p in enumerate(predictions):
        rec = _as_record(p, f"predictions[{n}]")
        key = (rec.frame, rec.object_id)
        if key in preds:
            raise InputError(f"predictions[{n}]", f"duplicate instance frame={key[0]!r} object_id={key[1]}")
        preds[key] = rec

    instances = tuple(instance_errors(g, preds.get(k)) for k, g in gts.items())
    mismatches = sum(1 for k, g in gts.items() if k in preds and preds[k].category != g.category)
    unmatched = sum(1 for k in preds if k not in gts)

    by_cat: dict[str, list[InstanceErrors]] = {}
    for name in BY_NAME:
        errs = [e for e in instances if e.category == name]
        if errs:
            by_cat[name] = errs
    per_category = {
        c: {k: 100.0 * float(v.mean()) for k, v in _passes(errs).items()} for c, errs in by_cat.items()
    }
    mean = {k: float(np.mean([d[k] for d in per_category.values()])) if per_category else math.nan
            for k in METRIC_KEYS}
    cat_curves = {c: _curves(errs) for c, errs in by_cat.items()}
    mean_curves = {
        k: np.mean([d[k] for d in cat_curves.values()], axis=0) if cat_curves else np.full(len(g), math.nan)
        for k, g in _CURVE_GRIDS.items()
    }
    return PoseReport(
        per_category=per_category,
        mean=mean,
        counts={c: len(errs) for c, errs in by_cat.items()},
        matched={c: sum(e.matched for e in errs) for c, errs in by_cat.items()},
        unmatched_predictions=unmatched,
        category_mismatches=mismatches,
        instances=instances,
        curves=AccuracyCurves(ROTATION_CURVE_DEG, TRANSLATION_CURVE_CM, IOU_CURVE, cat_curves, mean_curves),
    )


# ----------------------------------------------------------------------------------------------
# Depth and normal metrics
# ----------------------------------------------------------------------------------------------


def _mask_of(mask: Any, shape: tuple[int, ...], argument: str) -> np.ndarray:
    m = np.asarray(mask)
    if m.shape != shape:
        raise InputError(argument, f"expected shape {shape}, got {m.shape}")
    return m.astype(bool)


@dataclass(frozen=True)
class DepthMetrics:
    """Pooled depth metrics (SPEC 5); NaN fields when no pixel was scored.

    rmse_m, mae_m in metres; rel unitless; delta_105, delta_110, delta_125 in percent.
    """

    rmse_m: float
    rel: float
    mae_m: float
    delta_105: float
    delta_110: float
    delta_125: float
    n_pixels: int

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class DepthAccumulator:
    """Pools depth errors over frames: ``add(pred, gt, mask)`` per frame, ``result()`` at the end.

    Scored pixels: inside ``mask`` with a finite ground-truth depth > 0. A predicted depth that is
    not finite or <= 0 on a scored pixel is taken as 0: its absolute error is d, its relative
    error 1, and it fails every delta threshold.
    """

    DELTAS = (1.05, 1.10, 1.25)

    def __init__(self) -> None:
        self._n = 0
        self._sq = 0.0
        self._abs = 0.0
        self._rel = 0.0
        self._delta = [0, 0, 0]

    def add(self, pred: Any, gt: Any, mask: Any) -> None:
        """Accumulate one frame; ``pred`` and ``gt`` (H, W) metres, ``mask`` (H, W) bool."""
        gt = np.asarray(gt, dtype=np.float64)
        if gt.ndim != 2:
            raise InputError("gt", f"expected an (H, W) depth map, got shape {gt.shape}")
        pred = np.asarray(pred, dtype=np.float64)
        if pred.shape != gt.shape:
            raise InputError("pred", f"expected shape {gt.shape} (that of gt), got {pred.shape}")
        m = _mask_of(mask, gt.shape, "mask")
        scored = m & np.isfinite(gt) & (gt > 0)
        d = gt[scored]
        p = pred[scored]
        p = np.where(np.isfinite(p) & (p > 0), p, 0.0)
        err = np.abs(p - d)
        self._n += d.size
        self._sq += float(np.sum(err**2))
        self._abs += float(np.sum(err))
        self._rel += float(np.sum(err / d))
        valid = p > 0
        ratio = np.maximum(p[valid] / d[valid], d[valid] / p[valid])
        for i, thr in enumerate(self.DELTAS):
            self._delta[i] += int(np.count_nonzero(ratio < thr))

    def merge(self, other: DepthAccumulator) -> None:
        """Add the pixels pooled by ``other`` (e.g. one frame's, or another worker's)."""
        self._n += other._n
        self._sq += other._sq
        self._abs += other._abs
        self._rel += other._rel
        self._delta = [a + b for a, b in zip(self._delta, other._delta, strict=True)]

    def state(self) -> dict[str, Any]:
        """The pooled sums, JSON-ready; ``from_state`` restores them (resumable evaluations)."""
        return {"n": self._n, "sq": self._sq, "abs": self._abs, "rel": self._rel, "delta": list(self._delta)}

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> DepthAccumulator:
        acc = cls()
        acc._n, acc._sq, acc._abs, acc._rel = (int(state["n"]), float(state["sq"]), float(state["abs"]),
                                               float(state["rel"]))
        acc._delta = [int(v) for v in state["delta"]]
        return acc

    def result(self) -> DepthMetrics:
        if self._n == 0:
            nan = math.nan
            return DepthMetrics(nan, nan, nan, nan, nan, nan, 0)
        n = self._n
        return DepthMetrics(
            math.sqrt(self._sq / n), self._rel / n, self._abs / n,
            *(100.0 * c / n for c in self._delta), n,
        )


@dataclass(frozen=True)
class NormalMetrics:
    """Pooled normal metrics (SPEC 5); angles in radians, ``under_*`` in percent."""

    rmse_rad: float
    mae_rad: float
    under_11_25: float
    under_22_5: float
    under_30: float
    n_pixels: int

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class NormalAccumulator:
    """Pools normal angle errors over frames: ``add(pred, gt, mask)``, ``result()``.

    Scored pixels: inside ``mask`` where the ground-truth normal is finite and non-zero. Both
    vectors are normalised; theta = atan2(|p x g|, p . g). A predicted normal that is zero or
    not finite on a scored pixel counts as theta = pi / 2 (no information), failing every
    threshold.
    """

    THRESHOLDS_DEG = (11.25, 22.5, 30.0)

    def __init__(self) -> None:
        self._n = 0
        self._sq = 0.0
        self._sum = 0.0
        self._under = [0, 0, 0]

    def add(self, pred: Any, gt: Any, mask: Any) -> None:
        """Accumulate one frame; ``pred`` and ``gt`` (H, W, 3), ``mask`` (H, W) bool."""
        gt = np.asarray(gt, dtype=np.float64)
        if gt.ndim != 3 or gt.shape[2] != 3:
            raise InputError("gt", f"expected an (H, W, 3) normal map, got shape {gt.shape}")
        pred = np.asarray(pred, dtype=np.float64)
        if pred.shape != gt.shape:
            raise InputError("pred", f"expected shape {gt.shape} (that of gt), got {pred.shape}")
        m = _mask_of(mask, gt.shape[:2], "mask")
        g_norm = np.linalg.norm(gt, axis=2)
        scored = m & np.isfinite(g_norm) & (g_norm > 0)
        g = gt[scored] / g_norm[scored][:, None]
        p = pred[scored]
        p_norm = np.linalg.norm(p, axis=1)
        p_ok = np.isfinite(p_norm) & (p_norm > 0)
        theta = np.full(g.shape[0], math.pi / 2)
        pu = p[p_ok] / p_norm[p_ok][:, None]
        gv = g[p_ok]
        theta[p_ok] = np.arctan2(np.linalg.norm(np.cross(pu, gv), axis=1), np.sum(pu * gv, axis=1))
        self._n += theta.size
        self._sq += float(np.sum(theta**2))
        self._sum += float(np.sum(theta))
        for i, thr in enumerate(self.THRESHOLDS_DEG):
            self._under[i] += int(np.count_nonzero(theta < math.radians(thr)))

    def merge(self, other: NormalAccumulator) -> None:
        """Add the pixels pooled by ``other``."""
        self._n += other._n
        self._sq += other._sq
        self._sum += other._sum
        self._under = [a + b for a, b in zip(self._under, other._under, strict=True)]

    def state(self) -> dict[str, Any]:
        """The pooled sums, JSON-ready; ``from_state`` restores them."""
        return {"n": self._n, "sq": self._sq, "sum": self._sum, "under": list(self._under)}

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> NormalAccumulator:
        acc = cls()
        acc._n, acc._sq, acc._sum = int(state["n"]), float(state["sq"]), float(state["sum"])
        acc._under = [int(v) for v in state["under"]]
        return acc

    def result(self) -> NormalMetrics:
        if self._n == 0:
            nan = math.nan
            return NormalMetrics(nan, nan, nan, nan, nan, 0)
        n = self._n
        return NormalMetrics(math.sqrt(self._sq / n), self._sum / n, *(100.0 * c / n for c in self._under), n)


# ----------------------------------------------------------------------------------------------
# Text tables
# ----------------------------------------------------------------------------------------------


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table, the first column left-aligned and the others right-aligned."""
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.ljust(w) if i == 0 else c.rjust(w)
                                 for i, (c, w) in enumerate(zip(cells, widths, strict=True))) + " |"

    sep = "|" + "|".join(("-" * (w + 2)) if i == 0 else ("-" * (w + 1) + ":") for i, w in enumerate(widths)) + "|"
    return "\n".join([line(header), sep, *(line(r) for r in rows)])


def format_pose_report(report: PoseReport, keys: Iterable[str] = METRIC_KEYS, digits: int = 1) -> str:
    """Markdown table: one row per category and a mean row, one column per metric (percent)."""
    keys = list(keys)
    unknown = [k for k in keys if k not in METRIC_KEYS]
    if unknown:
        raise InputError("keys", f"unknown metric(s) {unknown}; known: {list(METRIC_KEYS)}")
    header = ["category", "n", "matched", *keys]
    rows = [
        [c, str(report.counts[c]), str(report.matched[c]), *(f"{d[k]:.{digits}f}" for k in keys)]
        for c, d in report.per_category.items()
    ]
    rows.append(["mean", str(sum(report.counts.values())), str(sum(report.matched.values())),
                 *(f"{report.mean[k]:.{digits}f}" for k in keys)])
    return markdown_table(header, rows)


def format_pixel_metrics(
    depth: DepthMetrics | Mapping[str, DepthMetrics] | None = None,
    normals: NormalMetrics | Mapping[str, NormalMetrics] | None = None,
) -> str:
    """Markdown tables of the depth and/or normal metrics (whichever is given).

    Each argument is one result (an unlabelled row) or a mapping ``{row label: result}``.
    """
    def rows(given):
        return given.items() if isinstance(given, Mapping) else [("", given)]

    parts = []
    if depth is not None:
        parts.append(markdown_table(
            ["depth", "pixels", "RMSE (m)", "REL", "MAE (m)", "d1.05 %", "d1.10 %", "d1.25 %"],
            [[label, str(d.n_pixels), f"{d.rmse_m:.4f}", f"{d.rel:.4f}", f"{d.mae_m:.4f}",
              f"{d.delta_105:.2f}", f"{d.delta_110:.2f}", f"{d.delta_125:.2f}"] for label, d in rows(depth)],
        ))
    if normals is not None:
        parts.append(markdown_table(
            ["normals", "pixels", "RMSE (rad)", "MAE (rad)", "<11.25 %", "<22.5 %", "<30 %"],
            [[label, str(n.n_pixels), f"{n.rmse_rad:.4f}", f"{n.mae_rad:.4f}",
              f"{n.under_11_25:.2f}", f"{n.under_22_5:.2f}", f"{n.under_30:.2f}"] for label, n in rows(normals)],
        ))
    if not parts:
        raise InputError("depth/normals", "give at least one of them")
    return "\n\n".join(parts)
