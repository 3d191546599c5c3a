"""The pose report: per-instance errors, threshold metrics per category, NOCS-style average
precision, accuracy curves (docs/METRICS.md)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..categories import BY_NAME
from ..errors import InputError
from ..inputs import is_number
from .iou import iou_3d
from .nocs_iou import iou_3d_nocs
from .pose_errors import Box, rotation_error_deg, symmetry_of, translation_error_cm

# (key, max rotation deg or None, max translation cm or None, min exact IoU or None,
#  min NOCS IoU or None). Pose thresholds pass with <= and IoU thresholds with a strict >, as in
#  the NOCS code (an IoU exactly on the threshold fails).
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
    """One instance's pose and size: a ground-truth or a predicted one (docs/SPEC.md §4.3 fields).

    ``frame`` is the frame key (``"<set>/<scene>/<frame id>"``), ``object_id`` the instance's
    label value; (frame, object_id) matches a prediction to its ground truth. ``score`` ranks a
    prediction for the average precision (docs/SPEC.md §4.3: 1.0 when none was given); ground truth
    ignores it.
    """

    frame: str
    object_id: int
    category: str
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    score: float = 1.0

    @classmethod
    def make(cls, frame: str, object_id: int, category: str, R: Any, t: Any, size: Any,
             score: Any = 1.0) -> PoseRecord:
        """Validated record with read-only float64 arrays."""
        box = Box.make(R, t, size, name=f"{frame}#{object_id}")
        if not is_number(score) or not math.isfinite(score):
            raise InputError(f"{frame}#{object_id}.score", f"expected a finite number, got {score!r}")
        return cls(str(frame), int(object_id), str(category), box.R, box.t, box.size, float(score))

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

    Rotation and translation: error <= threshold; IoU: IoU > threshold (strict, as the
    threshold metrics: the IoU curves start below 1 at 0 and end at 0 at 1). Unmatched instances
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
    """The pose report of docs/SPEC.md §5.6.

    Attributes
    ----------
    per_category : mapping category -> (mapping metric key -> percent)
        Categories with at least one ground-truth instance, in the order of categories.py.
    mean : mapping metric key -> percent
        Mean over those categories.
    ap_per_category, ap_mean : the same shape
        NOCS-style average precision (percent) of the score-ranked predictions, per metric key
        (:func:`average_precision`).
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
    ap_per_category: Mapping[str, Mapping[str, float]]
    ap_mean: Mapping[str, float]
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
            "ap": {"per_category": {c: dict(d) for c, d in self.ap_per_category.items()}, "mean": dict(self.ap_mean)},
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
    return PoseRecord.make(*(rec[k] for k in _RECORD_FIELDS), rec.get("score", 1.0))


def records_from_predictions(lines: Iterable[Mapping[str, Any]]) -> list[PoseRecord]:
    """PoseRecords of parsed ``predictions.jsonl`` lines (docs/SPEC.md §4.2); failed frames give none."""
    out: list[PoseRecord] = []
    for n, line in enumerate(lines):
        if "frame" not in line:
            raise InputError(f"predictions[{n}]", "has no 'frame' field")
        for j, obj in enumerate(line.get("objects", ())):
            missing = [k for k in _RECORD_FIELDS[1:] if k not in obj]
            if missing:
                raise InputError(f"predictions[{n}].objects[{j}]", f"missing field(s) {missing}")
            out.append(PoseRecord.make(line["frame"], *(obj[k] for k in _RECORD_FIELDS[1:]), obj.get("score", 1.0)))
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
            ok &= iou > iou_min
        if nocs_min is not None:
            ok &= iou_n > nocs_min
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
        "iou": (iou[None, :] > _CURVE_GRIDS["iou"][:, None]).mean(axis=1),
        "iou_nocs": (iou_n[None, :] > _CURVE_GRIDS["iou_nocs"][:, None]).mean(axis=1),
    }


def average_precision(scores: Any, hits: Any, n_truth: int) -> float:
    """Average precision (0..1) of score-ranked detections, interpolated as NOCS does.

    Parameters
    ----------
    scores : (n,) float
        One score per detection.
    hits : (n,) bool
        Whether each detection is a true positive (at the threshold in question).
    n_truth : int
        Ground-truth instances (the recall's denominator); 0 gives NaN.

    The detections are ranked by score, highest first; equal scores keep their given order (a
    stable sort: NOCS's ``argsort()[::-1]`` would reverse them). Precision and recall after each
    rank are padded with (recall 0, precision 0) in front and (recall 1, precision 0) behind;
    each precision becomes the maximum of those at its rank and after (the VOC envelope); AP is
    the sum, over the ranks where the recall grows, of the recall step times the precision
    there.
    """
    if n_truth <= 0:
        return math.nan
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    hits = np.asarray(hits, dtype=bool).reshape(-1)
    order = np.argsort(-scores, kind="stable")
    found = np.cumsum(hits[order])
    precision = np.concatenate([[0.0], found / np.arange(1, len(found) + 1), [0.0]])
    recall = np.concatenate([[0.0], found / n_truth, [1.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.flatnonzero(recall[1:] != recall[:-1]) + 1
    return float(np.sum((recall[steps] - recall[steps - 1]) * precision[steps]))


def _ap_table(
    by_cat: Mapping[str, list[InstanceErrors]], preds: Mapping[tuple[str, int], PoseRecord],
    gts: Mapping[tuple[str, int], PoseRecord],
) -> dict[str, dict[str, float]]:
    """Percent AP per category and metric key. The detections of a category are its
    predictions: a true positive where its ground truth (same key and category) passes the
    threshold; a false positive where it has none or one of another category."""
    table = {}
    for category, errs in by_cat.items():
        passes = _passes(errs)
        index = {(e.frame, e.object_id): i for i, e in enumerate(errs)}
        detections = [(key, p.score) for key, p in preds.items() if p.category == category]
        scores = [score for _, score in detections]
        truth_index = [index.get(key) if key in gts and gts[key].category == category else None
                       for key, _ in detections]
        table[category] = {
            metric: 100.0 * average_precision(
                scores, [i is not None and bool(ok[i]) for i in truth_index], len(errs))
            for metric, ok in passes.items()
        }
    return table


def evaluate_poses(
    ground_truth: Iterable[PoseRecord | Mapping[str, Any]],
    predictions: Iterable[PoseRecord | Mapping[str, Any]],
) -> PoseReport:
    """The pose report of docs/SPEC.md §5.6.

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
    ap_per_category = _ap_table(by_cat, preds, gts)
    ap_mean = {k: float(np.mean([d[k] for d in ap_per_category.values()])) if ap_per_category else math.nan
               for k in METRIC_KEYS}
    cat_curves = {c: _curves(errs) for c, errs in by_cat.items()}
    mean_curves = {
        k: np.mean([d[k] for d in cat_curves.values()], axis=0) if cat_curves else np.full(len(g), math.nan)
        for k, g in _CURVE_GRIDS.items()
    }
    return PoseReport(
        per_category=per_category,
        mean=mean,
        ap_per_category=ap_per_category,
        ap_mean=ap_mean,
        counts={c: len(errs) for c, errs in by_cat.items()},
        matched={c: sum(e.matched for e in errs) for c, errs in by_cat.items()},
        unmatched_predictions=unmatched,
        category_mismatches=mismatches,
        instances=instances,
        curves=AccuracyCurves(ROTATION_CURVE_DEG, TRANSLATION_CURVE_CM, IOU_CURVE, cat_curves, mean_curves),
    )
