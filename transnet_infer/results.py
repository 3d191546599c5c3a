"""Frozen result records of an estimate, and their JSON form (docs/SPEC.md §4.2, §4.3)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .geometry import box_corners


def _frozen(a: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.array(a, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"expected shape {shape}, got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class InstanceEstimate:
    """The pose and size of one instance.

    Attributes
    ----------
    object_id : int
        The instance's label value in the input label image, or its index in a mask stack.
    category : str
        Category name (docs/SPEC.md §2.1).
    R : (3, 3) ndarray
        Object-to-camera rotation; columns are the object's x, y, z axes in camera coordinates.
    t : (3,) ndarray
        Box centre in the camera frame, metres.
    size : (3,) ndarray
        Full box extents, metres.
    score : float
        The detection score given with the mask (1.0 when none was given).
    z_confidence, x_confidence : float
        The network's confidences in its z and x axes, in (0, 1). Axial categories ignore x. Where
        the x axis was read from the silhouette (the handle graph, docs/SPEC.md §2.8),
        ``x_confidence`` is that reading's: the probability of the azimuth bins it averaged.
    corners : (8, 3) ndarray
        Box corners in the camera frame (order of ``CORNER_SIGNS``).
    """

    object_id: int
    category: str
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    score: float
    z_confidence: float
    x_confidence: float
    corners: np.ndarray = field(repr=False)

    @classmethod
    def make(
        cls,
        object_id: int,
        category: str,
        R: np.ndarray,
        t: np.ndarray,
        size: np.ndarray,
        score: float,
        z_confidence: float,
        x_confidence: float,
    ) -> InstanceEstimate:
        """Build a record with read-only arrays and its corners computed."""
        R, t, size = _frozen(R, (3, 3)), _frozen(t, (3,)), _frozen(size, (3,))
        return cls(
            int(object_id),
            str(category),
            R,
            t,
            size,
            float(score),
            float(z_confidence),
            float(x_confidence),
            _frozen(box_corners(R, t, size), (8, 3)),
        )

    def to_dict(self) -> dict[str, Any]:
        """The docs/SPEC.md §4.3 object entry, plus the axis confidences."""
        return {
            "object_id": self.object_id,
            "category": self.category,
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "size": self.size.tolist(),
            "score": self.score,
            "z_confidence": self.z_confidence,
            "x_confidence": self.x_confidence,
        }


@dataclass(frozen=True)
class SkippedInstance:
    """An instance that was asked for but could not be estimated, and why."""

    object_id: int
    category: str | None
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"object_id": self.object_id, "category": self.category, "reason": self.reason}


@dataclass(frozen=True)
class FrameEstimate:
    """Everything one ``Estimator.estimate`` call returns.

    Attributes
    ----------
    instances : tuple of InstanceEstimate
        Estimated instances, in the order they were given.
    skipped : tuple of SkippedInstance
        Instances that could not be estimated, with reasons.
    timings : mapping of str to float
        Seconds spent in each part of the call (crop, stage1, points, stage2, rotation, total).
    """

    instances: tuple[InstanceEstimate, ...]
    skipped: tuple[SkippedInstance, ...]
    timings: Mapping[str, float] = field(default_factory=dict, compare=False)

    def to_dict(self, frame: str | None = None) -> dict[str, Any]:
        """One line of ``predictions.jsonl`` (docs/SPEC.md §4.2)."""
        d: dict[str, Any] = {}
        if frame is not None:
            d["frame"] = frame
        d["objects"] = [i.to_dict() for i in self.instances]
        d["skipped"] = [s.to_dict() for s in self.skipped]
        return d


@dataclass(frozen=True)
class InstancePatches:
    """Stage 1 of one instance: its crop and the networks' completed depth and normals.

    All arrays are (P, P[, 3]) patches of the square ``box`` (``crop.CropBox``), read-only.

    Attributes
    ----------
    object_id : int
    category : str
    box : CropBox
        The square of the image the patches sample (``box.to_image`` maps patch pixels back).
    mask : bool array
    raw_depth : float32 array
        The sensor depth, metres, 0 where invalid.
    completed_depth : float32 array
        Metres.
    normals : float32 array
        Unit normals, camera frame (not yet flipped toward the camera).
    """

    object_id: int
    category: str
    box: Any
    mask: np.ndarray
    raw_depth: np.ndarray
    completed_depth: np.ndarray
    normals: np.ndarray

    @classmethod
    def make(cls, object_id: int, category: str, box: Any, mask, raw_depth, completed_depth,
             normals) -> InstancePatches:
        def frozen(a: np.ndarray) -> np.ndarray:
            a = np.array(a)
            a.setflags(write=False)
            return a

        return cls(int(object_id), category, box, frozen(mask), frozen(raw_depth), frozen(completed_depth),
                   frozen(normals))
