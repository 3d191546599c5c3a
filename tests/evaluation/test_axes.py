"""Per-axis errors and confidence AUROC (evaluation/axes.py), against references computed another way."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from builders import quaternion_matrix, rot_x
from hypothesis import given, settings
from hypothesis import strategies as st

from transnet_infer.evaluation import evaluate_poses, records_from_predictions, rotation_error_deg
from transnet_infer.evaluation.axes import (
    AxisInstance,
    auroc,
    axis_errors_deg,
    axis_instances,
    axis_report,
    format_axis_report,
)
from transnet_infer.geometry import rot_z

quaternions = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.2)


@settings(max_examples=40, deadline=None)
@given(quaternions, st.floats(0.0, math.pi))
def test_a_turn_about_z_moves_x_only_and_a_turn_about_x_moves_z_only(q, a):
    R = quaternion_matrix(q)
    deg = math.degrees(a)
    z, x = axis_errors_deg(R, R @ rot_z(a), "none")
    assert z == pytest.approx(0.0, abs=1e-5) and x == pytest.approx(deg, abs=1e-5)
    z, x = axis_errors_deg(R, R @ rot_z(a), "two_fold")
    assert x == pytest.approx(min(deg, 180.0 - deg), abs=1e-5) and x <= 90.0 + 1e-9
    z, x = axis_errors_deg(R, R @ rot_x(a), "axial")
    assert z == pytest.approx(deg, abs=1e-5) and math.isnan(x)


@settings(max_examples=40, deadline=None)
@given(quaternions, quaternions)
def test_no_axis_error_exceeds_the_geodesic_rotation_error(q1, q2):
    R1, R2 = quaternion_matrix(q1), quaternion_matrix(q2)
    z, x = axis_errors_deg(R1, R2, "none")
    geodesic = rotation_error_deg(R1, R2, "none")
    assert z <= geodesic + 1e-6 and x <= geodesic + 1e-6


def _auroc_brute(scores, labels) -> float:
    pos = [s for s, y in zip(scores, labels, strict=True) if y]
    neg = [s for s, y in zip(scores, labels, strict=True) if not y]
    if not pos or not neg:
        return math.nan
    return sum(1.0 if p > n else 0.5 if p == n else 0.0 for p, n in itertools.product(pos, neg)) / (len(pos) * len(neg))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([0.0, 0.1, 0.5, 0.9, 1.0]), st.booleans()), min_size=1, max_size=30))
def test_auroc_equals_the_pairwise_count_with_ties_as_halves(pairs):
    scores, labels = zip(*pairs, strict=True)
    expected = _auroc_brute(scores, labels)
    got = auroc(scores, labels)
    assert (math.isnan(expected) and math.isnan(got)) or got == pytest.approx(expected, abs=1e-12)


def test_report_per_category_and_confidences_that_rank_perfectly():
    R = np.eye(3)
    truth, objects = [], []
    for i, (deg, conf) in enumerate([(2.0, 0.9), (4.0, 0.8), (30.0, 0.2), (50.0, 0.1)]):
        truth.append({"frame": "f", "object_id": i, "category": "container", "R": R, "t": [0, 0, 1],
                      "size": [0.1, 0.1, 0.1]})
        objects.append({"object_id": i, "category": "container", "R": rot_z(math.radians(deg)).tolist(),
                        "t": [0, 0, 1], "size": [0.1, 0.1, 0.1], "z_confidence": 0.95, "x_confidence": conf})
    truth.append({"frame": "f", "object_id": 9, "category": "bottle", "R": R, "t": [0, 0, 1], "size": [0.1, 0.1, 0.2]})
    objects.append({"object_id": 9, "category": "water_cup", "R": R.tolist(), "t": [0, 0, 1],
                    "size": [0.1, 0.1, 0.1], "z_confidence": 1.0, "x_confidence": 1.0})  # another category
    lines = [{"frame": "f", "objects": objects}]
    report = evaluate_poses(truth, records_from_predictions(lines))
    items = axis_instances(truth, lines, report)
    assert [i.category for i in items] == ["container"] * 4
    assert items[2].confidence == pytest.approx(0.2)
    report = axis_report(items)
    c = report.per_category["container"]
    assert c["n"] == 4 and c["z_median_deg"] == pytest.approx(0.0, abs=1e-6)
    assert c["x_median_deg"] == pytest.approx(17.0, abs=1e-6)  # container is two_fold: 2, 4, 30, 50
    assert c["x_10deg"] == 50.0 and c["x_conf_auroc"] == 1.0
    assert math.isnan(c["z_conf_auroc"])  # every z is right: nothing to rank
    assert c["conf_auroc_10deg5cm"] == 1.0
    table = format_axis_report(report)
    assert "| container" in table and "| mean" in table
    assert report.to_dict()["per_category"]["container"]["z_conf_auroc"] is None


def test_axial_instances_use_the_z_confidence():
    item = AxisInstance("bottle", 3.0, math.nan, 3.0, 1.0, 0.7, 0.1)
    assert item.confidence == 0.7
