"""NOCS-style average precision, checked against a transcription of the procedure written here
from its description, and the strict ">" of IoU thresholds (NOCS) in the metrics and curves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from transnet_infer.evaluation import IOU_CURVE, PoseRecord, average_precision, evaluate_poses
from transnet_infer.evaluation import report as report_module


def reference_ap(scores, hits, n_truth) -> float:
    """The NOCS procedure, step by step: rank the detections by score (ties in the order given),
    take precision and recall after each rank, give each recall level the best precision at
    that recall or beyond (0 where there is none), and add up recall step times that precision."""
    ranked = sorted(range(len(scores)), key=lambda i: -scores[i])  # sorted() is stable
    points, found = [], 0
    for rank, i in enumerate(ranked, start=1):
        found += bool(hits[i])
        points.append((found / n_truth, found / rank))
    total, previous = 0.0, 0.0
    for level in sorted({r for r, _ in points}):
        if level > previous:
            total += (level - previous) * max(p for r, p in points if r >= level)
            previous = level
    return total


def test_a_hand_computed_case():
    # 3 ground truths; ranked hit, miss, hit: precision 1, 1/2, 2/3 at recall 1/3, 1/3, 2/3.
    assert average_precision([0.9, 0.8, 0.7], [True, False, True], 3) == pytest.approx(1 / 3 + 1 / 3 * 2 / 3)
    assert average_precision([0.7, 0.9, 0.8], [True, True, False], 3) == pytest.approx(1 / 3 + 1 / 3 * 2 / 3)
    assert average_precision([], [], 2) == 0.0
    assert math.isnan(average_precision([1.0], [True], 0))
    assert average_precision([1.0, 1.0], [True, True], 2) == 1.0


@pytest.mark.parametrize("seed", range(40))
def test_it_matches_the_transcription_of_the_procedure(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 30))
    # Coarse scores: many ties, which keep their given order.
    scores = rng.integers(0, 4, n) / 4.0 if seed % 2 else rng.random(n)
    hits = rng.random(n) < rng.random()
    n_truth = int(hits.sum() + rng.integers(0, 5)) or 1
    assert average_precision(scores, hits, n_truth) == pytest.approx(reference_ap(scores.tolist(), hits, n_truth),
                                                                     abs=1e-12)


def _record(i: int, category: str = "bowl", dx: float = 0.0, score: float = 1.0) -> PoseRecord:
    return PoseRecord.make("s/f/000000", i, category, np.eye(3), [dx, 0.0, 1.0], [0.1, 0.1, 0.1], score)


def test_the_report_ranks_predictions_by_score_and_counts_false_positives():
    truth = [_record(i) for i in range(1, 5)]
    # Translation errors 0, 3, 0, 3 cm; scores rank the misses of 2cm first.
    preds = [_record(1, score=0.2), _record(2, dx=0.03, score=0.9), _record(3, score=0.1),
             _record(4, dx=0.03, score=0.8)]
    # A prediction without ground truth and one of the wrong category: false positives of their own categories.
    preds += [_record(9, score=0.95), PoseRecord.make("s/f/000000", 7, "bowl", np.eye(3), [0, 0, 1],
                                                      [0.1, 0.1, 0.1], 0.05)]
    report = evaluate_poses(truth, preds)
    assert report.per_category["bowl"]["2cm"] == 50.0
    hits = [False, False, False, True, True, False]  # in score order: 9, 2, 4, 1, 3, 7
    scores = [0.95, 0.9, 0.8, 0.2, 0.1, 0.05]
    assert report.ap_per_category["bowl"]["2cm"] == pytest.approx(100.0 * reference_ap(scores, hits, 4))
    assert report.ap_mean["2cm"] == report.ap_per_category["bowl"]["2cm"]
    assert report.to_dict()["ap"]["per_category"]["bowl"]["5cm"] == pytest.approx(100.0 * reference_ap(
        scores, [False, True, True, True, True, False], 4))


def test_a_prediction_of_another_category_is_a_false_positive_of_that_category():
    truth = [_record(1, "bowl"), _record(2, "bottle")]
    preds = [_record(1, "bottle", score=0.9), _record(2, "bottle", score=0.5)]
    report = evaluate_poses(truth, preds)
    assert report.ap_per_category["bowl"]["10cm"] == 0.0
    assert report.ap_per_category["bottle"]["10cm"] == pytest.approx(100.0 * reference_ap([0.9, 0.5],
                                                                                         [False, True], 1))


def test_an_iou_on_the_threshold_fails_as_in_nocs(monkeypatch):
    monkeypatch.setattr(report_module, "iou_3d", lambda *a: 0.5)
    monkeypatch.setattr(report_module, "iou_3d_nocs", lambda *a: 0.75)
    report = evaluate_poses([_record(1)], [_record(1)])
    d = report.per_category["bowl"]
    assert (d["3D25"], d["3D50"], d["3D75"]) == (100.0, 0.0, 0.0)
    assert (d["3D25_nocs"], d["3D50_nocs"], d["3D75_nocs"]) == (100.0, 100.0, 0.0)
    # The curves use the same strict ">": passed below 0.5, failed from 0.5 on.
    curve = report.curves.per_category["bowl"]["iou"]
    assert curve[np.isclose(IOU_CURVE, 0.49)] == 1.0 and curve[np.isclose(IOU_CURVE, 0.5)] == 0.0
    nocs_curve = report.curves.per_category["bowl"]["iou_nocs"]
    assert nocs_curve[np.isclose(IOU_CURVE, 0.74)] == 1.0 and nocs_curve[np.isclose(IOU_CURVE, 0.75)] == 0.0


def test_a_bad_score_is_refused():
    with pytest.raises(ValueError, match=r"s/f/000000#1.score: expected a finite number"):
        _record(1, score=float("nan"))
