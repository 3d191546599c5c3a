"""Pose errors of docs/SPEC.md §5: oriented boxes, symmetry-aware rotation error, translation error."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..categories import BY_NAME, SYMMETRIES
from ..errors import InputError
from ..geometry import rot_z, rotation_problem

# Orthonormality tolerance of a rotation given to the metrics (float32 poses pass easily).
_ROTATION_TOL = 1e-3

# Rotation steps of the prediction about its own z axis for axial categories (docs/SPEC.md §5.4): k * 18 deg.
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
        problem = rotation_problem(R, _ROTATION_TOL)
        if problem:
            raise InputError(f"{name}.R", problem)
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


def symmetry_of(category: str) -> str:
    """The symmetry (``none``, ``axial``, ``two_fold``) of a category name, from categories.py."""
    info = BY_NAME.get(category)
    if info is None:
        raise InputError("category", f"unknown category {category!r}; known: {sorted(BY_NAME)}")
    return info.symmetry


def check_symmetry(symmetry: str) -> None:
    if symmetry not in SYMMETRIES:
        raise InputError("symmetry", f"must be one of {SYMMETRIES}, got {symmetry!r}")


def _geodesic_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    cos = (np.trace(R1.T @ R2) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, float(cos)))))


def rotation_error_deg(R1: Any, R2: Any, symmetry: str = "none") -> float:
    """Rotation error in degrees, by symmetry (docs/SPEC.md §5.2).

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
    check_symmetry(symmetry)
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
