"""Per-axis rotation errors, and whether the predicted axis confidences rank the errors.

The rotation error of docs/SPEC.md §5.2 mixes both axes; these split it. The z error is the
angle between the true and the predicted z axis (every category has one). The x error is the
angle between the x axes: undefined for axial categories (their x is arbitrary), and for
two_fold categories the smaller of the angles to x and -x, so at most 90 degrees.

A confidence *ranks* the errors when instances with a higher confidence are more often right:
the AUROC of the confidence as a score for "within the threshold" (0.5 is chance, 1 a perfect
ranking) says how well.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .pose_errors import symmetry_of
from .report import PoseReport
from .tables import markdown_table

# The thresholds the confidences are scored against: an axis within 10 degrees, and the whole
# pose within 10deg5cm (docs/SPEC.md §5.6).
AXIS_THRESHOLD_DEG = 10.0
POSE_THRESHOLD = (10.0, 5.0)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def axis_errors_deg(R_true: Any, R_pred: Any, symmetry: str) -> tuple[float, float]:
    """The z-axis and x-axis errors of a predicted rotation, in degrees.

    Parameters
    ----------
    R_true, R_pred : (3, 3) array_like
        Object-to-camera rotations; columns are the object's x, y, z axes.
    symmetry : {"none", "axial", "two_fold"}
        The category's symmetry (docs/SPEC.md §2).

    Returns
    -------
    z_deg, x_deg : float
        ``x_deg`` is NaN for axial symmetry and at most 90 for two_fold.
    """
    gt, pred = np.asarray(R_true, dtype=np.float64), np.asarray(R_pred, dtype=np.float64)
    z = _angle_deg(gt[:, 2], pred[:, 2])
    if symmetry == "axial":
        return z, math.nan
    x = _angle_deg(gt[:, 0], pred[:, 0])
    return z, (min(x, 180.0 - x) if symmetry == "two_fold" else x)


def auroc(scores: Sequence[float], positives: Sequence[bool]) -> float:
    """Area under the ROC curve of ``scores`` for the labels ``positives`` (ties count one half).

    Returns NaN when either class is empty (no ranking to judge).
    """
    s = np.asarray(scores, dtype=np.float64)
    pos = np.asarray(positives, dtype=bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    # Mann-Whitney: mean rank of the positives, ties given their group's average (1-based) rank.
    _, group, counts = np.unique(s, return_inverse=True, return_counts=True)
    ranks = (np.cumsum(counts) - (counts - 1) / 2.0)[group]
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


@dataclass(frozen=True)
class AxisInstance:
    """One matched instance: its axis errors, pose errors and the predicted confidences."""

    category: str
    z_deg: float
    x_deg: float
    rotation_deg: float
    translation_cm: float
    z_confidence: float
    x_confidence: float

    @property
    def confidence(self) -> float:
        """One per-instance confidence: z's for axial categories, else the lower of the two."""
        return self.z_confidence if math.isnan(self.x_deg) else min(self.z_confidence, self.x_confidence)


@dataclass(frozen=True)
class AxisReport:
    """Per category (and the mean over categories): median axis errors, percent within 10
    degrees, and the AUROC of each confidence for its axis within 10 degrees and of the
    instance confidence for the pose within 10deg5cm. NaN where a value is undefined."""

    per_category: Mapping[str, Mapping[str, float]]
    mean: Mapping[str, float]

    def to_dict(self) -> dict[str, Any]:
        def clean(d):
            return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}

        return {"per_category": {c: clean(d) for c, d in self.per_category.items()}, "mean": clean(self.mean)}


AXIS_KEYS = ("n", "z_median_deg", "x_median_deg", "z_10deg", "x_10deg", "z_conf_auroc", "x_conf_auroc",
             "conf_auroc_10deg5cm")


def _summary(items: Sequence[AxisInstance]) -> dict[str, float]:
    z = np.array([i.z_deg for i in items])
    x = np.array([i.x_deg for i in items if not math.isnan(i.x_deg)])
    with_x = [i for i in items if not math.isnan(i.x_deg)]
    rot_t, cm_t = POSE_THRESHOLD
    return {
        "n": float(len(items)),
        "z_median_deg": float(np.median(z)) if len(z) else math.nan,
        "x_median_deg": float(np.median(x)) if len(x) else math.nan,
        "z_10deg": 100.0 * float(np.mean(z <= AXIS_THRESHOLD_DEG)) if len(z) else math.nan,
        "x_10deg": 100.0 * float(np.mean(x <= AXIS_THRESHOLD_DEG)) if len(x) else math.nan,
        "z_conf_auroc": auroc([i.z_confidence for i in items], z <= AXIS_THRESHOLD_DEG),
        "x_conf_auroc": auroc([i.x_confidence for i in with_x], x <= AXIS_THRESHOLD_DEG),
        "conf_auroc_10deg5cm": auroc([i.confidence for i in items],
                                     [i.rotation_deg <= rot_t and i.translation_cm <= cm_t for i in items]),
    }


def axis_instances(truth: Iterable[Mapping[str, Any]], lines: Iterable[Mapping[str, Any]],
                   report: PoseReport) -> list[AxisInstance]:
    """The instances that ``report`` (the pose report of ``truth`` against ``lines``) matched,
    with their axis errors and the predicted confidences.

    ``truth``: dicts with frame, object_id, category and R; ``lines``: predictions.jsonl records
    whose objects carry ``z_confidence`` and ``x_confidence``. The matching, the rotation and the
    translation errors are the report's own, so the two tables count the same instances.
    """
    true_R = {(g["frame"], g["object_id"]): g["R"] for g in truth}
    predicted = {(r["frame"], o["object_id"]): o for r in lines for o in r.get("objects", ())}
    out = []
    for e in report.instances:
        if not e.matched:
            continue
        o = predicted[(e.frame, e.object_id)]
        z, x = axis_errors_deg(true_R[(e.frame, e.object_id)], o["R"], symmetry_of(e.category))
        out.append(AxisInstance(e.category, z, x, e.rotation_deg, e.translation_cm,
                                float(o.get("z_confidence", math.nan)), float(o.get("x_confidence", math.nan))))
    return out


def axis_report(items: Sequence[AxisInstance]) -> AxisReport:
    """Summaries per category, in name order, and their unweighted mean (NaNs left out)."""
    per = {c: _summary([i for i in items if i.category == c]) for c in sorted({i.category for i in items})}
    mean = {}
    for k in AXIS_KEYS:
        values = [d[k] for d in per.values() if not math.isnan(d[k])]
        mean[k] = float(np.sum(values)) if k == "n" else (float(np.mean(values)) if values else math.nan)
    return AxisReport(per, mean)


def format_axis_report(report: AxisReport, digits: int = 1) -> str:
    """Markdown table of an AxisReport: one row per category and a mean row."""
    header = ["category", "n", "z median (deg)", "x median (deg)", "z <= 10deg %", "x <= 10deg %",
              "AUROC z_conf", "AUROC x_conf", "AUROC conf (10deg5cm)"]

    def cells(d):
        def f(v, nd=digits):
            return "-" if math.isnan(v) else f"{v:.{nd}f}"

        return [str(int(d["n"])), f(d["z_median_deg"]), f(d["x_median_deg"]), f(d["z_10deg"]), f(d["x_10deg"]),
                f(d["z_conf_auroc"], 2), f(d["x_conf_auroc"], 2), f(d["conf_auroc_10deg5cm"], 2)]

    rows = [[c, *cells(d)] for c, d in report.per_category.items()]
    rows.append(["mean", *cells(report.mean)])
    return markdown_table(header, rows)
